"""Search gradients and updates held against the exact LQR oracle ``lqr/dean``.

Everywhere theta = K.ravel() with K = 0.5 * K* (not optimal, p = 9), the policy is the
deterministic u = K x (action noise 0), and J is the 100-step undiscounted return.
Where noise is not the point J is DEAN.exact_return; where it is, J-hat is a sampled
mean return from :func:`rollout_returns` below, with common random numbers (CRN).
"""

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
import scipy.stats

from pg_ext.core.search import (
    SharedNoise,
    antithetic_least_squares_gradient,
    ars_update_direction,
    cem_elite_update,
    cem_improvement_update,
    central_difference_gradient,
    coordinate_perturbations,
    direction_indices,
    extra_noise_schedule,
    least_squares_gradient,
    noise_vector,
    paired_env_seeds,
    return_std,
    select_top_directions,
)
from pg_ext.envs.lqr import DEAN
import itertools

K_TEST = 0.5 * DEAN.optimal_gain()
THETA = K_TEST.ravel()
P = THETA.size
EXACT_GRADIENT = DEAN.exact_gradient(K_TEST, 0.0).ravel()
GRAD_NORM = np.linalg.norm(EXACT_GRADIENT)
# Perturbation scale for the noisy tests. With CRN the noise of a difference shrinks with
# sigma, so the estimate's noise does not grow as sigma -> 0, while the curvature bias of
# the antithetic form is O(sigma^2): at 1e-4 it is ~1e-4 |g| (measured below), far under
# the tests' confidence bounds (~5e-2 |g|).
SIGMA = 1e-4


def exact_objective(theta):
    return DEAN.exact_return(np.asarray(theta).reshape(3, 3), 0.0)


def rollout_returns(gains, seeds, n_episodes=1, system=DEAN):
    """Mean undiscounted return of u = K x for each gain in ``gains`` (B, 3, 3), vectorised.

    The initial states and process noise of gain b's episodes are drawn from
    ``np.random.default_rng(seeds[b])``, so two gains given the same seed see the same
    noise (common random numbers). Same distributions as ``DEAN.simulate``.
    """
    gains = np.asarray(gains, dtype=np.float64)
    n_gains, d, T = gains.shape[0], system.state_dim, system.horizon
    x = np.empty((n_gains, n_episodes, d))
    w = np.empty((n_gains, n_episodes, T, d))
    for b, seed in enumerate(seeds):
        rng = np.random.default_rng(int(seed))
        x[b] = system.init_std * rng.standard_normal((n_episodes, d))
        w[b] = system.noise_std * rng.standard_normal((n_episodes, T, d))
    total = np.zeros((n_gains, n_episodes))
    for k in range(T):
        u = np.einsum("bij,bnj->bni", gains, x)
        total -= np.einsum("bni,ij,bnj->bn", x, system.Q, x) + np.einsum("bni,ij,bnj->bn", u, system.R, u)
        x = x @ system.A.T + u @ system.B.T + w[:, :, k]
    return total.mean(axis=1)


def antithetic_estimates(n_estimates, m, sigma, seed, n_episodes=1):
    """n independent antithetic (8.6) estimates, each from m directions, J-hat with CRN per direction."""
    noise = SharedNoise(seed=seed, dim=P)
    xi = sigma * noise.directions(np.arange(n_estimates * m)).reshape(n_estimates, m, P)
    env_seeds = np.stack([paired_env_seeds(seed, i, m, common=True) for i in range(n_estimates)])
    returns_plus = rollout_returns((THETA + xi).reshape(-1, 3, 3), env_seeds[..., 0].ravel(), n_episodes)
    returns_minus = rollout_returns((THETA - xi).reshape(-1, 3, 3), env_seeds[..., 1].ravel(), n_episodes)
    returns_plus, returns_minus = returns_plus.reshape(n_estimates, m), returns_minus.reshape(n_estimates, m)
    return np.array(
        [antithetic_least_squares_gradient(xi[i], returns_plus[i], returns_minus[i]) for i in range(n_estimates)]
    )


def cosine(a, b):
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


# ----------------------------------------------------------------------------- shared noise


