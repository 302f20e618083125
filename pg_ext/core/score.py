"""Likelihood-ratio (score-function) policy gradients, (8.8)-(8.12), and their baselines (8.3.1).

The pieces, in the order a reader of the chapter meets them:

- a *policy* is an ``nn.Module`` whose ``forward(obs)`` returns a ``torch.distributions``
  object over actions (or a ``(mean, log_std)`` pair, read as a diagonal Gaussian);
  :func:`make_log_prob_fn` turns it into a pure function
  ``log_prob_fn(params, obs, actions) -> log u_theta(u | x)`` through
  ``torch.func.functional_call``, so parameters can be vmapped and differentiated;
- :func:`trajectory_scores` is the per-trajectory summed score
  g(tau) = sum_k grad log u_theta(u_k | x_k) (8.9), one ``vmap(grad)`` over trajectories;
  :func:`weighted_trajectory_scores` the per-trajectory sum_k w_k grad log u_theta(u_k | x_k)
  that the reward-to-go form (8.11, 8.12) needs;
- baselines: :func:`mean_baseline_weights`, :func:`optimal_baseline` and its
  leave-one-out twin; :func:`policy_gradient` ties everything together.

Shapes: a batch is ``n`` trajectories of ``T`` steps, observations ``(n, T, d)``,
actions ``(n, T, m)``, rewards ``(n, T)``, an optional ``mask`` ``(n, T)`` (1 on real steps,
0 on padding after an episode ended early; the real steps must be a prefix of each row).
Parameters ``p`` are the module's ``requires_grad`` parameters in ``named_parameters()``
order, flattened and concatenated; :class:`ParamLayout` converts between the flat vector
and the named tensors.

Every estimate here is of the gradient of J (to be *ascended*); :func:`set_ascent_grad`
writes ``-grad`` into ``.grad`` so a standard (descending) torch optimizer climbs J.
"""

from __future__ import annotations

import warnings

from collections import OrderedDict
from dataclasses import dataclass, field
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, grad, vjp, vmap

from pg_ext.core.returns import discounted_return, reward_to_go

__all__ = [
    "BASELINES",
    "BASELINE_ESTIMATES",
    "FORMS",
    "OPTIMAL_OFFSETS",
    "BaselineHistory",
    "LinearGaussianPolicy",
    "ParamLayout",
    "PolicyGradient",
    "TrajectoryBatch",
    "make_log_prob_fn",
    "mean_baseline_weights",
    "optimal_baseline",
    "optimal_baseline_leave_one_out",
    "optimal_baseline_moments",
    "optimal_baseline_of_history",
    "optimal_history_for",
    "optimal_offset_weights",
    "per_step_optimal_gradient",
    "policy_gradient",
    "policy_parameters",
    "scores_and_weighted_scores",
    "set_ascent_grad",
    "step_scores",
    "step_weights",
    "trajectory_scores",
    "weighted_trajectory_scores",
]

BASELINES = ("none", "mean", "optimal", "value")
FORMS = ("whole", "reward_to_go")
BASELINE_ESTIMATES = ("batch", "leave_one_out", "independent", "running")

LogProbFn = Callable[[Mapping[str, torch.Tensor], torch.Tensor, torch.Tensor], torch.Tensor]


# --------------------------------------------------------------------------- policies


class LinearGaussianPolicy(nn.Module):
    """The chapter's Gaussian controller u ~ N(K x (+ c), sigma^2 I) (8.4.1).

    ``K`` has shape ``(act_dim, obs_dim)`` (the LQR oracle's convention, u = K x, i.e. the
    chapter's theta^T). The log standard deviation is a fixed buffer (``learn_std=False``,
    the chapter's "sigma chosen by the user") or a learned per-dimension parameter.

    :param obs_dim: state dimension d.
    :param act_dim: control dimension m.
    :param sigma: initial (or fixed) standard deviation, scalar or ``(act_dim,)``.
    :param learn_std: make ``log_std`` a parameter.
    :param bias: add a learned offset c to the mean.
    :param gain: initial K (default zeros).
    :param dtype: parameter dtype (default torch's default dtype).
    """

    def __init__(self, obs_dim: int, act_dim: int, sigma: float | Sequence[float] = 1.0, *,
                 learn_std: bool = False, bias: bool = False, gain=None, dtype: torch.dtype | None = None):
        super().__init__()
        dtype = dtype or torch.get_default_dtype()
        if gain is None:
            K = torch.zeros(act_dim, obs_dim, dtype=dtype)
        else:
            K = torch.as_tensor(np.asarray(gain), dtype=dtype).clone()
        if K.shape != (act_dim, obs_dim):
            raise ValueError(f"gain must have shape (act_dim, obs_dim) = ({act_dim}, {obs_dim}); got {tuple(K.shape)}")
        self.K = nn.Parameter(K)
        self.bias = nn.Parameter(torch.zeros(act_dim, dtype=dtype)) if bias else None
        log_std = torch.log(torch.as_tensor(sigma, dtype=dtype)) * torch.ones(act_dim, dtype=dtype)
        if learn_std:
            self.log_std = nn.Parameter(log_std)
        else:
            self.register_buffer("log_std", log_std)

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        out = obs @ self.K.T
        return out if self.bias is None else out + self.bias

    def forward(self, obs: torch.Tensor) -> torch.distributions.Distribution:
        mean = self.mean(obs)
        std = self.log_std.exp().expand_as(mean)
        return torch.distributions.Independent(torch.distributions.Normal(mean, std, validate_args=False), 1)


# --------------------------------------------------------------------------- parameters


def policy_parameters(module: nn.Module) -> OrderedDict[str, torch.Tensor]:
    """The module's trainable parameters as a name -> detached tensor dict (the ``params`` of
    :func:`make_log_prob_fn`); frozen parameters and buffers stay inside the module."""
    return OrderedDict((n, p.detach()) for n, p in module.named_parameters() if p.requires_grad)


