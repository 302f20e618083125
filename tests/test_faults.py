"""Faults a search must survive or report: stuck and failing workers, a dead parent, diverging
candidates, and observation statistics far from the origin."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch
from helpers_envs import CountdownEnv, OffsetEnv, RaisingFactory, StuckFactory
from stable_baselines3.common.logger import KVWriter, Logger

from pg_ext.core.population import (
    Candidate,
    EvaluationError,
    InProcessEvaluator,
    LinearPolicyHead,
    Population,
    PopulationResult,
    ProcessPoolEvaluator,
    StateMoments,
    WorkerTimeLimit,
    make_linear_head,
)
from pg_ext.core.normalization import RunningObservationStats
from pg_ext.core.searchers import CEMConfig, CEMSearcher, LSRSConfig, LSRSSearcher
from pg_ext.core.search import SharedNoise, ars_update_direction

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_gone(pids, seconds: float) -> list[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        left = [p for p in pids if _alive(p)]
        if not left:
            return []
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


# ------------------------------------------------------------------------------------
# worker processes
# ------------------------------------------------------------------------------------


def test_a_stuck_worker_times_out_naming_worker_candidates_and_seeds_and_is_replaced():
    head = LinearPolicyHead(2, 1)
    pop = Population(np.zeros(2), 0.1, 0, [Candidate()] * 4)
    seeds = np.arange(10, 14).reshape(4, 1)
    with ProcessPoolEvaluator(StuckFactory(stuck_at=2), head, n_workers=2, envs_per_worker=1, task="stuck",
                              timeout=1.0) as pool:
        stuck_pid = pool._workers[0][0].pid
        began = time.monotonic()
        with pytest.raises(EvaluationError) as err:
            pool.evaluate(pop, 1, seeds)
        assert time.monotonic() - began < 15
        message = str(err.value)
        assert f"stuck: worker process 0 (pid {stuck_pid}) sent nothing within its time limit of 1 s" in message
        assert "candidates [0, 2] with env seeds [10, 12]" in message and "incomplete" in message
        assert _wait_gone([stuck_pid], 5) == []  # killed, not left running
        assert all(proc.is_alive() for proc, _ in pool._workers)  # replaced: the pool can go on


def test_sb3_search_with_a_stuck_worker_raises_within_worker_timeout():
    from pg_ext.sb3 import LSRS

    model = LSRS("LinearPolicy", CountdownEnv(5), n_workers=2, envs_per_worker=1, worker_env=StuckFactory(stuck_at=3),
                 worker_timeout=1.0, n_directions=2, seed=0)
    began = time.monotonic()
    with pytest.raises(EvaluationError, match=r"worker process \d \(pid \d+\) sent nothing within its time limit of 1 s"):
        model.learn(100)
    assert time.monotonic() - began < 30
    with pytest.raises(ValueError, match="worker_timeout must be"):
        LSRS("LinearPolicy", "lqr/dean", n_workers=2, worker_timeout=-1.0)


def test_the_adaptive_time_limit_follows_the_slowest_population():
    head = LinearPolicyHead(2, 1)
    with ProcessPoolEvaluator(lambda: CountdownEnv(5), head, n_workers=1, envs_per_worker=1, start_method="fork") as pool:
        assert pool.time_limit() == WorkerTimeLimit.FIRST_S
        pool.evaluate(Population(np.zeros(2), 0.1, 0, [Candidate()] * 2), 1, np.arange(2).reshape(2, 1))
        assert pool.time_limit() == WorkerTimeLimit.MIN_S  # 10 x a fast population is under the floor
    with pytest.raises(ValueError, match="timeout must be a positive number of seconds"):
        ProcessPoolEvaluator("classic/Pendulum-v1", head, timeout=-1)


def test_a_failing_env_factory_reports_the_workers_traceback():
    with pytest.raises(EvaluationError) as err:
        ProcessPoolEvaluator(RaisingFactory(), LinearPolicyHead(2, 1), n_workers=1, envs_per_worker=1, task="broken")
    message = str(err.value)
    assert "broken: worker process 0" in message and "building its envs failed" in message
    assert "FileNotFoundError: no such model file: /nowhere/robot.xml" in message
    assert "Traceback (most recent call last)" in message and "helpers_envs.py" in message


def test_a_worker_env_of_another_task_is_refused_at_start_up_naming_the_spaces():
    from pg_ext.sb3 import LSRS

    model = LSRS("LinearPolicy", "classic/Pendulum-v1", n_workers=2, envs_per_worker=1,
                 worker_env="mujoco/HalfCheetah-v5", n_directions=2)
    with pytest.raises(ValueError) as err:
        model.learn(400)
    message = str(err.value)
    assert "does not match the algorithm's env" in message
    assert "observation_space Box" in message and "(17,)" in message and "(3,)" in message
    assert "action_space" in message


def test_workers_exit_when_their_parent_is_killed():
    """A parent killed (SIGKILL) while its workers are stuck in env.step: the workers end too."""
    script = textwrap.dedent(f"""
        import sys, numpy as np
        sys.path.insert(0, {TESTS_DIR!r})
        from helpers_envs import StuckFactory
        from pg_ext.core.population import Candidate, LinearPolicyHead, Population, ProcessPoolEvaluator
        pool = ProcessPoolEvaluator(StuckFactory(stuck_at=2), LinearPolicyHead(2, 1), n_workers=2, envs_per_worker=1)
        print(" ".join(str(proc.pid) for proc, _ in pool._workers), flush=True)
        pool.evaluate(Population(np.zeros(2), 0.1, 0, [Candidate()] * 2), 1, np.arange(2).reshape(2, 1))
    """)
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        workers = [int(pid) for pid in parent.stdout.readline().split()]
        assert len(workers) == 2 and all(_alive(pid) for pid in workers)
        time.sleep(1.0)  # both are now asleep inside step()
        assert all(_alive(pid) for pid in workers)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        assert _wait_gone(workers, 10) == []
    finally:
        if parent.poll() is None:
            parent.kill()


# ------------------------------------------------------------------------------------
# diverging candidates
# ------------------------------------------------------------------------------------


class _Sum(KVWriter):
    """Adds up train/diverged over every logger dump."""

    def __init__(self):
        self.diverged = 0.0

    def write(self, key_values, key_excluded, step=0):
        self.diverged += key_values.get("train/diverged", 0.0)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.parametrize("seed", [1, 2])
def test_sb3_cem_defaults_on_lqr_dean_survive_diverging_candidates(seed):
    """Seeds 1 and 2 of the class defaults on lqr/dean meet an unstable candidate in iteration 0."""
    from pg_ext.sb3 import CEM

    model = CEM("LinearPolicy", "lqr/dean", seed=seed)
    writer = _Sum()
    model.set_logger(Logger(None, [writer]))
    model.learn(20_000)
    assert model.num_timesteps >= 20_000
    assert writer.diverged >= 1  # counted in the logger, and the search went on
    assert np.isfinite(model.searcher.mean).all()


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_torchrl_cem_defaults_on_lqr_dean_survive_diverging_candidates():
    from tensordict.nn import TensorDictModule
    from torch import nn

    from pg_ext.envs import make_torchrl_env
    from pg_ext.torchrl import CEM

    cem = CEM(TensorDictModule(nn.Linear(3, 3, bias=False), ["observation"], ["action"]),
              make_torchrl_env("lqr/dean"), seed=0, progress_bar=False)
    diverged = [cem.iteration()["diverged"] for _ in range(4)]
    assert diverged[0] >= 1  # the module's random initial gain makes unstable samples at once
    assert np.isfinite(cem.searcher.mean).all() and cem.searcher.iteration == 4


def _result(returns, diverged) -> PopulationResult:
    returns = np.where(diverged, np.nan, np.asarray(returns, dtype=float))
    n = len(returns)
    return PopulationResult(returns, returns[:, None], np.ones((n, 1), int), RunningObservationStats(3), n,
                            np.asarray(diverged), {i: "boom" for i in np.flatnonzero(diverged)})


def test_lsrs_drops_the_pairs_with_a_diverged_side():
    searcher = LSRSSearcher(np.zeros(3), 3, LSRSConfig(n_directions=4, n_top=3, normalize_observations=False), seed=0)
    searcher.ask()
    returns = np.array([1.0, 0.5, 3.0, 0.0, 2.0, 2.5, 0.2, 0.1])
    diverged = np.zeros(8, bool)
    diverged[3] = True  # the minus side of pair 1
    got = searcher.gradient(np.where(diverged, np.nan, returns), diverged)
    deltas = SharedNoise(0, 3).directions([0, 2, 3])
    expected = ars_update_direction(deltas, returns[[0, 4, 6]], returns[[1, 5, 7]], 3, True)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    # every pair broken: the update is defined, and zero
    np.testing.assert_array_equal(searcher.gradient(returns, np.array([True, False] * 4)), np.zeros(3))
    info = searcher.tell(_result(returns, diverged))
    assert info["diverged"] == 1 and np.isfinite(searcher.theta).all()
    assert info["return_mean"] == pytest.approx(np.delete(returns, 3).mean())


def test_cem_ranks_a_diverged_sample_worst():
    searcher = CEMSearcher(np.zeros(2), 2, CEMConfig(population_size=4, elite=0.5, normalize_observations=False))
    population, _ = searcher.ask()
    samples = population.parameters()
    diverged = np.array([True, False, False, False])
    searcher.tell(_result([100.0, 1.0, 3.0, 2.0], diverged))  # a diverged sample's return means nothing
    np.testing.assert_allclose(searcher.mean, samples[[2, 3]].mean(axis=0))


def test_a_diverging_unperturbed_policy_or_population_stays_an_error():
    envs = [CountdownEnv(5, nan_at=3)]
    head = LinearPolicyHead(2, 1)
    base_and_one = Population(np.zeros(2), 0.1, 0, [Candidate(None, 0.0), Candidate(0, 1.0)])
    with pytest.raises(EvaluationError, match=r"non-finite reward nan at step 2 of candidate 0 .*unperturbed policy"):
        InProcessEvaluator(envs, head, "countdown").evaluate(base_and_one, 1, np.array([[7], [8]]))
    perturbed = Population(np.zeros(2), 0.1, 0, [Candidate(0, 1.0), Candidate(0, -1.0)])
    with pytest.raises(EvaluationError, match="every candidate of the population diverged"):
        InProcessEvaluator(envs, head, "countdown").evaluate(perturbed, 1, np.array([[7], [8]]))


def test_a_diverged_episode_stays_out_of_the_statistics_and_its_steps_count():
    class BlowsUp(CountdownEnv):
        """Candidate with a positive first weight: states go to inf at step 2."""

        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            if float(np.asarray(action).ravel()[0]) > 0 and self.t == 2:
                obs = np.array([np.inf, 0.0], np.float32)
            return obs, reward, terminated, truncated, info

    head = LinearPolicyHead(2, 1)
    zero_policy_alone = Population(np.zeros(2), 1.0, 0, [Candidate(None, 0.0)])
    ref = InProcessEvaluator([BlowsUp(5)], head).evaluate(zero_policy_alone, 1, np.array([[3]]))

    class Explicit(Population):
        def is_unperturbed(self, i):
            return False

        def parameters(self, which=None):
            pts = np.array([[0.0, 0.0], [1.0, 0.0]])  # candidate 1 acts u = 5 > 0 at the first state
            return pts if which is None else pts[list(which)]

    result = InProcessEvaluator([BlowsUp(5)], head).evaluate(Explicit(np.zeros(2), 1.0, 0, [Candidate()] * 2), 1,
                                                              np.array([[3], [3]]))
    assert result.diverged.tolist() == [False, True] and np.isnan(result.returns[1])
    assert "non-finite observation at step 2 of candidate 1 (seed 3)" in result.divergence[1]
    assert result.lengths.tolist() == [[5], [2]] and result.timesteps == 7
    np.testing.assert_allclose(result.obs_stats.mean, ref.obs_stats.mean)  # only candidate 0's states
    assert result.obs_stats.count == 5


# ------------------------------------------------------------------------------------
# observation statistics far from the origin
# ------------------------------------------------------------------------------------


@pytest.mark.parametrize("offset", [1e3, 1e5, 1e6])
def test_state_moments_keep_their_digits_far_from_the_origin(offset):
    rng = np.random.default_rng(0)
    states = offset + 1e-3 * rng.standard_normal((200, 2))
    moments = StateMoments(1, 2)
    moments.restart(0, states[0])
    for x in states:
        moments.add(slice(0, 1), x[None])
    mean, var = moments.moments(0, len(states))
    np.testing.assert_allclose(mean, states.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(var, states.var(axis=0), rtol=1e-6)


@pytest.mark.parametrize("offset", [1e3, 1e5, 1e6])
def test_population_statistics_far_from_the_origin(offset):
    envs = [OffsetEnv(offset) for _ in range(2)]
    head = make_linear_head(envs[0].observation_space, envs[0].action_space)
    pop = Population(np.zeros(2), 0.1, 0, [Candidate()] * 3)
    result = InProcessEvaluator(envs, head).evaluate(pop, 2, np.arange(6).reshape(3, 2))
    visited = np.concatenate([env.visited for env in envs])
    assert result.obs_stats.count == len(visited) == 300
    np.testing.assert_allclose(result.obs_stats.var, visited.var(axis=0), rtol=1e-6)
    assert np.all(result.obs_stats.std > 5e-4)  # not the 1e-8 floor


@pytest.mark.parametrize("offset", [1e3, 1e6])
def test_vec_env_and_torchrl_statistics_far_from_the_origin(offset):
    from stable_baselines3.common.vec_env import DummyVecEnv
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.envs import GymWrapper

    from pg_ext.sb3._population_glue import VecEnvEvaluator
    from pg_ext.torchrl import LSRS

    envs = []

    def make():
        envs.append(OffsetEnv(offset))
        return envs[-1]

    vec = DummyVecEnv([make, make])
    head = make_linear_head(vec.observation_space, vec.action_space)
    pop = Population(np.zeros(2), 0.1, 0, [Candidate()] * 2)
    result = VecEnvEvaluator(vec, head).evaluate(pop, 1, np.arange(2).reshape(2, 1))
    assert np.all(result.obs_stats.std > 5e-4)
    np.testing.assert_allclose(result.obs_stats.var, np.full(2, 1e-6), rtol=0.5)  # 100 draws of std 1e-3

    search = LSRS(TensorDictModule(nn.Linear(2, 1, bias=False, dtype=torch.float64), ["observation"], ["action"]),
                  GymWrapper(OffsetEnv(offset)), n_directions=1, seed=0, progress_bar=False)
    out = search.evaluate(Population(np.zeros(2), 0.1, 0, [Candidate()] * 2), np.arange(2).reshape(2, 1))
    assert np.all(out.obs_stats.std > 5e-4)
    np.testing.assert_allclose(out.obs_stats.var, np.full(2, 1e-6), rtol=0.5)


def test_a_reward_beyond_float32s_range_counts_as_diverged_as_it_would_in_a_float32_env():
    """A float64 env's -1e39 is -inf once TorchRL's DoubleToFloat casts it: both faces call it diverged."""

    class Huge(CountdownEnv):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            return obs, (-1e39 if self.t == 2 and float(np.asarray(action).ravel()[0]) > 0 else reward), \
                terminated, truncated, info

    class Explicit(Population):
        def is_unperturbed(self, i):
            return False

        def parameters(self, which=None):
            pts = np.array([[0.0, 0.0], [1.0, 0.0]])  # candidate 1 acts u > 0
            return pts if which is None else pts[list(which)]

    result = InProcessEvaluator([Huge(5)], LinearPolicyHead(2, 1), "huge").evaluate(
        Explicit(np.zeros(2), 1.0, 0, [Candidate()] * 2), 1, np.array([[3], [3]]))
    assert result.diverged.tolist() == [False, True]
    assert "huge: reward -1e+39 beyond float32's range at step 1 of candidate 1 (seed 3)" in result.divergence[1]


def test_an_interrupted_evaluation_leaves_no_stale_answer_for_the_next_population():
    """Ctrl-C while waiting on worker 0: its unread answer must not be taken for the next population's."""
    from pg_ext.envs import make_gym_env

    head = make_linear_head(make_gym_env("lqr/dean").observation_space, make_gym_env("lqr/dean").action_space)
    first = Population(np.zeros(9), 0.1, 0, [Candidate(i, s) for i in range(2) for s in (1.0, -1.0)])
    second = Population(np.full(9, 0.05), 0.1, 7, [Candidate(i, s) for i in range(2) for s in (1.0, -1.0)])
    seeds = np.arange(4).reshape(4, 1)
    reference = InProcessEvaluator([make_gym_env("lqr/dean") for _ in range(2)], head).evaluate(second, 1, seeds)
    with ProcessPoolEvaluator("lqr/dean", head, n_workers=2, envs_per_worker=1) as pool:
        receive = pool._receive

        def interrupted(*args, **kwargs):
            pool._receive = receive
            raise KeyboardInterrupt

        pool._receive = interrupted
        with pytest.raises(KeyboardInterrupt):
            pool.evaluate(first, 1, seeds)
        got = pool.evaluate(second, 1, seeds)
    np.testing.assert_allclose(got.returns, reference.returns, rtol=1e-6)