def test_shared_noise_same_seed_and_index_give_the_same_vector_in_a_fresh_object():
    a, b = SharedNoise(seed=7, dim=50), SharedNoise(seed=7, dim=50)
    np.testing.assert_array_equal(a.direction(3), b.direction(3))
    np.testing.assert_array_equal(a.direction(3), noise_vector(7, 3, 50))
    np.testing.assert_array_equal(a.directions([3, 0, 3]), np.stack([a.direction(i) for i in (3, 0, 3)]))
    assert a.direction(3).shape == (50,) and a.direction(3).dtype == np.float64


def test_shared_noise_is_rebuilt_identically_in_a_spawned_process():
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
        remote = pool.submit(noise_vector, 2024, 11, 64).result(timeout=60)
    np.testing.assert_array_equal(remote, SharedNoise(seed=2024, dim=64).direction(11))


def test_shared_noise_different_indices_and_seeds_differ():
    noise = SharedNoise(seed=1, dim=20)
    first, second = noise.direction(0), noise.direction(1)
    assert not np.allclose(first, second)
    assert not np.allclose(first, SharedNoise(seed=2, dim=20).direction(0))
    # A longer vector of the same (seed, index) starts with the shorter one: one stream per index.
    np.testing.assert_array_equal(SharedNoise(seed=1, dim=30).direction(1)[:20], second)


def test_shared_noise_is_standard_normal_and_uncorrelated_across_indices():
    vectors = SharedNoise(seed=3, dim=50).directions(range(2000))  # 100k draws
    flat = vectors.ravel()
    n = flat.size
    assert abs(flat.mean()) < 5 / np.sqrt(n)
    assert abs(flat.var() - 1.0) < 5 * np.sqrt(2 / n)
    assert scipy.stats.kstest(flat, "norm").pvalue > 1e-3
    # consecutive indices: correlation of entries at the same coordinate
    corr = np.corrcoef(vectors[:-1].ravel(), vectors[1:].ravel())[0, 1]
    assert abs(corr) < 5 / np.sqrt(n)


def test_direction_indices_are_disjoint_across_iterations():
    np.testing.assert_array_equal(direction_indices(0, 4), [0, 1, 2, 3])
    np.testing.assert_array_equal(direction_indices(2, 4), [8, 9, 10, 11])


def test_paired_env_seeds_share_a_seed_within_a_pair_only_with_crn():
    common = paired_env_seeds(5, 0, 8, common=True)
    assert common.shape == (8, 2)
    np.testing.assert_array_equal(common[:, 0], common[:, 1])
    assert len(set(common[:, 0])) == 8  # directions still differ
    independent = paired_env_seeds(5, 0, 8, common=False)
    assert len(set(independent.ravel())) == 16
    np.testing.assert_array_equal(paired_env_seeds(5, 0, 8), common)  # deterministic
    assert not set(paired_env_seeds(5, 1, 8)[:, 0]) & set(common[:, 0])  # new iteration, new seeds


# ------------------------------------------------------------------ the rollout test helper


def test_rollout_helper_matches_the_exact_return_and_is_reproducible():
    n = 4000
    returns = rollout_returns(np.repeat(K_TEST[None], n, axis=0), np.arange(n))
    bound = 4 * returns.std(ddof=1) / np.sqrt(n)
    assert abs(returns.mean() - DEAN.exact_return(K_TEST, 0.0)) <= bound
    np.testing.assert_array_equal(rollout_returns(K_TEST[None], [17]), rollout_returns(K_TEST[None], [17]))


# ------------------------------------------------------------------- finite differences


def test_central_differences_match_the_exact_dean_gradient():
    eps = 1e-5  # error O(eps^2) is ~1e-7 relative here; roundoff ~1e-10
    plus, minus = coordinate_perturbations(THETA, eps)
    np.testing.assert_allclose(plus - minus, 2 * eps * np.eye(P), atol=1e-15)
    gradient = central_difference_gradient(
        [exact_objective(t) for t in plus], [exact_objective(t) for t in minus], eps
    )
    assert np.max(np.abs(gradient - EXACT_GRADIENT)) <= 1e-6 * GRAD_NORM
    # coordinate directions xi_i = eps e_i turn antithetic (8.6) into exactly these differences
    np.testing.assert_allclose(
        antithetic_least_squares_gradient(eps * np.eye(P), [exact_objective(t) for t in plus],
                                          [exact_objective(t) for t in minus]),
        gradient, rtol=1e-9, atol=0,
    )


