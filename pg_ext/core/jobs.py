"""A population's candidates, jobs and results, and the per-episode books every rollout loop keeps.

- a *population* is a list of :class:`Candidate` s, each named by integers (a noise
  index and a sign) on top of a base vector, so a worker rebuilds theta^i from
  :class:`~pg_ext.core.search.SharedNoise` without receiving it;
- a *job* is one episode of one candidate under a fixed env seed (:func:`make_jobs`); the
  results of a job depend on nothing else, so the population's results are the same
  whatever the number of envs, workers or backends that ran it;
- :func:`assemble` gathers :class:`JobResult` s in job order into a
  :class:`PopulationResult` (and :func:`check_divergence` tells a fault from a search
  outcome); :class:`EpisodeAccumulator` (with :class:`StateMoments`) keeps the books of
  a pool's episodes; :class:`Normalizer` is the fixed observation statistics a
  population is rolled out under.

Observation statistics (for ARS V2's state normalisation) are gathered per job as sums
and merged in job order, so they too do not depend on how the jobs were spread.
Re-exported by :mod:`pg_ext.core.population`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any
from collections.abc import Callable, Sequence

import numpy as np

from .normalization import RunningObservationStats, merge_moments
from .search import SharedNoise

__all__ = [
    "EPISODE_STEP_LIMIT", "FLOAT32_MAX", "Candidate", "EpisodeAccumulator", "EvaluationError", "Job", "JobResult",
    "Normalizer", "Population", "PopulationResult", "StateMoments", "assemble", "check_divergence",
    "describe_reward", "make_jobs", "never_ends", "representable",
]

# A state or reward beyond float32's range counts as non-finite whatever the env's dtype:
# TorchRL envs usually hand out float32 (DoubleToFloat), where such a value is inf, so a
# float64 rollout (SB3, gymnasium) and a float32 one agree on which candidates diverged.
FLOAT32_MAX = float(np.finfo(np.float32).max)


# An episode that has not ended after this many steps is taken to have no end (an env without a time
# limit): a population's rollout would never finish, so the evaluators raise instead.
EPISODE_STEP_LIMIT = 100_000


def never_ends(task: str, job: Job, steps: int) -> EvaluationError:
    """The error for an episode of ``job`` still running after ``steps`` steps (:data:`EPISODE_STEP_LIMIT`)."""
    return EvaluationError(
        f"{task}: the episode of candidate {job.candidate} (seed {job.seed}) has not ended after {steps} steps; "
        "evaluating a candidate needs episodes that end (wrap the env in a gymnasium TimeLimit)"
    )


def representable(values: np.ndarray) -> np.ndarray:
    """Elementwise: finite and within float32's range (NaN and inf are not)."""
    return np.abs(values) <= FLOAT32_MAX


