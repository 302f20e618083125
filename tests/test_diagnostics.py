"""pg_ext.diagnostics: gradient quality (arXiv 1811.02553's cosines) for the chapter's estimators.

Exact checks first (the cosine statistics on hand-made arrays, the LQR simulator against
``DEAN.simulate``, common random numbers, seeding, shapes, errors), then statistical checks
on the oracle ``lqr/dean``: the unbiased methods' cosine to the exact gradient rises with the
number of samples, and the optimal baseline's relative variance is no larger than the mean
baseline's. Statistical checks use fixed seeds and margins of several standard errors
(measured over other seeds too), and shortened episodes where that keeps them fast.
"""

import dataclasses
import math

import numpy as np
import pytest
import torch

from pg_ext import diagnostics as dg
from pg_ext.diagnostics.gradients import TrueGradient
from pg_ext.envs import DEAN, make_gym_env

torch.set_num_threads(1)

K_HALF = 0.5 * DEAN.optimal_gain()


# --------------------------------------------------------------------------- the statistics


def test_pairwise_cosine_matches_its_definition_on_a_hand_made_array():
    E = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, 3.0]])
    # pairs: (e1, e2) orthogonal: 0; (e1, [1, 1]) and (e2, [1, 1]): 1 / sqrt(2)
    assert dg.pairwise_cosine(E) == pytest.approx((0.0 + 2 / math.sqrt(2)) / 3, abs=1e-12)
    # the definition, literally: mean over r < s of <g_r, g_s> / (|g_r| |g_s|)
    rng = np.random.default_rng(0)
    G = rng.standard_normal((7, 5))
    pairs = [G[r] @ G[s] / (np.linalg.norm(G[r]) * np.linalg.norm(G[s])) for r in range(7) for s in range(r + 1, 7)]
    assert dg.pairwise_cosine(G) == pytest.approx(np.mean(pairs), abs=1e-12)
    assert dg.pairwise_cosine(G * rng.uniform(0.1, 10, (7, 1))) == pytest.approx(np.mean(pairs), abs=1e-12)


def test_pairwise_cosine_stays_in_minus_one_one():
    assert dg.pairwise_cosine(np.array([[1.0, 2.0], [-1.0, -2.0]])) == pytest.approx(-1.0)
    assert dg.pairwise_cosine(np.array([[1.0, 2.0], [2.0, 4.0], [0.5, 1.0]])) == pytest.approx(1.0)
    rng = np.random.default_rng(1)
    for _ in range(50):
        G = rng.standard_normal((rng.integers(2, 6), rng.integers(1, 4))) * 10.0 ** rng.uniform(-8, 8)
        assert -1.0 <= dg.pairwise_cosine(G) <= 1.0
        assert np.all(np.abs(dg.cosine_to(G, rng.standard_normal(G.shape[1]))) <= 1.0)
    # nearly parallel rows do not round past 1
    G = np.ones((4, 3)) + 1e-17
    assert dg.pairwise_cosine(G) <= 1.0


