"""TorchRL losses for the chapter's policy gradients: :class:`PGLoss` (8.8)-(8.12) and :class:`QVACLoss` (8.13)-(8.18).

Both are :class:`torchrl.objectives.LossModule` s: keys declared in one ``_AcceptedKeys``
dataclass (renamed with ``set_keys``), outputs named ``loss_*``, a
:class:`~torchrl.modules.ProbabilisticActor` for the policy and
:class:`~torchrl.modules.ValueOperator` s for the critics, built the usual way (the q
critic's ``in_keys`` include the action key).

None of the math lives here. The gradient of :class:`PGLoss` is
:func:`pg_ext.core.score.policy_gradient`'s estimate; the TD losses, the advantage and
the consistency penalty of :class:`QVACLoss` are :mod:`pg_ext.core.critics`'. This module
only moves tensors between TensorDicts and those functions: it reshapes a batch into
trajectories, checks that it has the layout the estimator needs, and wraps the TorchRL
networks as plain tensor functions.

Both losses run the same checks on every batch first (``_check_batch``): every entry they
read is present under its configured key (KeyError naming it; a missing done or
terminated flag is not taken to mean "never ends"), the batch has a valid step, the
action has the shape of the actor's actions, and the values read are finite (ValueError
naming the entry, row and step).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import distributions as D
from torch import nn
from torch.func import functional_call
from torchrl.modules.distributions import has_analytic_entropy
from torchrl.objectives.common import LossModule

from pg_ext.core.configs import PG_DEFAULTS as _PG
from pg_ext.core.configs import QVAC_DEFAULTS as _QVAC
from pg_ext.core.critics import (
    advantage,
    advantage_actor_loss,
    batch_next_actions,
    clipped_surrogate_loss,
    normalize_advantages,
    qvac_critic_losses,
    segment_ends,
    v_td_loss,
)
from pg_ext.core.returns import discounted_return
from pg_ext.core.score import (
    TrajectoryBatch,
    policy_gradient,
    policy_parameters,
)
from pg_ext.core.validation import validate_pg_hyperparameters, validate_qvac_hyperparameters

__all__ = ["PGLoss", "QVACLoss", "TrajectoryLayoutError"]

_DISCRETE_DISTRIBUTIONS = (D.Categorical, D.OneHotCategorical, D.Bernoulli, D.Binomial, D.Geometric, D.Poisson,
                           D.Multinomial, D.RelaxedOneHotCategorical)


class TrajectoryLayoutError(ValueError):
    """A batch lacks the trajectory structure a loss needs (time along the last batch dimension)."""


# --------------------------------------------------------------------------------- glue helpers


def _key_str(key: NestedKey) -> str:
    return key if isinstance(key, str) else ".".join(key)


@dataclass(frozen=True)
class _Features:
    """Some entries of a TensorDict as one flat feature vector, and back.

    Core's functions take tensors ``(..., d)``; TorchRL networks read named entries. The
    entries ``keys`` (event shapes ``shapes``, after the batch dims) are flattened and
    concatenated in this order, and :meth:`split` undoes it.
    """

    keys: tuple
    shapes: tuple
    dtypes: tuple

    @classmethod
    def of(cls, td: TensorDictBase, keys: Sequence[NestedKey]) -> _Features:
        missing = [k for k in keys if k not in td.keys(True)]
        if missing:
            raise KeyError(f"the batch has no entry {[_key_str(k) for k in missing]} (the networks' in_keys); "
                           f"it holds {sorted(_key_str(k) for k in td.keys(True, True))}")
        tensors = [td.get(k) for k in keys]
        return cls(tuple(keys), tuple(t.shape[td.batch_dims:] for t in tensors), tuple(t.dtype for t in tensors))

    @property
    def sizes(self) -> list[int]:
        return [int(torch.Size(s).numel()) for s in self.shapes]

    def cat(self, td: TensorDictBase, dtype: torch.dtype) -> torch.Tensor:
        batch = td.batch_size
        return torch.cat([td.get(k).reshape(*batch, -1).to(dtype) for k in self.keys], dim=-1)

    def split(self, x: torch.Tensor, keys: Sequence[NestedKey] | None = None) -> dict:
        batch = x.shape[:-1]
        pieces = torch.split(x, self.sizes, dim=-1)
        out = {}
        for k, shape, dtype, piece in zip(self.keys, self.shapes, self.dtypes, pieces):
            if keys is None or k in keys:
                t = piece.reshape(*batch, *shape)
                out[k] = t if t.dtype == dtype or dtype.is_floating_point else t.to(dtype)
        return out


def _td_from(entries: dict, batch) -> TensorDict:
    td = TensorDict({}, batch_size=batch)
    for k, v in entries.items():
        td.set(k, v)
    return td


@contextlib.contextmanager
def _no_distribution_validation():
    """Distributions built under ``vmap`` cannot run their data-dependent argument checks."""
    previous = D.Distribution._validate_args
    D.Distribution.set_default_validate_args(False)
    try:
        yield
    finally:
        D.Distribution.set_default_validate_args(previous)


def _sum_to(lp: torch.Tensor, ndim: int) -> torch.Tensor:
    while lp.ndim > ndim:
        lp = lp.sum(-1)
    return lp


def _distribution_class(actor: nn.Module):
    for m in actor.modules():
        cls = getattr(m, "distribution_class", None)
        if isinstance(cls, type):
            return cls
    return None


def _is_discrete_actor(actor: nn.Module, action_key: NestedKey) -> tuple[bool, str]:
    """Whether a TorchRL actor acts in a discrete space, and what said so."""
    cls = _distribution_class(actor)
    if cls is not None and issubclass(cls, _DISCRETE_DISTRIBUTIONS):
        return True, f"distribution {cls.__name__}"
    spec = getattr(actor, "spec", None)
    if spec is not None:
        try:
            leaf = spec[action_key] if action_key in spec.keys(True) else None
        except (KeyError, AttributeError, TypeError):
            leaf = None
        if leaf is not None and getattr(leaf, "domain", None) == "discrete":
            return True, f"action spec {type(leaf).__name__}"
    return False, ""


def _check_probabilistic_actor(actor, loss_name: str) -> None:
    if not isinstance(actor, ProbabilisticTensorDictSequential):
        raise ValueError(f"{loss_name} needs a probabilistic actor (e.g. torchrl.modules.ProbabilisticActor) whose "
                         f"get_dist gives u_theta(. | x); got {type(actor).__name__}")


def _entropy_bonus(actor: nn.Module, td: TensorDictBase, mask: torch.Tensor | None, coeff: float,
                   samples: int) -> dict:
    """``entropy``, the policy's entropy averaged over the valid steps of ``td``, and
    ``loss_entropy`` = -coeff x entropy: the exploration bonus of TorchRL's A2C and PPO losses
    (``entropy_coeff``) and of SB3's ``ent_coef``, not part of the chapter's estimators.
    ``mask`` None: every step is valid. ``coeff`` 0: no bonus, no entries (nothing is computed).

    The distribution's own entropy where it has one (a Normal, a Categorical: TorchRL's
    ``has_analytic_entropy``); otherwise (a TanhNormal) the Monte-Carlo estimate
    -mean_j log u_theta(u_j | x) over ``samples`` reparameterised draws u_j, as TorchRL's
    losses estimate it, so the bonus has a gradient.
    """
    if coeff == 0:
        return {}
    dist = actor.get_dist(td.select(*actor.in_keys, strict=True))
    if has_analytic_entropy(dist):
        entropy = dist.entropy()
    else:
        entropy = -dist.log_prob(dist.rsample((samples,))).mean(0)
    entropy = _sum_to(entropy, td.batch_dims)
    if mask is None:
        mean = entropy.mean()
    else:
        weights = mask.to(entropy.dtype)
        mean = (entropy * weights).sum() / weights.sum().clamp(min=1.0)
    return {"entropy": mean.detach(), "loss_entropy": -coeff * mean}


class _ActorLogProb(nn.Module):
    """log u_theta(u | x) of a TorchRL actor as a function of tensors: ``forward(obs, actions)``.

    ``obs`` is the actor's in_keys flattened by ``features``; ``actions`` is ``(..., m)``
    with the action's event shape flattened to m (restored, and cast back to an integer
    dtype for index actions, before ``log_prob``). Log-probabilities are summed over the
    action's event axes, so the result has shape ``obs.shape[:-1]``.
    """

    def __init__(self, actor: nn.Module, features: _Features, action_shape: torch.Size, action_dtype: torch.dtype):
        super().__init__()
        self.actor = actor
        self.features = features
        self.action_shape = action_shape
        self.action_dtype = action_dtype

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        batch = obs.shape[:-1]
        td = _td_from(self.features.split(obs), batch)
        dist = self.actor.get_dist(td)
        a = actions.reshape(*batch, *self.action_shape)
        if not self.action_dtype.is_floating_point:
            a = a.round().to(self.action_dtype)
        return _sum_to(dist.log_prob(a), len(batch))


class _ValueFunction(nn.Module):
    """A TorchRL value network v(x) on flat features: ``forward(obs) -> (...)`` (core's VCritic interface)."""

    def __init__(self, network: nn.Module, features: _Features, out_key: NestedKey):
        super().__init__()
        self.network = network
        self.features = features
        self.in_keys = [k for k in network.in_keys]
        self.out_key = out_key

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        td = _td_from(self.features.split(obs, self.in_keys), obs.shape[:-1])
        out = self.network(td).get(self.out_key)
        return out.squeeze(-1) if out.shape[-1:] == (1,) else out


class _QFunction(nn.Module):
    """A TorchRL q network q(x, u) on flat features: ``forward(obs, actions) -> (...)`` (core's QCritic interface)."""

    def __init__(self, network: nn.Module, features: _Features, action_key: NestedKey, action_shape: torch.Size,
                 out_key: NestedKey):
        super().__init__()
        self.network = network
        self.features = features
        self.in_keys = [k for k in network.in_keys if k != action_key]
        self.action_key = action_key
        self.action_shape = action_shape
        self.out_key = out_key

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        batch = obs.shape[:-1]
        entries = self.features.split(obs, self.in_keys)
        entries[self.action_key] = actions.reshape(*batch, *self.action_shape)
        out = self.network(_td_from(entries, batch)).get(self.out_key)
        return out.squeeze(-1) if out.shape[-1:] == (1,) else out


def _flag(td: TensorDictBase, key: NestedKey, default: bool | None = None) -> torch.Tensor:
    """A per-step boolean entry (``(..., 1)`` squeezed) of a TensorDict.

    Where it is absent: the constant ``default`` (the mask: every step valid), or, with no
    default, KeyError -- a missing done or terminated flag must not read as "never ends".
    """
    t = td.get(key, None)
    if t is None:
        if default is None:
            raise KeyError(f"the batch has no {_key_str(key)!r} entry")
        return torch.full(td.batch_size, default, dtype=torch.bool, device=td.device)
    t = t.bool()
    while t.ndim > td.batch_dims:
        t = t.any(-1) if t.shape[-1] != 1 else t.squeeze(-1)
    return t


def _scalar_per_step(td: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
    t = td.get(key, None)
    if t is None:
        raise KeyError(f"the batch has no {what} {_key_str(key)!r}")
    if t.ndim == td.batch_dims + 1 and t.shape[-1] == 1:
        t = t.squeeze(-1)
    if t.shape != td.batch_size:
        raise ValueError(f"{what} {_key_str(key)!r} must hold one scalar per step (shape {tuple(td.batch_size)} or "
                         f"{(*tuple(td.batch_size), 1)}); got {tuple(t.shape)}")
    return t


# --------------------------------------------------------------------------------- batch checks
#
# What both losses check on a batch before any math, through _check_batch. They exist because
# each of these inputs otherwise gives a wrong number or an error far from its cause: a missing
# entry reads as None (AttributeError: 'NoneType' ...), a missing done flag as "never ends", an
# empty batch fails in a reshape, a NaN goes through the critics' TD losses to NaN losses, and an
# action narrower than the actor's is broadcast by log_prob (PGLoss's gradient then doubles).


@dataclass(frozen=True)
class _Entry:
    """An entry a loss reads: its key in the batch, what it is (for messages), and the
    ``set_keys`` name that renames it (None for a network's in_key)."""

    key: NestedKey
    what: str
    setting: str | None = None
    finite: bool = True

    def describe(self) -> str:
        renamed = f", set_keys({self.setting}=...)" if self.setting else ""
        return f"{_key_str(self.key)!r} ({self.what}{renamed})"


def _next(key: NestedKey) -> NestedKey:
    return unravel_key(("next", key))


def _unique(entries: Sequence[_Entry]) -> list[_Entry]:
    """The entries with each key once (the first mention: actor and critics share observations)."""
    seen, out = set(), []
    for e in entries:
        k = unravel_key(e.key)
        if k not in seen:
            seen.add(k)
            out.append(e)
    return out


def _step_entries(keys, *, terminated: bool) -> list[_Entry]:
    """The per-step entries of a loss's ``tensor_keys``: the action, the reward and the done
    flag, and the terminated flag where a TD target bootstraps (a critic is fitted)."""
    entries = [_Entry(keys.action, "action", "action"), _Entry(_next(keys.reward), "reward", "reward"),
               _Entry(_next(keys.done), "done flag, where episodes end", "done", finite=False)]
    if terminated:
        entries.append(_Entry(_next(keys.terminated), "terminated flag, where TD targets stop bootstrapping",
                              "terminated", finite=False))
    return entries


def _require_entries(td: TensorDictBase, entries: Sequence[_Entry], loss_name: str) -> None:
    """KeyError naming every entry the loss reads that the batch lacks, under the configured keys.

    Without it a missing entry reads as None deep inside the loss, and a missing done or
    terminated flag would silently mean "episodes never end".
    """
    keys = td.keys(True)
    missing = [e for e in entries if e.key not in keys]
    if missing:
        raise KeyError(f"{loss_name}: the batch has no {', '.join(e.describe() for e in missing)}; it holds "
                       f"{sorted(_key_str(k) for k in td.keys(True, True))}")


def _require_steps(td: TensorDictBase, valid: torch.Tensor, loss_name: str, mask_key: NestedKey) -> None:
    """ValueError on an empty batch, or one whose steps are all padding: no step to average over."""
    if td.batch_size.numel() == 0:  # (not td.numel(), which counts an empty batch as 1)
        raise ValueError(f"{loss_name}: empty batch (batch_size {tuple(td.batch_size)}); it needs at least one step")
    if not bool(valid.any()):
        raise ValueError(f"{loss_name}: the batch has no valid step (every {_key_str(mask_key)!r} entry is False)")


def _require_actor_action_shape(actor: nn.Module, td: TensorDictBase, action_key: NestedKey, loss_name: str) -> None:
    """ValueError when the batch's action per step has another shape than the actor's actions.

    log_prob broadcasts a narrower action against the distribution (a (.., 1) action against
    a 2-d Gaussian gives two log-densities per step), so the loss would be computed, wrong:
    PGLoss's gradient comes out exactly twice the right one for a 1-wide action. The actor's
    shape is that of one sample at one step (drawn with the RNG state restored afterwards, so
    the check changes no later draw): the distributions' batch and event shapes do not give
    it (TorchRL's OneHotCategorical reports no event shape).
    """
    one = td.reshape(-1)[:1].select(*actor.in_keys, strict=True)
    device = td.device if td.device is not None and td.device.type != "cpu" else None
    with torch.no_grad(), _no_distribution_validation(), torch.random.fork_rng(devices=[device] if device else []):
        expected = tuple(actor.get_dist(one).sample().shape[1:])
    action = td.get(action_key)
    got = tuple(action.shape[td.batch_dims:])
    if got != expected:
        raise ValueError(f"{loss_name}: the batch's {_key_str(action_key)!r} has shape {got} per step "
                         f"(batch {tuple(action.shape)}), but the actor's actions have shape {expected}")


def _require_finite(td: TensorDictBase, read: torch.Tensor, valid: torch.Tensor, entries: Sequence[_Entry],
                    loss_name: str) -> None:
    """ValueError naming the first non-finite entry on a step the loss reads (``read``).

    A NaN or inf observation, action or reward gives NaN losses (and NaN parameters after a
    step) rather than an error; PGLoss's core estimator refuses them, and this is the same
    refusal for every loss, before any network runs. Padding (not ``valid``) is read too where
    a critic is fitted: the TD losses are masked by multiplication, and 0 x NaN is NaN.
    """
    for e in entries:
        if not e.finite:
            continue
        t = td.get(e.key)
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            continue
        bad = read & ~torch.isfinite(t.reshape(*td.batch_size, -1)).all(-1)
        if bool(bad.any()):
            idx = tuple(int(i) for i in torch.nonzero(bad)[0])
            where = f"in row {idx[0]} at step {idx[1]}" if len(idx) == 2 else f"at batch index {idx}"
            step = "a valid step" if bool(valid[idx]) else "a padding step, which the critics' TD losses read too"
            raise ValueError(f"{loss_name}: non-finite {e.what} {_key_str(e.key)!r} {where} ({step})")


def _check_batch(td: TensorDictBase, entries: Sequence[_Entry], *, actor: nn.Module, action_key: NestedKey,
                 mask_key: NestedKey, loss_name: str, reads_padding: bool) -> None:
    """Every check both losses make on a batch before computing anything: the entries they
    read are there, there is a step to average over, the action has the actor's shape, and
    the values read are finite -- on the valid steps, and with ``reads_padding`` (a critic is
    fitted) on the padding steps too."""
    _require_entries(td, entries, loss_name)
    valid = _flag(td, mask_key, default=True)  # without a mask entry every step is valid
    _require_steps(td, valid, loss_name, mask_key)
    _require_actor_action_shape(actor, td, action_key, loss_name)
    read = torch.ones_like(valid) if reads_padding else valid
    _require_finite(td, read, valid, entries, loss_name)


def _as_trajectories(tensordict: TensorDictBase, keys, *, loss_name: str, whole_episodes: bool,
                     allow_partial: bool = True) -> tuple[TensorDictBase, torch.Tensor]:
    """The batch as rows of consecutive steps, shape ``(n, T)``, and the valid-step mask ``(n, T)``.

    Time must be the last batch dimension. Leading dimensions are flattened into rows.
    ``whole_episodes``: each row must be one trajectory -- no episode ends before the
    last valid step of its row; with ``allow_partial=False`` it must also start at the
    beginning of an episode (step count 0, when a step counter is present). Raises
    :class:`TrajectoryLayoutError` naming what is wrong and how to get the layout.
    """
    how = ("collect with a batched env (one row per env, reset_at_each_iter=True and frames_per_batch a "
           "multiple of num_envs x the episode length), or with Collector(..., split_trajs=True), which pads "
           "every trajectory to its own row and marks the padding in ('collector', 'mask')")
    if tensordict.batch_dims == 0:
        raise TrajectoryLayoutError(f"{loss_name} needs trajectories along the time dimension; got a batch with no "
                                    f"batch dimension")
    if tensordict.batch_dims == 1:
        if whole_episodes:
            raise TrajectoryLayoutError(
                f"{loss_name} needs whole trajectories along the time dimension, a batch of shape (n_trajectories, T); "
                f"got a flat batch of shape {tuple(tensordict.batch_size)} (e.g. replay-buffer samples, or one "
                f"env's collector output), which has no trajectory structure: {how}")
        tensordict = tensordict.unsqueeze(0)
    td = tensordict.reshape(-1, tensordict.shape[-1])
    n, T = td.batch_size
    mask = _flag(td, keys.mask, default=True)
    if bool((mask[:, 1:] & ~mask[:, :-1]).any()):
        row = int(torch.nonzero((mask[:, 1:] & ~mask[:, :-1]).any(1))[0])
        raise TrajectoryLayoutError(f"{loss_name}: the valid steps ({_key_str(keys.mask)!r}) of row {row} are not a "
                                    f"prefix of the row, so the row is not one time-ordered trajectory: {how}")
    done = _flag(td.get("next"), keys.done)
    count = td.get(keys.step_count, None)
    if count is not None:
        count = count.reshape(n, T, -1)[..., 0].long()
        both = mask[:, 1:] & mask[:, :-1] & ~done[:, :-1]
        broken = both & (count[:, 1:] != count[:, :-1] + 1)
        if bool(broken.any()):
            i, k = (int(v) for v in torch.nonzero(broken)[0])
            raise TrajectoryLayoutError(
                f"{loss_name}: row {i} is not in time order: {_key_str(keys.step_count)!r} goes from "
                f"{int(count[i, k])} to {int(count[i, k + 1])} at position {k} without an episode end "
                f"(a shuffled or sub-sampled batch?); the last batch dimension must be time: {how}")
    if whole_episodes:
        last_valid = mask & ~torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], dim=1)
        inner_end = done & mask & ~last_valid
        if bool(inner_end.any()):
            i, k = (int(v) for v in torch.nonzero(inner_end)[0])
            raise TrajectoryLayoutError(
                f"{loss_name} needs one trajectory per row; row {i} holds more than one (an episode ends at step {k} "
                f"and the row goes on): {how}")
        if not allow_partial and count is not None:
            late = mask[:, 0] & (count[:, 0] != 0)
            if bool(late.any()):
                i = int(torch.nonzero(late)[0])
                raise TrajectoryLayoutError(
                    f"{loss_name}: row {i} starts in the middle of an episode ({_key_str(keys.step_count)!r} = "
                    f"{int(count[i, 0])}); pass allow_partial_trajectories=True to accept such rows, or {how}")
    return td, mask


