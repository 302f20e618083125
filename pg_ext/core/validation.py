"""Checks of hyperparameters, once for every face: core's configs, the SB3 classes, the TorchRL losses and trainers.

Each check raises ``ValueError`` with a message that names the parameter, the value it
got and what it accepts, e.g. ``"LSRS: step_size must be > 0; got -0.02"`` or
``"PG: n_steps must be an integer >= 1; got 2.5"``, and returns the value as a plain
Python ``int``/``float``/``bool``:

- :func:`check_int`: a real integer (``int`` or a numpy integer; not a bool, not a float
  such as 2.5 or 8.0) in a range;
- :func:`check_float`: a finite real number (``int``, ``float`` or a numpy scalar; not a
  bool) in a range, each end open or closed; nan and inf never pass;
- :func:`check_choice`: one of a few values; :func:`check_bool`: True or False.

The search methods' hyperparameters are checked by their configs
(:class:`pg_ext.core.searchers.LSRSConfig`, :class:`~pg_ext.core.searchers.CEMConfig`).
PG's and QVAC's defaults are their configs' (:class:`pg_ext.core.configs.PGConfig`,
:class:`~pg_ext.core.configs.QVACConfig`), but their hyperparameters are spread over an
SB3 algorithm and a TorchRL loss and trainer, under partly different names, so the rules
live here, once, in two tables, :func:`pg_rules` and :func:`qvac_rules` (name ->
:class:`Rule`): the configs check their fields with them, and each face passes the values
it takes to :func:`validate_pg_hyperparameters` or :func:`validate_qvac_hyperparameters`
under its own names. Where the faces name one quantity differently (SB3's ``ent_coef``,
TorchRL's ``entropy_coeff``) both names map to one rule, so the message names the
parameter the user wrote.
"""

from __future__ import annotations

import difflib
import functools
import inspect
import math
import numbers
from dataclasses import dataclass
from typing import Any
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = [
    "Rule",
    "check_bool",
    "check_choice",
    "check_float",
    "check_int",
    "keyword_arguments",
    "pg_rules",
    "qvac_rules",
    "validate_hyperparameters",
    "validate_pg_hyperparameters",
    "validate_qvac_hyperparameters",
]

# SB3 PG's ``returns`` and QVAC's ``rollout`` / ``critic_target``: defined here so every face reads one list
PG_RETURNS = ("reward_to_go", "trajectory")
QVAC_ROLLOUTS = ("episodes", "steps")
QVAC_CRITIC_TARGETS = ("td", "lambda")
CONSISTENCY_DETACH = (None, "q", "v")


# ------------------------------------------------------------------------------ helpers


