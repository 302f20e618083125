"""The Ray backend gives the same populations as one process, and names its failures."""

import os

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from helpers_envs import DieOnceFactory, check_a_dead_worker_is_named_and_a_retry_recovers  # noqa: E402

from pg_ext.core.population import (  # noqa: E402
    Candidate,
    EvaluationError,
    InProcessEvaluator,
    LinearPolicyHead,
    Population,
    make_linear_head,
)
from pg_ext.core.ray_backend import RayEvaluator  # noqa: E402
from pg_ext.envs import make_gym_env  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    # Ray's workers must import the test helpers (cloudpickle pickles them by reference)
    tests_dir = os.path.dirname(os.path.abspath(__file__))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": tests_dir + os.pathsep + os.environ.get("PYTHONPATH", "")}})
    yield
    ray.shutdown()


def test_ray_results_equal_one_process(local_ray):
    env = make_gym_env("classic/Pendulum-v1")
    head = make_linear_head(env.observation_space, env.action_space)
    pop = Population(np.zeros(3), 0.05, 5, [Candidate()] + [Candidate(i, s) for i in range(3) for s in (1.0, -1.0)])
    seeds = np.arange(14).reshape(7, 2)
    ref = InProcessEvaluator([make_gym_env("classic/Pendulum-v1") for _ in range(3)], head).evaluate(pop, 2, seeds)
    with RayEvaluator("classic/Pendulum-v1", head, n_workers=2, envs_per_worker=2) as evaluator:
        got = evaluator.evaluate(pop, 2, seeds)
    # actors pool 2 envs, the reference 3: other batch shapes, equal up to rounding
    np.testing.assert_allclose(got.returns, ref.returns, rtol=1e-6)
    np.testing.assert_allclose(got.obs_stats.var, ref.obs_stats.var, rtol=1e-6, atol=1e-9)
    assert got.timesteps == ref.timesteps
    assert ray.is_initialized()  # a Ray started by the caller stays up


def test_dead_actor_is_named_and_retry_recovers(local_ray, tmp_path):
    def actors(factory, **kwargs):
        return RayEvaluator(factory, LinearPolicyHead(2, 1), n_workers=1, envs_per_worker=1, **kwargs)

    check_a_dead_worker_is_named_and_a_retry_recovers(actors, 2, tmp_path / "died-once",
                                                      r"dying: Ray actor 0 died.*incomplete")


def test_a_stuck_actor_times_out_naming_it_its_candidates_and_seeds(local_ray):
    from helpers_envs import StuckFactory

    pop = Population(np.zeros(2), 0.1, 0, [Candidate()] * 2)
    with RayEvaluator(StuckFactory(stuck_at=2), LinearPolicyHead(2, 1), n_workers=1, envs_per_worker=1, task="stuck",
                      timeout=2.0) as evaluator:
        with pytest.raises(EvaluationError, match=r"stuck: Ray actor 0 sent nothing within its time limit of 2 s "
                                                  r"\(stuck env\?\); it was killed; candidates \[0, 1\] with env "
                                                  r"seeds \[5, 6\]"):
            evaluator.evaluate(pop, 1, np.array([[5], [6]]))


def test_a_dead_actor_is_replaced_even_without_retry(local_ray, tmp_path):
    pop = Population(np.zeros(2), 0.1, 0, [Candidate()] * 2)
    with RayEvaluator(DieOnceFactory(str(tmp_path / "died-once")), LinearPolicyHead(2, 1), n_workers=1,
                      envs_per_worker=1, task="flaky") as evaluator:
        with pytest.raises(EvaluationError, match="flaky: Ray actor 0 died"):
            evaluator.evaluate(pop, 1, np.arange(2).reshape(2, 1))
        assert (evaluator.evaluate(pop, 1, np.arange(2).reshape(2, 1)).lengths == 5).all()  # a fresh actor
