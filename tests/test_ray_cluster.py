"""LSRS on a real two-node Ray cluster on this machine (``ray.cluster_utils.Cluster``: a head and a
second node, one CPU each, each its own raylet and object store).

Core's LSRSSearcher drives RayEvaluator on it: the actors land on both nodes, the parameters
equal one process's, an actor killed mid-population (SIGKILL, from outside) has its jobs rerun
on a fresh actor with the same result, a second kill gives the error naming the node,
candidates and seeds, and a driver that exits without closing leaves no actor behind.
"""

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'pg-ext[ray]'): no cluster to test")
cluster_utils = pytest.importorskip("ray.cluster_utils")

from pg_ext.core.population import EvaluationError, InProcessEvaluator, make_linear_head, run_iteration  # noqa: E402
from pg_ext.core.ray_backend import RayEvaluator  # noqa: E402
from pg_ext.core.searchers import LSRSConfig, LSRSSearcher  # noqa: E402
from pg_ext.envs import make_gym_env  # noqa: E402
from helpers_processes import gone  # noqa: E402

TESTS_DIR = str(Path(__file__).resolve().parent)
TASK = "classic/Pendulum-v1"
STEPS = 40  # max_episode_steps: short episodes keep each population well under a second
CONFIG = dict(n_directions=4, n_top=2, noise_std=0.05, step_size=0.02)
ITERATIONS = 3


@pytest.fixture(scope="module")
def cluster(request):
    """Two nodes of one CPU each; torn down even when a test fails (a finalizer)."""
    nodes = cluster_utils.Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})

    def teardown():
        if ray.is_initialized():
            ray.shutdown()
        nodes.shutdown()
        # Cluster leaves its address as "this machine's Ray": a later plain ray.init() would try it
        current = Path("/tmp/ray/ray_current_cluster")
        if current.exists() and current.read_text().strip() == nodes.address:
            current.unlink(missing_ok=True)

    request.addfinalizer(teardown)
    nodes.add_node(num_cpus=1)
    nodes.wait_for_nodes()
    return nodes


def _evaluator(cluster, factory=TASK, **kwargs) -> RayEvaluator:
    # the evaluator connects this driver to the cluster by its address (and disconnects on close);
    # the actors import this module's env factory from the tests folder
    head = make_linear_head(*_spaces())
    return RayEvaluator(factory, head, n_workers=2, envs_per_worker=2, address=cluster.address, task="pendulum",
                        ray_init_kwargs={"runtime_env": {"env_vars": {"PYTHONPATH": TESTS_DIR}}}, **kwargs)


def _spaces():
    env = make_gym_env(TASK)
    return env.observation_space, env.action_space


def _train(evaluator, iterations: int = ITERATIONS, before_iteration=None):
    """LSRS through core's searcher: theta and the returns after each iteration
    (``before_iteration(k)`` is called before iteration k)."""
    obs_dim = _spaces()[0].shape[0]
    searcher = LSRSSearcher(np.zeros(obs_dim), obs_dim, LSRSConfig(**CONFIG), seed=3)
    out = []
    for k in range(iterations):
        if before_iteration is not None:
            before_iteration(k)
        outcome = run_iteration(searcher, lambda pop, seeds, norm: evaluator.evaluate(pop, 1, seeds, norm,
                                                                                       max_episode_steps=STEPS))
        out.append((searcher.theta.copy(), outcome.result.returns))
    return out


@pytest.fixture(scope="module")
def one_process():
    """The same search in this process: the reference."""
    evaluator = InProcessEvaluator([make_gym_env(TASK) for _ in range(3)], make_linear_head(*_spaces()))
    try:
        return _train(evaluator)
    finally:
        evaluator.close()


def _assert_same(got, ref):
    for (theta, returns), (ref_theta, ref_returns) in zip(got, ref, strict=True):
        np.testing.assert_allclose(returns, ref_returns, rtol=1e-6)
        np.testing.assert_allclose(theta, ref_theta, rtol=1e-6, atol=1e-12)


class SlowMarkedPendulum:
    """Builds Pendulum envs that sleep ``delay`` s per step and create ``<marker_dir>/busy-<pid>``
    while they step: the test then knows which actor process is mid-population."""

    def __init__(self, marker_dir: str, delay: float = 0.002):
        self.marker_dir, self.delay = marker_dir, delay

    def __call__(self):
        return _SlowMarked(make_gym_env(TASK), self.marker_dir, self.delay)


