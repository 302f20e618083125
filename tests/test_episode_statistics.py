"""observation_statistics="episode": ARS's online state filter, kept per episode (issue #24)."""

import numpy as np
import pytest

from pg_ext.core.jobs import Normalizer
from pg_ext.core.normalization import RunningObservationStats
from pg_ext.core.population import InProcessEvaluator, evaluate_jobs, make_jobs, make_linear_head
from pg_ext.core.searchers import LSRSConfig, LSRSSearcher
from pg_ext.envs import make_gym_env


def _stats(rows: np.ndarray) -> RunningObservationStats:
    return RunningObservationStats(rows.shape[1]).update(rows)


@pytest.mark.parametrize("prior", [0, 1, 500])
def test_each_state_is_normalised_with_the_prior_statistics_and_its_episode_so_far(prior):
    rng = np.random.default_rng(prior)
    stats = _stats(rng.normal(3.0, 2.0, (prior, 4))) if prior else RunningObservationStats(4)
    normalizer = Normalizer.from_stats(stats, per_episode=True)
    episode = rng.normal(-1.0, 5.0, (9, 4))
    shift, dev = episode[0], episode - episode[0]  # StateMoments' shifted sums
    for t in range(1, len(episode) + 1):
        got = normalizer.episode_normalized(episode[t - 1][None], shift[None], dev[:t].sum(0)[None],
                                            (dev[:t] ** 2).sum(0)[None], np.array([float(t)]))[0]
        merged = stats.merge(_stats(episode[:t]))
        np.testing.assert_allclose(got, (episode[t - 1] - merged.mean) / merged.std, rtol=1e-9, atol=1e-12)


def test_the_rollout_feeds_the_policy_those_inputs():
    """evaluate_jobs with a per-episode normaliser against a plain loop that merges the statistics each step."""
    task = "classic/Pendulum-v1"
    env = make_gym_env(task)
    head = make_linear_head(env.observation_space, env.action_space)
    rng = np.random.default_rng(0)
    params = rng.normal(0.0, 1.0, (2, head.n_params))
    prior = _stats(rng.normal(0.0, 0.5, (50, 3)))
    normalizer = Normalizer.from_stats(prior, per_episode=True)
    jobs = make_jobs(2, 1, np.array([[11], [12]]))
    results = sorted(evaluate_jobs([make_gym_env(task) for _ in range(2)], head, params, jobs, normalizer, 0.0, task),
                     key=lambda r: r.job.candidate)
    for c, result in enumerate(results):
        ref_env = make_gym_env(task)
        obs, _ = ref_env.reset(seed=int(jobs[c].seed))
        seen, total, done = [], 0.0, False
        while not done:
            x = np.asarray(obs, dtype=np.float64)
            seen.append(x)
            merged = prior.merge(_stats(np.array(seen)))
            action = head.actions(params[c:c + 1], ((x - merged.mean) / merged.std)[None])[0]
            obs, reward, terminated, truncated, _ = ref_env.step(action)
            total += float(reward)
            done = terminated or truncated
        assert result.length == len(seen) == 200
        # the same inputs up to rounding (merged one way here, from shifted sums there)
        assert result.episode_return == pytest.approx(total, rel=1e-6)


def test_the_statistics_carried_to_the_next_iteration_are_those_of_the_visited_states_either_way():
    """Only the policy's inputs change: the searcher absorbs every state as with frozen statistics."""
    task = "classic/Pendulum-v1"
    for mode in ("iteration", "episode"):
        searcher = LSRSSearcher(np.zeros(3), 3, LSRSConfig(n_directions=2, observation_statistics=mode), seed=0)
        assert searcher.normalizer().per_episode is (mode == "episode")
        population, seeds = searcher.ask()
        env = make_gym_env(task)
        head = make_linear_head(env.observation_space, env.action_space)
        result = InProcessEvaluator([make_gym_env(task) for _ in range(2)], head, task).evaluate(
            population, 1, seeds, searcher.normalizer())
        searcher.tell(result)
        assert searcher.obs_norm.stats.count == 4 * 200
        np.testing.assert_allclose(searcher.obs_norm.stats.mean, result.obs_stats.mean)


def test_an_unknown_statistics_mode_is_refused_naming_the_choices():
    with pytest.raises(ValueError, match=r"observation_statistics.*iteration.*episode"):
        LSRSConfig(observation_statistics="online")


def test_every_sb3_path_runs_it_and_the_seeded_ones_agree():
    """The in-process pool and worker processes give the same search; the VecEnv path uses the rule too."""
    from pg_ext.sb3 import LSRS
    from pg_ext.envs import make_vec_env

    def theta(statistics: str, **kw) -> np.ndarray:
        env = kw.pop("env", "classic/Pendulum-v1")
        model = LSRS("LinearPolicy", env, n_directions=2, seed=2, observation_statistics=statistics, **kw)
        return model.learn(2400).searcher.theta.copy()

    in_process = theta("episode")
    workers = theta("episode", n_workers=2, envs_per_worker=2)
    np.testing.assert_allclose(workers, in_process, rtol=1e-9, atol=1e-12)
    assert not np.allclose(in_process, theta("iteration"))  # the rule changed the search
    vec_env = dict(env=make_vec_env("classic/Pendulum-v1", n_envs=2, seed=0), evaluation="vec_env")
    per_episode_vec = theta("episode", **vec_env)
    vec_env["env"] = make_vec_env("classic/Pendulum-v1", n_envs=2, seed=0)
    assert not np.allclose(per_episode_vec, theta("iteration", **vec_env))


def test_a_setting_changed_at_load_is_the_one_the_search_runs(tmp_path):
    from pg_ext.sb3 import LSRS

    model = LSRS("LinearPolicy", "classic/Pendulum-v1", n_directions=2, seed=0).learn(800)
    model.save(tmp_path / "m.zip")
    loaded = LSRS.load(tmp_path / "m.zip", env="classic/Pendulum-v1", observation_statistics="episode")
    loaded.learn(800, reset_num_timesteps=False)
    assert loaded.searcher.config.observation_statistics == "episode"
    assert loaded.searcher.normalizer().per_episode
    loaded.normalize_observations = False  # an attribute changed after load applies too
    loaded.learn(800, reset_num_timesteps=False)
    assert loaded.searcher.normalizer() is None


def test_a_per_episode_normalizer_needs_the_fixed_statistics():
    with pytest.raises(ValueError, match="needs the fixed statistics' var"):
        Normalizer(np.zeros(2), np.ones(2), per_episode=True)