def test_central_differences_are_exact_for_a_quadratic_at_any_step():
    A = np.array([[2.0, 0.5], [0.5, 1.0]])
    b = np.array([1.0, -3.0])
    theta = np.array([0.3, -0.7])
    plus, minus = coordinate_perturbations(theta, 0.5)
    objective = lambda t: -0.5 * t @ A @ t + b @ t  # noqa: E731
    gradient = central_difference_gradient([objective(t) for t in plus], [objective(t) for t in minus], 0.5)
    np.testing.assert_allclose(gradient, b - A @ theta, atol=1e-12)


# --------------------------------------------------------------- least squares (8.6)


def test_least_squares_recovers_a_linear_objective_exactly_when_m_exceeds_p():
    rng = np.random.default_rng(0)
    g, c = rng.standard_normal(5), 2.5
    xi = 0.1 * rng.standard_normal((20, 5))
    np.testing.assert_allclose(least_squares_gradient(xi, c + xi @ g, c), g, atol=1e-10)
    np.testing.assert_allclose(antithetic_least_squares_gradient(xi, c + xi @ g, c - xi @ g), g, atol=1e-10)


def test_least_squares_is_minimum_norm_when_m_is_below_p():
    rng = np.random.default_rng(1)
    g, c = rng.standard_normal(5), -1.0
    xi = rng.standard_normal((3, 5))
    estimate = least_squares_gradient(xi, c + xi @ g, c)
    np.testing.assert_allclose(xi @ estimate, xi @ g, atol=1e-10)  # solves the system
    np.testing.assert_allclose(estimate, np.linalg.pinv(xi) @ (xi @ g), atol=1e-10)  # minimum norm
    # for a linear J that is the projection of g onto span{xi^i}
    basis, _ = np.linalg.qr(xi.T)
    np.testing.assert_allclose(estimate, basis @ (basis.T @ g), atol=1e-10)


def test_least_squares_with_exact_dean_J_one_sided_first_order_antithetic_second_order_in_sigma():
    """One-sided (8.6) errs O(sigma) (curvature); antithetic O(sigma^2): halving sigma halves / quarters the error."""
    directions = SharedNoise(seed=0, dim=P).directions(range(2 * P))
    errors = {}
    for sigma in (5e-4, 2.5e-4):
        xi = sigma * directions
        plus = np.array([exact_objective(THETA + x) for x in xi])
        minus = np.array([exact_objective(THETA - x) for x in xi])
        one_sided = least_squares_gradient(xi, plus, exact_objective(THETA))
        antithetic = antithetic_least_squares_gradient(xi, plus, minus)
        errors[sigma] = (np.linalg.norm(one_sided - EXACT_GRADIENT), np.linalg.norm(antithetic - EXACT_GRADIENT))
    assert errors[2.5e-4][1] <= 3e-3 * GRAD_NORM
    one_sided_ratio = errors[5e-4][0] / errors[2.5e-4][0]
    antithetic_ratio = errors[5e-4][1] / errors[2.5e-4][1]
    assert 1.8 < one_sided_ratio < 2.2
    assert 3.6 < antithetic_ratio < 4.4


def test_least_squares_with_exact_dean_J_below_p_is_the_projection_of_the_gradient():
    xi = SIGMA * SharedNoise(seed=4, dim=P).directions(range(4))  # m = 4 < p = 9
    plus = np.array([exact_objective(THETA + x) for x in xi])
    minus = np.array([exact_objective(THETA - x) for x in xi])
    basis, _ = np.linalg.qr(xi.T)
    projection = basis @ (basis.T @ EXACT_GRADIENT)
    estimate = antithetic_least_squares_gradient(xi, plus, minus)
    assert np.linalg.norm(estimate - projection) <= 1e-3 * np.linalg.norm(projection)


def test_antithetic_least_squares_with_noisy_crn_J_is_unbiased_within_4_standard_errors():
    """200 independent estimates, m = 18 = 2p directions, 2 episodes per J-hat, sigma = 1e-4, CRN."""
    estimates = antithetic_estimates(n_estimates=200, m=2 * P, sigma=SIGMA, seed=11, n_episodes=2)
    standard_error = estimates.std(axis=0, ddof=1) / np.sqrt(len(estimates))
    assert np.all(standard_error < 0.1 * GRAD_NORM)  # the bound is tight enough to mean something
    assert np.all(np.abs(estimates.mean(axis=0) - EXACT_GRADIENT) <= 4 * standard_error)