class _SlowMarked(gym.Wrapper):
    def __init__(self, env, marker_dir, delay):
        super().__init__(env)
        self.marker = os.path.join(marker_dir, f"busy-{os.getpid()}")
        self.delay = delay

    def step(self, action):
        if not os.path.exists(self.marker):
            open(self.marker, "w").close()
        time.sleep(self.delay)
        return self.env.step(action)


class Killer(threading.Thread):
    """SIGKILLs the first actor seen stepping, then (``twice``) the first new actor seen stepping after it."""

    def __init__(self, marker_dir: Path, originals: set[int], twice: bool = False):
        super().__init__(daemon=True)
        self.marker_dir, self.originals, self.twice = marker_dir, set(originals), twice
        self.killed: list[int] = []
        self.stop = threading.Event()

    def _stepping(self) -> list[int]:
        return [int(p.name.split("-")[1]) for p in self.marker_dir.glob("busy-*")]

    def run(self):
        while not self.stop.is_set() and len(self.killed) < (2 if self.twice else 1):
            for pid in self._stepping():
                first = not self.killed and pid in self.originals
                fresh = self.killed and pid not in self.originals and pid not in self.killed
                if first or fresh:
                    os.kill(pid, signal.SIGKILL)
                    self.killed.append(pid)
                    break
            time.sleep(0.005)


def test_lsrs_on_two_nodes_equals_one_process(cluster, one_process):
    with _evaluator(cluster) as evaluator:
        nodes = evaluator.actor_nodes
        # one actor on each node (SPREAD, and one CPU per node)
        assert sorted(nodes) == sorted(n.node_id for n in [cluster.head_node, *cluster.worker_nodes])
        got = _train(evaluator)
        assert 0 < evaluator.last_bytes_sent < 4_000 and evaluator.last_bytes_received > 0
    _assert_same(got, one_process)
    assert not ray.is_initialized()  # the evaluator connected this driver, and disconnected it on close


def test_an_actor_killed_mid_population_is_retried_on_a_fresh_actor(cluster, one_process, tmp_path):
    killers = []

    def kill_one_at_iteration_1(k):
        if k == 1:  # iteration 0 ran whole; now one actor dies mid-population
            for marker in tmp_path.glob("busy-*"):
                marker.unlink()
            killers.append(Killer(tmp_path, {evaluator.actor_info(w)["pid"] for w in range(2)}))
            killers[0].start()

    with _evaluator(cluster, SlowMarkedPendulum(str(tmp_path))) as evaluator:
        originals = {evaluator.actor_info(w)["pid"] for w in range(2)}
        got = _train(evaluator, before_iteration=kill_one_at_iteration_1)
        killers[0].stop.set()
        killers[0].join()
        assert len(killers[0].killed) == 1 and killers[0].killed[0] in originals
        pids_now = {evaluator.actor_info(w, wait=30)["pid"] for w in range(2)}
        assert killers[0].killed[0] not in pids_now and len(pids_now - originals) == 1  # one fresh actor
        assert sorted(evaluator.actor_nodes) == sorted(n.node_id for n in [cluster.head_node, *cluster.worker_nodes])
    _assert_same(got, one_process)


def test_a_second_loss_on_the_fresh_actor_names_the_node_candidates_and_seeds(cluster, tmp_path):
    obs_dim = _spaces()[0].shape[0]
    searcher = LSRSSearcher(np.zeros(obs_dim), obs_dim, LSRSConfig(**CONFIG), seed=3)
    population, seeds = searcher.ask()
    with _evaluator(cluster, SlowMarkedPendulum(str(tmp_path))) as evaluator:
        originals = {evaluator.actor_info(w)["pid"]: w for w in range(2)}
        killer = Killer(tmp_path, set(originals), twice=True)
        killer.start()
        with pytest.raises(EvaluationError) as err:
            evaluator.evaluate(population, 1, seeds, max_episode_steps=STEPS)
        killer.stop.set()
        killer.join()
    assert len(killer.killed) == 2
    w = originals[killer.killed[0]]
    mine = [c for c in range(len(population.candidates)) if c % 2 == w]  # dealt round-robin by candidate
    message = str(err.value)
    assert message.startswith(f"pendulum: Ray actor {w} (pid {killer.killed[0]} on node ")
    assert f"the retry on a fresh actor failed too: Ray actor {w} (pid {killer.killed[1]} on node " in message
    node_ids = {n.node_id[:12] for n in [cluster.head_node, *cluster.worker_nodes]}
    assert any(f"(node id {n})" in message for n in node_ids)
    assert f"candidates {mine}" in message and f"env seeds {sorted(int(s) for s in seeds[mine, 0])}" in message
    assert "this population is incomplete" in message


