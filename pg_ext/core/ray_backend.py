"""Population evaluation over Ray actors, on one machine or a cluster (``pip install 'pg-ext[ray]'``).

Each actor holds its own envs, built once from a task id or a picklable factory, and
rebuilds its candidates from the shared noise seed, exactly as the worker processes of
:class:`~pg_ext.core.population.ProcessPoolEvaluator` do; the same jobs are dealt the
same way and assembled in job order, so the results are the same as in one process.
The noise needs no object-store table: directions are counter-based (see
:class:`~pg_ext.core.search.SharedNoise`), so only integers travel: per population, the
base vector, the candidates' noise indices and signs, the env seeds and the
normaliser go out (the population once, through the object store), and per episode a
return, a length and the state moments come back. :attr:`RayEvaluator.last_bytes_sent`
and :attr:`RayEvaluator.last_bytes_received` say how many bytes that was.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pickle
import re
import time
import weakref
from typing import Any

import numpy as np

from .evaluators import ENVS_PER_WORKER, check_worker_spaces
from .population import (
    EvaluationError,
    JobResult,
    Normalizer,
    Population,
    PopulationResult,
    WorkerTimeLimit,
    WorkItem,
    env_factory,
    assemble,
    describe_failure,
    make_jobs,
    pin_one_thread,
    population_obs_dim,
    run_work_item,
    split_jobs,
)

ADDRESS_FORMS = ("None (start a local Ray, or attach to the one this machine runs), 'auto' (the cluster this "
                 "machine belongs to), 'ray://host:port' (Ray Client) or 'host:port' (a head node's address)")
_HOST_PORT = re.compile(r"[A-Za-z0-9_.\-]+:\d{1,5}|\[[0-9A-Fa-f:.]+\]:\d{1,5}")


#: where populations are evaluated: "local" (this process or worker processes) or "ray" (Ray actors)
BACKENDS = ("local", "ray")


def require_ray():
    """The ``ray`` module, or an ImportError saying how to install it."""
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the extra
        raise ImportError("backend='ray' needs Ray: pip install 'pg-ext[ray]'") from err
    return ray


def check_address(address: str | None) -> str | None:
    """``address`` if it is one Ray can connect to (see :data:`ADDRESS_FORMS`), else a ``ValueError`` saying the forms."""
    if address is None:
        return None
    if isinstance(address, str) and (address in ("auto", "local") or _HOST_PORT.fullmatch(address)
                                     or (address.startswith("ray://") and _HOST_PORT.fullmatch(address[6:]))):
        return address
    raise ValueError(f"address must be {ADDRESS_FORMS}; got {address!r}")


def connect(address: str | None = None, **init_kwargs: Any) -> bool:
    """Connect this process to Ray at ``address`` unless it already is; True when this call connected it.

    A process already connected keeps its connection, whatever ``address`` says (Ray holds
    one per process). ``init_kwargs`` go to ``ray.init`` (e.g. ``runtime_env``; ``num_cpus``
    for a local Ray only).
    """
    ray = require_ray()
    address = check_address(address)
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"log_to_driver": False}
    if address is None:
        kwargs["include_dashboard"] = False
    else:
        kwargs["address"] = address
    ray.init(**{**kwargs, **init_kwargs})
    return True


def node_label(info: dict[str, Any] | None) -> str:
    """Where an actor runs, for messages: its pid, its node's IP and the start of its node id."""
    if not info:
        return "on a node not known: the actor was never placed"
    pid = f"pid {info['pid']}" if info.get("pid") else "not started"
    return f"{pid} on node {info['ip']} (node id {info['node_id'][:12]})"


