"""The LQR oracle of ``lqr/dean``: exact return, exact gradient, Riccati gain, Q-function."""

import numpy as np
import pytest

from pg_ext.envs import DEAN, make_gym_env

K_HALF = 0.5 * DEAN.optimal_gain()  # a stabilising gain that is not optimal
SIGMA = 0.3


def test_exact_gradient_matches_central_differences_of_exact_return():
    grad = DEAN.exact_gradient(K_HALF, SIGMA)
    fd = np.zeros_like(K_HALF)
    h = 1e-5
    for i in range(3):
        for j in range(3):
            e = np.zeros_like(K_HALF)
            e[i, j] = h
            fd[i, j] = (DEAN.exact_return(K_HALF + e, SIGMA) - DEAN.exact_return(K_HALF - e, SIGMA)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(grad).max())


def test_riccati_gain_is_near_the_best_stationary_gain_for_the_horizon():
    """K* (infinite horizon) is within 3% of the best constant gain for 100 steps.

    The best constant gain is found by L-BFGS on the exact return with the exact gradient,
    so this also checks that gradient and return agree along a whole descent path.
    """
    from scipy.optimize import minimize

    def cost_and_grad(k):
        K = k.reshape(3, 3)
        return -DEAN.exact_return(K, 0.0), -DEAN.exact_gradient(K, 0.0).ravel()

    best = minimize(cost_and_grad, DEAN.optimal_gain().ravel(), jac=True, method="L-BFGS-B")
    assert best.success
    riccati_cost = -DEAN.exact_return(DEAN.optimal_gain(), 0.0)
    assert best.fun <= riccati_cost  # a finite horizon can only be served better
    assert riccati_cost < 1.03 * best.fun
    # the gradient vanishes there, against 33 at K* and 151 at K*/2
    assert np.linalg.norm(cost_and_grad(best.x)[1]) < 1e-2


def test_optimal_gain_solves_the_riccati_equation():
    import scipy.linalg

    P = scipy.linalg.solve_discrete_are(DEAN.A, DEAN.B, DEAN.Q, DEAN.R)
    K = DEAN.optimal_gain()
    M = DEAN.A + DEAN.B @ K
    # closed-loop Lyapunov identity P = Q + K'RK + M'PM holds at the Riccati solution
    np.testing.assert_allclose(P, DEAN.Q + K.T @ DEAN.R @ K + M.T @ P @ M, rtol=1e-9, atol=1e-12)


def test_env_returns_match_exact_return():
    """Mean of 400 env rollouts within 4 standard errors of J(K, sigma)."""
    env = make_gym_env("lqr/dean", seed=0)
    rng = np.random.default_rng(1)
    returns = []
    for _ in range(400):
        obs, _ = env.reset()
        total, done = 0.0, False
        while not done:
            action = K_HALF @ obs + SIGMA * rng.standard_normal(3)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += reward
            done = terminated or truncated
        returns.append(total)
    returns = np.array(returns)
    stderr = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - DEAN.exact_return(K_HALF, SIGMA)) < 4 * stderr


def test_vectorised_simulation_matches_exact_return():
    returns = DEAN.simulate(K_HALF, SIGMA, 20000, np.random.default_rng(2))["rewards"].sum(axis=1)
    stderr = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - DEAN.exact_return(K_HALF, SIGMA)) < 4 * stderr


def test_discounted_q_function_satisfies_bellman_equation():
    """q(x, u) = r(x, u) + gamma E[v(x')] and v(x) = E_u[q(x, u)] (8.13, 8.15), exactly."""
    gamma = 0.9
    H, h = DEAN.discounted_q_function(K_HALF, SIGMA, gamma)
    P, c = DEAN.discounted_value_function(K_HALF, SIGMA, gamma)
    rng = np.random.default_rng(3)
    x, u = rng.standard_normal(3), rng.standard_normal(3)
    xu = np.concatenate([x, u])
    q = xu @ H @ xu + h
    mean_next = DEAN.A @ x + DEAN.B @ u
    expected_next_value = -(mean_next @ P @ mean_next + DEAN.noise_std**2 * np.trace(P) + c)
    reward = -(x @ DEAN.Q @ x + u @ DEAN.R @ u)
    assert q == pytest.approx(reward + gamma * expected_next_value, rel=1e-10)
    # E_u[q(x, u)] with u ~ N(Kx, sigma^2 I): quadratic mean plus the trace of the noise
    mu = K_HALF @ x
    xm = np.concatenate([x, mu])
    expected_q = xm @ H @ xm + h + SIGMA**2 * np.trace(H[3:, 3:])
    assert expected_q == pytest.approx(-(x @ P @ x + c), rel=1e-10)


def test_finite_horizon_value_averages_to_the_exact_return():
    P, c = DEAN.finite_horizon_value_function(K_HALF, SIGMA)
    assert P.shape == (100, 3, 3) and c.shape == (100,)
    # E_{x0 ~ N(0, I)}[v_0(x0)] = -(tr P_0 + c_0) = J(K, sigma)
    assert -(np.trace(P[0]) + c[0]) == pytest.approx(DEAN.exact_return(K_HALF, SIGMA), rel=1e-12)
    # v_k(x) = E[r(x, u)] + E[v_{k+1}(x')] at a fixed state, with the one-step expectations exact
    x = np.array([0.3, -1.0, 2.0])
    k = 40
    M = DEAN.A + DEAN.B @ K_HALF
    expected_reward = -(x @ (DEAN.Q + K_HALF.T @ DEAN.R @ K_HALF) @ x + SIGMA**2 * np.trace(DEAN.R))
    W = SIGMA**2 * DEAN.B @ DEAN.B.T + DEAN.noise_std**2 * np.eye(3)
    mean_next = M @ x
    expected_next = -(mean_next @ P[k + 1] @ mean_next + np.trace(P[k + 1] @ W) + c[k + 1])
    assert -(x @ P[k] @ x + c[k]) == pytest.approx(expected_reward + expected_next, rel=1e-12)


def test_bad_gain_shape_and_unstable_discounting_raise():
    with pytest.raises(ValueError, match=r"shape \(action_dim, state_dim\) = \(3, 3\)"):
        DEAN.exact_return(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="unstable"):
        DEAN.discounted_value_function(5 * np.eye(3), 0.1, 0.99)
    with pytest.raises(ValueError, match="gamma"):
        DEAN.discounted_value_function(K_HALF, 0.1, 1.0)


def test_env_exposes_the_oracle():
    env = make_gym_env("lqr/dean").unwrapped
    np.testing.assert_array_equal(env.optimal_gain(), DEAN.optimal_gain())
    assert env.exact_return(K_HALF, SIGMA) == DEAN.exact_return(K_HALF, SIGMA)
    np.testing.assert_array_equal(env.exact_gradient(K_HALF, SIGMA), DEAN.exact_gradient(K_HALF, SIGMA))
    np.testing.assert_array_equal(env.finite_horizon_value_function(K_HALF, SIGMA)[1],
                                  DEAN.finite_horizon_value_function(K_HALF, SIGMA)[1])