def test_one_sided_least_squares_with_noisy_crn_J_is_unbiased_within_4_standard_errors():
    """200 estimates, m = 18, J-hat(theta) and every J-hat(theta + xi) of an estimate share one env seed (CRN)."""
    n_estimates, m = 200, 2 * P
    xi = SIGMA * SharedNoise(seed=12, dim=P).directions(range(n_estimates * m)).reshape(n_estimates, m, P)
    seeds = paired_env_seeds(12, 0, n_estimates)[:, 0]
    gains = np.concatenate([THETA + xi, np.broadcast_to(THETA, (n_estimates, 1, P))], axis=1)
    returns = rollout_returns(gains.reshape(-1, 3, 3), np.repeat(seeds, m + 1), n_episodes=2)
    returns = returns.reshape(n_estimates, m + 1)
    estimates = np.array([least_squares_gradient(xi[i], returns[i, :m], returns[i, m]) for i in range(n_estimates)])
    standard_error = estimates.std(axis=0, ddof=1) / np.sqrt(n_estimates)
    assert np.all(standard_error < 0.1 * GRAD_NORM)
    assert np.all(np.abs(estimates.mean(axis=0) - EXACT_GRADIENT) <= 4 * standard_error)


def test_least_squares_cosine_rises_with_m_and_passes_0_95_at_m_2304_noisy_crn_J():
    """Antithetic (8.6) with sampled J-hat (1 episode each, CRN per pair, sigma = 1e-4).

    The per-episode return gradient is noisy (one estimate from 2p = 18 rollouts has an
    error about 2 |g|), so m must be large: mean cosine ~0.05 at m = 9, ~0.45 at 36,
    ~0.75 at 144, ~0.91 at 576, ~0.98 at m = 2304 (~0.96 at 1152, too close to call).
    """
    schedule = [(9, 8), (36, 8), (144, 4), (576, 2), (2304, 2)]  # (m, number of estimates)
    mean_cosines = []
    for j, (m, repeats) in enumerate(schedule):
        estimates = antithetic_estimates(repeats, m, SIGMA, seed=100 + j)
        mean_cosines.append(np.mean([cosine(e, EXACT_GRADIENT) for e in estimates]))
    assert all(a < b for a, b in itertools.pairwise(mean_cosines)), mean_cosines
    assert mean_cosines[-2] < 0.95 < mean_cosines[-1], mean_cosines


@pytest.mark.parametrize("sigma, min_reduction", [(1e-3, 50.0), (1e-4, 2000.0)])
def test_common_random_numbers_cut_the_variance_of_antithetic_differences(sigma, min_reduction):
    """Var[J(theta + xi) - J(theta - xi)] with paired seeds vs independent seeds, 400 directions, 1 episode.

    Measured with these seeds: ~170x at sigma = 1e-3 and ~1.7e4x at sigma = 1e-4 (the CRN
    variance scales as sigma^2, the independent one stays 2 Var[J-hat] ~ 137).
    """
    n = 400
    xi = sigma * SharedNoise(seed=21, dim=P).directions(range(n))
    plus, minus = (THETA + xi).reshape(n, 3, 3), (THETA - xi).reshape(n, 3, 3)
    variances = {}
    for common in (True, False):
        seeds = paired_env_seeds(21, 0, n, common=common)
        variances[common] = np.var(rollout_returns(plus, seeds[:, 0]) - rollout_returns(minus, seeds[:, 1]))
    assert variances[False] / variances[True] > min_reduction


# ------------------------------------------------------------------------------------ ARS

ARS_DELTAS = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, -1.0]])
ARS_PLUS = np.array([1.0, 5.0, 2.0, 0.0])
ARS_MINUS = np.array([4.0, 0.0, 3.0, 6.0])


def test_select_top_directions_by_the_better_side_hand_computed():
    # max(J+, J-) = [4, 5, 3, 6]
    np.testing.assert_array_equal(select_top_directions(ARS_PLUS, ARS_MINUS, 4), [3, 1, 0, 2])
    np.testing.assert_array_equal(select_top_directions(ARS_PLUS, ARS_MINUS, 2), [3, 1])
    np.testing.assert_array_equal(select_top_directions([1.0, 2.0, 2.0], [0.0, 0.0, 0.0], 2), [1, 2])  # stable tie