def _gamma_hyperparameter(loss: LossModule, value_type, hyperparams: dict) -> LossModule:
    """``make_value_estimator`` of the losses here: only ``gamma`` is a hyperparameter.

    Their advantages are the chapter's estimates computed in :mod:`pg_ext.core` (returns
    and baselines, or q - v), not a TorchRL value estimator (GAE, TD(lambda), ...).
    """
    name = type(loss).__name__
    if value_type is not None:
        raise ValueError(
            f"{name} does not use a TorchRL value estimator ({value_type}): its advantage is the chapter's "
            "estimate from pg_ext.core; only make_value_estimator(gamma=...) is supported")
    unknown = set(hyperparams) - {"gamma", "device"}
    if unknown:
        raise TypeError(f"{name}.make_value_estimator accepts gamma only; got {sorted(unknown)}")
    if "gamma" in hyperparams:  # the constructor's rule, not a second copy of it
        loss.gamma = validate_pg_hyperparameters(f"{name}.make_value_estimator", gamma=hyperparams["gamma"])["gamma"]
    return loss


# --------------------------------------------------------------------------------- PGLoss


class _ChapterLoss(LossModule):
    """What :class:`PGLoss` and :class:`QVACLoss` share as TorchRL losses: the keys, no TorchRL
    value estimator (their advantages are the chapter's, computed in :mod:`pg_ext.core`), and
    the actor's sample key adopted as the action key."""

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys shared by :class:`PGLoss` and :class:`QVACLoss` (``set_keys(name=key)``).

        Attributes:
            action (NestedKey): the action taken. Defaults to the actor's sample key (``"action"``).
            reward (NestedKey): the reward, read under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): end of an episode, under ``"next"``. Defaults to ``"done"``.
            terminated (NestedKey): termination, under ``"next"``. Defaults to ``"terminated"``.
            value (NestedKey): the critic's output v(x) (QVACLoss: v's). Defaults to ``"state_value"``.
            mask (NestedKey): valid (non-padding) steps. Defaults to ``("collector", "mask")``.
            step_count (NestedKey): the step counter checked for time order. Defaults to ``"step_count"``.
        """

        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        value: NestedKey = "state_value"
        mask: NestedKey = ("collector", "mask")
        step_count: NestedKey = "step_count"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = None

    def _adopt_sample_key(self, actor_network: nn.Module) -> None:
        keys = getattr(actor_network, "dist_sample_keys", None)
        if keys:
            self.set_keys(action=keys[0])

    @property
    def functional(self) -> bool:
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No TorchRL value estimator to forward keys to."""

    def make_value_estimator(self, value_type=None, **hyperparams):
        return _gamma_hyperparameter(self, value_type, hyperparams)