def keyword_arguments(cls: type, given: Mapping[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """The keywords an ``__init__`` took in ``**`` (``given``) over their ``defaults``.

    A name that is not one of them is the ``TypeError`` Python raises for an unknown keyword,
    with the closest of the class's own names as a hint.
    """
    for name in given:
        if name not in defaults:
            known = [*inspect.signature(cls.__init__).parameters, *defaults]
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise TypeError(f"{cls.__name__}.__init__() got an unexpected keyword argument {name!r}{hint}")
    return {**defaults, **given}


def _prefix(owner: str | None) -> str:
    return f"{owner}: " if owner else ""


def _show(value: Any) -> str:
    """repr of a value, numpy scalars as the Python number they hold (``-0.02``, not ``np.float64(-0.02)``)."""
    if isinstance(value, np.generic):
        value = value.item()
    return repr(value)


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def _is_int(value: Any) -> bool:
    return isinstance(value, (numbers.Integral, np.integer)) and not _is_bool(value)


def _is_real(value: Any) -> bool:
    return isinstance(value, (numbers.Real, np.integer, np.floating)) and not _is_bool(value)


def _range_text(low, high, low_open: bool = False, high_open: bool = False) -> str:
    if low is None and high is None:
        return ""
    if high is None:
        return f"{'>' if low_open else '>='} {low}"
    if low is None:
        return f"{'<' if high_open else '<='} {high}"
    return f"in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"


def _in_range(value, low, high, low_open: bool, high_open: bool) -> bool:
    if low is not None and (value <= low if low_open else value < low):
        return False
    if high is not None and (value >= high if high_open else value > high):
        return False
    return True


def check_int(name: str, value: Any, low: int | None = None, high: int | None = None, *,
              optional: bool = False, owner: str | None = None) -> int | None:
    """``value`` as an ``int`` if it is an integer in [low, high] (None: unbounded), else ``ValueError``.

    Bools and floats (2.5, and 8.0 too) are refused; numpy integers are accepted.
    ``optional``: None is accepted (and returned).
    """
    if optional and value is None:
        return None
    what = _range_text(low, high)
    none = " or None" if optional else ""
    if not _is_int(value):
        raise ValueError(f"{_prefix(owner)}{name} must be an integer{' ' + what if what else ''}{none}; "
                         f"got {_show(value)}")
    value = int(value)
    if not _in_range(value, low, high, False, False):
        raise ValueError(f"{_prefix(owner)}{name} must be {what}{none}; got {value}")
    return value


def check_float(name: str, value: Any, low: float | None = None, high: float | None = None, *,
                low_open: bool = False, high_open: bool = False, optional: bool = False,
                owner: str | None = None) -> float | None:
    """``value`` as a ``float`` if it is a finite real number in the range, else ``ValueError``.

    The range is [low, high] with ``low_open``/``high_open`` making an end open (None:
    unbounded). nan and +-inf are refused whatever the range; so are bools and non-numbers.
    ``optional``: None is accepted (and returned).
    """
    if optional and value is None:
        return None
    what = _range_text(low, high, low_open, high_open)
    none = " or None" if optional else ""
    if not _is_real(value):
        raise ValueError(f"{_prefix(owner)}{name} must be a real number{' ' + what if what else ''}{none}; "
                         f"got {_show(value)}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{_prefix(owner)}{name} must be finite{' and ' + what if what else ''}{none}; "
                         f"got {_show(value)}")
    if not _in_range(value, low, high, low_open, high_open):
        raise ValueError(f"{_prefix(owner)}{name} must be {what}{none}; got {_show(value)}")
    return value


def _alternatives(choices: Sequence[Any]) -> str:
    shown = [_show(c) for c in choices]
    return shown[0] if len(shown) == 1 else ", ".join(shown[:-1]) + " or " + shown[-1]


def check_choice(name: str, value: Any, choices: Sequence[Any], *, owner: str | None = None) -> Any:
    """``value`` if it is one of ``choices``, else ``ValueError`` listing them."""
    try:
        known = not _is_bool(value) and value in choices
    except Exception:  # noqa: BLE001 - an array or another odd value is simply not a choice
        known = False
    if not known:
        raise ValueError(f"{_prefix(owner)}unknown {name} {_show(value)}; {name} must be {_alternatives(choices)}")
    return value


def check_bool(name: str, value: Any, *, owner: str | None = None) -> bool:
    """``value`` as a ``bool`` if it is True or False (a numpy bool too), else ``ValueError``."""
    if not _is_bool(value):
        raise ValueError(f"{_prefix(owner)}{name} must be True or False; got {_show(value)}")
    return bool(value)


# ------------------------------------------------------------------------------ rules


@dataclass(frozen=True)
class Rule:
    """What one hyperparameter accepts; :meth:`check` applies it.

    ``kind``: ``"int"`` (:func:`check_int`), ``"float"`` (:func:`check_float`),
    ``"choice"`` (:func:`check_choice` over ``choices``) or ``"bool"``. ``schedule``
    (floats): a callable is accepted too, as SB3 takes a schedule of the progress
    remaining; its value at the start, ``value(1.0)``, is checked.
    """

    kind: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    optional: bool = False
    choices: tuple = ()
    schedule: bool = False

    def check(self, name: str, value: Any, owner: str | None = None) -> Any:
        if self.kind == "int":
            return check_int(name, value, self.low, self.high, optional=self.optional, owner=owner)
        if self.kind == "float":
            if self.schedule and callable(value):
                check_float(f"{name}(1.0)", value(1.0), self.low, self.high, low_open=self.low_open,
                            high_open=self.high_open, owner=owner)
                return value
            return check_float(name, value, self.low, self.high, low_open=self.low_open, high_open=self.high_open,
                               optional=self.optional, owner=owner)
        if self.kind == "choice":
            return check_choice(name, value, self.choices, owner=owner)
        if self.kind == "bool":
            return check_bool(name, value, owner=owner)
        raise AssertionError(f"unknown rule kind {self.kind!r}")


def _positive(optional: bool = False, schedule: bool = False) -> Rule:
    return Rule("float", low=0, low_open=True, optional=optional, schedule=schedule)


_NONNEGATIVE = Rule("float", low=0)
_UNIT = Rule("float", low=0, high=1)
_FLAG = Rule("bool")


def _count(low: int, optional: bool = False) -> Rule:
    return Rule("int", low=low, optional=optional)


def validate_hyperparameters(owner: str, rules: Mapping[str, Rule], values: Mapping[str, Any]) -> dict[str, Any]:
    """Check each of ``values`` (name -> value) against its rule; the values back, normalised.

    A name without a rule is a ``TypeError`` (a face passing a parameter core does not know).
    """
    unknown = sorted(set(values) - set(rules))
    if unknown:
        raise TypeError(f"{owner}: no validation rule for {unknown}; known: {sorted(rules)}")
    return {name: rules[name].check(name, value, owner) for name, value in values.items()}


def _shared_rules() -> dict[str, Rule]:
    """What PG and QVAC share: discounting, step sizes, the entropy bonus, gradient clipping, critic SGD."""
    from pg_ext.core.critics import CRITIC_KINDS, TD_TARGETS

    return {
        # learning rates: SB3's actor rate may be a schedule
        "learning_rate": _positive(schedule=True),
        "actor_learning_rate": _positive(),
        "critic_learning_rate": _positive(),
        "value_learning_rate": _positive(optional=True),
        "gamma": _UNIT,
        # rollout / batch sizes
        "n_steps": _count(1),
        "total_frames": _count(1),
        "frames_per_batch": _count(1),
        "optim_steps_per_batch": _count(1),
        "split_trajs": _FLAG,
        # the entropy bonus (SB3's ent_coef, TorchRL's entropy_coeff) and its Monte-Carlo draws
        "ent_coef": _NONNEGATIVE,
        "entropy_coeff": _NONNEGATIVE,
        "samples_mc_entropy": _count(1),
        # gradient clipping (SB3's max_grad_norm, TorchRL trainers' clip_norm); a negative
        # norm would flip the gradient's sign
        "max_grad_norm": _positive(optional=True),
        "clip_norm": _positive(optional=True),
        "clip_grad_norm": _FLAG,
        # critics
        "critic": Rule("choice", choices=CRITIC_KINDS),
        "td_target": Rule("choice", choices=TD_TARGETS),
        "n_critic_epochs": _count(0),
        "critic_batch_size": _count(1),
        "value_coeff": _NONNEGATIVE,
    }


@functools.cache
def pg_rules() -> dict[str, Rule]:
    """The rules of REINFORCE's hyperparameters (SB3 :class:`~pg_ext.sb3.PG`, TorchRL ``PGLoss``, ``PGTrainer``).

    Built on first use: the choices come from :mod:`pg_ext.core.score` and
    :mod:`pg_ext.core.critics`, which import torch, and the search methods' configs
    import this module without needing it.
    """
    from pg_ext.core.score import BASELINE_ESTIMATES, BASELINES, FORMS

    return {
        **_shared_rules(),
        "baseline": Rule("choice", choices=BASELINES),
        "returns": Rule("choice", choices=PG_RETURNS),
        "form": Rule("choice", choices=FORMS),
        # SB3 PG's one estimate for both batch baselines; "independent" needs a second batch it does not collect
        "baseline_estimate": Rule("choice", choices=tuple(e for e in BASELINE_ESTIMATES if e != "independent")),
        "baseline_decay": _UNIT,
        "optimal_estimate": Rule("choice", choices=BASELINE_ESTIMATES),
        "mean_estimate": Rule("choice", choices=BASELINE_ESTIMATES),
        "state_discount": _FLAG,
        "allow_partial_trajectories": _FLAG,
        # the Gaussian policy's initial log std: any finite number
        "log_std_init": Rule("float"),
    }


@functools.cache
def qvac_rules() -> dict[str, Rule]:
    """The rules of QVAC's hyperparameters (SB3 :class:`~pg_ext.sb3.QVAC`, TorchRL ``QVACLoss``, ``QVACTrainer``)."""
    return {
        **_shared_rules(),
        "rollout": Rule("choice", choices=QVAC_ROLLOUTS),
        "critic_target": Rule("choice", choices=QVAC_CRITIC_TARGETS),
        "gae_lambda": _UNIT,
        "lmbda": _UNIT,  # TorchRL's name of gae_lambda
        "normalize_advantage": _FLAG,
        # the actor's passes: SB3's epochs and minibatches, TorchRL's steps per batch
        "n_actor_epochs": _count(1),
        "actor_batch_size": _count(1, optional=True),
        "critic_steps": _count(0),
        "actor_steps": _count(0),
        "minibatch_size": _count(1, optional=True),
        # PPO's clip range of the surrogate (SB3's clip_range, TorchRL's clip_epsilon)
        "clip_range": _positive(optional=True),
        "clip_epsilon": _positive(optional=True),
        # the consistency penalty of (8.15)
        "consistency_coef": _NONNEGATIVE,
        "consistency_coeff": _NONNEGATIVE,
        "n_consistency_samples": _count(1),
        "consistency_samples": _count(1),
        "consistency_detach": Rule("choice", choices=CONSISTENCY_DETACH),
        "qvalue_coeff": _NONNEGATIVE,
    }


def validate_pg_hyperparameters(owner: str, **values: Any) -> dict[str, Any]:
    """Check PG's hyperparameters given by name (see :func:`pg_rules`); ``ValueError`` naming the first bad one."""
    return validate_hyperparameters(owner, pg_rules(), values)


def validate_qvac_hyperparameters(owner: str, **values: Any) -> dict[str, Any]:
    """Check QVAC's hyperparameters given by name (see :func:`qvac_rules`); ``ValueError`` naming the first bad one.

    With both ``critic_steps`` and ``actor_steps`` given, they may not both be 0 (an
    iteration would do nothing).
    """
    out = validate_hyperparameters(owner, qvac_rules(), values)
    if out.get("critic_steps") == 0 and out.get("actor_steps") == 0:
        raise ValueError(f"{owner}: critic_steps and actor_steps must be >= 0, not both 0; got 0, 0")
    return out