def describe_reward(reward: float) -> str:
    """What is wrong with a reward :func:`representable` refused, for a divergence message."""
    if math.isfinite(reward):
        return f"reward {reward} beyond float32's range"
    return f"non-finite reward {reward}"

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
    # the episode's last observation as the env returned it (unencoded), and whether a time limit ended
    # it (the env's truncation, not a termination, or the evaluator's horizon); where the loop records them
    final_obs: Any = None
    truncated: bool = False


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

    ``job_results`` holds the :class:`JobResult` s in job order (candidate-major), for a
    caller that reports the episodes one by one (an SB3 callback after a worker pool ran them).
    """

    returns: np.ndarray
    episode_returns: np.ndarray
    lengths: np.ndarray
    obs_stats: RunningObservationStats
    timesteps: int
    diverged: np.ndarray | None = None
    divergence: dict[int, str] | None = None
    job_results: list[JobResult] | None = None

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
    in_order = [by_job[(c, e)] for c in range(n_candidates) for e in range(episodes)]
    result = PopulationResult(returns, raw, lengths, stats, int(lengths.sum()), diverged, divergence, in_order)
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
        self.where_reset = where_reset if where_reset is not None else self._at_reset

    def _at_reset(self, i: int) -> str:
        job = self.jobs[i]
        return f"at reset of candidate {job.candidate} (seed {job.seed})"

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
        if not representable(first_obs).all():  # no policy acted yet: the env's own fault
            raise EvaluationError(f"{self.task}: non-finite observation {self.where_reset(i)}")
        self.moments.restart(i, first_obs)

    def step(self, i: int, reward) -> bool:
        """Slot i took a step with ``reward``; False (and diverged, the step counted) when it is not finite."""
        if -FLOAT32_MAX <= reward <= FLOAT32_MAX:  # False for NaN too
            self.returns[i] += float(reward)
            self.lengths[i] += 1
            return True
        self.diverge(i, describe_reward(float(reward)), took_step=True)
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
        finite = representable(first_obs[:k]).all(axis=1)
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


@dataclass
class Normalizer:
    """The observation statistics applied during one population's rollouts (ARS V2).

    ``per_episode=False``: (x - mean) / std with the statistics fixed for the whole
    population. ``per_episode=True``: each episode normalises state x_t with those
    statistics merged with its own states x_0..x_t (ARS's online filter, kept per episode
    so that every episode's inputs depend on its own job alone -- not on which worker ran
    it or what ran before it there); ``count`` and ``var`` are the fixed statistics'
    size and variance, which that merge needs (:meth:`episode_normalized`).
    """

    mean: np.ndarray
    std: np.ndarray
    count: int = 0
    var: np.ndarray | None = None
    per_episode: bool = False
    std_floor: float = 1e-8

    def __post_init__(self) -> None:
        if self.per_episode and self.var is None:
            raise ValueError("a per-episode Normalizer needs the fixed statistics' var and count (Normalizer.from_stats)")

    @classmethod
    def from_stats(cls, stats: RunningObservationStats, per_episode: bool = False) -> Normalizer:
        return cls(stats.mean.copy(), stats.std.copy(), stats.count, stats.var.copy(), per_episode, stats.std_floor)

    def normalize(self, obs: np.ndarray, acc: EpisodeAccumulator, rows=slice(None)) -> np.ndarray:
        """The policy's inputs for the states ``obs`` of slots ``rows`` of ``acc``, just added to its books.

        Every rollout loop calls this after :meth:`EpisodeAccumulator.add_states`, so that
        with ``per_episode`` each row's statistics hold its episode's states up to x_t
        (``acc.lengths`` steps taken, so lengths + 1 states).
        """
        if not self.per_episode:
            return (obs - self.mean) / self.std
        m = acc.moments
        counts = np.asarray(acc.lengths, dtype=np.float64)[rows] + 1.0
        return self.episode_normalized(obs, m.shift[rows], m.sum[rows], m.sumsq[rows], counts)

    def episode_normalized(self, obs: np.ndarray, shift: np.ndarray, dev_sum: np.ndarray, dev_sumsq: np.ndarray,
                           counts: np.ndarray) -> np.ndarray:
        """(x_t - mean_t) / std_t per row, with mean_t, var_t those of the fixed statistics and the
        row's episode so far (``counts`` states, as :class:`StateMoments` holds them: sums of
        x - shift) together, by the parallel-variance merge of :func:`pg_ext.core.normalization.merge_moments`."""
        n_e = counts[:, None]
        ep_mean_dev = dev_sum / n_e
        ep_m2 = np.maximum(dev_sumsq - dev_sum * ep_mean_dev, 0.0)
        n = self.count + n_e
        delta = shift + ep_mean_dev - self.mean
        mean = self.mean + delta * (n_e / n)
        m2 = ep_m2 + self.var * self.count + delta * delta * (self.count * n_e / n)
        std = np.maximum(np.sqrt(m2 / n), self.std_floor)
        return (obs - mean) / std