class _EnvActor:
    """Holds envs; evaluates work items (wrapped by ``ray.remote`` at first use)."""

    def __init__(self, env_factory, n_envs: int, head, task: str):
        pin_one_thread()
        self.envs = [env_factory() for _ in range(n_envs)]
        self.head, self.task = head, task

    def describe(self) -> dict[str, Any]:
        """Where this actor runs and its envs' spaces (answered once its envs are built)."""
        import ray

        return {"node_id": ray.get_runtime_context().get_node_id(), "ip": ray.util.get_node_ip_address(),
                "pid": os.getpid(), "spaces": (self.envs[0].observation_space, self.envs[0].action_space)}

    def evaluate(self, population: Population, item: WorkItem) -> tuple[list[JobResult], float]:
        """The item's results and the seconds spent on them here (the population came once, by reference)."""
        began = time.perf_counter()
        results = run_work_item(self.envs, self.head, dataclasses.replace(item, population=population), self.task)
        return results, time.perf_counter() - began


@dataclasses.dataclass
class _Actors:
    """The actor handles of one evaluator, shared with its finalizer (which must not hold the evaluator)."""

    handles: list[Any]
    infos: list[Any]  # per actor: the ObjectRef of describe(), then its answer
    owns_ray: bool

    def release(self) -> None:
        """Kill every actor; disconnect a Ray this evaluator connected. Safe twice and at interpreter exit."""
        try:
            import ray
        except ImportError:  # pragma: no cover
            return
        if ray.is_initialized():
            for actor in self.handles:
                with contextlib.suppress(Exception):  # already dead, or Ray is going down
                    ray.kill(actor, no_restart=True)
        self.handles.clear()
        self.infos.clear()
        if self.owns_ray and ray.is_initialized():
            with contextlib.suppress(Exception):
                ray.shutdown()
        self.owns_ray = False


