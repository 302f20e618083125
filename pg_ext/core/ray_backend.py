"""Population evaluation over Ray actors (``pip install pg-ext[ray]``).

Each actor holds its own envs, built once from a task id or a picklable factory, and
rebuilds its candidates from the shared noise seed, exactly as the worker processes of
:class:`~pg_ext.core.population.ProcessPoolEvaluator` do; the same jobs are dealt the
same way and assembled in job order, so the results are the same as in one process.
The noise needs no object-store table: directions are counter-based (see
:class:`~pg_ext.core.search.SharedNoise`), so only integers travel.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .population import (
    EvaluationError,
    JobResult,
    Normalizer,
    Population,
    PopulationResult,
    WorkerTimeLimit,
    WorkItem,
    _env_factory,
    assemble,
    describe_failure,
    make_jobs,
    pin_one_thread,
    population_obs_dim,
    run_work_item,
    split_jobs,
)


def _require_ray():
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the extra
        raise ImportError("backend='ray' needs Ray: pip install 'pg-ext[ray]'") from err
    return ray


class _EnvActor:
    """Holds envs; evaluates work items (wrapped by ``ray.remote`` at first use)."""

    def __init__(self, env_factory, n_envs: int, head, task: str):
        pin_one_thread()
        self.envs = [env_factory() for _ in range(n_envs)]
        self.head, self.task = head, task

    def evaluate(self, item: WorkItem) -> list[JobResult]:
        return run_work_item(self.envs, self.head, item, self.task)


class RayEvaluator:
    """Evaluate populations over ``n_workers`` Ray actors: a
    :class:`~pg_ext.core.population.PopulationEvaluator`, as ``ProcessPoolEvaluator``.

    :param env_spec: a pg_ext task id, a gymnasium id, or a picklable env factory
    :param head: the batched policy
    :param n_workers: number of actors (one CPU each)
    :param envs_per_worker: envs each actor steps in one pool
    :param task: a name for error messages
    :param retry: rerun a failed actor's jobs once on a fresh actor before raising
    :param ray_init_kwargs: passed to ``ray.init`` when Ray is not running yet (e.g.
        ``{"num_cpus": 2}`` for a local cluster, ``{"address": "auto"}`` to join one); a Ray
        started here is shut down by :meth:`close`
    :param timeout: seconds an actor may take for its share of one population before it
        counts as stuck and is killed; None: adaptive
        (:class:`~pg_ext.core.population.WorkerTimeLimit`)

    The actors are owned by this driver process: Ray ends them when it ends, killed or not.
    """

    def __init__(self, env_spec, head, n_workers: int = 2, envs_per_worker: int = 8, task: str | None = None,
                 retry: bool = False, ray_init_kwargs: dict[str, Any] | None = None, timeout: float | None = None):
        ray = _require_ray()
        if n_workers < 1:
            raise ValueError(f"n_workers must be >= 1; got {n_workers}")
        self._limit = WorkerTimeLimit(timeout)
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            ray.init(**{"include_dashboard": False, "log_to_driver": False, **(ray_init_kwargs or {})})
        self._factory = _env_factory(env_spec)
        self.head, self.n_workers, self.envs_per_worker = head, n_workers, envs_per_worker
        self.task = task or (env_spec if isinstance(env_spec, str) else "env")
        self.retry = retry
        self._remote_cls = ray.remote(num_cpus=1)(_EnvActor)
        self._actors = [self._spawn() for _ in range(n_workers)]

    def _spawn(self):
        return self._remote_cls.remote(self._factory, self.envs_per_worker, self.head, self.task)

    def evaluate(self, population: Population, episodes: int, seeds: np.ndarray, normalizer: Normalizer | None = None,
                 reward_offset: float = 0.0, max_episode_steps: int | None = None) -> PopulationResult:
        ray = _require_ray()
        n_cand = len(population.candidates)
        items = split_jobs(population, make_jobs(n_cand, episodes, seeds), self.n_workers, normalizer, reward_offset,
                           max_episode_steps)
        futures = {}
        began = time.monotonic()
        for w, item in enumerate(items):
            if item.jobs:
                futures[w] = self._actors[w].evaluate.remote(item)
        results: list[JobResult] = []
        pending = list(futures)
        try:
            while pending:
                w = pending[0]
                results.extend(self._collect(ray, w, items[w], futures[w], began + self.time_limit()))
                pending.pop(0)
        except BaseException as err:
            # the other actors would go on with this population, and the next one would queue behind it
            for w in pending[1:] if isinstance(err, EvaluationError) else pending:
                self._replace(ray, w)
            raise
        self._limit.record(time.monotonic() - began)
        return assemble(results, n_cand, episodes, population_obs_dim(self.head, results), population)

    def time_limit(self) -> float:
        """Seconds each actor gets for its share of the next population (see ``timeout``)."""
        return self._limit.seconds()

    def _replace(self, ray, w: int) -> None:
        """Kill actor w (whatever it is doing) and start a fresh one in its place."""
        ray.kill(self._actors[w], no_restart=True)
        self._actors[w] = self._spawn()

    def _collect(self, ray, w: int, item: WorkItem, future, deadline: float) -> list[JobResult]:
        """Actor w's results. A stuck, dead or failed actor is replaced, so a later population finds a
        working one; with ``retry`` its jobs run once more; then an error names it, its candidates, seeds."""
        failures = (ray.exceptions.GetTimeoutError, ray.exceptions.RayActorError, ray.exceptions.RayTaskError)
        try:
            return ray.get(future, timeout=max(0.0, deadline - time.monotonic()))
        except failures as err:
            reason = self._reason(ray, w, err)
        self._replace(ray, w)
        if self.retry:
            try:
                return ray.get(self._actors[w].evaluate.remote(item), timeout=self.time_limit())
            except failures as err:
                reason = f"{reason}; the retry failed too ({self._reason(ray, w, err)})"
                self._replace(ray, w)
        raise describe_failure(self.task, item, reason)

    def _reason(self, ray, w: int, err: Exception) -> str:
        """What went wrong with actor w, for the error message."""
        if isinstance(err, ray.exceptions.GetTimeoutError):
            return f"Ray actor {w} sent nothing within its time limit of {self.time_limit():.0f} s (stuck env?); it was killed"
        if isinstance(err, ray.exceptions.RayActorError):
            detail = str(err).strip().splitlines()
            return f"Ray actor {w} died ({type(err).__name__}: {detail[0] if detail else ''})"
        return f"{type(err.cause).__name__ if err.cause else 'error'}: {err.cause or err}"

    def close(self) -> None:
        ray = _require_ray()
        for actor in self._actors:
            ray.kill(actor, no_restart=True)
        self._actors = []
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


__all__ = ["EvaluationError", "RayEvaluator"]