def test_a_driver_that_exits_without_close_leaves_no_actor(cluster):
    script = textwrap.dedent(f"""
        from pg_ext.core.population import LinearPolicyHead
        from pg_ext.core.ray_backend import RayEvaluator
        ev = RayEvaluator("lqr/dean", LinearPolicyHead(3, 3), n_workers=2, envs_per_worker=1,
                          address={cluster.address!r})
        print(*[ev.actor_info(w)["pid"] for w in range(2)], flush=True)
    """)  # and exits: no close()
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stderr[-2000:]
    pids = [int(p) for p in out.stdout.split()]
    assert len(pids) == 2
    assert gone(pids)


def test_the_benchmark_suite_runs_on_the_cluster(cluster, tmp_path, capsys):
    """``python -m benchmarks --address <head>``: the runs as Ray tasks on the two nodes (the benchmarks
    folder shipped by Ray), the records written here; a second start skips them."""
    from benchmarks.__main__ import main
    from benchmarks.runner import load_records

    argv = ["--algos", "random", "--tasks", "lqr/dean", "--seeds", "3", "--budget", "300", "--no-plots",
            "--out", str(tmp_path), "--address", cluster.address]
    main(argv)
    records = load_records(tmp_path / "runs.jsonl")
    assert sorted(r["key"] for r in records) == [f"random|lqr/dean|{s}|300" for s in range(3)]
    assert all(r["status"] == "ok" for r in records), [r.get("error") for r in records]
    main(argv)
    assert "resuming: 3 runs already in" in capsys.readouterr().out
    assert len(load_records(tmp_path / "runs.jsonl")) == 3


def test_a_node_lost_mid_population_has_its_jobs_rerun_on_the_other_node(cluster, tmp_path):
    """The second node (its raylet, object store and actor) goes while its actor is stepping: the
    actor's jobs are rerun on a fresh actor on the surviving node, and the result is one process's."""
    from pg_ext.core.population import Candidate, Population

    population = Population(np.zeros(3), 0.05, 7, [Candidate(i, s) for i in range(4) for s in (1.0, -1.0)])
    seeds = np.arange(8).reshape(8, 1)
    reference = InProcessEvaluator([make_gym_env(TASK)], make_linear_head(*_spaces()))
    expected = reference.evaluate(population, 1, seeds, max_episode_steps=STEPS)
    reference.close()
    node = next(iter(cluster.worker_nodes)) if cluster.worker_nodes else cluster.add_node(num_cpus=1)
    try:
        # half a CPU per actor: the head node has room for the fresh actor once the other node is gone
        with _evaluator(cluster, SlowMarkedPendulum(str(tmp_path), delay=0.01), num_cpus=0.5) as evaluator:
            assert sorted(evaluator.actor_nodes) == sorted([cluster.head_node.node_id, node.node_id])
            doomed = next(evaluator.actor_info(w)["pid"] for w in range(2)
                          if evaluator.actor_info(w)["node_id"] == node.node_id)

            def remove_when_stepping():
                end = time.monotonic() + 30
                while not (tmp_path / f"busy-{doomed}").exists() and time.monotonic() < end:
                    time.sleep(0.005)
                cluster.remove_node(node, allow_graceful=False)

            remover = threading.Thread(target=remove_when_stepping, daemon=True)
            remover.start()
            got = evaluator.evaluate(population, 1, seeds, max_episode_steps=STEPS)
            remover.join()
            assert evaluator.actor_nodes == [cluster.head_node.node_id] * 2  # both on the surviving node now
        np.testing.assert_allclose(got.returns, expected.returns, rtol=1e-6)
    finally:
        if not cluster.worker_nodes:  # leave two nodes for the other tests
            cluster.add_node(num_cpus=1)
            cluster.wait_for_nodes()