def test_ars_update_direction_hand_computed():
    # all 4 directions, no std scaling: ([-3, 5, -1, -6] @ deltas) / 4 = [-16, 10] / 4
    np.testing.assert_allclose(
        ars_update_direction(ARS_DELTAS, ARS_PLUS, ARS_MINUS, scale_by_return_std=False), [-4.0, 2.5], atol=1e-15
    )
    # top b = 2 (directions 3 and 1): (-6 * [2, -1] + 5 * [0, 1]) / 2 = [-6, 5.5]; returns used
    # {0, 6, 5, 0}: mean 2.75, variance 30.75 / 4
    sigma_r = np.sqrt(30.75 / 4)
    assert return_std(ARS_PLUS[[3, 1]], ARS_MINUS[[3, 1]]) == pytest.approx(sigma_r, abs=1e-15)
    np.testing.assert_allclose(
        ars_update_direction(ARS_DELTAS, ARS_PLUS, ARS_MINUS, n_top=2), np.array([-6.0, 5.5]) / sigma_r, atol=1e-14
    )


def test_ars_direction_is_2_nu_times_antithetic_least_squares_for_orthogonal_directions():
    rng = np.random.default_rng(5)
    p, nu = 6, 0.01
    orthogonal, _ = np.linalg.qr(rng.standard_normal((p, p)))
    deltas = np.sqrt(p) * orthogonal  # orthogonal rows with |delta|^2 = p, as Gaussian ones nearly are
    plus, minus = rng.standard_normal(p), rng.standard_normal(p)
    ls = antithetic_least_squares_gradient(nu * deltas, plus, minus)
    ars = ars_update_direction(deltas, plus, minus, scale_by_return_std=False)
    np.testing.assert_allclose(ars, 2 * nu * ls, atol=1e-12)
    np.testing.assert_allclose(
        ars_update_direction(deltas, plus, minus),
        2 * nu * antithetic_least_squares_gradient(nu * deltas, plus, minus, scale_by_return_std=True),
        atol=1e-12,
    )
    # b = 2 < p of them, minimum norm: ARS = 2 nu (p / b) g_LS
    ars_top = ars_update_direction(deltas, plus, minus, n_top=2, scale_by_return_std=False)
    ls_top = antithetic_least_squares_gradient(nu * deltas, plus, minus, n_top=2)
    np.testing.assert_allclose(ars_top, 2 * nu * (p / 2) * ls_top, atol=1e-12)


def test_ars_direction_is_zero_when_all_returns_are_equal():
    np.testing.assert_array_equal(ars_update_direction(ARS_DELTAS, np.ones(4), np.ones(4)), np.zeros(2))


# ------------------------------------------------------------------------------------ CEM

CEM_SAMPLES = np.array([[0.0, 0.0], [2.0, 4.0], [4.0, -2.0], [-2.0, 2.0]])
CEM_RETURNS = np.array([1.0, 5.0, 3.0, 0.0])


def test_cem_chapter_rule_averages_the_samples_that_beat_the_current_mean():
    # J(theta^k) = 2: samples 1 and 2 beat it -> mean of [2, 4] and [4, -2]
    new_mean, new_std = cem_improvement_update(CEM_SAMPLES, CEM_RETURNS, mean=[1.0, 1.0], return_at_mean=2.0, std=0.5)
    np.testing.assert_allclose(new_mean, [3.0, 1.0], atol=1e-15)
    np.testing.assert_array_equal(new_std, [0.5, 0.5])
    # strict inequality: J = 5 does not beat J(theta^k) = 5
    new_mean, _ = cem_improvement_update(CEM_SAMPLES, CEM_RETURNS, mean=[1.0, 1.0], return_at_mean=3.0, std=0.5)
    np.testing.assert_allclose(new_mean, [2.0, 4.0], atol=1e-15)


def test_cem_chapter_rule_keeps_the_mean_when_no_sample_improves():
    mean = np.array([1.0, 1.0])
    new_mean, new_std = cem_improvement_update(CEM_SAMPLES, CEM_RETURNS, mean=mean, return_at_mean=5.0, std=[0.1, 0.2])
    np.testing.assert_array_equal(new_mean, mean)
    np.testing.assert_array_equal(new_std, [0.1, 0.2])
    assert new_mean is not mean


