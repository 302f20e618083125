"""What :class:`~pg_ext.torchrl.PGLoss` and :class:`~pg_ext.torchrl.QVACLoss` share: the base
:class:`_ChapterLoss` (keys, hyperparameters as attributes, no TorchRL value estimator), the batch
checks both run first (``_check_batch``), the reshaping into trajectories, and the wrappers that
turn TorchRL networks into the plain tensor functions :mod:`pg_ext.core` takes.

Both losses run the same checks on every batch first (``_check_batch``): every entry they
read is present under its configured key (KeyError naming it; a missing done or
terminated flag is not taken to mean "never ends"), the batch has a valid step, the
action has the shape of the actor's actions, and the values read are finite (ValueError
naming the entry, row and step).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import distributions as D
from torch import nn
from torchrl.modules.distributions import has_analytic_entropy
from torchrl.objectives.common import LossModule

from pg_ext.core.validation import validate_pg_hyperparameters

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


def _last_valid_steps(mask: torch.Tensor) -> torch.Tensor:
    """True at the last valid step of each row of a ``(..., T)`` mask whose valid steps are a prefix."""
    return mask & ~torch.cat([mask[..., 1:], torch.zeros_like(mask[..., :1])], dim=-1)


def _unfinished_rows(td: TensorDictBase, keys) -> torch.Tensor:
    """``td.shape[:-1]``: True where a row (time along the last batch dimension) has valid steps
    and its last valid step carries no ``("next", done)`` flag -- the end of the batch cut its
    episode. An episode that ended, terminated or truncated by the env's time limit
    (``done = terminated | truncated``, TorchRL's convention), is whole."""
    mask = _flag(td, keys.mask, default=True)
    done = _flag(td.get("next"), keys.done)
    return mask.any(-1) & ~(done & _last_valid_steps(mask)).any(-1)


def _as_trajectories(tensordict: TensorDictBase, keys, *, loss_name: str, whole_episodes: bool,
                     allow_partial: bool = True) -> tuple[TensorDictBase, torch.Tensor]:
    """The batch as rows of consecutive steps, shape ``(n, T)``, and the valid-step mask ``(n, T)``.

    Time must be the last batch dimension. Leading dimensions are flattened into rows.
    ``whole_episodes``: each row must be one trajectory -- no episode ends before the
    last valid step of its row; with ``allow_partial=False`` it must also be a whole
    episode: start at the beginning of one (step count 0, when a step counter is present)
    and end with its end (a ``("next", done)`` flag on its last valid step, not the cut
    of the batch's end). Raises :class:`TrajectoryLayoutError` naming what is wrong and
    how to get the layout.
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
        inner_end = done & mask & ~_last_valid_steps(mask)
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
        cut = _unfinished_rows(td, keys) if not allow_partial else None
        if cut is not None and bool(cut.any()):
            i = int(torch.nonzero(cut)[0])
            k = int(mask[i].sum()) - 1
            raise TrajectoryLayoutError(
                f"{loss_name} needs whole episodes; row {i} ends at step {k} without an episode end "
                f"({_key_str(_next(keys.done))!r} is False there): the end of the batch cut the episode, so its "
                f"return (8.8) and reward-to-go (8.12) miss the rest of the episode's rewards (and the baseline "
                f"pooled over the rows with them). Collect frames_per_batch a multiple of num_envs x the env's "
                f"maximum episode length with reset_at_each_iter=True (PGTrainer.from_env checks this, and "
                f"PGTrainer drops the episodes an early termination leaves cut at the batch's end), or "
                f"Collector(..., trajs_per_batch=n), which yields whole episodes only; pass "
                f"allow_partial_trajectories=True to accept cut rows")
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


# --------------------------------------------------------------------------------- the shared base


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

    def _init_loss(self, hyperparameters: dict, *, actor_network: nn.Module, **critics: nn.Module | None) -> None:
        """The constructors' common body: ``LossModule.__init__``, the networks as submodules
        (``actor_network`` first, then the critics in the order given), each hyperparameter as an
        attribute of its name with the value core's check returned (``pg_ext.core.validation``),
        and the actor's sample key adopted as the action key."""
        super().__init__()
        self.actor_network = actor_network
        for name, network in critics.items():
            setattr(self, name, network)
        for name, value in hyperparameters.items():
            setattr(self, name, value)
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


def _float_dtype(module: nn.Module) -> torch.dtype:
    for p in module.parameters():
        if p.dtype.is_floating_point:
            return p.dtype
    return torch.get_default_dtype()

