"""Evaluators of a population: the in-process hot loop, worker processes, and one search iteration.

- :func:`evaluate_jobs` runs jobs on a pool of gymnasium envs in one process: each step
  computes the actions of every live env in one batched call (one numpy matmul for a
  linear policy, one vmapped torch forward for an MLP) and then steps the envs;
  :class:`InProcessEvaluator` wraps it;
- :class:`ProcessPoolEvaluator` splits jobs over worker processes that build their own
  envs (:func:`split_jobs`, :func:`run_work_item`, :class:`WorkerTimeLimit`);
  ``pg_ext.core.ray_backend`` does the same over Ray actors;
- every evaluator is a :class:`PopulationEvaluator`; one iteration of a search -- ask,
  evaluate, tell -- is :func:`run_iteration`, with :func:`solution_of` naming the
  searcher's current solution.

Re-exported by :mod:`pg_ext.core.population`.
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

from .heads import LinearPolicyHead, TorchPolicyHead
from .spaces import observation_encoder
from .jobs import (
    EPISODE_STEP_LIMIT,
    FLOAT32_MAX,
    EpisodeAccumulator,
    EvaluationError,
    Job,
    JobResult,
    Normalizer,
    Population,
    PopulationResult,
    assemble,
    describe_reward,
    make_jobs,
    never_ends,
    representable,
)

__all__ = [
    "ENVS_PER_WORKER", "EvaluationStopped", "InProcessEvaluator", "IterationOutcome", "PopulationEvaluator",
    "ProcessPoolEvaluator", "WorkItem", "WorkerTimeLimit", "check_worker_spaces", "describe_failure", "env_factory",
    "evaluate_jobs", "exit_with_parent", "pin_one_thread", "population_obs_dim", "run_iteration", "run_work_item",
    "solution_of", "split_jobs",
]

#: Envs a worker steps together, by default: a pool step's batched work (policy, state sums,
#: normalisation) is shared by that many env steps (compare with ``python -m benchmarks.throughput
#: --n-envs N``). Results do not depend on it.
ENVS_PER_WORKER = 8

# ------------------------------------------------------------------------------------
# The in-process pool: the hot loop
# ------------------------------------------------------------------------------------



@dataclass
class PoolSteps:
    """The env steps one pass of :func:`evaluate_jobs`'s loop took, in the order taken: what ``on_step`` receives.

    Step k was taken by pool slot ``slots[k]`` with action ``actions[k]`` and gave
    ``rewards[k]`` and ``infos[k]`` (the env's own dict, with ``"TimeLimit.truncated"``
    added as SB3's ``DummyVecEnv`` adds it). ``dones[k]``: the episode ended there
    (terminated, truncated, the horizon, or a non-finite reward); the slot then reset for
    its next job, so ``observations[k]`` is what it acts on next, as in a VecEnv: that
    job's first observation, the terminal one being ``infos[k]["terminal_observation"]``
    (a slot left without a job keeps the terminal one). Observations are the env's own
    (unencoded), not copied.
    """

    slots: list[int]
    actions: np.ndarray
    observations: list[Any]
    rewards: list[float]
    dones: list[bool]
    infos: list[dict]

    def __len__(self) -> int:
        return len(self.slots)


def evaluate_jobs(  # noqa: C901 - the hot loop stays one function: no call per env step
    envs: Sequence[Any],
    head: LinearPolicyHead | TorchPolicyHead,
    parameters: np.ndarray,
    jobs: Sequence[Job],
    normalizer: Normalizer | None = None,
    reward_offset: float = 0.0,
    task: str = "env",
    max_episode_steps: int | None = None,
    on_step: Callable[[PoolSteps], bool] | None = None,
    peel_wrappers: bool = False,
) -> list[JobResult]:
    """Run ``jobs`` on a pool of gymnasium envs; the actions of all live envs come from one batched call.

    Each env takes the next job when its episode ends (reset with the job's seed). Per
    step: encode the pool's observations as flat vectors x
    (:func:`pg_ext.core.spaces.observation_encoder` of the envs' observation space; a flat
    Box is copied as it is), normalise them (one op), compute all actions
    (``head.actions``, one matmul), step each env, accumulate rewards and state sums.

    :param envs: gymnasium envs (any wrappers), all with one observation space; at most ``len(jobs)`` are used
    :param head: the batched policy
    :param parameters: (n_candidates, p); job j uses row ``jobs[j].candidate``
    :param normalizer: fixed (mean, std) applied to x before the policy
    :param reward_offset: added to every reward for the shaped return (ARS's alive-bonus
        correction, e.g. -1 on Hopper)
    :param task: the task's name, for error messages
    :param max_episode_steps: truncate episodes here (None: the env's own horizon; an episode
        that has not ended after :data:`~pg_ext.core.jobs.EPISODE_STEP_LIMIT` steps then raises
        :class:`EvaluationError`: the env has no time limit)
    :param on_step: called after each pass over the live envs with the :class:`PoolSteps`
        taken; returning False stops the evaluation early (an SB3 callback asking to stop),
        which raises :class:`EvaluationStopped`. None: nothing is recorded
    :param peel_wrappers: step each env's :func:`stepping_view` (the same results, faster): for
        envs nobody else steps, i.e. a worker's own
    :return: one :class:`JobResult` per job, in the order the jobs finished, each with its
        last observation and whether a time limit ended it
    """
    if len(envs) == 0:
        raise ValueError("evaluate_jobs needs at least one env")
    encoder = observation_encoder(envs[0].observation_space)
    obs_dim, copy_obs = encoder.dim, encoder.identity
    pool = list(envs[: len(jobs)])
    n = len(pool)
    views = [stepping_view(env) if peel_wrappers else SteppingView(env) for env in pool]
    step_fns = [view.env.step for view in views]
    casts = [view.dtype for view in views]
    # a TimeLimit peeled off truncates here; math.inf: no limit of its own to enforce
    time_limits = [view.time_limit if view.time_limit is not None else math.inf for view in views]
    pending = list(reversed(jobs))  # pop() takes jobs in order
    acc = EpisodeAccumulator(n, obs_dim, task, reward_offset)
    # The accumulator's per-env lists, updated in place per step: a method call per env
    # step would cost more than the bookkeeping it does.
    ret_raw, steps = acc.returns, acc.lengths
    obs_buf = np.zeros((n, obs_dim))
    last_obs: list[Any] = [None] * n  # each env's latest observation as it returned it
    policies = head.pool(n)
    horizon = max_episode_steps if max_episode_steps is not None else EPISODE_STEP_LIMIT
    record = on_step is not None

    def start(i: int) -> bool:
        """Give env i the next job; False when none is left."""
        if not pending:  # the slot stays free (finish() freed it)
            return False
        job = pending.pop()
        try:
            obs, _ = views[i].env.reset(seed=job.seed)
            if casts[i] is not None:
                obs = casts[i](obs)
        except Exception as err:
            raise EvaluationError(f"{task}: reset failed for candidate {job.candidate} (seed {job.seed}): {err!r}") from err
        if copy_obs:
            obs_buf[i] = obs
        else:
            encoder.one(obs, obs_buf[i])
        last_obs[i] = obs
        acc.start(i, job, obs_buf[i])
        policies.load(i, parameters[job.candidate])
        return True

    def finish(i: int, diverged: str | None = None, truncated: bool = False) -> bool:
        """Record env i's episode (diverged: what stopped it), then start its next job."""
        result = acc.finish(i, diverged)
        result.final_obs, result.truncated = last_obs[i], truncated
        return start(i)

    live = [i for i in range(n) if start(i)]
    while live:
        # slices, not fancy indexing, while the whole pool is busy (the usual case)
        rows = slice(None) if len(live) == n else live
        obs = obs_buf[rows]
        finite = representable(obs).all(axis=1)
        if not finite.all():  # the last step blew these candidates up: end their episodes
            live = [i for k, i in enumerate(live) if finite[k] or finish(i, "non-finite observation")]
            continue
        acc.add_states(rows, obs)
        if normalizer is not None:
            obs = normalizer.normalize(obs, acc, rows)
        actions = policies.actions(rows, obs)
        if record:
            taken = PoolSteps(list(live), actions, [], [], [], [])
        still_live = []
        for k, i in enumerate(live):
            try:
                next_obs, reward, terminated, truncated, info = step_fns[i](actions[k])
                if casts[i] is not None:
                    next_obs = casts[i](next_obs)
            except Exception as err:
                job = acc.jobs[i]
                raise EvaluationError(
                    f"{task}: step {steps[i]} failed for candidate {job.candidate} (seed {job.seed}): {err!r}"
                ) from err
            last_obs[i] = next_obs
            reward = float(reward)  # summed in float64 as the other loops do (a float32 reward would stay float32)
            if not -FLOAT32_MAX <= reward <= FLOAT32_MAX:  # NaN, inf, or inf in float32
                acc.diverge(i, describe_reward(reward), took_step=True)  # the step was taken: it counts
                done = True
            else:
                ret_raw[i] += reward
                steps[i] += 1
                truncated = truncated or steps[i] >= time_limits[i]
                done = terminated or truncated or steps[i] >= horizon
            if done:
                cut = not terminated and (truncated or steps[i] >= horizon)
                if cut and not truncated and max_episode_steps is None:
                    raise never_ends(task, acc.jobs[i], steps[i])
                if record:
                    info["terminal_observation"] = next_obs
                    info["TimeLimit.truncated"] = cut
                if finish(i, truncated=cut):
                    still_live.append(i)
            else:
                if copy_obs:
                    obs_buf[i] = next_obs
                else:
                    encoder.one(next_obs, obs_buf[i])
                still_live.append(i)
                if record:
                    info["TimeLimit.truncated"] = False
            if record:
                taken.observations.append(last_obs[i])
                taken.rewards.append(reward)
                taken.dones.append(done)
                taken.infos.append(info)
        if record and on_step(taken) is False:
            raise EvaluationStopped(len(acc.finished))
        live = still_live
    return acc.finished


@dataclass(frozen=True)
class SteppingView:
    """What a worker steps in place of an env: the env under gymnasium's bookkeeping wrappers.

    ``gym.make`` wraps every env in ``PassiveEnvChecker``, ``OrderEnforcing`` and
    ``TimeLimit``, and pg_ext's tasks add a float32 ``DtypeObservation``: four Python calls
    per step around the simulator's own. A worker's
    envs are its own (nobody else steps them), so it may step ``env`` directly and do their
    work itself: cast each observation to ``dtype`` (None: as it comes) and truncate
    episodes at ``time_limit`` steps (None: no limit). The results are the same bit for bit.
    """

    env: Any
    dtype: Any = None
    time_limit: int | None = None


_BOOKKEEPING_WRAPPER_NAMES = ("TimeLimit", "OrderEnforcing", "PassiveEnvChecker")


def _gymnasiums_own(env, names: tuple[str, ...]) -> bool:
    return type(env).__name__ in names and type(env).__module__.startswith("gymnasium.")


def stepping_view(env) -> SteppingView:
    """Peel, from the outside in, the wrappers whose work :class:`SteppingView` does itself.

    An outer ``DtypeObservation`` of a Box becomes the cast, ``TimeLimit`` the step limit
    (the smaller one if several), ``OrderEnforcing`` and ``PassiveEnvChecker`` nothing (a
    worker resets before it steps). Only a stack of these alone is peeled: with any other
    wrapper in it (which might act on what ``TimeLimit`` says) the env is stepped as it is.
    """
    import gymnasium as gym

    whole, dtype, time_limit = env, None, None
    # gymnasium's own class only (by name and module, as below: a subclass may do more than the cast)
    if _gymnasiums_own(env, ("DtypeObservation",)) and isinstance(env.observation_space, gym.spaces.Box):
        dtype, env = env.observation_space.dtype.type, env.env
    while isinstance(env, gym.Wrapper):
        if not _gymnasiums_own(env, _BOOKKEEPING_WRAPPER_NAMES):
            return SteppingView(whole)
        if type(env).__name__ == "TimeLimit":
            limit = int(env._max_episode_steps)
            time_limit = limit if time_limit is None else min(time_limit, limit)
        env = env.env
    return SteppingView(env, dtype, time_limit)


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


def env_factory(env_spec) -> Callable[[], Any]:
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
                         item.max_episode_steps, peel_wrappers=True)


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
    """What differs between two gymnasium spaces that a policy relies on: type and shape; a Box's bounds
    where ``bounds``; the sizes (and starts) of Discrete, MultiDiscrete and MultiBinary; a Dict's keys and entries."""
    if type(expected) is not type(got) or getattr(expected, "shape", None) != getattr(got, "shape", None):
        return f"{got} instead of {expected}"
    entries = getattr(expected, "spaces", None)
    if isinstance(entries, dict):  # a Dict: the same keys in the same order, each entry alike
        if list(entries) != list(got.spaces):
            return f"{got} instead of {expected} (keys {list(got.spaces)} instead of {list(entries)})"
        for key, sub in entries.items():
            if (why := _space_mismatch(sub, got.spaces[key], bounds)) is not None:
                return f"{why} at key {key!r}"
        return None
    low, high = getattr(expected, "low", None), getattr(expected, "high", None)
    if low is None:  # Discrete, MultiDiscrete, MultiBinary: equal as spaces (n / nvec and start)
        return None if expected == got else f"{got} instead of {expected}"
    if bounds and not (np.array_equal(low, got.low) and np.array_equal(high, got.high)):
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

    def __init__(self, env_spec, head, n_workers: int = 2, envs_per_worker: int = ENVS_PER_WORKER, task: str | None = None,
                 retry: bool = False, start_method: str = "spawn", timeout: float | None = None,
                 startup_timeout: float = 300.0, spaces: tuple | None = None):
        import multiprocessing as mp

        if isinstance(n_workers, bool) or not isinstance(n_workers, (int, np.integer)) or n_workers < 1:
            raise ValueError(f"n_workers must be an integer >= 1; got {n_workers!r}")
        self._limit = WorkerTimeLimit(timeout)
        if not (isinstance(startup_timeout, (int, float)) and math.isfinite(startup_timeout) and startup_timeout > 0):
            raise ValueError(f"startup_timeout must be a positive number of seconds; got {startup_timeout!r}")
        self._factory = env_factory(env_spec)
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

    @property
    def worker_pids(self) -> list[int]:
        """The worker processes' pids, in worker order (a replaced worker's successor takes its place)."""
        return [proc.pid for proc, _ in self._workers]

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
        except BaseException as err:
            # no answer to this population may be read as the next one's: _receive replaced the worker
            # it raised for (an EvaluationError); after anything else (Ctrl-C) that one is unread too
            stale = pending[1:] if isinstance(err, EvaluationError) else pending
            for w in stale:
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
        raise describe_failure(self.task, item, payload + ("; the retry failed too" if retried else ""))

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
                 on_step: Callable[[PoolSteps], bool] | None = None) -> PopulationResult:
        n_cand = len(population.candidates)
        jobs = make_jobs(n_cand, episodes, seeds)
        results = evaluate_jobs(self.envs, self.head, population.parameters(), jobs, normalizer, reward_offset,
                                self.task, max_episode_steps, on_step)
        return assemble(results, n_cand, episodes, observation_encoder(self.envs[0].observation_space).dim, population)

    def close(self) -> None:
        for env in self.envs:
            env.close()
