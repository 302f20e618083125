"""Rollouts of linear-Gaussian policies for the gradient diagnostics, with common random numbers.

Every gradient estimator in :mod:`pg_ext.diagnostics.gradients` sees a task through one
small interface, a *simulator*:

- ``draw(n, rng)`` returns the randomness of ``n`` episodes (an opaque "noise" handle):
  for ``lqr/dean`` the initial states, action noise and process noise themselves, for a
  gymnasium task one env seed per episode;
- ``rollouts(gains, noise, record)`` runs episode j of the policy
  u = K_j x + sigma eps under noise item j, with one gain per episode (``(c, m, d)``) or
  one gain for all (``(m, d)``). Two episodes given the same noise item see the same
  initial state, the same action noise eps and the same dynamics noise: the common random
  numbers (CRN) of the search methods' paired rollouts.

The LQR simulator is vectorised over episodes *and gains* (``DEAN.simulate`` takes one
gain; the search methods need hundreds of perturbed gains at once) and reproduces
``DEAN.simulate`` draw for draw: ``draw`` takes x0, eps, w from the generator in the same
order. The gymnasium simulator steps a pool of envs in lockstep, one batched matmul per
step; the env applies clip(u) to its action bounds while the recorded action is the
unclipped u, so the score grad log N(u; K x, sigma^2 I) is exact with the clip counted as
part of the environment (the search methods' rollouts clip the same way).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any
from collections.abc import Sequence

import numpy as np

from pg_ext.envs.lqr import LQRSystem

__all__ = ["GymSimulator", "LQRNoise", "LQRSimulator", "exact_lqr_values", "time_to_go_features"]

_SEED_LIMIT = 2**31 - 1


def time_to_go_features(obs: np.ndarray, horizon: int, offset: int = 0) -> np.ndarray:
    """[x_k, (horizon - k - offset) / horizon] for observations ``(n, T, d)``: the time-to-go feature
    that lets a stationary critic represent the finite-horizon value v_k(x) (the return has
    ``horizon - k`` steps left). ``offset=1`` for next states x_{k+1}, stored at index k."""
    obs = np.asarray(obs)
    T = obs.shape[1]
    ttg = (horizon - np.arange(T) - offset) / horizon
    return np.concatenate([obs, np.broadcast_to(ttg[None, :, None], (*obs.shape[:2], 1))], axis=-1)


def exact_lqr_values(system: LQRSystem, K: np.ndarray, sigma: float):
    """The policy's exact finite-horizon value v_k(x) = -(x^T P_k x + c_k) (the oracle's
    ``finite_horizon_value_function``) as a function ``values(obs (n, T, d)) -> (n, T)`` (torch)."""
    import torch

    P, c = system.finite_horizon_value_function(K, sigma)
    P_t, c_t = torch.as_tensor(P), torch.as_tensor(c)

    def values(obs):
        obs = torch.as_tensor(obs, dtype=P_t.dtype)
        return -(torch.einsum("ntd,tde,nte->nt", obs, P_t, obs) + c_t)

    return values


def _gains(gains: np.ndarray, c: int, m: int, d: int) -> np.ndarray:
    gains = np.asarray(gains, dtype=np.float64)
    if gains.shape == (m, d):
        return np.broadcast_to(gains, (c, m, d))
    if gains.shape != (c, m, d):
        raise ValueError(f"gains must have shape ({m}, {d}) or ({c}, {m}, {d}); got {gains.shape}")
    return gains


# --------------------------------------------------------------------------- LQR


@dataclass
class LQRNoise:
    """The randomness of n LQR episodes: x0 (n, d), eps (n, T, m), w (n, T, d)."""

    x0: np.ndarray
    eps: np.ndarray
    w: np.ndarray

    def __len__(self) -> int:
        return self.x0.shape[0]

    def take(self, index) -> LQRNoise:
        index = np.asarray(index)
        return LQRNoise(self.x0[index], self.eps[index], self.w[index])


class LQRSimulator:
    """Episodes of u = K x + sigma eps on an :class:`~pg_ext.envs.lqr.LQRSystem`, vectorised over gains."""

    def __init__(self, system: LQRSystem, sigma: float, horizon: int | None = None):
        self.system = system
        self.sigma = float(sigma)
        self.horizon = system.horizon if horizon is None else int(horizon)
        if not 1 <= self.horizon <= system.horizon:
            raise ValueError(f"horizon must be in [1, {system.horizon}] for this LQR; got {self.horizon}")
        self.obs_dim, self.act_dim = system.state_dim, system.action_dim

    def draw(self, n: int, rng: np.random.Generator) -> LQRNoise:
        """Noise for n episodes, drawn in ``DEAN.simulate``'s order (so the same generator state gives
        the same episodes as ``system.simulate``)."""
        s, T, d, m = self.system, self.system.horizon, self.obs_dim, self.act_dim
        x0 = s.init_std * rng.standard_normal((n, d))
        eps = rng.standard_normal((n, T, m))
        w = s.noise_std * rng.standard_normal((n, T, d))
        return LQRNoise(x0, eps[:, : self.horizon], w[:, : self.horizon])

    def rollouts(self, gains: np.ndarray, noise: LQRNoise, record: bool = False) -> dict[str, np.ndarray]:
        """Episode j with gain ``gains[j]`` under ``noise`` item j; ``returns`` (c,) and, with
        ``record``, ``obs``, ``actions``, ``rewards``, ``next_obs`` (c, T, ...)."""
        s = self.system
        c, T, d, m = len(noise), self.horizon, self.obs_dim, self.act_dim
        K = _gains(gains, c, m, d)
        shared = K.strides[0] == 0  # one gain for all episodes: a plain matmul
        x = noise.x0.copy()
        ret = np.zeros(c)
        out = {}
        if record:
            out = {"obs": np.empty((c, T, d)), "actions": np.empty((c, T, m)), "rewards": np.empty((c, T)),
                   "next_obs": np.empty((c, T, d))}
        At, Bt = s.A.T, s.B.T
        for k in range(T):
            u = (x @ K[0].T if shared else np.einsum("cij,cj->ci", K, x)) + self.sigma * noise.eps[:, k]
            r = -(np.einsum("ci,ij,cj->c", x, s.Q, x) + np.einsum("ci,ij,cj->c", u, s.R, u))
            ret += r
            if record:
                out["obs"][:, k], out["actions"][:, k], out["rewards"][:, k] = x, u, r
            x = x @ At + u @ Bt + noise.w[:, k]
            if record:
                out["next_obs"][:, k] = x
        out["returns"] = ret
        return out


# --------------------------------------------------------------------------- gymnasium


class GymSimulator:
    """Fixed-length episodes of clip(K x + sigma eps) on a pool of gymnasium envs, in lockstep.

    Noise item j is an env seed s_j: the env is reset with ``seed=s_j`` and eps is drawn from
    ``np.random.default_rng([s_j, 1])`` (not ``default_rng(s_j)``, which is the env's own
    reset stream). Episodes last exactly ``horizon`` steps; a termination before that
    raises ``ValueError`` (the diagnostics compare fixed-length returns), as does a
    non-finite observation or reward, naming the task, the seed and the step.
    """

    def __init__(self, envs: Sequence[Any], sigma: float, horizon: int, task: str = "env"):
        if not envs:
            raise ValueError("GymSimulator needs at least one env")
        self.envs = list(envs)
        self.sigma, self.horizon, self.task = float(sigma), int(horizon), task
        space = self.envs[0].action_space
        self.obs_dim = int(np.prod(self.envs[0].observation_space.shape))
        self.act_dim = int(np.prod(space.shape))
        low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
        bounded = np.isfinite(low).all() and np.isfinite(high).all()
        self.low, self.high = (low, high) if bounded else (None, None)

    def draw(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(0, _SEED_LIMIT, size=n, dtype=np.int64)

    def rollouts(self, gains: np.ndarray, noise: np.ndarray, record: bool = False) -> dict[str, np.ndarray]:
        seeds = np.asarray(noise, dtype=np.int64)
        c, T, d, m = len(seeds), self.horizon, self.obs_dim, self.act_dim
        K = _gains(gains, c, m, d)
        ret = np.zeros(c)
        out = {}
        if record:
            out = {"obs": np.empty((c, T, d)), "actions": np.empty((c, T, m)), "rewards": np.empty((c, T)),
                   "next_obs": np.empty((c, T, d))}
        n_pool = len(self.envs)
        for start in range(0, c, n_pool):
            idx = np.arange(start, min(start + n_pool, c))
            self._chunk(K[idx], seeds[idx], idx, ret, out if record else None)
        out["returns"] = ret
        return out

    def _chunk(self, K, seeds, idx, ret, out) -> None:
        n, T = len(seeds), self.horizon
        envs = self.envs[:n]
        x = np.empty((n, self.obs_dim))
        for i, (env, s) in enumerate(zip(envs, seeds)):
            x[i] = env.reset(seed=int(s))[0]
        eps = np.stack([np.random.default_rng([int(s), 1]).standard_normal((T, self.act_dim)) for s in seeds])
        for k in range(T):
            if not np.isfinite(x).all():
                i = int(np.flatnonzero(~np.isfinite(x).all(axis=1))[0])
                raise ValueError(f"{self.task}: non-finite observation at step {k} of the episode with seed {seeds[i]}")
            u = np.einsum("cij,cj->ci", K, x) + self.sigma * eps[:, k]
            a = u if self.low is None else np.clip(u, self.low, self.high)
            if out is not None:
                out["obs"][idx, k], out["actions"][idx, k] = x, u
            for i, env in enumerate(envs):
                nxt, r, terminated, truncated, _ = env.step(a[i])
                if not math.isfinite(r):
                    raise ValueError(f"{self.task}: non-finite reward {r} at step {k} of the episode with seed {seeds[i]}")
                if terminated or (truncated and k < T - 1):
                    raise ValueError(
                        f"{self.task}: the episode with seed {seeds[i]} ended at step {k} of {T}; the gradient "
                        "diagnostics need fixed-length episodes (a task without terminations, e.g. "
                        "mujoco/Swimmer-v5 or mujoco/HalfCheetah-v5, and a horizon within its time limit)")
                ret[idx[i]] += r
                if out is not None:
                    out["rewards"][idx[i], k] = r
                x[i] = nxt
            if out is not None:
                out["next_obs"][idx, k] = x

    def close(self) -> None:
        for env in self.envs:
            env.close()