def test_cem_elite_rule_hand_computed_mean_and_std_with_extra_noise():
    samples = np.array([[1.0, 2.0], [3.0, 0.0], [5.0, 4.0], [0.0, 0.0], [2.0, 2.0]])
    returns = np.array([0.1, 0.9, 0.5, 0.3, 0.7])
    # elite fraction 0.4 of 5 -> 2 elites: [3, 0] and [2, 2]: mean [2.5, 1], variance [0.25, 1]
    new_mean, new_std = cem_elite_update(samples, returns, elite_fraction=0.4)
    np.testing.assert_allclose(new_mean, [2.5, 1.0], atol=1e-15)
    np.testing.assert_allclose(new_std, [0.5, 1.0], atol=1e-15)
    # noisy CEM adds Z = 0.75 to the variance: std = sqrt([1.0, 1.75])
    _, noisy_std = cem_elite_update(samples, returns, elite_fraction=0.4, extra_noise=0.75)
    np.testing.assert_allclose(noisy_std, np.sqrt([1.0, 1.75]), atol=1e-15)


def test_cem_elite_count_rounds_down_robustly_and_breaks_ties_by_index():
    samples = np.arange(100.0)[:, None]
    new_mean, _ = cem_elite_update(samples, returns=np.arange(100.0), elite_fraction=0.29)
    assert new_mean[0] == pytest.approx(np.mean(np.arange(71, 100)), abs=1e-12)  # 29 elites, not 28
    tied = np.array([[0.0], [10.0], [20.0]])
    new_mean, _ = cem_elite_update(tied, returns=[1.0, 1.0, 1.0], elite_fraction=0.34)  # 1 elite: index 0
    assert new_mean[0] == 0.0


def test_extra_noise_schedules():
    assert extra_noise_schedule(0, initial=5.0, decay=0.1) == 5.0  # Szita & Lorincz: max(5 - t / 10, 0)
    assert extra_noise_schedule(10, initial=5.0, decay=0.1) == pytest.approx(4.0)
    assert extra_noise_schedule(60, initial=5.0, decay=0.1) == 0.0
    assert extra_noise_schedule(3, initial=1.0, decay=0.5, schedule="geometric") == pytest.approx(0.125)
    assert extra_noise_schedule(3, initial=1.0, decay=0.5, schedule="geometric", final=0.2) == 0.2
    assert extra_noise_schedule(7, initial=0.3, decay=0.0, schedule="constant") == 0.3
    with pytest.raises(ValueError, match="unknown schedule"):
        extra_noise_schedule(0, initial=1.0, decay=0.5, schedule="cosine")


# --------------------------------------------------------------------------------- errors


def test_bad_inputs_raise_clear_value_errors():
    xi = np.ones((3, 2))
    with pytest.raises(ValueError, match="m = 0"):
        least_squares_gradient(np.empty((0, 2)), np.empty(0), 0.0)
    with pytest.raises(ValueError, match="returns_perturbed must have length 3"):
        least_squares_gradient(xi, np.ones(2), 0.0)
    with pytest.raises(ValueError, match=r"returns_plus\[2\] = nan"):
        antithetic_least_squares_gradient(xi, [0.0, 1.0, np.nan], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"returns_minus\[0\] = inf"):
        ars_update_direction(xi, [0.0, 1.0, 2.0], [np.inf, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"returns\[1\] = nan"):
        cem_elite_update(xi, [0.0, np.nan, 1.0], elite_fraction=0.5)
    with pytest.raises(ValueError, match="return_at_mean must be finite"):
        cem_improvement_update(xi, [0.0, 1.0, 2.0], mean=[0.0, 0.0], return_at_mean=np.nan, std=1.0)
    with pytest.raises(ValueError, match="mean must have length 2"):
        cem_improvement_update(xi, [0.0, 1.0, 2.0], mean=[0.0, 0.0, 0.0], return_at_mean=0.0, std=1.0)
    with pytest.raises(ValueError, match="n_top must be an integer in"):
        select_top_directions([0.0, 1.0], [0.0, 1.0], 3)
    with pytest.raises(ValueError, match="elite_fraction"):
        cem_elite_update(xi, [0.0, 1.0, 2.0], elite_fraction=0.0)
    with pytest.raises(ValueError, match="eps"):
        coordinate_perturbations([0.0, 1.0], eps=0.0)
    with pytest.raises(ValueError, match="index"):
        noise_vector(0, -1, 3)