class PGLoss(_ChapterLoss):
    """REINFORCE with a baseline: the likelihood-ratio policy gradient (8.8)-(8.12) with the baselines of 8.3.1.

    ``loss_objective`` is a surrogate whose gradient with respect to the actor's
    parameters is minus :func:`pg_ext.core.score.policy_gradient`'s estimate of grad J on
    the batch (minus, for minimisation), so any torch optimizer stepping on it climbs J;
    its *value* is minus the batch's mean discounted return, -J-hat (8.5). With a critic,
    ``loss_value`` is the TD loss (8.16) of v (:func:`pg_ext.core.critics.v_td_loss`).

    Batch layout. The estimator works on whole trajectories: the batch must have time
    as its last batch dimension and one trajectory per row, shape ``(n_trajectories, T)``
    (leading dimensions beyond two are flattened into rows). Two ways to collect it:

    - a batched env of ``n`` copies, ``Collector(..., reset_at_each_iter=True)`` and
      ``frames_per_batch`` a multiple of ``n`` x the episode length (each row is one
      env's episode); or
    - ``Collector(..., split_trajs=True)``, which pads each trajectory to its own row
      and marks the padding in ``("collector", "mask")`` (read through ``set_keys(mask=...)``).

    A flat batch (replay-buffer samples, an unbatched env's output), a row with more
    than one episode, or a row out of time order (checked on the ``step_count`` entry of
    :class:`~torchrl.envs.StepCounter`, when present) raises
    :class:`TrajectoryLayoutError`. This holds for every baseline (the returns are sums
    along rows), and matters most for ``"optimal"``, whose per-parameter baseline is
    built from per-trajectory scores g(tau). Rows that start mid-episode (step count not 0)
    are rejected unless ``allow_partial_trajectories=True``; rows cut by the end of the
    batch are accepted (a trajectory truncated there).

    Bad batches are refused before any math, as :class:`QVACLoss` refuses them: a missing
    entry (the action, ``("next", reward)``, ``("next", done)``; with a critic also its
    inputs at x_{k+1} and ``("next", terminated)``) raises ``KeyError`` naming the configured
    key; an empty batch, an action whose shape is not the actor's, or a non-finite value
    on a valid step (and, with a critic, on padding too: its TD loss reads it) raises
    ``ValueError``.

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy u_theta(u | x), e.g. a
            :class:`~torchrl.modules.ProbabilisticActor`; continuous or discrete actions.
        critic_network (TensorDictModule, optional): v(x), e.g. a
            :class:`~torchrl.modules.ValueOperator` writing ``"state_value"``; needed by
            ``baseline="value"`` (and usable under ``"optimal"`` with
            ``form="reward_to_go"``, where the per-parameter baseline is fitted on top of v).

    Keyword Args (defaults: :class:`pg_ext.core.configs.PGConfig`'s, shared with the SB3
    :class:`~pg_ext.sb3.PG`; SB3's names in :data:`~pg_ext.core.configs.PG_TORCHRL_NAMES`):
        baseline (str): ``"optimal"`` (default; b_i = E[g_i^2 R] / E[g_i^2], 8.3.1 example 2),
            ``"mean"`` (the batch mean return, example 1), ``"none"`` or ``"value"`` (v(x_k), 8.17).
        form (str): ``"reward_to_go"`` (default; (8.11) with the single-trajectory q estimate
            (8.12)) or ``"whole"`` (R(tau) weights every step, (8.8)); SB3 PG's ``returns``
            (``"trajectory"`` is ``"whole"``). ``"value"`` needs ``"reward_to_go"``.
        gamma (float): discount factor. Defaults to 0.99.
        optimal_estimate (str): where the optimal baseline comes from: ``"batch"``,
            ``"leave_one_out"`` (unbiased) -- see :func:`~pg_ext.core.score.policy_gradient`.
        mean_estimate (str): the same choice for the mean baseline. Both default to
            ``"batch"``, SB3 PG's ``baseline_estimate``.
        state_discount (bool): keep the gamma^k of the discounted visitation in (8.11).
            Defaults to ``False`` (every step weighs alike, the usual practice).
        value_coeff (float): weight of ``loss_value``.
        td_target (str): ``"semi_gradient"`` (default) or ``"residual"`` TD target for v.
        allow_partial_trajectories (bool): accept rows that start mid-episode.
        entropy_coeff (float): weight of an entropy bonus, ``loss_entropy`` = -entropy_coeff x
            the policy's mean entropy over the valid steps (TorchRL's ``entropy_coeff``, SB3's
            ``ent_coef``; not in the chapter's estimate). Defaults to 0 (no ``loss_entropy``).
        samples_mc_entropy (int): draws for the entropy's Monte-Carlo estimate where the
            distribution has no closed form (a TanhNormal). Defaults to 1.

    The keys (``set_keys``): ``action``, ``reward``, ``done``, ``terminated``, ``value``
    (the critic's output), ``mask`` (valid steps), ``step_count``.

    Examples:
        >>> actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ...                            in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> loss = PGLoss(actor, baseline="optimal")
        >>> out = loss(batch)   # batch: (n_trajectories, T)
        >>> out["loss_objective"].backward()
    """

    def __init__(self, actor_network: ProbabilisticTensorDictSequential, critic_network: TensorDictModuleBase | None = None,
                 *, baseline: str = _PG.baseline, form: str = _PG.form, gamma: float = _PG.gamma,
                 optimal_estimate: str = _PG.baseline_estimate, mean_estimate: str = _PG.baseline_estimate,
                 state_discount: bool = _PG.state_discount, value_coeff: float = _PG.value_coeff,
                 td_target: str = _PG.td_target, allow_partial_trajectories: bool = _PG.allow_partial_trajectories,
                 entropy_coeff: float = _PG.ent_coef, samples_mc_entropy: int = _PG.samples_mc_entropy):
        # every hyperparameter is checked by core (pg_ext.core.validation), as for the SB3 PG
        hp = validate_pg_hyperparameters(
            "PGLoss", baseline=baseline, form=form, gamma=gamma, optimal_estimate=optimal_estimate,
            mean_estimate=mean_estimate, state_discount=state_discount, value_coeff=value_coeff, td_target=td_target,
            allow_partial_trajectories=allow_partial_trajectories, entropy_coeff=entropy_coeff,
            samples_mc_entropy=samples_mc_entropy)
        if baseline == "value" and critic_network is None:
            raise ValueError("PGLoss(baseline='value') needs a critic_network v(x)")
        if baseline == "value" and form != "reward_to_go":
            raise ValueError("PGLoss(baseline='value') subtracts v(x_k) from the reward-to-go: use form='reward_to_go'")
        if critic_network is not None and baseline in ("none", "mean"):
            raise ValueError(f"PGLoss(baseline={baseline!r}) does not use a critic; pass critic_network only with "
                             "baseline='value' (or 'optimal' with form='reward_to_go')")
        if critic_network is not None and baseline == "optimal" and form != "reward_to_go":
            raise ValueError("the optimal baseline on top of a critic's v(x_k) needs form='reward_to_go'")
        _check_probabilistic_actor(actor_network, "PGLoss")
        super().__init__()
        self.actor_network = actor_network
        self.critic_network = critic_network
        self.baseline = baseline
        self.form = form
        self.gamma = hp["gamma"]
        self.optimal_estimate = optimal_estimate
        self.mean_estimate = mean_estimate
        self.state_discount = hp["state_discount"]
        self.value_coeff = hp["value_coeff"]
        self.td_target = td_target
        self.allow_partial_trajectories = hp["allow_partial_trajectories"]
        self.entropy_coeff = hp["entropy_coeff"]
        self.samples_mc_entropy = hp["samples_mc_entropy"]
        self._adopt_sample_key(actor_network)
        if critic_network is not None and self.tensor_keys.action in critic_network.in_keys:
            raise ValueError("PGLoss's critic is a state value v(x); its in_keys must not include the action key "
                             f"{_key_str(self.tensor_keys.action)!r}")

    @property
    def in_keys(self):
        k = self.tensor_keys
        keys = [k.action, ("next", k.reward), ("next", k.done), ("next", k.terminated), *self.actor_network.in_keys]
        if self.critic_network is not None:
            keys += [*self.critic_network.in_keys, *[("next", key) for key in self.critic_network.in_keys]]
        return list(dict.fromkeys(keys))

    @property
    def out_keys(self):
        return ["loss_objective", *(["loss_value"] if self.critic_network is not None else []),
                *(["loss_entropy", "entropy"] if self.entropy_coeff > 0 else []), "return_mean"]

    # -- pieces

    def _batch_entries(self) -> list[_Entry]:
        """The entries the loss reads: the action, the actor's inputs, the reward and the done
        flag; with a critic, its inputs at x_k and x_{k+1} and the terminated flag (the TD target)."""
        critic = self.critic_network
        entries = [*_step_entries(self.tensor_keys, terminated=critic is not None),
                   *(_Entry(key, "actor input") for key in self.actor_network.in_keys)]
        if critic is not None:
            entries += [*(_Entry(key, "critic input") for key in critic.in_keys),
                        *(_Entry(_next(key), "next critic input") for key in critic.in_keys)]
        return _unique(entries)

    def _trajectories(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        _check_batch(tensordict, self._batch_entries(), actor=self.actor_network, action_key=self.tensor_keys.action,
                     mask_key=self.tensor_keys.mask, loss_name="PGLoss",
                     reads_padding=self.critic_network is not None)  # core zeroes padding for the gradient
        return _as_trajectories(tensordict, self.tensor_keys, loss_name=f"PGLoss(baseline={self.baseline!r})",
                                whole_episodes=True, allow_partial=self.allow_partial_trajectories)

    def _values(self, td: TensorDictBase) -> tuple[_ValueFunction, torch.Tensor, torch.Tensor]:
        """The critic as core's v(x) on flat features, with the features of x_k and x_{k+1}."""
        features = _Features.of(td, self.critic_network.in_keys)
        v = _ValueFunction(self.critic_network, features, self.tensor_keys.value)
        dtype = _float_dtype(self.critic_network)
        return v, features.cat(td, dtype), features.cat(td.get("next"), dtype)

    def log_prob_module(self, td: TensorDictBase) -> tuple[_ActorLogProb, torch.Tensor, torch.Tensor]:
        """The actor as core's ``log_prob_fn`` module for this batch, with its flat observations and actions."""
        features = _Features.of(td, self.actor_network.in_keys)
        action = td.get(self.tensor_keys.action)
        if action.requires_grad:
            raise RuntimeError(f"the stored {_key_str(self.tensor_keys.action)!r} requires grad")
        module = _ActorLogProb(self.actor_network, features, action.shape[td.batch_dims:], action.dtype)
        dtype = _float_dtype(self.actor_network)
        obs = features.cat(td, dtype)
        actions = action.reshape(*td.batch_size, -1).to(dtype)
        return module, obs, actions

    def trajectory_batch(self, tensordict: TensorDictBase) -> tuple[TrajectoryBatch, _ActorLogProb, TensorDictBase]:
        """The batch as core's :class:`~pg_ext.core.score.TrajectoryBatch` (checked layout), the
        actor's log-likelihood module, and the ``(n, T)`` TensorDict."""
        td, mask = self._trajectories(tensordict)
        module, obs, actions = self.log_prob_module(td)
        rewards = _scalar_per_step(td.get("next"), self.tensor_keys.reward, "the reward")
        values = None
        if self.critic_network is not None:
            with torch.no_grad():
                v, obs_v, _ = self._values(td)
                values = v(obs_v)
        batch = TrajectoryBatch(obs, actions, rewards, mask.to(obs.dtype), values, dtype=obs.dtype)
        return batch, module, td

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch, module, td = self.trajectory_batch(tensordict)
        params = policy_parameters(module)
        if not params:
            raise ValueError("PGLoss: the actor has no trainable parameters")

        def log_prob_fn(p, obs, actions):
            return functional_call(module, dict(p), (obs, actions), strict=False)

        with _no_distribution_validation():
            pg = policy_gradient(log_prob_fn, params, batch, baseline=self.baseline, form=self.form, gamma=self.gamma,
                                 optimal_estimate=self.optimal_estimate, mean_estimate=self.mean_estimate,
                                 state_discount=self.state_discount)
        live = [p for _, p in module.named_parameters() if p.requires_grad]
        flat = torch.cat([p.reshape(-1) for p in live])
        J = discounted_return(batch.rewards, self.gamma).mean()
        # gradient: -grad J-hat from core; value: -J-hat (the surrogate term is zero-valued)
        loss_objective = -(pg.grad.detach().to(flat.dtype) * (flat - flat.detach())).sum() - J.detach()
        out = TensorDict({"loss_objective": loss_objective, "return_mean": J.detach()}, batch_size=[])
        if self.critic_network is not None:
            out.set("loss_value", self.value_coeff * self._value_loss(td, batch.mask))
        out.update(_entropy_bonus(self.actor_network, td, batch.mask, self.entropy_coeff, self.samples_mc_entropy))
        return out

    def _value_loss(self, td: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        v, obs, next_obs = self._values(td)
        k = self.tensor_keys
        rewards = _scalar_per_step(td.get("next"), k.reward, "the reward")
        terminated = _flag(td.get("next"), k.terminated)
        return v_td_loss(v, obs, rewards, next_obs, terminated & mask.bool(), self.gamma, target=self.td_target,
                         mask=mask)

    def value_loss(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Only ``loss_value``, the TD loss (8.16) of the critic."""
        if self.critic_network is None:
            raise ValueError("PGLoss has no critic_network")
        td, mask = self._trajectories(tensordict)
        return TensorDict({"loss_value": self.value_coeff * self._value_loss(td, mask.float())}, batch_size=[])


def _float_dtype(module: nn.Module) -> torch.dtype:
    for p in module.parameters():
        if p.dtype.is_floating_point:
            return p.dtype
    return torch.get_default_dtype()


# --------------------------------------------------------------------------------- QVACLoss


class QVACLoss(_ChapterLoss):
    """Q-plus-V advantage actor-critic, 8.5: q fitted by (8.14), v by (8.16), advantage a = q - v (8.17, 8.18).

    Outputs:

    - ``loss_objective``: minus the sum over valid steps of a(x_k, u_k) log u_theta(u_k | x_k),
      divided by the number of segments (see :meth:`actor_loss`), with a = q - v from
      :func:`pg_ext.core.critics.advantage` (detached), whose gradient is minus (8.17)'s
      estimate; it reaches the actor only;
    - ``loss_qvalue``: :func:`pg_ext.core.critics.q_td_loss`, (8.14), with the next action
      u_{k+1} taken from the batch (the on-policy, SARSA-style target of the chapter); where
      the batch has no next action (the last step of a row, or an episode boundary inside
      a row) it is sampled from the actor at the next observation, so a truncated
      episode still bootstraps; after a termination nothing bootstraps;
    - ``loss_value``: :func:`pg_ext.core.critics.v_td_loss`, (8.16);
    - ``loss_consistency`` (when ``consistency_coeff > 0``): ``consistency_coeff`` times
      :func:`pg_ext.core.critics.consistency_penalty`, (v(x) - mean_j q(x, u_j))^2 with
      ``consistency_samples`` actions u_j ~ u_theta(. | x): the chapter's way of imposing
      E_u[a(x, u)] = 0 (8.15) on partly fitted critics.

    The critic losses reach the critics only; the actor loss reaches the actor only.
    ``critic_loss`` and ``actor_loss`` give the two groups separately, so the chapter's
    order -- fit the critics a few warm-started steps, then step the actor -- is a loop
    over them (:class:`pg_ext.torchrl.QVACTrainer` does it).

    Batch layout: time along the last batch dimension (a collector's ``(num_envs, T)`` or
    ``(T,)`` output, episodes may follow each other within a row: the done flags mark
    the boundaries; ``split_trajs=True`` padding is honoured through the ``mask`` key).
    A batch out of time order (checked on ``step_count``, when present) raises
    :class:`TrajectoryLayoutError`, since u_{k+1} must come from the step after u_k.

    Bad batches are refused before any math, as :class:`PGLoss` refuses them: a missing
    action, ``("next", reward)``, ``("next", done)``, ``("next", terminated)`` or network
    input (at x_k or x_{k+1}) raises ``KeyError`` naming the configured key; an empty batch,
    an action whose shape is not the actor's, or a non-finite value (on any step, padding
    included: the TD losses read it) raises ``ValueError``.

    QVAC needs a continuous action space: q is a function of [x; u] (8.5). A discrete
    actor raises ``ValueError``.

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy.
        qvalue_network (TensorDictModule): q(x, u), e.g.
            ``ValueOperator(net, in_keys=["observation", "action"])`` writing ``"state_action_value"``.
        value_network (TensorDictModule): v(x), e.g. ``ValueOperator(net, in_keys=["observation"])``.

    Keyword Args (defaults: :class:`pg_ext.core.configs.QVACConfig`'s, shared with the SB3
    :class:`~pg_ext.sb3.QVAC`; SB3's names in :data:`~pg_ext.core.configs.QVAC_TORCHRL_NAMES`):
        consistency_coeff (float): weight of the consistency penalty (0 disables it; SB3 QVAC's
            ``consistency_coef``). Defaults to 0 (off).
        consistency_samples (int): actions sampled per state for it (SB3's
            ``n_consistency_samples``). Defaults to 8.
        consistency_detach (str, optional): ``None`` (both critics move), ``"q"`` (only v) or ``"v"``.
        gamma (float): discount factor. Defaults to 0.99.
        qvalue_coeff, value_coeff (float): weights of the TD losses.
        td_target (str): ``"semi_gradient"`` (default) or ``"residual"``.
        normalize_advantage (bool): divide the advantage by its std over the batch (not centred).
        clip_epsilon (float, optional): the actor's loss on :meth:`transitions` minibatches
            (:meth:`surrogate_loss`) is PPO's clipped surrogate of (8.17) with this clip
            range; ``None`` leaves the ratio unclipped. Defaults to ``None``.
        entropy_coeff (float): weight of the entropy bonus in the actor's losses (TorchRL's
            ``entropy_coeff``, the SB3 QVAC's ``ent_coef``). Defaults to 0 (none).
        samples_mc_entropy (int): draws for the entropy's Monte-Carlo estimate where the
            distribution has no closed form (a TanhNormal). Defaults to 1.

    Minibatches. ``loss_qvalue``/``loss_value`` are means over the valid steps, so they can be
    taken on any subset of them once u_{k+1} is fixed: :meth:`transitions` flattens a batch
    to its valid steps ``(N,)`` with u_{k+1} (and, after :meth:`add_advantage`, the
    advantage and the sampling log-probability) stored under ``"qvac"``;
    :meth:`minibatch_critic_loss` and :meth:`surrogate_loss` take any index subset of it.
    :class:`pg_ext.torchrl.QVACOptimizationStepper` with ``minibatch_size`` uses them for
    shuffled minibatch epochs, as PPO does.
    """

    @dataclass
    class _AcceptedKeys(_ChapterLoss._AcceptedKeys):
        """Configurable tensordict keys of :class:`QVACLoss` (``set_keys(name=key)``): those of
        :class:`PGLoss` (``value`` is v's output) and

        Attributes:
            state_action_value (NestedKey): q's output. Defaults to ``"state_action_value"``.
        """

        state_action_value: NestedKey = "state_action_value"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: ProbabilisticTensorDictSequential, qvalue_network: TensorDictModuleBase,
                 value_network: TensorDictModuleBase, *, consistency_coeff: float = _QVAC.consistency_coef,
                 consistency_samples: int = _QVAC.n_consistency_samples,
                 consistency_detach: str | None = _QVAC.consistency_detach, gamma: float = _QVAC.gamma,
                 qvalue_coeff: float = _QVAC.qvalue_coeff, value_coeff: float = _QVAC.value_coeff,
                 td_target: str = _QVAC.td_target, normalize_advantage: bool = _QVAC.normalize_advantage,
                 clip_epsilon: float | None = _QVAC.clip_range, entropy_coeff: float = _QVAC.ent_coef,
                 samples_mc_entropy: int = _QVAC.samples_mc_entropy):
        _check_probabilistic_actor(actor_network, "QVACLoss")
        # every hyperparameter is checked by core (pg_ext.core.validation), as for the SB3 QVAC
        hp = validate_qvac_hyperparameters(
            "QVACLoss", consistency_coeff=consistency_coeff, consistency_samples=consistency_samples,
            consistency_detach=consistency_detach, gamma=gamma, qvalue_coeff=qvalue_coeff, value_coeff=value_coeff,
            td_target=td_target, normalize_advantage=normalize_advantage, clip_epsilon=clip_epsilon,
            entropy_coeff=entropy_coeff, samples_mc_entropy=samples_mc_entropy)
        super().__init__()
        self.actor_network = actor_network
        self.qvalue_network = qvalue_network
        self.value_network = value_network
        self.consistency_coeff = hp["consistency_coeff"]
        self.consistency_samples = hp["consistency_samples"]
        self.consistency_detach = consistency_detach
        self.gamma = hp["gamma"]
        self.qvalue_coeff = hp["qvalue_coeff"]
        self.value_coeff = hp["value_coeff"]
        self.td_target = td_target
        self.normalize_advantage = hp["normalize_advantage"]
        self.clip_epsilon = hp["clip_epsilon"]
        self.entropy_coeff = hp["entropy_coeff"]
        self.samples_mc_entropy = hp["samples_mc_entropy"]
        self._adopt_sample_key(actor_network)
        discrete, why = _is_discrete_actor(actor_network, self.tensor_keys.action)
        if discrete:
            raise ValueError(f"QVACLoss needs a continuous action space (q is a function of [x; u], 8.5); the actor "
                             f"is discrete ({why})")
        self._check_critics()

    def _check_critics(self) -> None:
        a = self.tensor_keys.action
        if a not in self.qvalue_network.in_keys:
            raise ValueError(f"QVACLoss's qvalue_network is q(x, u): its in_keys {self.qvalue_network.in_keys} must "
                             f"include the action key {_key_str(a)!r}")
        if a in self.value_network.in_keys:
            raise ValueError(f"QVACLoss's value_network is v(x): its in_keys must not include the action key "
                             f"{_key_str(a)!r}")

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        if "action" in kwargs and hasattr(self, "qvalue_network"):
            self._check_critics()

    @property
    def in_keys(self):
        k = self.tensor_keys
        keys = [k.action, ("next", k.reward), ("next", k.done), ("next", k.terminated)]
        for net in (self.actor_network, self.qvalue_network, self.value_network):
            keys += [key for key in net.in_keys if key != k.action]
            keys += [("next", key) for key in net.in_keys if key != k.action]
        return list(dict.fromkeys(keys))

    @property
    def out_keys(self):
        return ["loss_objective", "loss_qvalue", "loss_value",
                *(["loss_consistency"] if self.consistency_coeff > 0 else []),
                *(["loss_entropy", "entropy"] if self.entropy_coeff > 0 else []), "advantage_mean", "advantage_std"]

    # -- pieces

    def _batch_entries(self) -> list[_Entry]:
        """The entries the loss reads: the action, the reward, the done and terminated flags, and
        the networks' inputs at x_k and at x_{k+1} (the critics bootstrap there, and u_{k+1} is
        sampled there where the batch has none)."""
        k = self.tensor_keys
        inputs = [key for net in (self.actor_network, self.qvalue_network, self.value_network)
                  for key in net.in_keys if key != k.action]
        return _unique([*_step_entries(k, terminated=True),
                        *(_Entry(key, "observation (a network input)") for key in inputs),
                        *(_Entry(_next(key), "next observation (a network input)") for key in inputs)])

    def _check(self, td: TensorDictBase) -> None:
        _check_batch(td, self._batch_entries(), actor=self.actor_network, action_key=self.tensor_keys.action,
                     mask_key=self.tensor_keys.mask, loss_name="QVACLoss", reads_padding=True)

    def _prepare(self, tensordict: TensorDictBase) -> dict:
        """Everything the four losses share, computed once per batch (rows of consecutive steps)."""
        self._check(tensordict)
        td, mask = _as_trajectories(tensordict, self.tensor_keys, loss_name="QVACLoss", whole_episodes=False)
        return self._parts(td, mask)

    def _parts(self, td: TensorDictBase, mask: torch.Tensor) -> dict:
        """The batch's tensors as core's functions take them, for ``(n, T)`` rows or ``(N,)`` transitions."""
        k = self.tensor_keys
        action = td.get(k.action)
        if not action.dtype.is_floating_point:
            raise ValueError(f"QVACLoss needs continuous actions (q is a function of [x; u], 8.5); the batch's "
                             f"{_key_str(k.action)!r} has dtype {action.dtype}")
        if action.requires_grad:
            raise RuntimeError(f"the stored {_key_str(k.action)!r} requires grad")
        action_shape = action.shape[td.batch_dims:]
        dtype = _float_dtype(self.qvalue_network)
        critic_keys = list(dict.fromkeys([key for key in self.qvalue_network.in_keys if key != k.action]
                                         + list(self.value_network.in_keys)))
        features = _Features.of(td, critic_keys)
        nxt = td.get("next")
        q = _QFunction(self.qvalue_network, features, k.action, action_shape, k.state_action_value)
        v = _ValueFunction(self.value_network, features, k.value)
        actions = action.reshape(*td.batch_size, -1).to(dtype)
        done = _flag(nxt, k.done)
        terminated = _flag(nxt, k.terminated)
        return {
            "td": td, "mask": mask, "q": q, "v": v, "obs": features.cat(td, dtype), "next_obs": features.cat(nxt, dtype),
            "actions": actions, "action_shape": action_shape, "rewards": _scalar_per_step(nxt, k.reward, "the reward"),
            "done": done, "terminated": terminated,
        }

    def _actor_td(self, td: TensorDictBase) -> TensorDictBase:
        return td.select(*self.actor_network.in_keys, strict=True)

    @torch.no_grad()
    def _sample_actions(self, td: TensorDictBase, shape=()) -> torch.Tensor:
        dist = self.actor_network.get_dist(self._actor_td(td))
        u = dist.sample(shape)
        return u.reshape(*u.shape[: len(shape) + td.batch_dims], -1)

    def _next_actions(self, p: dict) -> torch.Tensor:
        """u_{k+1} for (8.14): the batch's next action, or one sampled at x_{k+1} where the batch has none."""
        td, mask, done = p["td"], p["mask"], p["done"]
        sampled = self._sample_actions(td.get("next")).to(p["actions"].dtype)
        shifted, _ = batch_next_actions(p["actions"], sampled[:, -1])
        # a row may hold several episodes: each segment's last step takes the sampled action
        return torch.where(segment_ends(done, mask)[..., None], sampled, shifted)

    def _critic_losses(self, p: dict, next_actions: torch.Tensor | None = None) -> dict:
        m = p["mask"].to(p["obs"].dtype)
        term = p["terminated"] & p["mask"]
        if next_actions is None:
            next_actions = self._next_actions(p)
        valid = p["mask"]
        losses = qvac_critic_losses(
            p["q"], p["v"], p["obs"], p["actions"], p["rewards"], p["next_obs"], next_actions, term, self.gamma,
            target=self.td_target, mask=m, qvalue_coeff=self.qvalue_coeff, value_coeff=self.value_coeff,
            consistency_coeff=self.consistency_coeff, consistency_obs=p["obs"][valid],
            consistency_detach=self.consistency_detach,
            sample_actions=lambda: self._sample_actions(p["td"][valid], (self.consistency_samples,)).to(m.dtype))
        out = {"loss_qvalue": losses.q, "loss_value": losses.v}
        if losses.consistency is not None:
            out["loss_consistency"] = losses.consistency
        return out

    def _actor_losses(self, p: dict) -> dict:
        with torch.no_grad():
            adv = advantage(p["q"], p["v"], p["obs"], p["actions"])
        # summed over each segment's steps, averaged over the segments: the SB3 QVAC's scale (core's)
        loss, mean, std = advantage_actor_loss(self._log_prob(p["td"]), adv, p["mask"],
                                               normalize=self.normalize_advantage,
                                               ends=segment_ends(p["done"], p["mask"]))
        return {"loss_objective": loss, "advantage_mean": mean, "advantage_std": std,
                **self._entropy_losses(p["td"], p["mask"])}

    def _entropy_losses(self, td: TensorDictBase, mask: torch.Tensor | None = None) -> dict:
        return _entropy_bonus(self.actor_network, td, mask, self.entropy_coeff, self.samples_mc_entropy)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        p = self._prepare(tensordict)
        return TensorDict({**self._actor_losses(p), **self._critic_losses(p)}, batch_size=[])

    def critic_loss(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_qvalue``, ``loss_value`` and ``loss_consistency``: gradients reach the critics only."""
        return TensorDict(self._critic_losses(self._prepare(tensordict)), batch_size=[])

    def actor_loss(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_objective`` (and advantage statistics) with the current critics: gradients reach the actor only.

        The loss sums each segment's steps (an episode's stretch within a row: rows may hold
        several episodes, the done flags mark them) and averages over the segments, the
        scale of (8.11), of the SB3 PG and of the SB3 :class:`~pg_ext.sb3.QVAC`'s single step
        (:func:`pg_ext.core.critics.advantage_actor_loss` with ``ends``), so on the same batch
        both QVACs take the same gradient. :meth:`surrogate_loss` is a mean over steps, as
        the SB3 QVAC's surrogate steps are."""
        return TensorDict(self._actor_losses(self._prepare(tensordict)), batch_size=[])

    # -- minibatches of transitions

    @torch.no_grad()
    def transitions(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The batch's valid steps as one flat TensorDict ``(N,)``, each with its u_{k+1} for (8.14).

        u_{k+1} is chosen on the time-ordered batch as :meth:`critic_loss` chooses it (the
        batch's next action, or one sampled at x_{k+1} at a boundary) and stored under
        ``("qvac", "next_action")``, so the transitions can then be shuffled.
        """
        p = self._prepare(tensordict)
        flat = p["td"][p["mask"]]
        flat.set(("qvac", "next_action"), self._next_actions(p)[p["mask"]])
        return flat

    def _flat_parts(self, flat: TensorDictBase) -> dict:
        if ("qvac", "next_action") not in flat.keys(True):
            raise KeyError("QVACLoss's minibatch losses take the output of QVACLoss.transitions(batch)")
        self._check(flat)
        return self._parts(flat, torch.ones(flat.batch_size, dtype=torch.bool, device=flat.device))

    def minibatch_critic_loss(self, flat: TensorDictBase) -> TensorDictBase:
        """:meth:`critic_loss` on transitions (a subset of :meth:`transitions`' output): the means
        of (8.14), (8.16) and the consistency penalty over those steps."""
        p = self._flat_parts(flat)
        return TensorDict(self._critic_losses(p, flat.get(("qvac", "next_action")).to(p["actions"].dtype)),
                          batch_size=[])

    @torch.no_grad()
    def add_advantage(self, flat: TensorDictBase) -> TensorDictBase:
        """Store a = q - v (8.18) with the critics as they stand (divided by its std over all of
        ``flat`` with ``normalize_advantage``) and the actor's log-probability of each action, the
        fixed data of :meth:`surrogate_loss`'s steps, under ``("qvac", "advantage" | "log_prob")``."""
        p = self._flat_parts(flat)
        adv = advantage(p["q"], p["v"], p["obs"], p["actions"])
        if self.normalize_advantage:
            adv = normalize_advantages(adv, p["mask"])
        flat.set(("qvac", "advantage"), adv)
        flat.set(("qvac", "log_prob"), self._log_prob(flat))
        return flat

    def _log_prob(self, td: TensorDictBase) -> torch.Tensor:
        dist = self.actor_network.get_dist(self._actor_td(td))
        return _sum_to(dist.log_prob(td.get(self.tensor_keys.action)), td.batch_dims)

    def surrogate_loss(self, flat: TensorDictBase) -> TensorDictBase:
        """``loss_objective``: the surrogate of (8.17) (:func:`pg_ext.core.critics.clipped_surrogate_loss`;
        its ratio clipped to ``clip_epsilon`` when that is set) on transitions with :meth:`add_advantage`'s data; at the
        sampling parameters its gradient is (8.17)'s estimate. Also ``clip_fraction`` and ``approx_kl``."""
        if ("qvac", "advantage") not in flat.keys(True):
            raise KeyError("QVACLoss.surrogate_loss takes transitions after QVACLoss.add_advantage(transitions)")
        log_prob, old = self._log_prob(flat), flat.get(("qvac", "log_prob"))
        loss, clip_fraction = clipped_surrogate_loss(log_prob, old, flat.get(("qvac", "advantage")),
                                                     self.clip_epsilon)
        return TensorDict({"loss_objective": loss, "clip_fraction": clip_fraction,
                           "approx_kl": (old - log_prob).mean().detach(), **self._entropy_losses(flat)},
                          batch_size=[])