@dataclass(frozen=True)
class ParamLayout:
    """Names and shapes of a parameter dict, to go between it and one flat vector."""

    names: tuple[str, ...]
    shapes: tuple[torch.Size, ...]

    @classmethod
    def of(cls, params: Mapping[str, torch.Tensor]) -> ParamLayout:
        return cls(tuple(params), tuple(t.shape for t in params.values()))

    @property
    def numels(self) -> tuple[int, ...]:
        return tuple(int(np.prod(s)) if len(s) else 1 for s in self.shapes)

    @property
    def size(self) -> int:
        return sum(self.numels)

    def flatten(self, tensors: Mapping[str, torch.Tensor], batch_dims: int = 0) -> torch.Tensor:
        """Concatenate ``tensors`` (each ``(*batch, *shape)``) to ``(*batch, p)``."""
        if tuple(tensors) != self.names:
            raise ValueError(f"parameter names {tuple(tensors)} do not match the layout {self.names}")
        parts = [t.reshape(*t.shape[:batch_dims], -1) for t in tensors.values()]
        return torch.cat(parts, dim=-1)

    def unflatten(self, flat: torch.Tensor) -> OrderedDict[str, torch.Tensor]:
        """Split a ``(*batch, p)`` tensor back into named ``(*batch, *shape)`` tensors."""
        if flat.shape[-1] != self.size:
            raise ValueError(f"flat vector has {flat.shape[-1]} entries; the layout has {self.size}")
        batch = flat.shape[:-1]
        pieces = torch.split(flat, self.numels, dim=-1)
        return OrderedDict((n, t.reshape(*batch, *s)) for n, s, t in zip(self.names, self.shapes, pieces))


# --------------------------------------------------------------------------- log-likelihood


