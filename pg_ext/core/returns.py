"""Returns of trajectories: R(tau) (8.2), the finite-horizon return, reward-to-go (8.12), TD and
lambda-return targets.

Conventions shared by every function here:

- time is the last axis of ``rewards``; leading axes are batch axes (trajectories,
  environments, ...), so ``(n_traj, T)`` and a flat ``(N,)`` batch both work;
- numpy arrays and torch tensors are both accepted and the result has the input's type
  (and, for torch, its dtype and device); torch results keep the autograd graph;
- a ``dones`` / ``terminated`` mask has exactly the shape of ``rewards``.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np


def _torch():
    """The torch module if it is already imported, else None.

    A tensor can only exist once torch is imported, so this never misses one, and
    numpy-only callers (rollout workers) do not pay torch's import time.
    """
    return sys.modules.get("torch")


def _is_tensor(x: Any) -> bool:
    torch = _torch()
    return torch is not None and isinstance(x, torch.Tensor)


def _as_float_rewards(rewards: Any, name: str = "rewards"):
    """Rewards as a floating array/tensor with at least one (time) axis."""
    torch = _torch()
    if _is_tensor(rewards):
        out = rewards if torch.is_floating_point(rewards) else rewards.to(torch.get_default_dtype())
    else:
        out = np.asarray(rewards)
        if not np.issubdtype(out.dtype, np.floating):
            out = out.astype(np.float64)
    if out.ndim < 1:
        raise ValueError(f"{name} must have a time axis (last axis); got a scalar")
    return out


def _mask_like(mask: Any, like: Any, name: str):
    """``mask`` converted to the container type of ``like`` (bool), shape checked."""
    torch = _torch()
    if _is_tensor(like):
        m = mask if _is_tensor(mask) else torch.as_tensor(np.asarray(mask))
        m = m.to(device=like.device).bool()
    else:
        m = (mask.detach().cpu().numpy() if _is_tensor(mask) else np.asarray(mask)).astype(bool)
    if tuple(m.shape) != tuple(like.shape):
        raise ValueError(f"{name} must have the shape of rewards {tuple(like.shape)}; got {tuple(m.shape)}")
    return m


def _check_gamma(gamma: float) -> float:
    gamma = float(gamma)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1]; got {gamma}")
    return gamma


def discounted_return(rewards, gamma: float):
    """Discounted return R(tau) = sum_k gamma^k r_k of each trajectory, (8.2).

    :param rewards: rewards, time on the last axis, shape ``(..., T)``; each row is one
        trajectory starting at k = 0 (truncated at T, so this is (8.2) summed up to T).
    :param gamma: discount factor in [0, 1].
    :return: shape ``(...)``, same type as ``rewards``.
    """
    torch = _torch()
    rewards = _as_float_rewards(rewards)
    gamma = _check_gamma(gamma)
    T = rewards.shape[-1]
    if _is_tensor(rewards):
        discounts = gamma ** torch.arange(T, dtype=rewards.dtype, device=rewards.device)
        return (rewards * discounts).sum(dim=-1)
    discounts = gamma ** np.arange(T, dtype=rewards.dtype)
    return (rewards * discounts).sum(axis=-1)


def finite_horizon_return(rewards, horizon: int | None = None):
    """Undiscounted finite-horizon return sum_{k=0}^{T-1} r_k (the chapter's remark after (8.2)).

    This is the objective of ``lqr/dean`` and of ARS-style benchmarks; (8.5) averages it
    over trajectories with gamma = 1.

    :param rewards: shape ``(..., T_max)``, time last.
    :param horizon: sum only the first ``horizon`` steps (default: all ``T_max``).
    :return: shape ``(...)``, same type as ``rewards``.
    """
    rewards = _as_float_rewards(rewards)
    T = rewards.shape[-1]
    if horizon is None:
        horizon = T
    if not 0 < int(horizon) <= T:
        raise ValueError(f"horizon must be in [1, {T}] (the rewards' time length); got {horizon}")
    clipped = rewards[..., : int(horizon)]
    return clipped.sum(dim=-1) if _is_tensor(clipped) else clipped.sum(axis=-1)


def reward_to_go(rewards, gamma: float, dones=None):
    """Single-trajectory estimate of q(x_k, u_k) (8.12): q_k = sum_{j >= k} gamma^(j-k) r_j.

    The sum runs to the end of the episode containing step k: ``dones[..., k]`` true means
    the episode ended *after* receiving r_k (terminated or truncated alike; no bootstrap,
    which is what the chapter's one-trajectory estimate in 8.4.1 does), so q_k = r_k there
    and step k+1 starts a new episode. This handles flat concatenated batches ``(N,)`` and
    rows of a ``(n_traj, T)`` batch that hold several episodes. The end of the last axis is
    always an episode boundary (an unfinished episode is cut there).

    The discount restarts at each step (gamma^(j-k)), as in (8.12). The extra gamma^k of
    the discounted state-visitation weighting in (8.11) is left to the caller.

    :param rewards: shape ``(..., T)``, time last; numpy or torch.
    :param gamma: discount factor in [0, 1].
    :param dones: optional boolean mask of the shape of ``rewards``.
    :return: shape ``(..., T)``, same type as ``rewards`` (torch keeps gradients).
    """
    torch = _torch()
    rewards = _as_float_rewards(rewards)
    gamma = _check_gamma(gamma)
    T = rewards.shape[-1]
    # keep[..., k] = 0 where an episode ends at k: the future beyond k is cut off.
    if dones is None:
        keep = None
    else:
        mask = _mask_like(dones, rewards, "dones")
        keep = (~mask).to(rewards.dtype) if _is_tensor(rewards) else (~mask).astype(rewards.dtype)

    if _is_tensor(rewards):
        # Backward recursion q_k = r_k + gamma * keep_k * q_{k+1}, vectorised over the batch
        # axes. Built as a list and stacked (no in-place writes) so autograd works.
        out = [None] * T
        running = torch.zeros_like(rewards[..., 0])
        for k in range(T - 1, -1, -1):
            carry = running if keep is None else running * keep[..., k]
            running = rewards[..., k] + gamma * carry
            out[k] = running
        return torch.stack(out, dim=-1)

    out = np.empty_like(rewards)
    running = np.zeros(rewards.shape[:-1], dtype=rewards.dtype)
    for k in range(T - 1, -1, -1):
        carry = running if keep is None else running * keep[..., k]
        running = rewards[..., k] + gamma * carry
        out[..., k] = running
    return out


def td_targets(rewards, next_values, terminated, gamma: float):
    """One-step TD targets y_k = r_k + gamma (1 - terminated_k) v(x_{k+1}), as in (8.14), (8.16).

    ``next_values`` is the critic at the next state: q(x_{k+1}, u_{k+1}) for (8.14) or
    v(x_{k+1}) for (8.16). Only *termination* zeroes the bootstrap; a time-limit
    truncation keeps it (the state after a truncation still has a value), so pass the
    ``terminated`` flags, not ``terminated | truncated``.

    :param rewards: any shape (elementwise), numpy or torch.
    :param next_values: the shape of ``rewards``.
    :param terminated: boolean mask of the shape of ``rewards``.
    :param gamma: discount factor in [0, 1].
    :return: the shape of ``rewards``, same type as ``rewards``.
    """
    torch = _torch()
    gamma = _check_gamma(gamma)
    if _is_tensor(rewards):
        rewards = rewards if torch.is_floating_point(rewards) else rewards.to(torch.get_default_dtype())
        if not _is_tensor(next_values):
            next_values = torch.as_tensor(np.asarray(next_values), dtype=rewards.dtype, device=rewards.device)
    else:
        rewards = np.asarray(rewards)
        if not np.issubdtype(rewards.dtype, np.floating):
            rewards = rewards.astype(np.float64)
        if _is_tensor(next_values):
            next_values = next_values.detach().cpu().numpy()
        next_values = np.asarray(next_values)
    if tuple(next_values.shape) != tuple(rewards.shape):
        raise ValueError(
            f"next_values must have the shape of rewards {tuple(rewards.shape)}; got {tuple(next_values.shape)}"
        )
    mask = _mask_like(terminated, rewards, "terminated")
    alive = (~mask).to(rewards.dtype) if _is_tensor(rewards) else (~mask).astype(rewards.dtype)
    return rewards + gamma * alive * next_values


def lambda_returns(rewards, next_values, ends, terminated, gamma: float, lam: float):
    """TD(lambda) targets: G_k = r_k + gamma (1 - term_k) [(1 - lam) v(x_{k+1}) + lam G_{k+1}].

    A regression target for v(x_k), and for q(x_k, u_k) (by (8.13) and (8.15),
    q(x_k, u_k) = E[r_k + gamma v(x_{k+1})], so the same bootstrap applies), that mixes the
    one-step targets of (8.14)/(8.16) (``lam = 0``: exactly :func:`td_targets`) with the
    sampled rewards of the rest of the segment (``lam = 1``: the discounted reward-to-go
    (8.12) plus gamma^(L-k) v at the segment's end). Sutton and Barto, ch. 12; the
    generalized advantage estimator (Schulman et al. 2016) is G_k - v(x_k).

    ``ends[..., k]`` marks the last step of a segment (an episode's end or the rollout's
    cut): the recursion does not carry G_{k+1} across it and bootstraps from
    ``next_values[..., k]`` instead, unless ``terminated[..., k]`` zeroes the bootstrap.
    Several segments may follow each other along the time axis.

    :param rewards: shape ``(..., T)``, time last; numpy or torch.
    :param next_values: v(x_{k+1}), the shape of ``rewards`` (at a segment's last step the
        value of its final observation).
    :param ends: boolean mask of the shape of ``rewards``.
    :param terminated: boolean mask of the shape of ``rewards``.
    :param gamma: discount factor in [0, 1].
    :param lam: the trace parameter lambda in [0, 1].
    :return: shape ``(..., T)``, same type as ``rewards``.
    """
    torch = _torch()
    rewards = _as_float_rewards(rewards)
    gamma = _check_gamma(gamma)
    if not 0.0 <= float(lam) <= 1.0:
        raise ValueError(f"lam must be in [0, 1]; got {lam}")
    lam = float(lam)
    is_torch = _is_tensor(rewards)
    if is_torch and not _is_tensor(next_values):
        next_values = torch.as_tensor(np.asarray(next_values), dtype=rewards.dtype, device=rewards.device)
    elif not is_torch:
        next_values = next_values.detach().cpu().numpy() if _is_tensor(next_values) else np.asarray(next_values)
    if tuple(next_values.shape) != tuple(rewards.shape):
        raise ValueError(f"next_values must have the shape of rewards {tuple(rewards.shape)}; "
                         f"got {tuple(next_values.shape)}")
    end = _mask_like(ends, rewards, "ends")
    term = _mask_like(terminated, rewards, "terminated")
    to_float = (lambda m: m.to(rewards.dtype)) if is_torch else (lambda m: m.astype(rewards.dtype))
    alive, cut = to_float(~term), to_float(end)
    T = rewards.shape[-1]
    out = [None] * T
    following = next_values[..., T - 1]  # G_{k+1}; unused where the segment ends at k
    for k in range(T - 1, -1, -1):
        # where the segment ends at k there is no G_{k+1}: bootstrap from v(x_{k+1}) alone
        carry = cut[..., k] * next_values[..., k] + (1 - cut[..., k]) * following
        boot = (1 - lam) * next_values[..., k] + lam * carry
        following = rewards[..., k] + gamma * alive[..., k] * boot
        out[k] = following
    return torch.stack(out, dim=-1) if is_torch else np.stack(out, axis=-1)
