"""Evaluating a population of parameter vectors on a pool of environments: the hot loop.

CEM (8.7) and least-squares random search (8.6) need J-hat(theta^i) (8.5) for many
parameter vectors theta^i at once. This module runs those rollouts:

- a *population* is a list of :class:`Candidate` s, each named by integers (a noise
  index and a sign) on top of a base vector, so a worker rebuilds theta^i from
  :class:`~pg_ext.core.search.SharedNoise` without receiving it;
- a *job* is one episode of one candidate under a fixed env seed; the results of a job
  depend on nothing else, so the population's results are the same whatever the number
  of envs, workers or backends that ran it;
- :func:`evaluate_jobs` runs jobs on a pool of gymnasium envs in one process: each step
  computes the actions of every live env in one batched call (one numpy matmul for a
  linear policy, one vmapped torch forward for an MLP) and then steps the envs;
- :class:`ProcessPoolEvaluator` splits jobs over worker processes that build their own
  envs; ``pg_ext.core.ray_backend`` does the same over Ray actors.

One evaluation contract. Every evaluator -- :class:`InProcessEvaluator`,
:class:`ProcessPoolEvaluator`, ``ray_backend.RayEvaluator``, the SB3 ``VecEnvEvaluator``
-- is a :class:`PopulationEvaluator` (``evaluate(population, episodes, seeds, normalizer,
reward_offset, ...) -> PopulationResult`` and ``close()``), and every rollout loop keeps
its per-episode books (returns, lengths, state moments, finite checks, divergence
messages, :class:`JobResult` s) with one :class:`EpisodeAccumulator`. One iteration of a
search -- ask, evaluate, tell -- is :func:`run_iteration`, with :func:`solution_of`
naming the searcher's current solution (LSRS's theta, CEM's mean).

Observation statistics (for ARS V2's state normalisation) are gathered per job as sums
and merged in job order, so they too do not depend on how the jobs were spread.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable
from collections.abc import Callable, Sequence

import numpy as np

from .normalization import RunningObservationStats, merge_moments
from .search import SharedNoise

# ------------------------------------------------------------------------------------
# Policies evaluated in batch: parameters (n, p) and observations (n, d) -> actions
# ------------------------------------------------------------------------------------


def _finish_actions(out: np.ndarray, discrete: bool, low: np.ndarray | None, high: np.ndarray | None) -> np.ndarray:
    """Raw policy outputs to env actions: argmax for discrete, clipped to the bounds for Box."""
    if discrete:
        return out.argmax(axis=1)
    if low is not None:  # two ufuncs: cheaper than np.clip's Python wrapper
        np.minimum(out, high, out=out)
        np.maximum(out, low, out=out)
    return out


class _PoolHead:
    """A batched policy head: ``pool(n)`` holds n slots' parameters; ``actions`` for one-off rows."""

    def actions(self, params: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """Actions of policies ``params[i]`` at observations ``obs[i]``."""
        pool = self.pool(params.shape[0])
        for i, row in enumerate(params):
            pool.load(i, row)
        return pool.actions(slice(None), obs)


@dataclass(frozen=True)
class LinearPolicyHead(_PoolHead):
    """A batch of linear policies u = W x (+ b), W of shape (act_dim, obs_dim).

    The flat parameter vector is ``W.ravel()`` (row-major) followed by ``b`` when
    ``bias``. Continuous actions are clipped to ``[low, high]`` where those are finite;
    with ``discrete`` the action is the argmax of the ``act_dim`` outputs.
    """

    obs_dim: int
    act_dim: int
    bias: bool = False
    discrete: bool = False
    low: np.ndarray | None = None
    high: np.ndarray | None = None

    @property
    def n_params(self) -> int:
        return self.act_dim * self.obs_dim + (self.act_dim if self.bias else 0)

    def pool(self, n: int) -> _LinearPool:
        """Weights for a pool of n envs, loaded per env when it starts a job."""
        return _LinearPool(self, n)



class _LinearPool:
    """The pool's weights as one (n, act_dim, obs_dim) array: one matmul per step."""

    def __init__(self, head: LinearPolicyHead, n: int):
        self.head = head
        self.weights = np.zeros((n, head.act_dim, head.obs_dim))
        self.bias = np.zeros((n, head.act_dim)) if head.bias else None

    def load(self, i: int, params: np.ndarray) -> None:
        h = self.head
        self.weights[i] = params[: h.act_dim * h.obs_dim].reshape(h.act_dim, h.obs_dim)
        if self.bias is not None:
            self.bias[i] = params[h.act_dim * h.obs_dim :]

    def actions(self, rows, obs: np.ndarray) -> np.ndarray:
        out = np.matmul(self.weights[rows], obs[:, :, None])[:, :, 0]
        if self.bias is not None:
            out += self.bias[rows]
        h = self.head
        return _finish_actions(out, h.discrete, h.low, h.high)


def _numpy_activation(layer):
    """The numpy twin of an elementwise torch activation, or None when there is none here."""
    name = type(layer).__name__
    if name == "Tanh":
        return np.tanh
    if name == "ReLU":
        return lambda x: np.maximum(x, 0.0)
    if name == "LeakyReLU":
        slope = layer.negative_slope
        return lambda x: np.where(x > 0, x, slope * x)
    if name == "ELU":
        alpha = layer.alpha
        return lambda x: np.where(x > 0, x, alpha * np.expm1(np.minimum(x, 0.0)))
    if name == "Sigmoid":
        return lambda x: 0.5 * (1.0 + np.tanh(0.5 * x))
    if name == "SiLU":
        return lambda x: x * 0.5 * (1.0 + np.tanh(0.5 * x))
    if name == "Identity":
        return lambda x: x
    return None


class TorchPolicyHead(_PoolHead):
    """A batch of copies of one torch module, each with its own flat parameter vector.

    ``module(obs) -> action`` must be deterministic (e.g. the mean of a Gaussian policy);
    discrete modules output logits and the action is their argmax. The flat vector is the
    module's parameters in ``named_parameters`` order (``parameters_to_vector``).

    Actions for the whole pool come from one batched forward per step, the weights stacked
    once per job. For an ``nn.Sequential`` of ``Linear`` layers and the common elementwise
    activations (Tanh, ReLU, LeakyReLU, ELU, Sigmoid, SiLU, Identity) the forward is a
    chain of batched numpy matmuls in the module's dtype: on a CPU, at these sizes, numpy's batched
    matmul costs a fifth of ``torch.baddbmm`` (about 8 against 46 us for 8 x 64 x 64), and
    no torch call is made per step. Any other module runs through ``torch.func.vmap`` of
    ``functional_call`` under ``no_grad``.
    """

    def __init__(self, module, discrete: bool = False, low: np.ndarray | None = None, high: np.ndarray | None = None):
        import torch

        self.module = module
        self.discrete = discrete
        self.low, self.high = low, high
        self._names = [name for name, _ in module.named_parameters()]
        self._shapes = [tuple(p.shape) for _, p in module.named_parameters()]
        self._sizes = [p.numel() for _, p in module.named_parameters()]
        self._dtype = next(module.parameters()).dtype
        self.sequential = isinstance(module, torch.nn.Sequential) and all(
            isinstance(layer, torch.nn.Linear) or _numpy_activation(layer) is not None for layer in module
        )

    @property
    def n_params(self) -> int:
        return sum(self._sizes)

    def flat_parameters(self) -> np.ndarray:
        """The module's current parameters as one float64 vector (the order ``actions`` uses)."""
        return np.concatenate([p.detach().cpu().double().numpy().ravel() for p in self.module.parameters()])

    def pool(self, n: int) -> _TorchPool:
        return _TorchPool(self, n)



class _TorchPool:
    """Stacked parameters (n, *shape) of a pool of copies of one module."""

    def __init__(self, head: TorchPolicyHead, n: int):
        import torch

        self.head = head
        self._offsets = np.cumsum([0, *head._sizes])
        if head.sequential:
            # numpy in the module's own dtype (float32 for a default module: also the faster)
            self._np_dtype = torch.empty((), dtype=head._dtype).numpy().dtype
            self.stacked = [np.zeros((n, *shape), dtype=self._np_dtype) for shape in head._shapes]
            self._layers = [layer if isinstance(layer, torch.nn.Linear) else _numpy_activation(layer)
                            for layer in head.module]
        else:
            self.stacked = [torch.zeros((n, *shape), dtype=head._dtype) for shape in head._shapes]
            module = head.module

            def call(params, obs):
                return torch.func.functional_call(module, params, (obs,))

            self._vmapped = torch.func.vmap(call)

    def load(self, i: int, params: np.ndarray) -> None:
        import torch

        flat = params if self.head.sequential else torch.as_tensor(params, dtype=self.head._dtype)
        for k, shape in enumerate(self.head._shapes):
            self.stacked[k][i] = flat[self._offsets[k] : self._offsets[k + 1]].reshape(shape)

    def actions(self, rows, obs: np.ndarray) -> np.ndarray:
        head = self.head
        params = self.stacked if isinstance(rows, slice) else [p[rows] for p in self.stacked]
        if head.sequential:
            out = self._numpy_forward(params, obs)
        else:
            import torch

            with torch.no_grad():
                out = self._vmapped(dict(zip(head._names, params)), torch.as_tensor(obs, dtype=head._dtype))
                out = out.double().numpy()
        return _finish_actions(out, head.discrete, head.low, head.high)

    def _numpy_forward(self, params, obs: np.ndarray) -> np.ndarray:
        import torch

        x = obs.astype(self._np_dtype)[:, :, None]
        k = 0
        for layer in self._layers:
            if isinstance(layer, torch.nn.Linear):
                x = np.matmul(params[k], x)
                if layer.bias is not None:
                    x += params[k + 1][:, :, None]
                    k += 2
                else:
                    k += 1
            else:
                x = layer(x)
        return x[:, :, 0].astype(np.float64)


def make_linear_head(observation_space, action_space, bias: bool = False) -> LinearPolicyHead:
    """A :class:`LinearPolicyHead` for gymnasium spaces (flat Box observations; Box or Discrete actions)."""
    from gymnasium import spaces

    if not (isinstance(observation_space, spaces.Box) and len(observation_space.shape) == 1):
        raise ValueError(f"a linear policy needs a flat Box observation space; got {observation_space}")
    obs_dim = observation_space.shape[0]
    if isinstance(action_space, spaces.Discrete):
        return LinearPolicyHead(obs_dim, int(action_space.n), bias=bias, discrete=True)
    if isinstance(action_space, spaces.Box) and len(action_space.shape) == 1:
        low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
        bounded = np.isfinite(low).all() and np.isfinite(high).all()
        return LinearPolicyHead(
            obs_dim, action_space.shape[0], bias=bias, low=low if bounded else None, high=high if bounded else None
        )
    raise ValueError(f"a linear policy needs a Box or Discrete action space; got {action_space}")


# ------------------------------------------------------------------------------------
# Candidates and jobs
# ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Candidate:
    """theta = base + sign * scale * direction(noise_index); ``noise_index=None`` is base itself."""

    noise_index: int | None = None
    sign: float = 0.0


@dataclass
class Population:
    """A population named by integers: base vector, noise source, scale and candidates.

    ``scale`` is a scalar (sigma of (8.6)) or a per-coordinate std (CEM's diagonal
    Gaussian). Workers receive this object (small: base, scale and integers) and rebuild
    every candidate with :meth:`parameters`.
    """

    base: np.ndarray
    scale: float | np.ndarray
    noise_seed: int
    candidates: list[Candidate]

    def is_unperturbed(self, i: int) -> bool:
        """Whether candidate i is the base vector itself (a diverging base is a fault, not a search outcome)."""
        cand = self.candidates[i]
        return cand.noise_index is None or cand.sign == 0.0

    def parameters(self, which: Sequence[int] | None = None) -> np.ndarray:
        """theta^i for candidates ``which`` (default all), shape ``(len(which), p)``."""
        which = range(len(self.candidates)) if which is None else which
        noise = SharedNoise(self.noise_seed, self.base.shape[0])
        rows = []
        for i in which:
            cand = self.candidates[i]
            if cand.noise_index is None or cand.sign == 0.0:
                rows.append(self.base.copy())
            else:
                rows.append(self.base + cand.sign * np.asarray(self.scale) * noise.direction(cand.noise_index))
        return np.stack(rows) if rows else np.empty((0, self.base.shape[0]))


@dataclass(frozen=True)
class Job:
    """One episode of candidate ``candidate`` from an env reset with ``seed``."""

    candidate: int
    episode: int
    seed: int


@dataclass
class JobResult:
    """What one episode gave: its return (raw and with the reward offset), length and state moments.

    ``diverged`` is None for an episode that ran to its end, else the message saying where a
    non-finite observation, reward or return stopped it: an unstable candidate is an
    ordinary outcome of search (the searchers rank it worst or drop its pair), and its
    states, which may be inf, stay out of the observation statistics.
    """

    job: Job
    episode_return: float  # sum of env rewards
    shaped_return: float  # sum of (reward + reward_offset): what the search maximises
    length: int
    obs_mean: np.ndarray  # mean of the episode's states
    obs_var: np.ndarray  # their (ddof = 0) variance
    diverged: str | None = None


@dataclass
class PopulationResult:
    """Per-candidate results of a population, assembled in job order.

    ``returns`` (n_candidates,) is the mean over episodes of the shaped return (J-hat of
    (8.5), with the alive-bonus offset); ``episode_returns`` and ``lengths`` are
    (n_candidates, episodes) with the raw env returns; ``obs_stats`` merges the states of
    every job in job order; ``timesteps`` counts every env step taken.

    ``diverged`` (n_candidates,) marks candidates with an episode stopped by a non-finite
    value; their ``returns`` are NaN and ``divergence`` holds the first message per
    candidate. The searchers decide what a diverged candidate means for the update.
    """

    returns: np.ndarray
    episode_returns: np.ndarray
    lengths: np.ndarray
    obs_stats: RunningObservationStats
    timesteps: int
    diverged: np.ndarray | None = None
    divergence: dict[int, str] | None = None

    def __post_init__(self) -> None:
        if self.diverged is None:
            self.diverged = np.zeros(self.returns.shape[0], dtype=bool)
        if self.divergence is None:
            self.divergence = {}

    @property
    def n_diverged(self) -> int:
        return int(self.diverged.sum())

    @property
    def finite_returns(self) -> np.ndarray:
        """The returns of the candidates that did not diverge."""
        return self.returns[~self.diverged]


class EvaluationError(RuntimeError):
    """An env or worker failed; the message names the task, the seed and the candidate."""


def make_jobs(n_candidates: int, episodes: int, seeds: np.ndarray) -> list[Job]:
    """Jobs in canonical order (candidate-major). ``seeds`` has shape (n_candidates, episodes)."""
    seeds = np.asarray(seeds, dtype=np.int64)
    if seeds.shape != (n_candidates, episodes):
        raise ValueError(f"seeds must have shape (n_candidates, episodes) = ({n_candidates}, {episodes}); got {seeds.shape}")
    return [Job(c, e, int(seeds[c, e])) for c in range(n_candidates) for e in range(episodes)]


def assemble(results: Sequence[JobResult], n_candidates: int, episodes: int, obs_dim: int,
             population: Population | None = None) -> PopulationResult:
    """Gather job results into a :class:`PopulationResult`; every job must be present exactly once.

    A partial population never passes for a full one: a missing or duplicated job raises.
    Diverged episodes mark their candidate (see :class:`PopulationResult`) and their states
    are left out of the statistics. Given the ``population``, a divergence that is not a
    search outcome raises (:func:`check_divergence`).
    """
    shaped = np.full((n_candidates, episodes), np.nan)
    raw = np.full((n_candidates, episodes), np.nan)
    lengths = np.zeros((n_candidates, episodes), dtype=np.int64)
    seen = np.zeros((n_candidates, episodes), dtype=bool)
    diverged = np.zeros(n_candidates, dtype=bool)
    divergence: dict[int, str] = {}
    by_job: dict[tuple[int, int], JobResult] = {}
    for res in results:
        key = (res.job.candidate, res.job.episode)
        if seen[key]:
            raise EvaluationError(f"job {key} was reported twice")
        seen[key] = True
        by_job[key] = res
        shaped[key], raw[key], lengths[key] = res.shaped_return, res.episode_return, res.length
    if not seen.all():
        missing = [tuple(int(v) for v in idx) for idx in np.argwhere(~seen)[:5]]
        raise EvaluationError(f"population incomplete: {int((~seen).sum())} of {seen.size} episodes missing, e.g. {missing}")
    stats = RunningObservationStats(obs_dim)
    for c in range(n_candidates):
        for e in range(episodes):
            res = by_job[(c, e)]
            if res.diverged is not None:
                diverged[c] = True
                divergence.setdefault(c, res.diverged)
                continue
            stats.count, stats.mean, stats.var = merge_moments(stats.count, stats.mean, stats.var, res.length,
                                                               res.obs_mean, res.obs_var)
    returns = shaped.mean(axis=1)
    returns[diverged] = np.nan
    result = PopulationResult(returns, raw, lengths, stats, int(lengths.sum()), diverged, divergence)
    if population is not None:
        check_divergence(population, result)
    return result


def check_divergence(population: Population, result: PopulationResult) -> None:
    """Raise when a divergence is a fault rather than an outcome of search.

    A perturbed candidate that blows up tells the search where not to go. But a non-finite
    value for the unperturbed policy (theta itself), or for every candidate at once, leaves
    nothing to compare against: the env or theta is broken, and that stays an error.
    """
    if not result.diverged.any():
        return
    for c in np.flatnonzero(result.diverged):
        if population.is_unperturbed(int(c)):
            raise EvaluationError(f"{result.divergence[int(c)]}; candidate {int(c)} is the unperturbed policy")
    if result.diverged.all():
        first = result.divergence[int(np.flatnonzero(result.diverged)[0])]
        raise EvaluationError(f"{first}; every candidate of the population diverged, so there is nothing to rank")


class StateMoments:
    """Each pool slot's running sums of its episode's states, shifted by the episode's first state.

    ARS V2 normalises by the mean and std of every state visited. sum(x^2)/n - mean^2
    cancels catastrophically when |mean| >> std (states at 1e5 with std 1e-3 give var 0);
    sums of x - x_0 keep the deviations small, so the variance keeps its digits. One
    subtraction per step for the whole pool.
    """

    def __init__(self, n: int, obs_dim: int):
        self.shift = np.zeros((n, obs_dim))
        self.sum = np.zeros((n, obs_dim))
        self.sumsq = np.zeros((n, obs_dim))

    def restart(self, i, first_obs: np.ndarray) -> None:
        """Slot(s) ``i`` begin an episode at ``first_obs``."""
        self.shift[i] = first_obs
        self.sum[i] = 0.0
        self.sumsq[i] = 0.0

    def add(self, rows, obs: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Add the states ``obs`` of slots ``rows``; rows where ``mask`` is False add nothing (even inf)."""
        dev = obs - self.shift[rows]
        if mask is not None:
            dev = np.where(mask[:, None], dev, 0.0)
        self.sum[rows] += dev
        self.sumsq[rows] += dev * dev

    def moments(self, i: int, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(mean, ddof-0 variance) of slot i's episode of ``count`` states."""
        if count == 0:
            return self.shift[i].copy(), np.zeros_like(self.shift[i])
        m = self.sum[i] / count
        return self.shift[i] + m, np.maximum(self.sumsq[i] / count - m * m, 0.0)


class EpisodeAccumulator:
    """The per-episode bookkeeping of a pool of ``n`` slots, each running one job at a time.

    Every rollout loop over populations (:func:`evaluate_jobs`, the SB3 ``VecEnvEvaluator``,
    the TorchRL generic rollout) keeps the same books with it: a slot *starts* a job at its
    first observation (a non-finite one is the env's own fault -- no policy acted yet -- and
    raises :class:`EvaluationError` naming the task, candidate and seed), *adds* each
    step's reward and states, is marked *diverged* with the message saying where a
    non-finite value stopped it, and *finishes* into a :class:`JobResult` (a non-finite sum
    of finite rewards diverges there).

    Per-slot scalars are Python lists -- ``jobs``, ``returns``, ``lengths`` -- since numpy
    scalar arithmetic costs more than the bookkeeping; a hot loop may update ``returns``
    and ``lengths`` in place (``evaluate_jobs`` does). States go to :class:`StateMoments`.
    The ``*_rows`` methods do the same for a whole batch under an alive mask (numpy
    arrays; numpy views of CPU torch tensors are free).

    Messages read ``f"{task}: {what} {where(i)}"``; ``where(i)`` defaults to ``"at step
    <length> of candidate <c> (seed <s>)"``, and the reset error's to ``"at reset " +
    where(i)``.

    :param n: slots
    :param obs_dim: flat observation size
    :param task: the task's name, for messages
    :param reward_offset: added to every reward for the shaped return
    :param where: slot -> where it is, for divergence messages
    :param where_reset: slot -> where it is, for the non-finite first observation error
    """

    def __init__(self, n: int, obs_dim: int, task: str = "env", reward_offset: float = 0.0,
                 where: Callable[[int], str] | None = None, where_reset: Callable[[int], str] | None = None):
        self.task = task
        self.reward_offset = reward_offset
        self.jobs: list[Job | None] = [None] * n
        self.returns = [0.0] * n
        self.lengths = [0] * n
        self.diverged: list[str | None] = [None] * n
        self.moments = StateMoments(n, obs_dim)
        self.finished: list[JobResult] = []
        self.where = where if where is not None else self._at_step
        self.where_reset = where_reset if where_reset is not None else (lambda i: "at reset " + self.where(i))

    def _at_step(self, i: int) -> str:
        job = self.jobs[i]
        return f"at step {self.lengths[i]} of candidate {job.candidate} (seed {job.seed})"

    def message(self, i: int, what: str) -> str:
        """``what`` happened to slot i, said with the task and where."""
        return f"{self.task}: {what} {self.where(i)}"

    # -- one slot

    def start(self, i: int, job: Job, first_obs: np.ndarray) -> None:
        """Slot i begins ``job`` at ``first_obs`` (flat float64); raises when it is not finite."""
        self.jobs[i] = job
        self.returns[i], self.lengths[i], self.diverged[i] = 0.0, 0, None
        if not np.isfinite(first_obs).all():  # no policy acted yet: the env's own fault
            raise EvaluationError(f"{self.task}: non-finite observation {self.where_reset(i)}")
        self.moments.restart(i, first_obs)

    def step(self, i: int, reward) -> bool:
        """Slot i took a step with ``reward``; False (and diverged, the step counted) when it is not finite."""
        if math.isfinite(reward):
            self.returns[i] += float(reward)
            self.lengths[i] += 1
            return True
        self.diverge(i, f"non-finite reward {reward}", took_step=True)
        return False

    def diverge(self, i: int, what: str, took_step: bool = False) -> None:
        """Mark slot i's episode diverged (``what``, said where it is now); ``took_step``: count the step after."""
        self.diverged[i] = self.message(i, what)
        if took_step:
            self.lengths[i] += 1

    def finish(self, i: int, what: str | None = None) -> JobResult:
        """Slot i's episode as a :class:`JobResult` (``what``: it diverged so, now); the slot is then free."""
        ret, length = self.returns[i], self.lengths[i]
        diverged = self.message(i, what) if what is not None else self.diverged[i]
        if diverged is None and not math.isfinite(ret):
            diverged = self.message(i, f"non-finite return {ret}")
        mean, var = self.moments.moments(i, length)
        result = JobResult(self.jobs[i], ret, ret + self.reward_offset * length, length, mean, var, diverged)
        self.finished.append(result)
        self.jobs[i], self.diverged[i] = None, None
        return result

    # -- a batch of slots under an alive mask

    def start_rows(self, jobs: Sequence[Job], first_obs: np.ndarray) -> None:
        """Slots 0..len(jobs)-1 begin ``jobs`` at ``first_obs`` (n, obs_dim); the first non-finite row raises."""
        k = len(jobs)
        for i, job in enumerate(jobs):
            self.jobs[i] = job
            self.returns[i], self.lengths[i], self.diverged[i] = 0.0, 0, None
        finite = np.isfinite(first_obs[:k]).all(axis=1)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise EvaluationError(f"{self.task}: non-finite observation {self.where_reset(i)}")
        self.moments.restart(slice(None), first_obs)

    def add_states(self, rows, obs: np.ndarray, mask: np.ndarray | None = None) -> None:
        """The states ``obs`` of slots ``rows`` (where ``mask``; a masked-out row adds nothing, even inf)."""
        self.moments.add(rows, obs, mask)

    def add_rewards(self, rewards: np.ndarray, alive: np.ndarray) -> None:
        """Every alive slot i took a step with ``rewards[i]`` (checked finite by the caller: see :meth:`diverge_rows`)."""
        for i in np.flatnonzero(alive).tolist():
            self.returns[i] += float(rewards[i])
            self.lengths[i] += 1

    def diverge_rows(self, bad: np.ndarray, what: Callable[[int], str], took_step: bool = False) -> None:
        """:meth:`diverge` every slot i where ``bad``, with ``what(i)``."""
        for i in np.flatnonzero(bad).tolist():
            self.diverge(i, what(i), took_step)

    def finish_rows(self, k: int) -> list[JobResult]:
        """:meth:`finish` slots 0..k-1, in order."""
        return [self.finish(i) for i in range(k)]


# ------------------------------------------------------------------------------------
# The in-process pool: the hot loop
# ------------------------------------------------------------------------------------


@dataclass
class Normalizer:
    """Fixed observation statistics applied during one population's rollouts (ARS V2)."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def from_stats(cls, stats: RunningObservationStats) -> Normalizer:
        return cls(stats.mean.copy(), stats.std.copy())


def evaluate_jobs(  # noqa: C901 - the hot loop stays one function: no call per env step
    envs: Sequence[Any],
    head: LinearPolicyHead | TorchPolicyHead,
    parameters: np.ndarray,
    jobs: Sequence[Job],
    normalizer: Normalizer | None = None,
    reward_offset: float = 0.0,
    task: str = "env",
    max_episode_steps: int | None = None,
    on_step: Callable[[int], bool] | None = None,
) -> list[JobResult]:
    """Run ``jobs`` on a pool of gymnasium envs; the actions of all live envs come from one batched call.

    Each env takes the next job when its episode ends (reset with the job's seed). Per
    step: normalise the pool's observations (one op), compute all actions
    (``head.actions``, one matmul), step each env, accumulate rewards and state sums.

    :param envs: gymnasium envs (any wrappers); at most ``len(jobs)`` are used
    :param head: the batched policy
    :param parameters: (n_candidates, p); job j uses row ``jobs[j].candidate``
    :param normalizer: fixed (mean, std) applied to observations before the policy
    :param reward_offset: added to every reward for the shaped return (ARS's alive-bonus
        correction, e.g. -1 on Hopper)
    :param task: the task's name, for error messages
    :param max_episode_steps: truncate episodes here (None: the env's own horizon)
    :param on_step: called with the number of env steps just taken; returning False stops
        the evaluation early (an SB3 callback asking to stop), which raises
        :class:`EvaluationStopped`
    :return: one :class:`JobResult` per job, in the order the jobs finished
    """
    if len(envs) == 0:
        raise ValueError("evaluate_jobs needs at least one env")
    obs_dim = int(np.prod(envs[0].observation_space.shape))
    pool = list(envs[: len(jobs)])
    n = len(pool)
    pending = list(reversed(jobs))  # pop() takes jobs in order
    acc = EpisodeAccumulator(n, obs_dim, task, reward_offset)
    # The accumulator's per-env lists, updated in place per step: a method call per env
    # step would cost more than the bookkeeping it does.
    ret_raw, steps = acc.returns, acc.lengths
    obs_buf = np.zeros((n, obs_dim))
    policies = head.pool(n)
    horizon = max_episode_steps if max_episode_steps is not None else math.inf

    def start(i: int) -> bool:
        """Give env i the next job; False when none is left."""
        if not pending:
            acc.jobs[i] = None
            return False
        job = pending.pop()
        try:
            obs, _ = pool[i].reset(seed=job.seed)
        except Exception as err:
            raise EvaluationError(f"{task}: reset failed for candidate {job.candidate} (seed {job.seed}): {err!r}") from err
        obs_buf[i] = obs
        acc.start(i, job, obs_buf[i])
        policies.load(i, parameters[job.candidate])
        return True

    def finish(i: int, diverged: str | None = None) -> bool:
        """Record env i's episode (diverged: what stopped it), then start its next job."""
        acc.finish(i, diverged)
        return start(i)

    live = [i for i in range(n) if start(i)]
    while live:
        # slices, not fancy indexing, while the whole pool is busy (the usual case)
        rows = slice(None) if len(live) == n else live
        obs = obs_buf[rows]
        finite = np.isfinite(obs).all(axis=1)
        if not finite.all():  # the last step blew these candidates up: end their episodes
            live = [i for k, i in enumerate(live) if finite[k] or finish(i, "non-finite observation")]
            continue
        acc.add_states(rows, obs)
        if normalizer is not None:
            obs = (obs - normalizer.mean) / normalizer.std
        actions = policies.actions(rows, obs)
        still_live = []
        for k, i in enumerate(live):
            try:
                next_obs, reward, terminated, truncated, _ = pool[i].step(actions[k])
            except Exception as err:
                job = acc.jobs[i]
                raise EvaluationError(
                    f"{task}: step {steps[i]} failed for candidate {job.candidate} (seed {job.seed}): {err!r}"
                ) from err
            if not math.isfinite(reward):
                acc.diverge(i, f"non-finite reward {reward}", took_step=True)  # the step was taken: it counts
                if finish(i):
                    still_live.append(i)
                continue
            ret_raw[i] += reward
            steps[i] += 1
            if terminated or truncated or steps[i] >= horizon:
                if finish(i):
                    still_live.append(i)
            else:
                obs_buf[i] = next_obs
                still_live.append(i)
        if on_step is not None and on_step(len(live)) is False:
            raise EvaluationStopped(len(acc.finished))
        live = still_live
    return acc.finished


@runtime_checkable
class PopulationEvaluator(Protocol):
    """What evaluates a population: the contract of every evaluator (and what the searchers' callers rely on).

    ``evaluate`` runs every (candidate, episode) job of ``population`` -- ``seeds`` of shape
    ``(n_candidates, episodes)`` -- with observations normalised by ``normalizer`` (fixed for
    the population) and ``reward_offset`` added to every reward of the shaped return, and
    returns the :class:`PopulationResult` assembled in job order (:func:`assemble`): a
    missing job raises, a diverged episode marks its candidate, a fault (the unperturbed
    policy or every candidate diverging) raises :class:`EvaluationError`. Evaluators may
    take further keyword arguments after these (``max_episode_steps``, ``on_step``).
    ``close`` releases what the evaluator owns (envs, workers, actors); an evaluator on
    someone else's envs leaves them open.

    Satisfied by :class:`InProcessEvaluator`, :class:`ProcessPoolEvaluator`,
    ``pg_ext.core.ray_backend.RayEvaluator`` and ``pg_ext.sb3._population_glue.VecEnvEvaluator``.
    """

    def evaluate(self, population: Population, episodes: int, seeds: np.ndarray, normalizer: Normalizer | None = None,
                 reward_offset: float = 0.0) -> PopulationResult: ...

    def close(self) -> None: ...


def solution_of(searcher) -> np.ndarray:
    """The current solution of an ask/tell searcher: its ``solution`` where it names one, LSRS's ``theta``, CEM's ``mean``.

    The one name for what the SB3 ``_solution`` and the TorchRL ``solution`` hooks return.
    """
    for name in ("solution", "theta", "mean"):
        value = getattr(searcher, name, None)
        if value is not None:
            return value
    raise TypeError(f"{type(searcher).__name__} names no solution (solution, theta or mean)")


@dataclass
class IterationOutcome:
    """What one ask -> evaluate -> tell iteration gave: the population, its seeds, its result and the searcher's info."""

    population: Population
    seeds: np.ndarray
    result: PopulationResult
    info: dict[str, float]


def run_iteration(searcher, evaluate: Callable[[Population, np.ndarray, Normalizer | None], PopulationResult],
                  before_ask: Callable[[], None] | None = None) -> IterationOutcome:
    """One iteration of a search: ``before_ask()`` (scheduled hyperparameters), ask, evaluate, tell.

    ``evaluate(population, seeds, normalizer)`` runs the population (the caller binds its
    evaluator, episodes, reward offset and callbacks); the normaliser is the searcher's
    before ``tell``. An exception from ``evaluate`` (e.g. :class:`EvaluationStopped`)
    propagates before ``tell``, so the searcher is left at the last complete iteration.
    """
    if before_ask is not None:
        before_ask()
    population, seeds = searcher.ask()
    result = evaluate(population, seeds, searcher.normalizer())
    info = searcher.tell(result)
    return IterationOutcome(population, seeds, result, info)


class EvaluationStopped(Exception):
    """A callback asked to stop in the middle of a population; the partial population is dropped."""


# ------------------------------------------------------------------------------------
# Worker processes
# ------------------------------------------------------------------------------------


def _env_factory(env_spec) -> Callable[[], Any]:
    """A picklable env builder from a pg_ext task id, a gymnasium id or a callable."""
    if callable(env_spec):
        return env_spec
    if isinstance(env_spec, str):
        return _TaskOrGymEnv(env_spec)
    raise ValueError(
        "worker processes build their own envs: give a pg_ext task id, a gymnasium id or a picklable "
        f"env factory, not {type(env_spec).__name__}"
    )


@dataclass(frozen=True)
class _TaskOrGymEnv:
    env_id: str

    def __call__(self):
        import gymnasium as gym

        from pg_ext.envs import TASKS, make_gym_env

        if self.env_id in TASKS:
            return make_gym_env(self.env_id)
        return gym.make(self.env_id)


@dataclass
class WorkItem:
    """The share of a population that one worker evaluates."""

    population: Population
    rows: list[int]  # candidates whose parameters this worker needs
    jobs: list[Job]
    normalizer: Normalizer | None
    reward_offset: float
    max_episode_steps: int | None


def split_jobs(population: Population, jobs: Sequence[Job], n_workers: int, normalizer: Normalizer | None,
               reward_offset: float, max_episode_steps: int | None) -> list[WorkItem]:
    """Deal jobs to workers round-robin by candidate; each item names only its candidates."""
    shares: list[list[Job]] = [[] for _ in range(n_workers)]
    for job in jobs:
        shares[job.candidate % n_workers].append(job)
    return [
        WorkItem(population, sorted({j.candidate for j in share}), share, normalizer, reward_offset, max_episode_steps)
        for share in shares
    ]


def run_work_item(envs: Sequence[Any], head, item: WorkItem, task: str) -> list[JobResult]:
    """Worker side: rebuild this item's candidates from the noise seed and run its jobs."""
    params = np.zeros((len(item.population.candidates), item.population.base.shape[0]))
    params[item.rows] = item.population.parameters(item.rows)
    return evaluate_jobs(envs, head, params, item.jobs, item.normalizer, item.reward_offset, task,
                         item.max_episode_steps)


def pin_one_thread() -> None:
    """One BLAS / torch thread per worker: workers are the parallelism."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def exit_with_parent(parent_pid: int, kill_on_parent_thread_exit: bool = True, poll_s: float = 0.5) -> None:
    """End this (worker) process when the process ``parent_pid`` dies, even mid-episode.

    A worker blocked in a stuck ``env.step`` never reads its pipe again, so it cannot learn
    of its parent's death from there. Two guards: on Linux, ``prctl(PR_SET_PDEATHSIG,
    SIGKILL)`` has the kernel kill it (this fires when the parent *thread* that started it
    ends, so it is only set when that was the parent's main thread); everywhere, a daemon
    thread polls ``os.getppid()`` and exits once the worker has been re-parented.
    """
    if kill_on_parent_thread_exit and sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the parent died before the guards were up
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


_PR_SET_PDEATHSIG = 1


def describe_failure(task: str, item: WorkItem, reason: str) -> EvaluationError:
    seeds = sorted({j.seed for j in item.jobs})[:6]
    return EvaluationError(
        f"{task}: {reason}; candidates {item.rows[:10]} with env seeds {seeds}... were not evaluated, "
        "so this population is incomplete"
    )


def _space_mismatch(expected, got, bounds: bool) -> str | None:
    """What differs between two gymnasium spaces that a policy relies on (type, shape, Discrete n, Box bounds)."""
    if type(expected) is not type(got) or getattr(expected, "shape", None) != getattr(got, "shape", None):
        return f"{got} instead of {expected}"
    if getattr(expected, "n", None) != getattr(got, "n", None):
        return f"{got} instead of {expected}"
    low, high = getattr(expected, "low", None), getattr(expected, "high", None)
    if bounds and low is not None and not (np.array_equal(low, got.low) and np.array_equal(high, got.high)):
        return f"bounds [{got.low}, {got.high}] instead of [{low}, {high}]"
    return None


def check_worker_spaces(task: str, worker: str, expected: tuple | None, got: tuple) -> None:
    """Refuse a worker env whose observation or action space differs from the algorithm's env, saying which.

    Observations must agree in type and shape (wrappers may change their bounds); actions
    in their bounds too, since the policy's actions are clipped to them.
    """
    if expected is None:
        return
    problems = [f"{name} {why}" for name, exp, sp, bounds in zip(("observation_space", "action_space"), expected, got,
                                                                 (False, True))
                if (why := _space_mismatch(exp, sp, bounds)) is not None]
    if problems:
        raise ValueError(f"{task}: the env built by {worker} does not match the algorithm's env: "
                         + "; ".join(problems) + " (is the worker env another task?)")


def _worker_main(conn, env_factory, n_envs: int, head, task: str, parent_pid: int, main_thread_parent: bool) -> None:
    """A worker process: builds its envs once, says it is ready, then evaluates work items until told to stop.

    Every failure travels back as text with its traceback, so the parent can say what went
    wrong inside the worker, not just that it died.
    """
    exit_with_parent(parent_pid, kill_on_parent_thread_exit=main_thread_parent)
    pin_one_thread()
    try:
        envs = [env_factory() for _ in range(n_envs)]
        conn.send(("ready", (envs[0].observation_space, envs[0].action_space)))
    except Exception:  # noqa: BLE001 - sent back to the parent, which raises
        conn.send(("error", f"building its envs failed:\n{traceback.format_exc()}"))
        return
    while True:
        try:
            item = conn.recv()
        except (EOFError, OSError):  # the parent closed the pipe or died
            break
        if item is None:
            break
        try:
            conn.send(("ok", run_work_item(envs, head, item, task)))
        except Exception:  # noqa: BLE001 - sent back to the parent, which raises
            conn.send(("error", traceback.format_exc()))
    for env in envs:
        env.close()


class WorkerTimeLimit:
    """How long a worker may take for its share of one population before it counts as stuck.

    A fixed number of seconds, or (None) adaptive: 600 s for the first population, then
    10 x the slowest population so far, at least 60 s -- far above a healthy worker's
    time, so only a worker that has stopped answering trips it.
    """

    FIRST_S = 600.0
    MIN_S = 60.0
    FACTOR = 10.0

    def __init__(self, fixed: float | None = None):
        if fixed is not None and not (isinstance(fixed, (int, float)) and math.isfinite(fixed) and fixed > 0):
            raise ValueError(f"timeout must be a positive number of seconds or None (adaptive); got {fixed!r}")
        self.fixed = fixed
        self.slowest: float | None = None

    def seconds(self) -> float:
        """The limit for the next population."""
        if self.fixed is not None:
            return float(self.fixed)
        if self.slowest is None:
            return self.FIRST_S
        return max(self.MIN_S, self.FACTOR * self.slowest)

    def record(self, elapsed: float) -> None:
        """A population took ``elapsed`` seconds."""
        self.slowest = elapsed if self.slowest is None else max(self.slowest, elapsed)


class ProcessPoolEvaluator:
    """Evaluate populations over ``n_workers`` persistent processes, each with its own envs.

    Jobs are dealt to workers round-robin by candidate, so each worker rebuilds only its
    candidates' vectors from the shared noise seed. Results are assembled in job order, so
    the outcome is the same as in one process. A worker that dies, raises or sends nothing
    within ``timeout`` stops the evaluation with an :class:`EvaluationError` naming the task,
    the worker, and the candidates and seeds it held (with the worker's traceback when it
    raised); with ``retry=True`` its jobs are run once more on a fresh worker first. Workers
    end with their parent, even when it is killed.

    :param env_spec: a pg_ext task id, a gymnasium id, or a picklable factory returning an env
    :param head: the batched policy (picklable: a :class:`LinearPolicyHead`, or a
        :class:`TorchPolicyHead` of a picklable module)
    :param n_workers: worker processes
    :param envs_per_worker: envs each worker steps in one pool
    :param task: a name for error messages (defaults to ``env_spec`` when it is a string)
    :param retry: rerun a failed worker's jobs once on a fresh worker before raising
    :param timeout: seconds a worker may take for its share of one population before it
        counts as stuck (then it is killed and replaced). None: adaptive (:class:`WorkerTimeLimit`)
    :param startup_timeout: seconds a worker may take to build its envs
    :param spaces: ``(observation_space, action_space)`` of the algorithm's env; a worker
        whose env has other spaces is refused at start-up, naming what differs
    """

    def __init__(self, env_spec, head, n_workers: int = 2, envs_per_worker: int = 8, task: str | None = None,
                 retry: bool = False, start_method: str = "spawn", timeout: float | None = None,
                 startup_timeout: float = 300.0, spaces: tuple | None = None):
        import multiprocessing as mp

        if isinstance(n_workers, bool) or not isinstance(n_workers, (int, np.integer)) or n_workers < 1:
            raise ValueError(f"n_workers must be an integer >= 1; got {n_workers!r}")
        self._limit = WorkerTimeLimit(timeout)
        if not (isinstance(startup_timeout, (int, float)) and math.isfinite(startup_timeout) and startup_timeout > 0):
            raise ValueError(f"startup_timeout must be a positive number of seconds; got {startup_timeout!r}")
        self._factory = _env_factory(env_spec)
        self.head = head
        self.n_workers = int(n_workers)
        self.envs_per_worker = envs_per_worker
        self.task = task or (env_spec if isinstance(env_spec, str) else getattr(env_spec, "__name__", "env"))
        self.retry = retry
        self.startup_timeout = float(startup_timeout)
        self.spaces = spaces
        self._ctx = mp.get_context(start_method)
        self._workers: list = [self._start() for _ in range(self.n_workers)]
        try:
            for w in range(self.n_workers):
                self._await_ready(w)
        except BaseException:
            self.close()
            raise

    # -- worker lifecycle

    def _start(self):
        parent, child = self._ctx.Pipe()
        args = (child, self._factory, self.envs_per_worker, self.head, self.task, os.getpid(),
                threading.current_thread() is threading.main_thread())
        proc = self._ctx.Process(target=_worker_main, args=args, daemon=True)
        proc.start()
        child.close()
        return proc, parent

    def _await_ready(self, w: int) -> None:
        """Wait for worker w's envs; raise with its traceback, or naming the spaces that differ."""
        proc, conn = self._workers[w]
        name = f"worker process {w} (pid {proc.pid})"
        if not conn.poll(self.startup_timeout):
            raise EvaluationError(f"{self.task}: {name} did not build its envs within {self.startup_timeout:.0f} s")
        try:
            status, payload = conn.recv()
        except (EOFError, OSError):
            proc.join(timeout=5)
            raise EvaluationError(f"{self.task}: {name} died while building its envs, exit code {proc.exitcode}") from None
        if status != "ready":
            raise EvaluationError(f"{self.task}: {name} {payload}")
        check_worker_spaces(self.task, name, self.spaces, payload)

    def _replace(self, w: int) -> None:
        """Stop worker w (whatever it is doing) and start a fresh one in its place."""
        proc, conn = self._workers[w]
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=5)
        conn.close()
        self._workers[w] = self._start()
        self._await_ready(w)

    # -- evaluation

    def time_limit(self) -> float:
        """Seconds each worker gets for its share of the next population (see ``timeout``)."""
        return self._limit.seconds()

    def evaluate(self, population: Population, episodes: int, seeds: np.ndarray, normalizer: Normalizer | None = None,
                 reward_offset: float = 0.0, max_episode_steps: int | None = None) -> PopulationResult:
        n_cand = len(population.candidates)
        items = split_jobs(population, make_jobs(n_cand, episodes, seeds), self.n_workers, normalizer, reward_offset,
                           max_episode_steps)
        busy = [w for w, item in enumerate(items) if item.jobs]
        began = time.monotonic()
        for w in busy:
            self._send(w, items[w])
        results: list[JobResult] = []
        pending = list(busy)
        try:
            while pending:
                w = pending[0]
                results.extend(self._receive(w, items[w], began + self.time_limit()))
                pending.pop(0)
        except BaseException:
            # the others' answers to this population must not be read as the next one's
            for w in pending[1:]:
                with contextlib.suppress(Exception):  # a worker that cannot restart reports itself next time
                    self._replace(w)
            raise
        self._limit.record(time.monotonic() - began)
        return assemble(results, n_cand, episodes, population_obs_dim(self.head, results), population)

    def _send(self, w: int, item: WorkItem) -> None:
        # a dead worker shows itself in _receive, which names it and its jobs
        with contextlib.suppress(BrokenPipeError, EOFError, OSError):
            self._workers[w][1].send(item)

    def _receive(self, w: int, item: WorkItem, deadline: float, retried: bool = False) -> list[JobResult]:
        proc, conn = self._workers[w]
        name = f"worker process {w} (pid {proc.pid})"
        try:
            if conn.poll(max(0.0, deadline - time.monotonic())):
                status, payload = conn.recv()
            else:
                status, payload = "stuck", (f"{name} sent nothing within its time limit of "
                                            f"{self.time_limit():.0f} s (stuck env?); it was killed")
        except (EOFError, OSError, ConnectionResetError):
            proc.join(timeout=1)
            status, payload = "died", f"{name} died, exit code {proc.exitcode}"
        if status == "ok":
            return payload
        if status == "error":
            payload = f"{name} raised:\n{payload}"
        try:  # a dead, stuck or failed worker must not answer a later population
            self._replace(w)
        except (EvaluationError, ValueError) as err:
            raise describe_failure(self.task, item, f"{payload}; a fresh worker failed too: {err}") from None
        if self.retry and not retried:
            self._send(w, item)
            return self._receive(w, item, time.monotonic() + self.time_limit(), retried=True)
        raise describe_failure(self.task, item, payload)

    def close(self) -> None:
        for _, conn in self._workers:
            with contextlib.suppress(BrokenPipeError, OSError):
                conn.send(None)
        for proc, conn in self._workers:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5)
            conn.close()
        self._workers = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def population_obs_dim(head, results: Sequence[JobResult]) -> int:
    if isinstance(head, LinearPolicyHead):
        return head.obs_dim
    return int(results[0].obs_mean.shape[0]) if results else 0


class InProcessEvaluator:
    """A :class:`PopulationEvaluator` on envs held in this process (:func:`evaluate_jobs`), as
    :class:`ProcessPoolEvaluator`."""

    def __init__(self, envs: Sequence[Any], head, task: str = "env"):
        self.envs, self.head, self.task = list(envs), head, task

    def evaluate(self, population: Population, episodes: int, seeds: np.ndarray, normalizer: Normalizer | None = None,
                 reward_offset: float = 0.0, max_episode_steps: int | None = None,
                 on_step: Callable[[int], bool] | None = None) -> PopulationResult:
        n_cand = len(population.candidates)
        jobs = make_jobs(n_cand, episodes, seeds)
        results = evaluate_jobs(self.envs, self.head, population.parameters(), jobs, normalizer, reward_offset,
                                self.task, max_episode_steps, on_step)
        obs_dim = int(np.prod(self.envs[0].observation_space.shape))
        return assemble(results, n_cand, episodes, obs_dim, population)

    def close(self) -> None:
        for env in self.envs:
            env.close()
