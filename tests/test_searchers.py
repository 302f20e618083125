"""Ask/tell searchers on lqr/dean, where the exact return of any gain is known."""

import operator

import numpy as np
import pytest

from pg_ext.core.population import InProcessEvaluator, make_linear_head
from pg_ext.core.searchers import (
    CEMConfig,
    CEMSearcher,
    LSRSConfig,
    LSRSSearcher,
    common_episode_seeds,
    episode_seeds,
)
from pg_ext.envs import DEAN, make_gym_env

OPTIMAL_COST = -DEAN.exact_return(DEAN.optimal_gain(), 0.0)


@pytest.fixture(scope="module")
def lqr_evaluator():
    envs = [make_gym_env("lqr/dean") for _ in range(8)]
    return InProcessEvaluator(envs, make_linear_head(envs[0].observation_space, envs[0].action_space), "lqr/dean")


def _train(searcher, evaluator, iterations):
    for _ in range(iterations):
        population, seeds = searcher.ask()
        searcher.tell(evaluator.evaluate(population, searcher.config.episodes_per_candidate, seeds,
                                         searcher.normalizer()))
    return searcher


def _cost(theta):
    return -DEAN.exact_return(np.asarray(theta).reshape(3, 3), 0.0)


def test_seed_helpers_pair_and_separate():
    crn = common_episode_seeds(0, 3, n_directions=4, episodes=2)
    np.testing.assert_array_equal(crn[0::2], crn[1::2])
    assert len(np.unique(crn[0::2])) == 8
    ind = episode_seeds(0, 3, 8, 2)
    assert ind.shape == (8, 2) and len(np.unique(ind)) == 16
    assert not np.array_equal(episode_seeds(0, 4, 8, 2), ind)


def test_lsrs_ars_step_reaches_within_ten_percent_of_the_optimal_cost(lqr_evaluator):
    """ARS step, 16 directions, top 8, sigma 0.01, alpha 0.005, CRN, 60 iterations (192k steps)."""
    cfg = LSRSConfig(n_directions=16, n_top=8, noise_std=0.01, step_size=0.005, normalize_observations=False,
                     common_random_numbers=True)
    searcher = _train(LSRSSearcher(np.zeros(9), 3, cfg, seed=0), lqr_evaluator, 60)
    assert _cost(np.zeros(9)) > 5 * OPTIMAL_COST  # the start is far away
    assert _cost(searcher.theta) < 1.10 * OPTIMAL_COST


def test_cem_elite_rule_reaches_within_fifteen_percent_of_the_optimal_cost(lqr_evaluator):
    cfg = CEMConfig(population_size=32, init_std=0.03, elite=0.25, extra_noise=1e-5, extra_noise_decay=1e-7,
                    normalize_observations=False)
    searcher = _train(CEMSearcher(np.zeros(9), 3, cfg, seed=0), lqr_evaluator, 60)
    assert _cost(searcher.mean) < 1.15 * OPTIMAL_COST


def test_coordinate_differences_with_crn_point_along_the_exact_gradient(lqr_evaluator):
    """The chapter's central differences, 2p = 18 points x 100 episodes each, eps = 1e-3, CRN.

    With CRN the noise of each difference shrinks with eps like the signal, so the cosine
    is set by the number of episodes: over seeds 1-5 it was 0.93-0.97 at 100 episodes.
    """
    K = 0.5 * DEAN.optimal_gain()
    cfg = LSRSConfig(directions="coordinate", noise_std=1e-3, normalize_observations=False,
                     common_random_numbers=True, episodes_per_candidate=100)
    searcher = LSRSSearcher(K.ravel(), 3, cfg, seed=1)
    population, seeds = searcher.ask()
    assert seeds.shape == (18, 100)
    np.testing.assert_array_equal(seeds[0::2], seeds[1::2])
    result = lqr_evaluator.evaluate(population, 100, seeds)
    grad = searcher.gradient(result.returns)
    exact = DEAN.exact_gradient(K, 0.0).ravel()
    cosine = grad @ exact / np.linalg.norm(grad) / np.linalg.norm(exact)
    assert cosine > 0.9


@pytest.mark.parametrize("make, fresh, fields", [
    (lambda seed: LSRSSearcher(np.zeros(9), 3, LSRSConfig(n_directions=4, noise_std=0.01, step_size=0.005,
                                                          normalize_observations=True), seed=seed),
     lambda: LSRSSearcher(np.ones(9), 3, LSRSConfig(), seed=99), ["theta", "obs_norm.stats.mean"]),
    (lambda seed: CEMSearcher(np.zeros(9), 3, CEMConfig(population_size=6, init_std=0.02, elite="improvement",
                                                        normalize_observations=False), seed=seed),
     lambda: CEMSearcher(np.zeros(9), 3, CEMConfig(), seed=0), ["mean", "std"]),
], ids=["LSRS", "CEM"])
def test_state_dict_resumes_the_same_run(lqr_evaluator, make, fresh, fields):
    """A searcher of other settings, loaded from a state after k iterations, goes on as the straight run."""
    straight = _train(make(3), lqr_evaluator, 3)
    first = _train(make(3), lqr_evaluator, 1)
    resumed = fresh()
    resumed.load_state_dict(first.state_dict())
    _train(resumed, lqr_evaluator, 2)
    for field in fields:
        np.testing.assert_array_equal(operator.attrgetter(field)(resumed), operator.attrgetter(field)(straight))


def test_observation_normalisation_absorbs_the_visited_states(lqr_evaluator):
    searcher = LSRSSearcher(np.zeros(9), 3, LSRSConfig(n_directions=2, normalize_observations=True), seed=0)
    assert searcher.normalizer().std.tolist() == [1.0, 1.0, 1.0]  # nothing seen yet
    _train(searcher, lqr_evaluator, 1)
    assert searcher.obs_norm.stats.count == 4 * 100
    assert not np.allclose(searcher.normalizer().std, 1.0)


def test_bad_configurations_are_named():
    with pytest.raises(ValueError, match="n_top must be in"):
        LSRSConfig(n_directions=4, n_top=5)
    with pytest.raises(ValueError, match="directions must be 'gaussian' or 'coordinate'"):
        LSRSConfig(directions="sobol")
    with pytest.raises(ValueError, match="ARS update needs antithetic pairs"):
        LSRSConfig(antithetic=False)
    with pytest.raises(ValueError, match="elite must be 'improvement'"):
        CEMConfig(elite="best")
    with pytest.raises(RuntimeError, match="without a matching ask"):
        LSRSSearcher(np.zeros(9), 3, LSRSConfig()).tell(None)