def make_log_prob_fn(policy: nn.Module, dist_fn: Callable | None = None) -> LogProbFn:
    """A pure function ``log_prob_fn(params, obs, actions) -> log u_theta(u | x)`` of a policy module.

    The module's ``forward(obs)`` must return a ``torch.distributions.Distribution`` (after
    ``dist_fn(output)`` if given) or a ``(mean, log_std)`` pair, read as a diagonal
    Gaussian. A distribution whose ``log_prob`` keeps a trailing action axis (a plain
    ``Normal``) is summed over it. ``params`` overrides the module's parameters through
    ``torch.func.functional_call``; any parameter or buffer not in ``params`` is taken from
    the module. The result has shape ``obs.shape[:-1]``.
    """

    def log_prob_fn(params: Mapping[str, torch.Tensor], obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        out = functional_call(policy, dict(params), (obs,), strict=False)
        if dist_fn is not None:
            dist = dist_fn(out)
        elif isinstance(out, torch.distributions.Distribution):
            dist = out
        elif isinstance(out, (tuple, list)) and len(out) == 2:
            mean, log_std = out
            dist = torch.distributions.Independent(
                torch.distributions.Normal(mean, log_std.exp().expand_as(mean), validate_args=False), 1)
        else:
            raise ValueError(
                "the policy's forward must return a torch.distributions.Distribution or a "
                f"(mean, log_std) pair (or pass dist_fn); got {type(out).__name__}")
        logp = dist.log_prob(actions)
        if logp.shape == actions.shape and actions.ndim == obs.ndim:
            logp = logp.sum(-1)
        return logp

    return log_prob_fn


# --------------------------------------------------------------------------- scores


def _ones_mask(obs: torch.Tensor) -> torch.Tensor:
    return torch.ones(obs.shape[:2], dtype=obs.dtype, device=obs.device)


def weighted_trajectory_scores(log_prob_fn: LogProbFn, params: Mapping[str, torch.Tensor], obs: torch.Tensor,
                               actions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Per-trajectory sum_k w_k grad log u_theta(u_k | x_k), the summand of (8.11) with q ~ w (8.12).

    One ``vmap`` over trajectories of ``grad`` of the weighted summed log-likelihood: the
    cost of one batched backward pass, with the weight gradients kept per trajectory.
    Padding steps must carry weight 0.

    :return: ``(n, p)`` in :class:`ParamLayout` order.
    """

    def weighted_logp(p, o, a, w):
        return (log_prob_fn(p, o, a) * w).sum()

    g = vmap(grad(weighted_logp), in_dims=(None, 0, 0, 0))(params, obs, actions, weights)
    return ParamLayout.of(params).flatten(g, batch_dims=1)


def trajectory_scores(log_prob_fn: LogProbFn, params: Mapping[str, torch.Tensor], obs: torch.Tensor,
                      actions: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Per-trajectory summed score g(tau) = grad log p_theta(tau) = sum_k grad log u_theta(u_k | x_k), (8.9).

    The dynamics drop out of the gradient (8.9), so only the policy's log-likelihoods are
    needed. Computed with ``torch.func``: ``vmap`` over trajectories of ``grad`` of the
    summed log-likelihood. ``mask`` (n, T) excludes padding steps.

    :return: ``(n, p)`` flat scores in :class:`ParamLayout` order.
    """
    weights = _ones_mask(obs) if mask is None else mask.to(obs.dtype)
    return weighted_trajectory_scores(log_prob_fn, params, obs, actions, weights)


def scores_and_weighted_scores(log_prob_fn: LogProbFn, params: Mapping[str, torch.Tensor], obs: torch.Tensor,
                               actions: torch.Tensor, weights: torch.Tensor,
                               mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Both g(tau) (8.9) and sum_k w_k grad log u_theta(u_k | x_k) per trajectory, one forward pass.

    ``vmap`` over trajectories of one ``vjp`` of the per-step log-likelihoods, pulled back
    twice (cotangents m and w * m): the policy is evaluated once and back-propagated twice,
    about 1.4x the cost of :func:`weighted_trajectory_scores` for an MLP. Used by the
    reward-to-go form of the optimal baseline, which needs both.

    :return: ``(scores, weighted)``, each ``(n, p)`` in :class:`ParamLayout` order.
    """
    m = _ones_mask(obs) if mask is None else mask.to(obs.dtype)

    def both(p, o, a, c1, c2):
        _, pull = vjp(lambda q: log_prob_fn(q, o, a), p)
        return pull(c1)[0], pull(c2)[0]

    g, h = vmap(both, in_dims=(None, 0, 0, 0, 0))(params, obs, actions, m, weights * m)
    layout = ParamLayout.of(params)
    return layout.flatten(g, batch_dims=1), layout.flatten(h, batch_dims=1)


# --------------------------------------------------------------------------- batches


def _to_tensor(x, dtype, device, name):
    if x is None:
        return None
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.detach().to(dtype=dtype, device=device)


@dataclass
class TrajectoryBatch:
    """n trajectories of T steps: ``obs`` (n, T, d), ``actions`` (n, T, m), ``rewards`` (n, T).

    ``mask`` (n, T), optional, marks real steps (1) and padding (0) after an episode that
    ended early; rewards on padding are ignored. ``values`` (n, T), optional, is a state
    baseline v(x_k) for ``baseline="value"``. numpy or torch inputs; stored as detached
    tensors of ``dtype`` (default torch's default dtype), padding set to 0. Raises
    ``ValueError`` on shape mismatches and on a non-finite observation, action, reward or
    value on a real step, naming the trajectory and step.
    """

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    mask: torch.Tensor | None = None
    values: torch.Tensor | None = None
    dtype: torch.dtype | None = field(default=None, repr=False)
    device: torch.device | str | None = field(default=None, repr=False)

    def __post_init__(self):
        dtype = self.dtype or torch.get_default_dtype()
        dev = self.device
        self.obs = _to_tensor(self.obs, dtype, dev, "obs")
        self.actions = _to_tensor(self.actions, dtype, dev, "actions")
        self.rewards = _to_tensor(self.rewards, dtype, dev, "rewards")
        self.mask = _to_tensor(self.mask, dtype, dev, "mask")
        self.values = _to_tensor(self.values, dtype, dev, "values")
        if self.obs.ndim != 3:
            raise ValueError(f"obs must have shape (n_traj, T, obs_dim); got {tuple(self.obs.shape)}")
        n, T = self.obs.shape[:2]
        if self.actions.ndim != 3 or self.actions.shape[:2] != (n, T):
            raise ValueError(f"actions must have shape (n_traj, T, act_dim) = ({n}, {T}, m) to match obs "
                             f"{tuple(self.obs.shape)}; got {tuple(self.actions.shape)}")
        for name in ("rewards", "mask", "values"):
            t = getattr(self, name)
            if t is not None and t.shape != (n, T):
                raise ValueError(f"{name} must have shape (n_traj, T) = ({n}, {T}) to match obs "
                                 f"{tuple(self.obs.shape)}; got {tuple(t.shape)}")
        if self.mask is not None:
            if not bool(((self.mask == 0) | (self.mask == 1)).all()):
                raise ValueError("mask must hold 0/1 entries")
            if bool((self.mask[:, 1:] > self.mask[:, :-1]).any()):
                bad = int(torch.nonzero((self.mask[:, 1:] > self.mask[:, :-1]).any(dim=1))[0])
                raise ValueError(f"mask of trajectory {bad} is not a prefix of ones (a real step after padding)")
        if self.mask is not None:
            # padding carries weight 0; zero it so that garbage there (NaN) cannot leak into
            # gradients through 0 * NaN
            keep = self.mask > 0
            for name in ("obs", "actions", "rewards", "values"):
                t = getattr(self, name)
                if t is not None:
                    k = keep if t.ndim == 2 else keep[..., None]
                    setattr(self, name, torch.where(k, t, torch.zeros_like(t)))
        for name in ("obs", "actions", "rewards", "values"):
            t = getattr(self, name)
            if t is None:
                continue
            bad = ~torch.isfinite(t) if t.ndim == 2 else ~torch.isfinite(t).all(dim=-1)
            if bool(bad.any()):
                i, k = (int(v) for v in torch.nonzero(bad)[0])
                what = {"obs": "observation", "actions": "action", "rewards": "reward", "values": "value"}[name]
                raise ValueError(f"non-finite {what} in trajectory {i} at step {k}")

    @property
    def n(self) -> int:
        return self.obs.shape[0]

    @property
    def horizon(self) -> int:
        return self.obs.shape[1]

    def step_mask(self) -> torch.Tensor:
        return _ones_mask(self.obs) if self.mask is None else self.mask


def step_weights(batch: TrajectoryBatch, form: str, gamma: float = 1.0, state_discount: bool = True) -> torch.Tensor:
    """The per-step return weights of the likelihood-ratio gradient, shape (n, T), zero on padding.

    ``form="whole"``: R(tau) = sum_k gamma^k r_k on every step, (8.8) with (8.9).
    ``form="reward_to_go"``: gamma^k * sum_{l >= k} gamma^(l-k) r_l, the single-trajectory q
    estimate (8.12) in (8.11); the gamma^k is the discounted visitation d^theta of (8.11)
    (``state_discount=False`` drops it, as most implementations do; for gamma = 1 the two agree).
    Both forms have the same expectation, grad J.
    """
    m = batch.step_mask()
    if form == "whole":
        R = discounted_return(batch.rewards, gamma)
        _check_finite_returns(R)
        return R[:, None] * m
    if form == "reward_to_go":
        G = reward_to_go(batch.rewards, gamma)
        _check_finite_returns(G)
        if state_discount and gamma != 1.0:
            G = G * gamma ** torch.arange(batch.horizon, dtype=G.dtype, device=G.device)
        return G * m
    raise ValueError(f"unknown form {form!r}; known: {FORMS}")


def _discounted_values(batch: TrajectoryBatch, gamma: float, state_discount: bool) -> torch.Tensor:
    """v(x_k) on the scale of :func:`step_weights`' reward-to-go (times gamma^k with state_discount)."""
    v = batch.values * batch.step_mask()
    if state_discount and gamma != 1.0:
        v = v * gamma ** torch.arange(batch.horizon, dtype=v.dtype, device=v.device)
    return v


def _check_finite_returns(R: torch.Tensor) -> None:
    if not bool(torch.isfinite(R).all()):
        bad = torch.nonzero(~torch.isfinite(R.reshape(R.shape[0], -1)).all(dim=1))[0]
        raise ValueError(f"non-finite return in trajectory {int(bad)} (reward overflow?)")


# --------------------------------------------------------------------------- baselines


def _leading_pad(ref: torch.Tensor, T: int) -> torch.Tensor:
    """Cut or zero-pad the time axis (last) of ``ref`` to length T."""
    if ref.shape[-1] < T:
        ref = torch.nn.functional.pad(ref, (0, T - ref.shape[-1]))
    return ref[..., :T]


def _safe_div(num: torch.Tensor, den: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


def _sum_of_others(x: torch.Tensor, dim: int) -> torch.Tensor:
    """sum_{l != j} x_l along ``dim`` for every j: the total minus the own term, O(n).

    The subtraction loses about eps * total / others relative precision when one term
    dominates the sum; callers treat "others" below a relative eps of the total as empty.
    """
    return x.sum(dim, keepdim=True) - x


def _others_ok(others: torch.Tensor, x: torch.Tensor, dim: int) -> torch.Tensor:
    """Where the sum of the others of a non-negative x is meaningfully positive."""
    eps = torch.finfo(x.dtype).eps
    return others > 8 * x.shape[dim] * eps * x.sum(dim, keepdim=True)


@dataclass(frozen=True)
class BaselineHistory:
    """The earlier batches' moments of a baseline, decayed: what ``estimate="running"`` reads.

    For the optimal baseline (8.3.1, example 2) ``numerator`` and ``denominator`` are, per
    parameter i, the decayed sums over earlier batches of sum_j h_i(tau^j) g_i(tau^j) and
    sum_j g_i(tau^j)^2 (shape ``(p,)``); b_i is their ratio, E[h_i g_i] / E[g_i^2] estimated
    from every earlier batch instead of from the current one's few trajectories. For the mean
    baseline (example 1) they are, per step k, the decayed sums of the weights w_k and of the
    trajectories alive at k (shape ``(T,)``, the longest horizon seen). An optimal history fitted on
    top of the per-step mean (reward-to-go, :func:`optimal_offset_weights`) sums the centred weights'
    h_i and carries that mean's own history as ``offset``.

    Why: the chapter's theorem holds for the true b_i. Estimated from the same 4 trajectories it
    is applied to, b_i's own noise costs more than the optimal constant saves (measured:
    ``python -m benchmarks.gradients --suite``). Earlier batches are independent of the
    current one, so the estimate stays unbiased given the past; they were drawn with earlier
    parameters, which ``decay`` forgets geometrically (an effective 1 / (1 - decay) batches).
    """

    numerator: torch.Tensor
    denominator: torch.Tensor
    # the optimal baseline's per-step offset (the running mean it is fitted on top of, see
    # :func:`policy_gradient`): that mean's own history; None for the mean baseline's history
    offset: BaselineHistory | None = None

    @classmethod
    def of(cls, numerator: torch.Tensor, denominator: torch.Tensor, previous: BaselineHistory | None,
           decay: float, offset: BaselineHistory | None = None) -> BaselineHistory:
        """The history after one batch: its sums, plus ``decay`` times ``previous`` if any (on the
        sums' device and dtype; time axes padded to the longer); ``offset`` the offset's history after it."""
        numerator, denominator = numerator.detach(), denominator.detach()
        if previous is None:
            return cls(numerator, denominator, offset)
        return cls(_padded_sum(decay * previous.numerator.to(numerator), numerator),
                   _padded_sum(decay * previous.denominator.to(denominator), denominator), offset)

    def cpu(self) -> BaselineHistory:
        """The same history on the CPU (what a saved model keeps, so that it loads on any device)."""
        return BaselineHistory(self.numerator.cpu(), self.denominator.cpu(),
                               None if self.offset is None else self.offset.cpu())

    def as_state(self) -> dict:
        """Plain tensors in a dict (a TorchRL loss's extra state); :meth:`from_state` reads it back."""
        return {"numerator": self.numerator, "denominator": self.denominator,
                "offset": None if self.offset is None else self.offset.as_state()}

    @classmethod
    def from_state(cls, state: dict | None) -> BaselineHistory | None:
        """The history of :meth:`as_state`'s dict; None for None (a state without ``offset``, saved
        before the offset existed, gives a history without one, which :func:`policy_gradient` does
        not mix with the offset's: see :func:`optimal_history_for`)."""
        if state is None:
            return None
        return cls(state["numerator"], state["denominator"], cls.from_state(state.get("offset")))


def _padded_sum(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a + b along the last axis, the shorter zero-padded (the mean baseline's per-step sums)."""
    if a.shape[-1] != b.shape[-1]:
        n = max(a.shape[-1], b.shape[-1])
        a, b = _leading_pad(a, n), _leading_pad(b, n)
    return a + b


def _check_history(history: BaselineHistory | None, size: int | None, what: str) -> None:
    if history is not None and size is not None and history.numerator.shape[-1] != size:
        raise ValueError(f"the {what} baseline's history has {history.numerator.shape[-1]} entries; this policy has "
                         f"{size} parameters (a history from another policy?)")


def mean_baseline_weights(weights: torch.Tensor, mask: torch.Tensor, estimate: str = "batch",
                          reference: tuple[torch.Tensor, torch.Tensor] | None = None,
                          history: BaselineHistory | None = None) -> torch.Tensor:
    """Subtract the mini-batch mean return, 8.3.1 example 1: returns ``(weights - b) * mask``.

    ``weights`` and ``mask`` are ``(..., n, T)`` (trajectories on axis -2). ``b`` is the mean
    over trajectories of the per-step weights at each step k: for the whole-trajectory form
    every step holds R(tau), so b is the chapter's (1/l) sum_i R(tau^i); for reward-to-go it
    is the time-dependent mean of the reward-to-go at step k over the trajectories alive at k.

    ``estimate``: ``"batch"`` (the chapter's; the estimate's expectation is (1 - 1/n) grad J,
    since each trajectory's own return sits in its baseline), ``"leave_one_out"``
    (trajectory j's baseline averages the other n - 1: unbiased; without padding it equals
    n / (n - 1) times the batch estimate), ``"independent"`` (the mean of
    ``reference = (weights_ref, mask_ref)``, ``(n_ref, T_ref)``, from a separate batch:
    unbiased), ``"running"`` (the decayed mean of the earlier batches in ``history``, see
    :class:`BaselineHistory`; without a history, the batch estimate). A step that no (other)
    trajectory reaches gets b = 0.
    """
    m = mask.to(weights.dtype)
    if estimate == "running":
        if history is None:
            estimate = "batch"
        else:
            T = weights.shape[-1]
            tot, cnt = (_leading_pad(t.to(weights), T) for t in (history.numerator, history.denominator))
            b = _safe_div(tot, cnt, cnt > 0)
            return (weights - b) * m
    if estimate == "batch":
        tot, cnt = (weights * m).sum(-2, keepdim=True), m.sum(-2, keepdim=True)
    elif estimate == "leave_one_out":
        tot, cnt = _sum_of_others(weights * m, -2), _sum_of_others(m, -2).round()
    elif estimate == "independent":
        if reference is None:
            raise ValueError("mean baseline with estimate='independent' needs a reference batch")
        w_ref, m_ref = (_leading_pad(t.to(weights.dtype), weights.shape[-1]) for t in reference)
        tot, cnt = (w_ref * m_ref).sum(-2, keepdim=True), m_ref.sum(-2, keepdim=True)
    else:
        raise ValueError(f"unknown baseline estimate {estimate!r}; known: {BASELINE_ESTIMATES}")
    b = _safe_div(tot, cnt, cnt > 0)
    return (weights - b) * m


def optimal_baseline(weighted: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """Per-parameter optimal constant baseline b_i = E[h_i g_i] / E[g_i^2], 8.3.1 example 2.

    ``scores`` ``(..., n, p)`` are the summed scores g(tau) (8.9) (trajectories on axis -2);
    ``weighted`` the per-trajectory estimates without baseline,
    h(tau) = sum_k w_k grad log u_theta(u_k | x_k). In the whole-trajectory form h = R(tau) g(tau)
    and b_i = E[g_i^2 R] / E[g_i^2], the chapter's formula. In either form it is the
    variance-minimising c of the control variate (8.10) with X = h_i, Y = g_i (E[Y] = 0), so
    h_i - b_i g_i has the least variance of all per-parameter constants (for the population
    expectations; here they are batch means). Returns ``(..., p)``; a coordinate with
    sum g_i^2 = 0 gets b_i = 0. :func:`optimal_baseline_of_history` is the same ratio of the
    earlier batches' sums.
    """
    num = (weighted * scores).sum(-2)
    den = (scores * scores).sum(-2)
    return _safe_div(num, den, den > 0)


def optimal_baseline_moments(weighted: torch.Tensor, scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One batch's sums sum_j h_i g_i and sum_j g_i^2, the numerator and denominator of b_i (8.3.1, example 2)."""
    return (weighted * scores).sum(-2), (scores * scores).sum(-2)


def optimal_baseline_of_history(history: BaselineHistory, like: torch.Tensor | None = None) -> torch.Tensor:
    """b_i = E[h_i g_i] / E[g_i^2] from the earlier batches' decayed sums (:class:`BaselineHistory`), ``(p,)``,
    on the device and in the dtype of ``like`` if given."""
    num, den = history.numerator, history.denominator
    if like is not None:
        num, den = num.to(like), den.to(like)
    return _safe_div(num, den, den > 0)


def optimal_baseline_leave_one_out(weighted: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """Leave-one-out optimal baselines: b_i for trajectory j from the other n - 1, shape ``(..., n, p)``.

    Trajectory j's baseline is independent of it, so E[b^(-j) g(tau^j)] = 0 and the estimate
    stays unbiased, unlike the same-batch :func:`optimal_baseline` (whose own-term
    correlation biases it by O(1/n)). O(n p): the batch sums minus the own term.
    """
    if scores.shape[-2] < 2:
        raise ValueError("the leave-one-out baseline needs at least 2 trajectories")
    gg = scores * scores
    num = _sum_of_others(weighted * scores, -2)
    den = _sum_of_others(gg, -2)
    return _safe_div(num, den, _others_ok(den, gg, -2))


OPTIMAL_OFFSETS = ("mean", "none")


def optimal_offset_weights(weights: torch.Tensor, mask: torch.Tensor, estimate: str,
                           history: BaselineHistory | None, decay: float | None
                           ) -> tuple[torch.Tensor, BaselineHistory | None]:
    """The reward-to-go weights less their per-step mean, the offset the optimal constant b_i is fitted on.

    In the reward-to-go form one constant per parameter cannot follow the reward-to-go's decay
    along an episode. Fitting b_i to what the per-step mean b_k of example 1 leaves gives the
    baseline b_k + b_i: by (8.10), with the true moments, its variance is at most the mean
    baseline's (b_i = 0 is one of the constants it minimises over). ``estimate`` ``"batch"`` or
    ``"running"`` (the mean of :func:`mean_baseline_weights`; ``history`` the mean's own, the
    optimal history's ``offset``). Returns the residual weights ``(n, T)`` and, for
    ``"running"``, the mean's history including this batch (else None).

    Measured (``python -m benchmarks.gradients --suite``, issue #20): at the suite's 4
    trajectories per batch, on Swimmer after 100k steps of PG's training, the plain running b_i
    keeps no signal at all, while on top of the running mean it is level with the mean.
    """
    residual = mean_baseline_weights(weights, mask, estimate, history=history)
    if estimate != "running":
        return residual, None
    m = mask.to(weights.dtype)
    return residual, BaselineHistory.of((weights * m).sum(0), m.sum(0), history, decay)


def optimal_history_for(history: BaselineHistory | None, with_offset: bool) -> BaselineHistory | None:
    """``history`` if its sums were made the way this call makes them (on top of the per-step mean,
    or not: ``with_offset``), else None with a warning, so the running b_i starts afresh from this
    batch. A history without an offset (saved before the offset existed, or under
    ``optimal_offset="none"``) holds sums of the raw reward-to-go; applied to the centred weights
    it would subtract the mean a second time, fading only over ~1 / (1 - decay) updates."""
    if history is None or (history.offset is not None) == with_offset:
        return history
    warnings.warn("the optimal baseline's running history was made " + ("without" if with_offset else "with")
                  + " the per-step mean offset (saved before it existed, or under the other optimal_offset); "
                  "it does not fit this estimate and starts afresh from this batch", stacklevel=3)
    return None


def step_scores(log_prob_fn, params, batch: TrajectoryBatch) -> torch.Tensor:
    """psi_k = grad log u_theta(u_k | x_k) per trajectory and step, ``(n, T, p)``, zero on padding."""
    def one(p, o, a):
        return log_prob_fn(p, o[None], a[None])[0]

    per_step = vmap(vmap(grad(one), in_dims=(None, 0, 0)), in_dims=(None, 0, 0))(params, batch.obs, batch.actions)
    psi = ParamLayout.of(params).flatten(per_step, batch_dims=2)
    return psi * batch.step_mask()[..., None].to(psi)


def per_step_optimal_gradient(log_prob_fn, params, batch: TrajectoryBatch, *, gamma: float, state_discount: bool,
                              history: BaselineHistory | None, decay: float) -> tuple[torch.Tensor, BaselineHistory]:
    """(8.11) with the per-parameter, per-step baseline b_ik = E[psi_ik^2 w_k] / E[psi_ik^2].

    8.3.1's example 2 minimises the variance of one constant per parameter; applied to each term
    psi_ik (w_k - b_ik) of the reward-to-go form it gives this ratio (ignoring the covariance
    between steps). b is read from ``history``, the earlier batches' decayed sums of
    sum_j psi_ik^2 w_k and sum_j psi_ik^2 (``(T, p)``; the first batch uses its own), so it is
    independent of the batch it is applied to. Returns the estimate ``(p,)`` and the history
    including this batch. Episodes of one fixed length only (no padding of the history).
    """
    psi = step_scores(log_prob_fn, params, batch)
    w = step_weights(batch, "reward_to_go", gamma, state_discount)
    squares = psi * psi
    num, den = (squares * w[..., None]).sum(0), squares.sum(0)
    if history is not None and history.numerator.shape != num.shape:
        raise ValueError(f"per-step history of shape {tuple(history.numerator.shape)}; this batch's sums are "
                         f"{tuple(num.shape)} (episodes of another length?)")
    source = (num, den) if history is None else (history.numerator.to(num), history.denominator.to(den))
    b = torch.where(source[1] > 0, source[0] / torch.where(source[1] > 0, source[1], 1.0), 0.0)
    estimate = (psi * (w[..., None] - b)).sum(1).mean(0)
    return estimate, BaselineHistory.of(num, den, history, decay)


# --------------------------------------------------------------------------- estimator


@dataclass
class PolicyGradient:
    """A likelihood-ratio gradient estimate of grad J.

    ``grad`` (p,) flat, in ``layout`` order; ``per_trajectory`` (n, p) the summands whose
    mean is ``grad`` (when computed); ``baseline`` the baseline used: (p,) or (n, p) for
    ``"optimal"`` (its constant b_i), (n, T) per-step for ``"mean"``/``"value"``, ``None`` for
    ``"none"``; ``offset`` the per-step baseline ``(n, T)`` that ``"optimal"``'s b_i is fitted
    on top of (the per-step mean, or the values), else None;
    ``history`` the baseline's history including this batch, for the next call (estimate
    ``"running"`` only).
    """

    grad: torch.Tensor
    layout: ParamLayout
    per_trajectory: torch.Tensor | None = None
    baseline: torch.Tensor | None = None
    history: BaselineHistory | None = None
    offset: torch.Tensor | None = None

    def as_dict(self) -> OrderedDict[str, torch.Tensor]:
        """``grad`` as named tensors shaped like the policy's parameters."""
        return self.layout.unflatten(self.grad)


def check_policy_gradient_options(baseline: str, form: str, optimal_estimate: str = "batch",
                                  mean_estimate: str = "batch", optimal_offset: str = "mean") -> None:
    """Raise a ValueError naming the option if any of :func:`policy_gradient`'s choices is unknown."""
    if baseline not in BASELINES:
        raise ValueError(f"unknown baseline {baseline!r}; known: {BASELINES}")
    if form not in FORMS:
        raise ValueError(f"unknown form {form!r}; known: {FORMS}")
    for name, est in (("optimal_estimate", optimal_estimate), ("mean_estimate", mean_estimate)):
        if est not in BASELINE_ESTIMATES:
            raise ValueError(f"unknown {name} {est!r}; known: {BASELINE_ESTIMATES}")
    if optimal_offset not in OPTIMAL_OFFSETS:
        raise ValueError(f"unknown optimal_offset {optimal_offset!r}; known: {OPTIMAL_OFFSETS}")


def policy_gradient(  # noqa: C901 - one dispatch over the chapter's forms and baselines
        log_prob_fn: LogProbFn, params: Mapping[str, torch.Tensor], batch: TrajectoryBatch, *,
        baseline: str = "mean", form: str = "whole", gamma: float = 1.0,
        optimal_estimate: str = "batch", mean_estimate: str = "batch",
        reference: TrajectoryBatch | None = None, state_discount: bool = True,
        per_trajectory: bool = False, history: BaselineHistory | None = None,
        history_decay: float | None = None, optimal_offset: str = "mean") -> PolicyGradient:
    """Likelihood-ratio policy gradient (8.8) / (8.11) with a baseline (8.3.1, 8.5.1).

    grad J ~ (1/n) sum_j sum_k grad log u_theta(u_k^j | x_k^j) (w_k^j - b), with w the
    per-step weights of :func:`step_weights` (R(tau) for ``form="whole"``, the reward-to-go
    for ``form="reward_to_go"``) and b:

    - ``"none"``: b = 0, (8.8) / (8.11)-(8.12) as written;
    - ``"mean"``: the batch mean return, example 1 (:func:`mean_baseline_weights`;
      ``mean_estimate`` picks batch / leave-one-out / independent);
    - ``"optimal"``: the per-parameter constant b_i = E[h_i g_i] / E[g_i^2] of example 2
      (:func:`optimal_baseline`; the chapter's E[g_i^2 R] / E[g_i^2] in the whole form).
      Reward-to-go form, what we chose: still one constant per parameter (not per time
      step), the control-variate optimum for the time-weighted scores
      h_i = sum_k w_k grad_i log u_theta(u_k | x_k), i.e. b_i = E[h_i g_i] / E[g_i^2]. A
      constant cannot follow the reward-to-go's decay along a finite episode, so on its own
      it is weak there; given ``batch.values`` it is fitted on top of the state baseline
      (w_k = reward-to-go - v(x_k)), which combines both; without values, and with
      ``optimal_offset="mean"`` (the default) and a ``"batch"`` or ``"running"`` estimate, it
      is fitted on top of the per-step mean of example 1 estimated the same way
      (:func:`optimal_offset_weights`: b_k + b_i, never worse than the mean with true
      moments; ``"none"``: the plain constant; the leave-one-out and independent estimates,
      whose point is exact unbiasedness, keep the plain constant). ``optimal_estimate``:
      ``"batch"`` (b from the same batch: O(1/n) bias), ``"leave_one_out"`` (b for
      trajectory j from the others: unbiased) or ``"independent"`` (b from ``reference``,
      a separate batch, with its own ``values`` if any: unbiased) or ``"running"`` (b from
      ``history``, the decayed sums of the earlier batches, :class:`BaselineHistory`:
      unbiased given the past; the first batch, with no history, uses its own);
    - ``"value"``: b = v(x_k) from ``batch.values``, the state baseline of (8.17) (any
      function of the state keeps the estimate unbiased); ``form="reward_to_go"`` only.

    ``mean_estimate="running"`` is the decayed per-step mean of the earlier batches' weights.
    With a ``"running"`` estimate the result's ``history`` is ``history`` decayed by
    ``history_decay`` plus this batch's sums: pass it to the next call.

    ``"none"``, ``"mean"`` and ``"value"`` need no per-trajectory gradients: one backward
    pass of the surrogate sum_jk (w - b) log u_theta / n (unless ``per_trajectory=True``).
    ``"optimal"`` needs the per-trajectory scores (a ``vmap``; the reward-to-go form a
    second cotangent, see :func:`scores_and_weighted_scores`).
    """
    check_policy_gradient_options(baseline, form, optimal_estimate, mean_estimate, optimal_offset)
    if baseline in ("value", "optimal") and batch.values is not None and form != "reward_to_go":
        raise ValueError(f"baseline={baseline!r} with batch.values subtracts v(x_k) from the reward-to-go; "
                         "use form='reward_to_go'")
    if baseline == "value" and batch.values is None:
        raise ValueError("baseline='value' needs batch.values, v(x_k) per step (n_traj, T)")
    if baseline in ("none", "mean") and batch.values is not None:
        raise ValueError(f"batch.values is given but baseline={baseline!r} does not use it; "
                         "use baseline='value' (or 'optimal' on top of the values)")
    running = (baseline == "optimal" and optimal_estimate == "running") or (
        baseline == "mean" and mean_estimate == "running")
    if running and history_decay is None:
        raise ValueError(f"baseline={baseline!r} with estimate 'running' needs history_decay (0 <= decay <= 1)")
    if running and not 0.0 <= history_decay <= 1.0:
        raise ValueError(f"history_decay must be in [0, 1]; got {history_decay!r}")
    needs_ref = (baseline == "optimal" and optimal_estimate == "independent") or (
        baseline == "mean" and mean_estimate == "independent")
    if needs_ref and reference is None:
        raise ValueError(f"baseline={baseline!r} with estimate 'independent' needs reference=TrajectoryBatch(...)")
    if (baseline == "optimal" and optimal_estimate == "independent" and batch.values is not None
            and reference.values is None):
        raise ValueError("optimal baseline on top of batch.values with estimate 'independent' needs "
                         "reference.values too")
    if reference is not None and reference.obs.shape[2:] != batch.obs.shape[2:]:
        raise ValueError(f"reference obs {tuple(reference.obs.shape)} do not match batch obs {tuple(batch.obs.shape)}")

    layout = ParamLayout.of(params)
    n = batch.n
    mask = batch.step_mask()
    w = step_weights(batch, form, gamma, state_discount)
    if batch.values is not None:  # reward-to-go minus the state baseline v(x_k), (8.17)
        w = w - _discounted_values(batch, gamma, state_discount)

    if baseline == "optimal":
        offset_history, offset = None, None
        with_offset = (form == "reward_to_go" and batch.values is None and optimal_offset == "mean"
                       and optimal_estimate in ("batch", "running"))
        if optimal_estimate == "running":
            _check_history(history, layout.size, "optimal")
            history = optimal_history_for(history, with_offset)
        if batch.values is not None:
            offset = _discounted_values(batch, gamma, state_discount)
        if with_offset:
            centred, offset_history = optimal_offset_weights(w, mask, optimal_estimate,
                                                             None if history is None else history.offset,
                                                             history_decay)
            offset, w = w - centred, centred
        if form == "whole":
            S = trajectory_scores(log_prob_fn, params, batch.obs, batch.actions, batch.mask)
            H = discounted_return(batch.rewards, gamma)[:, None] * S  # h = R(tau) g(tau)
        else:
            S, H = scores_and_weighted_scores(log_prob_fn, params, batch.obs, batch.actions, w, batch.mask)
        new_history = None
        if optimal_estimate == "running":  # history checked above, before its offset was read
            b = optimal_baseline(H, S) if history is None else optimal_baseline_of_history(history, H)
            new_history = BaselineHistory.of(*optimal_baseline_moments(H, S), history, history_decay, offset_history)
        elif optimal_estimate == "batch":
            b = optimal_baseline(H, S)
        elif optimal_estimate == "leave_one_out":
            b = optimal_baseline_leave_one_out(H, S)
        else:
            if form == "whole":
                S_ref = trajectory_scores(log_prob_fn, params, reference.obs, reference.actions, reference.mask)
                H_ref = discounted_return(reference.rewards, gamma)[:, None] * S_ref
            else:
                w_ref = step_weights(reference, form, gamma, state_discount)
                if reference.values is not None:
                    w_ref = w_ref - _discounted_values(reference, gamma, state_discount)
                S_ref, H_ref = scores_and_weighted_scores(log_prob_fn, params, reference.obs, reference.actions,
                                                          w_ref, reference.mask)
            b = optimal_baseline(H_ref, S_ref)
        contrib = H - b * S
        return PolicyGradient(contrib.mean(0), layout, contrib if per_trajectory else None, b, new_history, offset)

    new_history = None
    if baseline == "none":
        adv, b = w, None
    elif baseline == "mean":
        ref = None
        if mean_estimate == "independent":
            ref = (step_weights(reference, form, gamma, state_discount), reference.step_mask())
        adv = mean_baseline_weights(w, mask, mean_estimate, ref, history)
        b = w - adv
        if mean_estimate == "running":
            new_history = BaselineHistory.of((w * mask).sum(0), mask.to(w.dtype).sum(0), history, history_decay)
    else:  # "value": w already holds the reward-to-go minus v(x_k)
        adv = w
        b = _discounted_values(batch, gamma, state_discount)

    if per_trajectory:
        contrib = weighted_trajectory_scores(log_prob_fn, params, batch.obs, batch.actions, adv)
        return PolicyGradient(contrib.mean(0), layout, contrib, b, new_history)

    def surrogate(p):
        return (log_prob_fn(p, batch.obs, batch.actions) * adv).sum() / n

    return PolicyGradient(layout.flatten(grad(surrogate)(params)), layout, None, b, new_history)


# --------------------------------------------------------------------------- optimizer glue


def set_ascent_grad(module: nn.Module, grad_J: torch.Tensor | PolicyGradient | Mapping[str, torch.Tensor]) -> None:
    """Write -grad J into each trainable parameter's ``.grad`` (overwriting), so that
    ``optimizer.step()`` of any torch optimizer (which descends) performs gradient *ascent* on J.

    ``grad_J`` is a flat ``(p,)`` tensor in :func:`policy_parameters` order, a
    :class:`PolicyGradient`, or a name -> tensor dict.
    """
    named = OrderedDict((n, p) for n, p in module.named_parameters() if p.requires_grad)
    layout = ParamLayout(tuple(named), tuple(p.shape for p in named.values()))
    if isinstance(grad_J, PolicyGradient):
        grad_J = grad_J.grad
    if isinstance(grad_J, torch.Tensor):
        if grad_J.shape != (layout.size,):
            raise ValueError(f"flat gradient must have shape ({layout.size},) for this module; "
                             f"got {tuple(grad_J.shape)}")
        grad_J = layout.unflatten(grad_J)
    if set(grad_J) != set(named):
        raise ValueError(f"gradient names {sorted(grad_J)} do not match the module's trainable "
                         f"parameters {sorted(named)}")
    for name, p in named.items():
        g = grad_J[name]
        if g.shape != p.shape:
            raise ValueError(f"gradient for {name!r} has shape {tuple(g.shape)}; the parameter has {tuple(p.shape)}")
        p.grad = (-g).detach().to(dtype=p.dtype, device=p.device).clone()
