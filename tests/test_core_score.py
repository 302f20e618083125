"""pg_ext.core.score: score functions (8.9), likelihood-ratio estimators (8.8, 8.11) and baselines.

Exact checks against closed forms and loop references, then statistical checks on the LQR
oracle ``lqr/dean``: every unbiased estimator's mean over many independent estimates
matches ``DEAN.exact_gradient`` within 5 standard errors per coordinate (computed from the
estimates' own spread), and the variance orders none > mean >= optimal hold within a
paired-bootstrap tolerance.
"""

import numpy as np
import pytest
import torch

from pg_ext.core.score import (
    BASELINES,
    LinearGaussianPolicy,
    ParamLayout,
    TrajectoryBatch,
    make_log_prob_fn,
    mean_baseline_weights,
    optimal_baseline,
    optimal_baseline_leave_one_out,
    policy_gradient,
    policy_parameters,
    scores_and_weighted_scores,
    set_ascent_grad,
    step_weights,
    trajectory_scores,
    weighted_trajectory_scores,
)
from pg_ext.envs.lqr import DEAN

torch.set_num_threads(1)
F64 = torch.float64


def _random_linear_case(n=5, T=7, d=3, m=2, sigma=0.7, seed=0, **kw):
    g = torch.Generator().manual_seed(seed)
    K = torch.randn(m, d, generator=g, dtype=F64)
    pol = LinearGaussianPolicy(d, m, sigma, gain=K, dtype=F64, **kw)
    obs = torch.randn(n, T, d, generator=g, dtype=F64)
    with torch.no_grad():
        actions = pol(obs).sample()
    rewards = torch.randn(n, T, generator=g, dtype=F64)
    return pol, obs, actions, rewards


def _loop_reference(pol, obs, actions, weights):
    """Python loop over trajectories with plain autograd: sum_k w_k grad log pi(u_k|x_k)."""
    out = []
    for j in range(obs.shape[0]):
        pol.zero_grad()
        (pol(obs[j]).log_prob(actions[j]) * weights[j]).sum().backward()
        out.append(torch.cat([p.grad.reshape(-1).clone() for p in pol.parameters() if p.requires_grad]))
    return torch.stack(out)


# --------------------------------------------------------------------------- exact checks