class RayEvaluator:
    """Evaluate populations over ``n_workers`` Ray actors: a
    :class:`~pg_ext.core.population.PopulationEvaluator`, as ``ProcessPoolEvaluator``, on one
    machine or across a cluster's nodes.

    Jobs are dealt to actors round-robin by candidate and assembled in job order, so the
    results are those of one process whatever the number of actors or nodes. An actor that
    dies (its process or its node lost), raises, or sends nothing within ``timeout`` is
    killed and replaced by a fresh one, which reruns its jobs once (``retry``); a second
    failure raises :class:`~pg_ext.core.population.EvaluationError` naming the actor, its
    node (IP and node id), the candidates and the env seeds. The actors are killed by
    :meth:`close`, when a ``with`` block exits (by an exception too), when the evaluator is
    garbage collected and at interpreter exit; Ray also ends them with this driver.

    :param env_spec: a pg_ext task id, a gymnasium id, or a picklable env factory (a cluster's
        nodes must be able to import it: pg_ext installed there, or ``runtime_env``)
    :param head: the batched policy (sent once, when an actor starts)
    :param n_workers: number of actors, ``num_cpus`` CPUs each
    :param envs_per_worker: envs each actor steps in one pool
    :param task: a name for error messages (defaults to ``env_spec`` when it is a string)
    :param retry: rerun a failed actor's jobs once on a fresh actor before raising
    :param address: where Ray runs: None starts a local Ray, or attaches to the one this
        machine already runs (``ray start``); ``"auto"`` joins the cluster this machine is a
        node of; ``"ray://host:port"`` connects through Ray Client; ``"host:port"`` to a
        head node. A process already connected to Ray keeps its connection. A connection made
        here is closed by :meth:`close`
    :param timeout: seconds an actor may take for its share of one population before it
        counts as stuck and is killed; None: adaptive
        (:class:`~pg_ext.core.population.WorkerTimeLimit`)
    :param spaces: ``(observation_space, action_space)`` of the algorithm's env; an actor
        whose env has other spaces is refused at start-up, naming what differs
    :param startup_timeout: seconds the actors may take to be placed and to build their envs
        (a cluster without enough free CPUs leaves them waiting)
    :param num_cpus: CPUs each actor reserves (Ray's ``num_cpus``)
    :param ray_init_kwargs: passed to ``ray.init`` when this process is not connected yet
        (e.g. ``{"num_cpus": 2}`` for a local Ray, ``{"runtime_env": {...}}``)

    After each :meth:`evaluate`: :attr:`last_bytes_sent` and :attr:`last_bytes_received`
    (pickled sizes of what went to the actors -- the population once, each actor's jobs --
    and of what came back), :attr:`last_actor_seconds` (each busy actor's time inside
    :func:`~pg_ext.core.population.evaluate_jobs`) and :attr:`last_seconds` (the call's wall
    time); :attr:`bytes_sent` and :attr:`bytes_received` add them up over the evaluator's life.
    """

    def __init__(self, env_spec, head, n_workers: int = 2, envs_per_worker: int = ENVS_PER_WORKER,
                 task: str | None = None,
                 retry: bool = True, address: str | None = None, timeout: float | None = None,
                 spaces: tuple | None = None, startup_timeout: float = 300.0, num_cpus: float = 1.0,
                 ray_init_kwargs: dict[str, Any] | None = None):
        ray = require_ray()
        if isinstance(n_workers, bool) or not isinstance(n_workers, (int, np.integer)) or n_workers < 1:
            raise ValueError(f"n_workers must be an integer >= 1; got {n_workers!r}")
        if isinstance(envs_per_worker, bool) or not isinstance(envs_per_worker, (int, np.integer)) or envs_per_worker < 1:
            raise ValueError(f"envs_per_worker must be an integer >= 1; got {envs_per_worker!r}")
        if not (isinstance(startup_timeout, (int, float)) and np.isfinite(startup_timeout) and startup_timeout > 0):
            raise ValueError(f"startup_timeout must be a positive number of seconds; got {startup_timeout!r}")
        if not (isinstance(num_cpus, (int, float)) and not isinstance(num_cpus, bool) and num_cpus >= 0):
            raise ValueError(f"num_cpus must be a number >= 0; got {num_cpus!r}")
        self._limit = WorkerTimeLimit(timeout)
        self._factory = env_factory(env_spec)
        self.head, self.n_workers, self.envs_per_worker = head, int(n_workers), int(envs_per_worker)
        self.task = task or (env_spec if isinstance(env_spec, str) else getattr(env_spec, "__name__", "env"))
        self.retry, self.spaces, self.startup_timeout = bool(retry), spaces, float(startup_timeout)
        self.address = check_address(address)
        self.num_cpus = num_cpus
        self.last_bytes_sent = self.last_bytes_received = 0
        self.bytes_sent = self.bytes_received = 0
        self.last_actor_seconds: list[float] = []
        self.last_seconds = 0.0
        self._actors = _Actors([], [], connect(self.address, **(ray_init_kwargs or {})))
        # the actors die with this object, or at interpreter exit, whichever comes first
        self._finalizer = weakref.finalize(self, self._actors.release)
        self._remote_cls = ray.remote(num_cpus=num_cpus)(_EnvActor)
        try:
            for _ in range(self.n_workers):
                self._actors.handles.append(None)
                self._actors.infos.append(None)
                self._spawn(len(self._actors.handles) - 1)
            self._await_ready(ray)
        except BaseException:
            self.close()
            raise

    # -- actor lifecycle

    def _spawn(self, w: int, avoid: str | None = None) -> None:
        """Start actor w: spread over the nodes; away from node ``avoid`` (where the one it replaces failed)
        where another node can take it, since a lost node may still look alive to Ray for a while."""
        strategy: Any = "SPREAD"
        target = self._other_node(avoid) if avoid else None
        if target is not None:
            from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

            try:  # soft, and spilling: anywhere else when that node has no CPU free (else it would wait for one)
                strategy = NodeAffinitySchedulingStrategy(target, soft=True, _spill_on_unavailable=True)
            except TypeError:  # a Ray without the (private) spill option: its default spread
                pass
        actor = self._remote_cls.options(scheduling_strategy=strategy).remote(self._factory, self.envs_per_worker,
                                                                              self.head, self.task)
        self._actors.handles[w] = actor
        self._actors.infos[w] = actor.describe.remote()

    def _other_node(self, avoid: str) -> str | None:
        """A live node other than ``avoid`` with the CPUs for an actor, the one with fewest of ours; None if none."""
        import ray

        try:
            nodes = [n["NodeID"] for n in ray.nodes() if n.get("Alive") and n["NodeID"] != avoid
                     and n.get("Resources", {}).get("CPU", 0) >= self.num_cpus]
        except Exception:  # noqa: BLE001 - e.g. Ray Client without the call: Ray's default placement
            return None
        ours = [info.get("node_id") for info in self._actors.infos if isinstance(info, dict)]
        return min(nodes, key=ours.count) if nodes else None

    def _await_ready(self, ray) -> None:
        """Wait until every actor is placed and has built its envs; check their spaces."""
        refs = list(self._actors.infos)
        _, waiting = ray.wait(refs, num_returns=len(refs), timeout=self.startup_timeout)
        if waiting:
            late = [refs.index(r) for r in waiting]
            raise EvaluationError(
                f"{self.task}: Ray did not start actor(s) {late} within {self.startup_timeout:.0f} s; each needs "
                f"{self.num_cpus:g} CPU(s) and the cluster has "
                f"{ray.cluster_resources().get('CPU', 0):g} CPUs, {ray.available_resources().get('CPU', 0):g} free")
        for w, ref in enumerate(refs):
            try:
                info = ray.get(ref)
            except ray.exceptions.RayError as err:
                raise EvaluationError(f"{self.task}: Ray actor {w} failed to build its envs: {_first_line(err)}") from err
            self._actors.infos[w] = info
            check_worker_spaces(self.task, f"Ray actor {w} ({node_label(info)})", self.spaces, info["spaces"])

    def actor_info(self, w: int, wait: float = 0.0) -> dict[str, Any] | None:
        """Actor w's ``node_id``, ``ip`` and ``pid`` (None while it is not known within ``wait`` seconds)."""
        ray = require_ray()
        if not 0 <= w < len(self._actors.infos):  # closed, or no such actor
            return None
        info = self._actors.infos[w]
        if isinstance(info, dict) or info is None:
            return info
        try:
            info = ray.get(info, timeout=wait)
        except ray.exceptions.RayError:  # not started yet, or its answer was lost as it died: ask Ray's GCS
            return _placement(self._actors.handles[w])
        self._actors.infos[w] = info
        return info

    @property
    def actor_nodes(self) -> list[str | None]:
        """The node id of each actor (None where not known yet)."""
        return [(info or {}).get("node_id") for info in (self.actor_info(w) for w in range(self.n_workers))]

    def _replace(self, ray, w: int) -> None:
        """Kill actor w (whatever it is doing) and start a fresh one in its place, on another node if one has room."""
        failed_on = (self.actor_info(w) or {}).get("node_id")
        with contextlib.suppress(Exception):  # already dead
            ray.kill(self._actors.handles[w], no_restart=True)
        self._spawn(w, avoid=failed_on)

    # -- evaluation

    def time_limit(self) -> float:
        """Seconds each actor gets for its share of the next population (see ``timeout``)."""
        return self._limit.seconds()

    def evaluate(self, population: Population, episodes: int, seeds: np.ndarray, normalizer: Normalizer | None = None,
                 reward_offset: float = 0.0, max_episode_steps: int | None = None) -> PopulationResult:
        ray = require_ray()
        if not self._actors.handles:
            raise RuntimeError("this RayEvaluator is closed")
        n_cand = len(population.candidates)
        items = split_jobs(population, make_jobs(n_cand, episodes, seeds), self.n_workers, normalizer, reward_offset,
                           max_episode_steps)
        items = [dataclasses.replace(item, population=None) for item in items]  # the population goes once
        began = time.monotonic()
        pop_ref = ray.put(population)
        self.last_bytes_sent, self.last_bytes_received = _size(population), 0
        self.last_actor_seconds = []
        in_flight: dict[Any, tuple[int, float, bool]] = {}  # ref -> (actor, deadline, is a retry)
        for w, item in enumerate(items):
            if item.jobs:
                in_flight[self._submit(w, pop_ref, item)] = (w, began + self.time_limit(), False)
        results: list[JobResult] = []
        reasons: dict[int, str] = {}
        try:
            while in_flight:
                ref, timed_out = self._next(ray, in_flight)
                w, _, retried = in_flight.pop(ref)
                try:
                    if timed_out:
                        raise ray.exceptions.GetTimeoutError()
                    got, busy = ray.get(ref)
                except ray.exceptions.RayError as err:
                    reason = self._reason(ray, w, err)
                    self._replace(ray, w)  # a dead, stuck or failed actor must not serve a later population
                    if retried:
                        raise describe_failure(self.task, items[w], f"{reasons[w]}; the retry on a fresh actor "
                                                                    f"failed too: {reason}") from None
                    if not self.retry:
                        raise describe_failure(self.task, items[w], reason) from None
                    reasons[w] = reason
                    in_flight[self._submit(w, pop_ref, items[w])] = (w, time.monotonic() + self.time_limit(), True)
                    continue
                self.last_bytes_received += _size(got)
                self.last_actor_seconds.append(busy)
                results.extend(got)
        except BaseException:
            # the other actors would go on with this population, and the next one would queue behind it
            for w, _, _ in in_flight.values():
                self._replace(ray, w)
            raise
        finally:
            self.bytes_sent += self.last_bytes_sent
            self.bytes_received += self.last_bytes_received
        self.last_seconds = time.monotonic() - began
        self._limit.record(self.last_seconds)
        return assemble(results, n_cand, episodes, population_obs_dim(self.head, results), population)

    def _submit(self, w: int, pop_ref, item: WorkItem):
        self.last_bytes_sent += _size(item)
        return self._actors.handles[w].evaluate.remote(pop_ref, item)

    @staticmethod
    def _next(ray, in_flight: dict) -> tuple[Any, bool]:
        """The next answer to read: (ref, False) for one that is in, or (ref, True) for one past its deadline."""
        while True:
            first = min(in_flight, key=lambda r: in_flight[r][1])
            left = in_flight[first][1] - time.monotonic()
            if left <= 0:
                return first, True
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=left)
            if ready:
                return ready[0], False

    def _reason(self, ray, w: int, err: Exception) -> str:
        """What went wrong with actor w, and where it ran, for the error message."""
        where = node_label(self.actor_info(w, wait=1.0))
        if isinstance(err, ray.exceptions.GetTimeoutError):
            return (f"Ray actor {w} ({where}) sent nothing within its time limit of {self.time_limit():.0f} s "
                    "(stuck env?); it was killed")
        if isinstance(err, (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError,
                            ray.exceptions.ObjectLostError, ray.exceptions.NodeDiedError)):
            return f"Ray actor {w} ({where}) died ({type(err).__name__}: {_first_line(err)})"
        cause = getattr(err, "cause", None)
        return f"Ray actor {w} ({where}) raised {type(cause).__name__ if cause else 'an error'}: {cause or err}"

    def close(self) -> None:
        """Kill the actors (and disconnect from Ray if this evaluator connected); safe to call twice."""
        self._finalizer()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _placement(actor) -> dict[str, Any] | None:
    """Where Ray's control store says ``actor`` ran (dead ones too), or None (never placed; Ray Client)."""
    try:
        from ray._private import state  # no public call reads a dead actor's node without the dashboard

        entry = state.actors(actor_id=actor._actor_id.hex())
        node_id = entry["Address"]["NodeID"]
        if not node_id or set(node_id) == {"f"}:
            return None
        return {"node_id": node_id, "ip": entry["Address"]["IPAddress"], "pid": entry.get("Pid")}
    except Exception:  # noqa: BLE001 - only a message depends on it
        return None


def _size(obj) -> int:
    """Bytes of ``obj`` pickled: what travels between the driver and the actors."""
    return len(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _first_line(err: Exception) -> str:
    lines = [line for line in str(err).strip().splitlines() if line.strip()]
    return lines[0] if lines else type(err).__name__


__all__ = ["ADDRESS_FORMS", "EvaluationError", "RayEvaluator", "check_address", "connect", "node_label"]
