"""Workers step their envs under gymnasium's bookkeeping wrappers (issue #24): same results, fewer calls."""

import gymnasium as gym
import numpy as np
import pytest

from pg_ext.core.evaluators import SteppingView, stepping_view
from pg_ext.core.population import evaluate_jobs, make_jobs, make_linear_head
from pg_ext.core.jobs import Normalizer


class _Shift(gym.ObservationWrapper):
    """A user's wrapper: anything not known to be bookkeeping stops the peeling."""

    def observation(self, observation):
        return observation + 1.0


def _as_gym_make_wraps(gym_id: str, cast: bool) -> gym.Env:
    """gymnasium's standard stack built by hand: ``gym.make``'s own can change with the process (rl_zoo3's
    import patches TimeLimit in the registry, which stops the peeling -- see the next test)."""
    base = gym.make(gym_id).unwrapped
    time_limit = gym.wrappers.TimeLimit
    while not time_limit.__module__.startswith("gymnasium."):  # rl_zoo3's subclass in its place: the original
        time_limit = time_limit.__base__
    env = time_limit(gym.wrappers.OrderEnforcing(gym.wrappers.PassiveEnvChecker(base)),
                     gym.spec(gym_id).max_episode_steps)
    return gym.wrappers.DtypeObservation(env, np.float32) if cast else env


def test_the_view_of_a_task_is_the_simulator_with_its_cast_and_time_limit():
    view = stepping_view(_as_gym_make_wraps("HalfCheetah-v5", cast=True))  # MuJoCo's float64 states, to float32
    assert type(view.env).__name__ == "HalfCheetahEnv" and not isinstance(view.env, gym.Wrapper)
    assert view.dtype is np.float32 and view.time_limit == 1000
    plain = stepping_view(_as_gym_make_wraps("Pendulum-v1", cast=False))  # float32 already: no cast
    assert type(plain.env).__name__ == "PendulumEnv" and plain.dtype is None and plain.time_limit == 200


@pytest.mark.parametrize("wrap", [lambda e: _Shift(e), lambda e: gym.wrappers.TimeLimit(_Shift(e), 50)])
def test_a_stack_with_any_other_wrapper_is_stepped_as_it_is(wrap):
    env = wrap(gym.make("Pendulum-v1"))
    assert stepping_view(env) == SteppingView(env)


@pytest.mark.parametrize("task, max_steps", [("Pendulum-v1", None), ("CartPole-v1", None),
                                             ("Pendulum-v1", 120), ("Hopper-v5", 150)])
def test_peeled_envs_give_the_same_episodes_bit_for_bit(task, max_steps):
    def make():
        return _as_gym_make_wraps(task, cast=task == "Hopper-v5")

    assert stepping_view(make()).time_limit is not None  # the peeled path is the one compared
    probe = make()
    head = make_linear_head(probe.observation_space, probe.action_space)
    rng = np.random.default_rng(3)
    n = 6
    params = rng.normal(0.0, 0.5 if task != "Hopper-v5" else 0.05, (n, head.n_params))
    jobs = make_jobs(n, 2, np.arange(2 * n).reshape(n, 2))
    obs_dim = probe.observation_space.shape[0]
    normalizer = Normalizer(rng.normal(0.0, 0.1, obs_dim), np.full(obs_dim, 0.7))

    def run(peel: bool):
        results = evaluate_jobs([make() for _ in range(3)], head, params, jobs, normalizer, -0.5, task, max_steps,
                                peel_wrappers=peel)
        return sorted(results, key=lambda r: (r.job.candidate, r.job.episode))

    plain, peeled = run(False), run(True)
    assert [r.job for r in plain] == [r.job for r in peeled]
    for a, b in zip(plain, peeled):  # the same computation on the same floats: exactly equal
        assert (a.episode_return, a.shaped_return, a.length, a.truncated) == \
               (b.episode_return, b.shaped_return, b.length, b.truncated)
        np.testing.assert_array_equal(a.obs_mean, b.obs_mean)
        np.testing.assert_array_equal(a.obs_var, b.obs_var)
        assert np.asarray(a.final_obs).dtype == np.asarray(b.final_obs).dtype
        np.testing.assert_array_equal(a.final_obs, b.final_obs)
    lengths = {r.length for r in plain}
    if task in ("CartPole-v1", "Hopper-v5"):
        assert min(lengths) < (max_steps or 500)  # terminations happened
    else:
        assert lengths == {max_steps or 200} and all(r.truncated for r in plain)