def test_trajectory_score_matches_closed_form_and_loop():
    """g(tau) = sum_k (u_k - K x_k) x_k^T / s^2 for N(Kx, s^2 I), (8.9); and a loop reference."""
    pol, obs, actions, _ = _random_linear_case(sigma=0.7)
    params = policy_parameters(pol)
    S = trajectory_scores(make_log_prob_fn(pol), params, obs, actions)
    K = pol.K.detach()
    closed = torch.einsum("ntm,ntd->nmd", actions - obs @ K.T, obs) / 0.7**2
    assert S.shape == (5, 6)
    torch.testing.assert_close(S, closed.reshape(5, -1), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(S, _loop_reference(pol, obs, actions, torch.ones(5, 7, dtype=F64)),
                               rtol=1e-12, atol=1e-12)


def test_trajectory_score_learned_std_and_bias_closed_form():
    """With learned log-std and bias: d/dc = sum (u - mu)/s^2, d/dlog s = sum ((u - mu)^2/s^2 - 1)."""
    pol, obs, actions, _ = _random_linear_case(sigma=0.5, learn_std=True, bias=True)
    with torch.no_grad():
        pol.bias.copy_(torch.tensor([0.3, -0.2], dtype=F64))
        pol.log_std.copy_(torch.log(torch.tensor([0.5, 0.9], dtype=F64)))
        actions = pol(obs).sample()
    params = policy_parameters(pol)
    assert list(params) == ["K", "bias", "log_std"]
    S = ParamLayout.of(params).unflatten(trajectory_scores(make_log_prob_fn(pol), params, obs, actions))
    s2 = torch.tensor([0.5, 0.9], dtype=F64) ** 2
    resid = actions - (obs @ pol.K.detach().T + pol.bias.detach())
    torch.testing.assert_close(S["K"], torch.einsum("ntm,ntd->nmd", resid / s2, obs), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(S["bias"], (resid / s2).sum(1), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(S["log_std"], (resid**2 / s2 - 1).sum(1), rtol=1e-12, atol=1e-12)


class _MLPGaussian(torch.nn.Module):
    """A diagonal Gaussian: an MLP mean (a plain nn.Sequential) and a learned state-independent log-std."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 8), torch.nn.Tanh(),
                                       torch.nn.Linear(8, 2))
        self.log_std = torch.nn.Parameter(torch.zeros(2))

    def forward(self, obs):
        mean = self.net(obs)
        return torch.distributions.Independent(torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean)), 1)


def test_weighted_and_paired_scores_match_loop():
    """sum_k w_k grad log pi (reward-to-go summand) from vmap, the 2-cotangent pair and a loop
    reference all agree (MLP policy: the generic path)."""
    torch.manual_seed(0)
    pol = _MLPGaussian().double()
    obs = torch.randn(3, 6, 4, dtype=F64)
    with torch.no_grad():
        actions = pol(obs).sample()
    w = torch.randn(3, 6, dtype=F64)
    lp, params = make_log_prob_fn(pol), policy_parameters(pol)
    layout = ParamLayout.of(params)
    H = weighted_trajectory_scores(lp, params, obs, actions, w)
    ref = _loop_reference(pol, obs, actions, w)
    torch.testing.assert_close(H, ref, rtol=1e-10, atol=1e-10)
    S2, H2 = scores_and_weighted_scores(lp, params, obs, actions, w)
    torch.testing.assert_close(H2, ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(S2, trajectory_scores(lp, params, obs, actions), rtol=1e-10, atol=1e-10)
    assert H.shape == (3, layout.size)


def test_mask_drops_padding_even_if_it_holds_nan():
    pol, obs, actions, rewards = _random_linear_case(n=3, T=6)
    lengths = [6, 4, 2]
    mask = torch.zeros(3, 6, dtype=F64)
    for j, L in enumerate(lengths):
        mask[j, :L] = 1
    bad_obs, bad_act = obs.clone(), actions.clone()
    bad_obs[mask == 0] = float("nan")
    bad_act[mask == 0] = float("nan")
    rewards = rewards.masked_fill(mask == 0, float("inf"))
    batch = TrajectoryBatch(bad_obs, bad_act, rewards, mask=mask, dtype=F64)
    lp, params = make_log_prob_fn(pol), policy_parameters(pol)
    S = trajectory_scores(lp, params, batch.obs, batch.actions, batch.mask)
    for j, L in enumerate(lengths):
        ref = trajectory_scores(lp, params, obs[j:j + 1, :L], actions[j:j + 1, :L])
        torch.testing.assert_close(S[j:j + 1], ref, rtol=1e-12, atol=1e-12)
    for baseline in ("none", "mean", "optimal"):
        pg = policy_gradient(lp, params, batch, baseline=baseline, form="reward_to_go")
        assert torch.isfinite(pg.grad).all()


def test_estimators_match_hand_formulas():
    """Each baseline's estimate equals its formula written out by hand, and the surrogate
    (single backward) path equals the per-trajectory path."""
    pol, obs, actions, rewards = _random_linear_case(n=6, T=5)
    lp, params = make_log_prob_fn(pol), policy_parameters(pol)
    batch = TrajectoryBatch(obs, actions, rewards, dtype=F64)
    S = trajectory_scores(lp, params, obs, actions)
    R = rewards.sum(1)
    n = 6
    G = torch.flip(torch.cumsum(torch.flip(rewards, [1]), 1), [1])
    hand = {
        ("none", "whole"): (R[:, None] * S).mean(0),
        ("mean", "whole"): ((R - R.mean())[:, None] * S).mean(0),
        ("none", "reward_to_go"): _loop_reference(pol, obs, actions, G).mean(0),
        ("mean", "reward_to_go"): _loop_reference(pol, obs, actions, G - G.mean(0, keepdim=True)).mean(0),
    }
    b = (S**2 * R[:, None]).sum(0) / (S**2).sum(0)  # the chapter's E[g_i^2 R] / E[g_i^2]
    hand[("optimal", "whole")] = ((R[:, None] - b) * S).mean(0)
    for (baseline, form), expected in hand.items():
        pg = policy_gradient(lp, params, batch, baseline=baseline, form=form)
        torch.testing.assert_close(pg.grad, expected, rtol=1e-10, atol=1e-10)
        pt = policy_gradient(lp, params, batch, baseline=baseline, form=form, per_trajectory=True)
        assert pt.per_trajectory.shape == (n, 6)
        torch.testing.assert_close(pt.grad, expected, rtol=1e-10, atol=1e-10)
    # leave-one-out optimal: b for trajectory j from the other trajectories, by a loop
    loo = torch.stack([((S**2 * R[:, None]).sum(0) - S[j] ** 2 * R[j]) / ((S**2).sum(0) - S[j] ** 2)
                       for j in range(n)])
    pg = policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="leave_one_out")
    torch.testing.assert_close(pg.grad, ((R[:, None] - loo) * S).mean(0), rtol=1e-10, atol=1e-10)
    # the batch mean baseline is exactly (n-1)/n times the leave-one-out one
    m_b = policy_gradient(lp, params, batch, baseline="mean").grad
    m_l = policy_gradient(lp, params, batch, baseline="mean", mean_estimate="leave_one_out").grad
    torch.testing.assert_close(m_b, (n - 1) / n * m_l, rtol=1e-10, atol=1e-10)
    # independent: b from the reference batch only
    _, obs2, act2, rew2 = _random_linear_case(n=4, T=5, seed=1)
    ref = TrajectoryBatch(obs2, act2, rew2, dtype=F64)
    S_ref, R_ref = trajectory_scores(lp, params, obs2, act2), rew2.sum(1)
    b_ind = (S_ref**2 * R_ref[:, None]).sum(0) / (S_ref**2).sum(0)
    pg = policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="independent", reference=ref)
    torch.testing.assert_close(pg.grad, ((R[:, None] - b_ind) * S).mean(0), rtol=1e-10, atol=1e-10)
    pg = policy_gradient(lp, params, batch, baseline="mean", mean_estimate="independent", reference=ref)
    torch.testing.assert_close(pg.grad, ((R - R_ref.mean())[:, None] * S).mean(0), rtol=1e-10, atol=1e-10)


def test_step_weights_discounting():
    """whole: R = sum_k g^k r_k on every step; reward-to-go: g^k sum_{l>=k} g^(l-k) r_l (the g^k of
    d^theta in (8.11)), or without the g^k when state_discount=False."""
    _, obs, actions, rewards = _random_linear_case(n=2, T=4)
    batch = TrajectoryBatch(obs, actions, rewards, dtype=F64)
    g = 0.9
    R = sum(g**k * rewards[:, k] for k in range(4))
    torch.testing.assert_close(step_weights(batch, "whole", g), R[:, None].expand(2, 4))
    G = torch.stack([sum(g ** (t - k) * rewards[:, t] for t in range(k, 4)) for k in range(4)], 1)
    torch.testing.assert_close(step_weights(batch, "reward_to_go", g, state_discount=False), G)
    torch.testing.assert_close(step_weights(batch, "reward_to_go", g), G * g ** torch.arange(4, dtype=F64))


def test_reward_to_go_optimal_baseline_is_the_variance_minimising_constant():
    """RTG form: b_i = sum_j h_ji g_ji / sum_j g_ji^2 minimises the batch's sum_j (h_ji - b g_ji)^2; by
    default h is weighted by the reward-to-go less its per-step batch mean (the offset), else by the
    reward-to-go itself (``optimal_offset="none"``)."""
    pol, obs, actions, rewards = _random_linear_case(n=8, T=6, seed=3)
    lp, params = make_log_prob_fn(pol), policy_parameters(pol)
    batch = TrajectoryBatch(obs, actions, rewards, dtype=F64)
    G = step_weights(batch, "reward_to_go")
    for offset, weights in (("none", G), ("mean", G - G.mean(0, keepdim=True))):
        pg = policy_gradient(lp, params, batch, baseline="optimal", form="reward_to_go", per_trajectory=True,
                             optimal_offset=offset)
        S, H = scores_and_weighted_scores(lp, params, obs, actions, weights)
        b = pg.baseline
        torch.testing.assert_close(b, (H * S).sum(0) / (S * S).sum(0))
        torch.testing.assert_close(pg.grad, (H - b * S).mean(0))
        for delta in (-1e-3, 1e-3):  # second moment is minimal at b, coordinate-wise
            assert ((H - (b + delta) * S) ** 2).sum(0).ge(((H - b * S) ** 2).sum(0)).all()
    # on top of a state baseline: the same constant fitted to the weights G_k - v(x_k)
    v = torch.randn(8, 6, dtype=F64)
    with_values = TrajectoryBatch(obs, actions, rewards, values=v, dtype=F64)
    pg = policy_gradient(lp, params, with_values, baseline="optimal", form="reward_to_go")
    S, Hv = scores_and_weighted_scores(lp, params, obs, actions, step_weights(batch, "reward_to_go") - v)
    torch.testing.assert_close(pg.grad, (Hv - optimal_baseline(Hv, S) * S).mean(0))


def test_set_ascent_grad_makes_a_torch_optimizer_climb():
    pol, obs, actions, rewards = _random_linear_case(learn_std=True)
    lp = make_log_prob_fn(pol)
    pg = policy_gradient(lp, policy_parameters(pol), TrajectoryBatch(obs, actions, rewards, dtype=F64))
    named = pg.as_dict()
    assert named["K"].shape == (2, 3) and named["log_std"].shape == (2,)
    before = torch.cat([p.detach().reshape(-1).clone() for p in pol.parameters()])
    opt = torch.optim.SGD(pol.parameters(), lr=0.1)
    set_ascent_grad(pol, pg)
    opt.step()
    after = torch.cat([p.detach().reshape(-1) for p in pol.parameters()])
    torch.testing.assert_close(after - before, 0.1 * pg.grad)
    set_ascent_grad(pol, named)  # the dict form works too
    torch.testing.assert_close(pol.K.grad, -named["K"])
    with pytest.raises(ValueError, match="shape"):
        set_ascent_grad(pol, pg.grad[:-1])


def test_bad_input_raises_clear_errors():
    pol, obs, actions, rewards = _random_linear_case(n=4, T=5)
    lp, params = make_log_prob_fn(pol), policy_parameters(pol)
    with pytest.raises(ValueError, match="actions must have shape"):
        TrajectoryBatch(obs, actions[:, :4], rewards)
    with pytest.raises(ValueError, match="rewards must have shape"):
        TrajectoryBatch(obs, actions, rewards[:3])
    bad = rewards.clone()
    bad[2, 3] = float("nan")
    with pytest.raises(ValueError, match="trajectory 2 at step 3"):
        TrajectoryBatch(obs, actions, bad)
    batch = TrajectoryBatch(obs, actions, rewards, dtype=F64)
    with pytest.raises(ValueError, match=r"unknown baseline 'avg'.*'none', 'mean', 'optimal', 'value'"):
        policy_gradient(lp, params, batch, baseline="avg")
    with pytest.raises(ValueError, match="unknown form"):
        policy_gradient(lp, params, batch, form="gae")
    with pytest.raises(ValueError, match="unknown optimal_estimate"):
        policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="jackknife")
    with pytest.raises(ValueError, match=r"needs batch.values"):
        policy_gradient(lp, params, batch, baseline="value", form="reward_to_go")
    with_values = TrajectoryBatch(obs, actions, rewards, values=torch.zeros_like(rewards), dtype=F64)
    with pytest.raises(ValueError, match="form='reward_to_go'"):
        policy_gradient(lp, params, with_values, baseline="value")
    with pytest.raises(ValueError, match="does not use it"):
        policy_gradient(lp, params, with_values, baseline="mean", form="reward_to_go")
    with pytest.raises(ValueError, match=r"reference.values"):
        policy_gradient(lp, params, with_values, baseline="optimal", form="reward_to_go",
                        optimal_estimate="independent", reference=batch)
    with pytest.raises(ValueError, match="reference"):
        policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="independent")
    huge = torch.full_like(rewards, 1e308, dtype=F64)
    with pytest.raises(ValueError, match="non-finite return in trajectory 0"):
        policy_gradient(lp, params, TrajectoryBatch(obs, actions, huge, dtype=F64))
    assert BASELINES == ("none", "mean", "optimal", "value")


# --------------------------------------------------------------------------- statistics on lqr/dean

SIGMA = 0.5  # score variance scales as 1/sigma^2: 0.5 gives 1.5x tighter bounds than 0.3 per trajectory
N_PER = 32
REPEATS = 500
Z_BOUND = 5.0


def finite_horizon_value(K, sigma):
    """The exact time-dependent value v_k(x) = -(x^T P_k x + c_k) of DEAN's 100-step episode."""
    return DEAN.finite_horizon_value_function(K, sigma)


def _values(obs, P, c):
    return -(torch.einsum("ntd,tde,nte->nt", obs, torch.as_tensor(P), obs) + torch.as_tensor(c))


@pytest.fixture(scope="module")
def dean_estimates():
    """REPEATS independent estimates (batches of N_PER trajectories) of every estimator, on
    the same draws (paired), at K = 0.5 K*, sigma = SIGMA. The per-trajectory pieces come
    from the library's vmap paths on all trajectories at once, grouped afterwards; that the
    grouped formulas are exactly policy_gradient's is checked in test_grouped_matches_policy_gradient."""
    K = 0.5 * DEAN.optimal_gain()
    rng = np.random.default_rng(12345)
    d = DEAN.simulate(K, SIGMA, REPEATS * N_PER, rng)
    ref = DEAN.simulate(K, SIGMA, 2048, rng)  # one large independent batch for "independent"
    pol = LinearGaussianPolicy(3, 3, SIGMA, gain=K, dtype=F64)
    lp, params = make_log_prob_fn(pol), policy_parameters(pol)
    obs, act, rew = (torch.as_tensor(d[k]) for k in ("obs", "actions", "rewards"))
    batch = TrajectoryBatch(obs, act, rew, dtype=F64)
    P, c = finite_horizon_value(K, SIGMA)
    Pd, cd = DEAN.discounted_value_function(K, SIGMA, 0.99)
    G = step_weights(batch, "reward_to_go")
    S = trajectory_scores(lp, params, obs, act)
    H_rtg = weighted_trajectory_scores(lp, params, obs, act, G)
    H_val = weighted_trajectory_scores(lp, params, obs, act, G - _values(obs, P, c))
    v_disc = -(torch.einsum("ntd,de,nte->nt", obs, torch.as_tensor(Pd), obs) + cd)
    H_dval = weighted_trajectory_scores(lp, params, obs, act, G - v_disc)
    G_grp = G.reshape(REPEATS, N_PER, -1)
    ones = torch.ones_like(G_grp)
    H_rtg_mean = weighted_trajectory_scores(lp, params, obs, act,
                                            mean_baseline_weights(G_grp, ones, "leave_one_out").reshape(G.shape))
    S, H_rtg, H_val, H_dval, H_rtg_mean = (
        t.reshape(REPEATS, N_PER, -1) for t in (S, H_rtg, H_val, H_dval, H_rtg_mean))
    R = rew.sum(1).reshape(REPEATS, N_PER, 1)
    H = R * S

    ref_obs, ref_act, ref_rew = (torch.as_tensor(ref[k]) for k in ("obs", "actions", "rewards"))
    S_ref = trajectory_scores(lp, params, ref_obs, ref_act)
    R_ref = ref_rew.sum(1)[:, None]
    b_ind = optimal_baseline(R_ref * S_ref, S_ref)
    est = {
        "none": H.mean(1),
        "mean_batch": ((R - R.mean(1, keepdim=True)) * S).mean(1),
        "mean_loo": ((R - (R.sum(1, keepdim=True) - R) / (N_PER - 1)) * S).mean(1),
        "mean_independent": ((R - R_ref.mean()) * S).mean(1),
        "optimal_batch": (H - optimal_baseline(H, S)[:, None] * S).mean(1),
        "optimal_loo": (H - optimal_baseline_leave_one_out(H, S) * S).mean(1),
        "optimal_independent": (H - b_ind * S).mean(1),
        "rtg_none": H_rtg.mean(1),
        "rtg_mean_loo": H_rtg_mean.mean(1),
        "rtg_optimal_loo": (H_rtg - optimal_baseline_leave_one_out(H_rtg, S) * S).mean(1),
        "rtg_value_exact": H_val.mean(1),
        "rtg_value_discounted_0.99": H_dval.mean(1),
        "rtg_value_optimal_loo": (H_val - optimal_baseline_leave_one_out(H_val, S) * S).mean(1),
    }
    exact = torch.as_tensor(DEAN.exact_gradient(K, SIGMA)).reshape(-1)
    return {"est": {k: v.numpy() for k, v in est.items()}, "exact": exact.numpy(), "K": K, "d": d, "ref": ref,
            "pol": pol}


UNBIASED = ["none", "mean_loo", "mean_independent", "optimal_loo", "optimal_independent", "rtg_none",
            "rtg_mean_loo", "rtg_optimal_loo", "rtg_value_exact", "rtg_value_discounted_0.99",
            "rtg_value_optimal_loo"]


@pytest.mark.parametrize("name", UNBIASED)
def test_unbiased_estimators_match_exact_gradient_on_dean(dean_estimates, name):
    """Mean of REPEATS estimates is within Z_BOUND standard errors of DEAN.exact_gradient, per
    coordinate. The value baselines are any function of the state (8.17): the exact
    finite-horizon time-dependent v_k, and the *stationary discounted* v at gamma = 0.99,
    which is not this episode's value but still leaves the estimate unbiased."""
    e, exact = dean_estimates["est"][name], dean_estimates["exact"]
    mean, se = e.mean(0), e.std(0, ddof=1) / np.sqrt(len(e))
    z = (mean - exact) / se
    assert np.all(np.abs(z) < Z_BOUND), f"{name}: z = {np.round(z, 2)}"


@pytest.mark.parametrize("name", ["mean_loo", "optimal_loo", "rtg_mean_loo", "rtg_value_exact"])
def test_bound_has_power(dean_estimates, name):
    """The 5-SE bound is tight enough to reject a zero gradient and a gradient off by 2x (a
    sigma-for-sigma^2 or missing-factor bug at sigma = 0.5), so the test above can fail."""
    e, exact = dean_estimates["est"][name], dean_estimates["exact"]
    mean, se = e.mean(0), e.std(0, ddof=1) / np.sqrt(len(e))
    for wrong in (0.0 * exact, 2.0 * exact):
        assert np.max(np.abs(mean - wrong) / se) > Z_BOUND


def test_batch_mean_baseline_has_its_known_bias(dean_estimates):
    """The same-batch mean baseline estimates (1 - 1/n) grad J exactly in expectation."""
    e, exact = dean_estimates["est"]["mean_batch"], dean_estimates["exact"]
    mean, se = e.mean(0), e.std(0, ddof=1) / np.sqrt(len(e))
    assert np.all(np.abs(mean - (1 - 1 / N_PER) * exact) / se < Z_BOUND)
    loo = dean_estimates["est"]["mean_loo"]
    np.testing.assert_allclose(e, (N_PER - 1) / N_PER * loo, rtol=1e-9, atol=1e-9)


def _total_var(e):
    return np.var(e, axis=0, ddof=1).sum()


def _paired_bootstrap_se(a, b, n_boot=400, seed=0):
    """Bootstrap standard error (over repeats, paired) of total_var(a) - total_var(b)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), size=(n_boot, len(a)))
    diffs = [_total_var(a[i]) - _total_var(b[i]) for i in idx]
    return float(np.std(diffs, ddof=1))


def test_variance_orders_on_dean(dean_estimates):
    """none > mean (significantly); optimal <= mean within 3 paired-bootstrap SEs, with both
    baselines taken from the same independent 2048-trajectory batch (so b is close to the
    population optimum, where the chapter's example 2 guarantees it); the exact value
    baseline beats the time-dependent mean in the reward-to-go form."""
    est = dean_estimates["est"]
    diff = _total_var(est["none"]) - _total_var(est["mean_independent"])
    assert diff > 3 * _paired_bootstrap_se(est["none"], est["mean_independent"])
    diff = _total_var(est["optimal_independent"]) - _total_var(est["mean_independent"])
    assert diff <= 3 * _paired_bootstrap_se(est["optimal_independent"], est["mean_independent"])
    diff = _total_var(est["rtg_mean_loo"]) - _total_var(est["rtg_value_exact"])
    assert diff > 3 * _paired_bootstrap_se(est["rtg_mean_loo"], est["rtg_value_exact"])
    diff = _total_var(est["optimal_batch"]) - _total_var(est["mean_batch"])
    assert diff <= 3 * _paired_bootstrap_se(est["optimal_batch"], est["mean_batch"])


def test_grouped_matches_policy_gradient(dean_estimates):
    """The vectorised grouping used by the statistics equals policy_gradient group by group."""
    d, ref, pol = dean_estimates["d"], dean_estimates["ref"], dean_estimates["pol"]
    lp, params = make_log_prob_fn(pol), policy_parameters(pol)
    P, c = finite_horizon_value(dean_estimates["K"], SIGMA)
    ref_batch = TrajectoryBatch(ref["obs"], ref["actions"], ref["rewards"], dtype=F64)
    cases = {
        "none": dict(baseline="none"),
        "mean_batch": dict(baseline="mean"),
        "mean_loo": dict(baseline="mean", mean_estimate="leave_one_out"),
        "mean_independent": dict(baseline="mean", mean_estimate="independent", reference=ref_batch),
        "optimal_batch": dict(baseline="optimal"),
        "optimal_loo": dict(baseline="optimal", optimal_estimate="leave_one_out"),
        "optimal_independent": dict(baseline="optimal", optimal_estimate="independent", reference=ref_batch),
        "rtg_none": dict(baseline="none", form="reward_to_go"),
        "rtg_mean_loo": dict(baseline="mean", form="reward_to_go", mean_estimate="leave_one_out"),
        "rtg_optimal_loo": dict(baseline="optimal", form="reward_to_go", optimal_estimate="leave_one_out"),
        "rtg_value_exact": dict(baseline="value", form="reward_to_go"),
        "rtg_value_optimal_loo": dict(baseline="optimal", form="reward_to_go", optimal_estimate="leave_one_out"),
    }
    for r in (0, 7):
        sl = slice(r * N_PER, (r + 1) * N_PER)
        obs = torch.as_tensor(d["obs"][sl])
        values = _values(obs, P, c)
        for name, kw in cases.items():
            batch = TrajectoryBatch(d["obs"][sl], d["actions"][sl], d["rewards"][sl],
                                    values=values if name.startswith("rtg_value") else None, dtype=F64)
            g = policy_gradient(lp, params, batch, **kw).grad.numpy()
            np.testing.assert_allclose(g, dean_estimates["est"][name][r], rtol=1e-8, atol=1e-8 * np.abs(g).max(),
                                       err_msg=name)