def test_cosine_errors_and_basics():
    assert dg.cosine_similarity([1.0, 0.0], [0.0, 3.0]) == 0.0
    assert dg.cosine_similarity([2.0, 2.0], [1.0, 1.0]) == pytest.approx(1.0)
    assert np.allclose(dg.cosine_to(np.array([[1.0, 0.0], [-1.0, 0.0]]), [2.0, 0.0]), [1.0, -1.0])
    with pytest.raises(ValueError, match="zero"):
        dg.pairwise_cosine(np.array([[1.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="at least 2"):
        dg.pairwise_cosine(np.array([[1.0, 0.0]]))
    with pytest.raises(ValueError, match="zero"):
        dg.cosine_similarity([0.0, 0.0], [1.0, 0.0])


def test_quality_row_statistics():
    g = np.array([3.0, 4.0])
    E = np.array([[3.0, 4.0], [4.0, 3.0], [3.0, 5.0], [2.0, 4.0]])
    row = dg.quality_row("x", 100, E, TrueGradient(g, np.zeros(2), True, "exact", 0))
    assert row.cos_true == pytest.approx(np.mean([dg.cosine_similarity(e, g) for e in E]))
    assert row.cos_pair == pytest.approx(dg.pairwise_cosine(E))
    assert row.rel_var == pytest.approx(E.var(0, ddof=1).sum() / 25.0)
    assert row.bias == pytest.approx(np.linalg.norm(E.mean(0) - g) / 5.0)
    assert row.bias_se == pytest.approx(math.sqrt(E.var(0, ddof=1).sum() / 4) / 5.0)
    assert row.cos_pair_ci > 0 and row.rel_var_ci > 0


# --------------------------------------------------------------------------- simulators and seeding


def test_lqr_simulator_reproduces_dean_simulate_and_takes_many_gains():
    sim = dg.LQRSimulator(DEAN, 0.3)
    mine = sim.rollouts(K_HALF, sim.draw(6, np.random.default_rng(3)), record=True)
    ref = DEAN.simulate(K_HALF, 0.3, 6, np.random.default_rng(3))
    for key in ("obs", "actions", "rewards", "next_obs"):
        np.testing.assert_allclose(mine[key], ref[key], rtol=0, atol=1e-12)
    np.testing.assert_allclose(mine["returns"], ref["rewards"].sum(1), rtol=1e-12)
    # one gain per episode; the same noise item gives the same episode (common random numbers)
    noise = sim.draw(2, np.random.default_rng(4))
    gains = np.stack([K_HALF, K_HALF + 0.01, K_HALF])
    out = sim.rollouts(gains, noise.take([0, 0, 0]))["returns"]
    assert out[0] == out[2] != out[1]
    alone = sim.rollouts(K_HALF + 0.01, noise.take([0]))["returns"]
    assert alone[0] == pytest.approx(out[1], rel=1e-12)


def test_gym_simulator_common_random_numbers_and_fixed_length():
    sim = dg.GymSimulator([make_gym_env("mujoco/Swimmer-v5") for _ in range(2)], sigma=0.3, horizon=15, task="swimmer")
    K = np.random.default_rng(0).normal(0, 0.1, (2, 8))
    out = sim.rollouts(np.stack([K, K, K + 0.05]), np.array([11, 11, 11]), record=True)
    assert out["obs"].shape == (3, 15, 8) and out["actions"].shape == (3, 15, 2)
    assert out["returns"][0] == out["returns"][1] != out["returns"][2]
    np.testing.assert_allclose(out["rewards"].sum(1), out["returns"])
    np.testing.assert_array_equal(out["next_obs"][:, :-1], out["obs"][:, 1:])
    # a different seed: a different initial state and action noise
    other = sim.rollouts(K, np.array([12]), record=True)
    assert not np.allclose(other["obs"][0, 0], out["obs"][0, 0])
    sim.close()


def test_gym_simulator_refuses_an_episode_that_terminates():
    sim = dg.GymSimulator([make_gym_env("mujoco/Hopper-v5")], sigma=1.0, horizon=1000, task="mujoco/Hopper-v5")
    with pytest.raises(ValueError, match=r"mujoco/Hopper-v5: the episode with seed 5 ended at step \d+ of 1000"):
        sim.rollouts(np.zeros((3, 11)), np.array([5]))
    sim.close()


def test_estimates_shape_seeding_and_pairing():
    G = dg.estimate_gradients("pg-optimal", "lqr/dean", K_HALF, n_samples=400, repeats=3, seed=7, horizon=20)
    assert G.shape == (3, 9) and np.isfinite(G).all()
    np.testing.assert_array_equal(G, dg.estimate_gradients("pg-optimal", "lqr/dean", K_HALF.ravel(), 400, 3, seed=7,
                                                        horizon=20))
    assert not np.allclose(G, dg.estimate_gradients("pg-optimal", "lqr/dean", K_HALF, 400, 3, seed=8, horizon=20))
    assert not np.allclose(G[0], G[1])  # repeats are independent draws
    # all methods at once give exactly what separate calls give (the likelihood-ratio ones share batches)
    methods = [*list(dg.METHODS), "pg-value-exact"]
    together = dg.estimate_gradients_paired(methods, "lqr/dean", K_HALF, 720, 2, seed=1, horizon=20)
    for m in methods:
        alone = dg.estimate_gradients(m, "lqr/dean", K_HALF, 720, 2, seed=1, horizon=20)
        np.testing.assert_array_equal(together[m], alone)
        assert together[m].shape == (2, 9) and np.isfinite(together[m]).all()


def test_estimates_on_a_gym_task():
    theta = np.random.default_rng(0).normal(0, 0.1, 16)
    est = dg.estimate_gradients_paired(["fd", "pg-mean", "qvac"], "mujoco/Swimmer-v5", theta, n_samples=320, repeats=2,
                                    horizon=10, n_envs=4)
    assert all(e.shape == (2, 16) and np.isfinite(e).all() for e in est.values())


def test_true_gradient():
    t = dg.true_gradient("lqr/dean", K_HALF)
    assert t.exact and t.relative_error == 0.0 and t.cosine_ceiling == 1.0
    np.testing.assert_allclose(t.grad, DEAN.exact_gradient(K_HALF, 0.3).ravel())
    short = dg.true_gradient("lqr/dean", K_HALF, horizon=20, sigma=0.5)
    np.testing.assert_allclose(short.grad, dataclasses.replace(DEAN, horizon=20).exact_gradient(K_HALF, 0.5).ravel())
    theta = np.random.default_rng(0).normal(0, 0.1, 16)
    s = dg.true_gradient("mujoco/Swimmer-v5", theta, n_samples=40, repeats=3, horizon=10, n_envs=4)
    assert not s.exact and s.grad.shape == (16,) and (s.se > 0).all() and s.n_samples == 120
    assert s.relative_error > 0 and 0 < s.cosine_ceiling < 1


def test_errors_are_clear():
    with pytest.raises(ValueError, match=r"unknown method 'pg-magic'; known: .*'qvac'"):
        dg.estimate_gradients("pg-magic", "lqr/dean", K_HALF, 1000, 1)
    with pytest.raises(ValueError, match="'fd' needs at least 1800 env steps"):
        dg.estimate_gradients("fd", "lqr/dean", K_HALF, 1000, 1)
    with pytest.raises(ValueError, match=r"shape \(act_dim, obs_dim\) = \(3, 3\)"):
        dg.estimate_gradients("pg-none", "lqr/dean", np.zeros(4), 1000, 1)
    with pytest.raises(ValueError, match="needs the LQR oracle"):
        dg.estimate_gradients("pg-value-exact", "mujoco/Swimmer-v5", np.zeros(16), 100, 1, horizon=10, n_envs=1)
    with pytest.raises(ValueError, match="unknown task id"):
        dg.estimate_gradients("pg-none", "lqr/nope", K_HALF, 1000, 1)
    with pytest.raises(ValueError, match="unknown setting"):
        dg.gradient_setting("lqr/dean", sigmaa=1.0)
    with pytest.raises(ValueError, match="horizon must be in"):
        dg.gradient_setting("lqr/dean", horizon=101)
    assert dg.min_samples("fd", 9, 100) == 1800 and dg.min_samples("lsrs", 9, 100) == 200


# --------------------------------------------------------------------------- statistical checks on lqr/dean


def test_unbiased_methods_cosine_to_the_exact_gradient_rises_with_samples():
    """20-step episodes (the same LQR, a shorter return) keep this fast; from 720 to 184,320 steps
    per estimate the mean cosine rises by > 4 standard errors for every method (seeds 0-3)."""
    methods = list(dg.UNBIASED_METHODS) + list(dg.SEARCH_METHODS)
    lo, hi = 720, 720 * 256
    q = dg.gradient_quality("lqr/dean", K_HALF, methods, sample_counts=[lo, hi], repeats=12, seed=0, horizon=20)
    assert not q.skipped
    for m in methods:
        a, b = q.row(m, lo), q.row(m, hi)
        se = math.hypot(a.cos_true_ci, b.cos_true_ci) / 1.96
        assert b.cos_true - a.cos_true > 3 * se, (m, a.cos_true, b.cos_true, se)
        assert b.cos_true > 0.5 and b.cos_pair > a.cos_pair, m
        # unbiased: the mean estimate is within the noise of the exact gradient
        assert b.bias < 3.5 * b.bias_se, (m, b.bias, b.bias_se)


def test_optimal_baseline_relative_variance_is_no_larger_than_the_mean_baselines():
    """Paired: both baselines on the same batches (full 100-step episodes); ratio 0.75-0.85 over
    seeds 0-3 at 144 trajectories per estimate."""
    q = dg.gradient_quality("lqr/dean", K_HALF, ["pg-mean", "pg-optimal", "pg-none"], sample_counts=[14400],
                         repeats=32, seed=0)
    opt, mean, none = (q.row(m, 14400) for m in ("pg-optimal", "pg-mean", "pg-none"))
    assert opt.rel_var <= mean.rel_var < none.rel_var


def test_gradient_quality_table_plot_and_skips(tmp_path):
    q = dg.gradient_quality("lqr/dean", K_HALF, ["fd", "pg-mean", "qvac"], sample_counts=[200, 340, 720], repeats=3,
                         horizon=20, keep_estimates=True)
    assert ("fd", 200) in q.skipped and ("fd", 340) in q.skipped and ("fd", 720) not in q.skipped
    assert [(r.method, r.n_samples) for r in q.rows] == [("fd", 720), ("pg-mean", 200), ("pg-mean", 340),
                                                         ("pg-mean", 720), ("qvac", 200), ("qvac", 340), ("qvac", 720)]
    assert q.estimates[("qvac", 340)].shape == (3, 9)
    for r in q.rows:
        assert -1 <= r.cos_true <= 1 and -1 <= r.cos_pair <= 1 and r.rel_var > 0 and r.bias >= 0
    table = dg.format_quality_table(q)
    assert "qvac" in table and "pairwise cos" in table and len(table.splitlines()) == 2 + 7 + 2
    path = tmp_path / "q.png"
    dg.plot_gradient_quality(q, path)
    assert path.stat().st_size > 10_000


def test_ars_checkpoint_runs():
    theta, log = dg.ars_checkpoint("mujoco/Swimmer-v5", 2)
    assert theta.shape == (16,) and np.isfinite(theta).all() and len(log) == 2
    assert log[-1]["timesteps"] == 2000 and np.linalg.norm(theta) > 0
