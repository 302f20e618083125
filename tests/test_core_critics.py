"""pg_ext.core.critics: parameterisations, TD losses (8.14), (8.16), LSTD, advantage (8.17, 8.18),
the consistency penalty (8.15).

The headline check: on lqr/dean, with transitions of the fixed linear policy
u = K x + sigma eps (K = 0.5 K*, sigma = 0.3), treated as continuing (bootstrap at the
100-step truncation, next action there sampled from the policy), the quadratic critics fitted
in closed form by LSTD (the semi-gradient fixed point of (8.14) / (8.16)) recover the policy's
exact stationary discounted Q and V at gamma = 0.9 (DEAN.discounted_q_function /
discounted_value_function). Stated tolerances, 2000 episodes (199,900 + 100 transitions):

    Q: ||H_fit - H||_F / ||H||_F <= 3%,  |h_fit - h| / |h| <= 2%,
       x-block ||H_xx,fit - H_xx||_F / ||H_xx||_F <= 8%,  |linear terms| <= 0.02;
    V: ||P_fit - P||_F / ||P||_F <= 8%,  |c_fit - c| / c <= 2%,  |linear terms| <= 0.02.

(Observed on this seed: 0.6%, 0.08%, 1.3%, 0.0015 for Q and 1.4%, 0.1%, 0.0007 for V;
across other seeds up to about 1.2% / 0.4% / 3% / 0.004 and 3.2% / 0.4%.) The literal
least-squares argmin of (8.14) misses H by 45% on the same data (double-sampling bias).
"""

import math

import numpy as np
import pytest
import torch

from pg_ext.core.critics import (
    CRITIC_KINDS,
    MAX_LOG_RATIO,
    advantage,
    advantage_actor_loss,
    batch_next_actions,
    clipped_surrogate_loss,
    consistency_penalty,
    importance_ratio,
    least_squares_fit,
    lstd_q,
    lstd_v,
    make_q_critic,
    make_v_critic,
    q_target_loss,
    q_td_loss,
    quadratic_features,
    v_target_loss,
    v_td_loss,
)
from pg_ext.core.score import LinearGaussianPolicy
from pg_ext.envs.lqr import DEAN

torch.set_num_threads(1)
F64 = torch.float64
GAMMA, SIGMA, N_EPISODES = 0.9, 0.3, 2000


@pytest.fixture(scope="module")
def dean_transitions():
    K = 0.5 * DEAN.optimal_gain()
    rng = np.random.default_rng(2024)
    d = DEAN.simulate(K, SIGMA, N_EPISODES, rng)
    obs, act, rew, nobs = (torch.as_tensor(d[k]) for k in ("obs", "actions", "rewards", "next_obs"))
    # at the truncation the next action is not in the batch: sample it from the policy
    final = torch.as_tensor(d["next_obs"][:, -1] @ K.T + SIGMA * rng.standard_normal((N_EPISODES, 3)))
    nact, valid = batch_next_actions(act, final)
    assert valid.all()
    return dict(K=K, obs=obs, act=act, rew=rew, nobs=nobs, nact=nact,
                term=torch.zeros_like(rew, dtype=torch.bool))


def test_quadratic_q_lstd_recovers_exact_discounted_q(dean_transitions):
    t = dean_transitions
    H, h = DEAN.discounted_q_function(t["K"], SIGMA, GAMMA)
    q = make_q_critic("quadratic", 3, 3, dtype=F64)
    lstd_q(q, t["obs"], t["act"], t["rew"], t["nobs"], t["nact"], t["term"], GAMMA)
    Phi = q.phi_matrix().detach().numpy()  # order [1, x, u]
    assert np.linalg.norm(Phi[1:, 1:] - H) / np.linalg.norm(H) <= 0.03
    assert abs(Phi[0, 0] - h) / abs(h) <= 0.02
    assert np.linalg.norm(Phi[1:4, 1:4] - H[:3, :3]) / np.linalg.norm(H[:3, :3]) <= 0.08
    assert np.abs(Phi[0, 1:]).max() <= 0.02
    # the literal argmin of (8.14) (residual minimisation) is biased on stochastic transitions
    q_res = make_q_critic("quadratic", 3, 3, dtype=F64)
    lstd_q(q_res, t["obs"], t["act"], t["rew"], t["nobs"], t["nact"], t["term"], GAMMA, method="residual")
    Phi_res = q_res.phi_matrix().detach().numpy()
    assert np.linalg.norm(Phi_res[1:, 1:] - H) / np.linalg.norm(H) > 0.3


def test_quadratic_v_lstd_recovers_exact_discounted_v(dean_transitions):
    t = dean_transitions
    P, c = DEAN.discounted_value_function(t["K"], SIGMA, GAMMA)
    v = make_v_critic("quadratic", 3, dtype=F64)
    lstd_v(v, t["obs"], t["rew"], t["nobs"], t["term"], GAMMA)
    Psi = v.phi_matrix().detach().numpy()  # v(x) = -(x'Px + c)
    assert np.linalg.norm(Psi[1:, 1:] + P) / np.linalg.norm(P) <= 0.08
    assert abs(Psi[0, 0] + c) / c <= 0.02
    assert np.abs(Psi[0, 1:]).max() <= 0.02


def test_lstd_is_the_semi_gradient_fixed_point(dean_transitions):
    """At the LSTD solution the semi-gradient of (8.14) vanishes; at the residual solution the
    full (residual) gradient vanishes; each is far from zero at the other's solution."""
    t = {k: (v[:200] if isinstance(v, torch.Tensor) else v) for k, v in dean_transitions.items()}
    args = (t["obs"], t["act"], t["rew"], t["nobs"], t["nact"], t["term"], GAMMA)
    norms = {}
    for method in ("lstd", "residual"):
        q = make_q_critic("quadratic", 3, 3, dtype=F64)
        lstd_q(q, *args, method=method)
        for target in ("semi_gradient", "residual"):
            q.zero_grad()
            q_td_loss(q, *args, target=target).backward()
            norms[method, target] = q.phi.grad.norm().item()
    q0 = make_q_critic("quadratic", 3, 3, dtype=F64)
    q_td_loss(q0, *args).backward()
    scale = q0.phi.grad.norm().item()
    assert norms["lstd", "semi_gradient"] < 1e-8 * scale
    assert norms["residual", "residual"] < 1e-8 * scale
    assert norms["lstd", "residual"] > 1e-3 * scale
    assert norms["residual", "semi_gradient"] > 1e-3 * scale


def test_semi_gradient_descent_converges_to_lstd():
    """Full-batch gradient descent on the default (semi-gradient) v TD loss reaches the LSTD fit."""
    g = torch.Generator().manual_seed(0)
    obs, nobs = torch.randn(400, 2, generator=g, dtype=F64), torch.randn(400, 2, generator=g, dtype=F64)
    rew = torch.randn(400, generator=g, dtype=F64) + obs[:, 0]
    term = torch.rand(400, generator=g, dtype=F64) < 0.1
    v_ref = make_v_critic("linear", 2, dtype=F64)
    phi_ref = lstd_v(v_ref, obs, rew, nobs, term, 0.5)
    v = make_v_critic("linear", 2, dtype=F64)
    opt = torch.optim.SGD(v.parameters(), lr=0.2)
    for _ in range(400):
        opt.zero_grad()
        v_td_loss(v, obs, rew, nobs, term, 0.5).backward()
        opt.step()
    torch.testing.assert_close(v.phi.detach(), phi_ref, rtol=1e-6, atol=1e-8)


def test_td_targets_bootstrap_on_truncation_not_termination():
    """Hand case, linear q(x,u) = 1 + 2x + 3u, v(x) = 1 + 2x, gamma = 0.5."""
    q = make_q_critic("linear", 1, 1, dtype=F64)
    q.set_phi([1.0, 2.0, 3.0])
    v = make_v_critic("linear", 1, dtype=F64)
    v.set_phi([1.0, 2.0])
    obs, act = torch.tensor([[1.0], [0.0]], dtype=F64), torch.tensor([[1.0], [2.0]], dtype=F64)
    rew = torch.tensor([1.0, -1.0], dtype=F64)
    nobs = torch.tensor([[2.0], [1.0]], dtype=F64)
    nact = torch.tensor([[0.0], [float("nan")]], dtype=F64)  # unused after a termination
    term = torch.tensor([False, True])  # row 0 was truncated (or continues): bootstrap
    # q(x,u) = [6, 7]; targets: 1 + 0.5 * q(2, 0) = 1 + 0.5 * 5 = 3.5 and -1 (no bootstrap)
    expected = ((6 - 3.5) ** 2 + (7 + 1) ** 2) / 2
    assert q_td_loss(q, obs, act, rew, nobs, nact, term, 0.5).item() == pytest.approx(expected)
    # v(x) = [3, 1]; targets 1 + 0.5 * v(2) = 3.5 and -1
    expected_v = ((3 - 3.5) ** 2 + (1 + 1) ** 2) / 2
    assert v_td_loss(v, obs, rew, nobs, term, 0.5).item() == pytest.approx(expected_v)
    # mask drops a transition
    m = torch.tensor([1.0, 0.0], dtype=F64)
    assert v_td_loss(v, obs, rew, nobs, term, 0.5, mask=m).item() == pytest.approx((3 - 3.5) ** 2)


def test_td_loss_gradients_reach_only_the_critic():
    """Next actions come from a policy with gradients (rsample); the TD losses must not touch it.
    Semi-gradient: d/dphi = 2/N sum delta f(x,u); residual: 2/N sum delta (f(x,u) - gamma f(x',u'))."""
    torch.manual_seed(0)
    pol = LinearGaussianPolicy(2, 1, 0.5, learn_std=True, dtype=F64)
    with torch.no_grad():
        pol.K.copy_(torch.tensor([[0.3, -0.2]], dtype=F64))
    obs, nobs = torch.randn(8, 2, dtype=F64), torch.randn(8, 2, dtype=F64)
    act = pol(obs).rsample()
    nact = pol(nobs).rsample()
    rew = torch.randn(8, dtype=F64)
    term = torch.zeros(8, dtype=torch.bool)
    q = make_q_critic("linear", 2, 1, dtype=F64)
    q.set_phi([0.1, 0.2, -0.3, 0.4])
    f, fn = q.features(obs, act).detach(), q.features(nobs, nact).detach()
    delta = (f @ q.phi - rew - 0.7 * fn @ q.phi).detach()
    for target, expected in (("semi_gradient", 2 / 8 * (delta[:, None] * f).sum(0)),
                             ("residual", 2 / 8 * (delta[:, None] * (f - 0.7 * fn)).sum(0))):
        q.zero_grad()
        loss = q_td_loss(q, obs, act, rew, nobs, nact, term, 0.7, target=target)
        loss.backward()
        torch.testing.assert_close(q.phi.grad, expected)
        assert pol.K.grad is None and pol.log_std.grad is None
    v = make_v_critic("mlp", 2, hidden_sizes=(8,), dtype=F64)
    v_td_loss(v, pol(obs).rsample()[:, :1].expand(8, 2), rew, nobs, term, 0.7).backward()
    assert all(p.grad is not None for p in v.parameters())
    assert pol.K.grad is None


def test_advantage_and_consistency_penalty_hand_case():
    """q(x,u) = 1 + x + 2u, v(x) = 0.5 + x; a = q - v = 0.5 + 2u. Sampled u_j in {0, 1, 2} at
    x = 1 and {-1, 1, 6} at x = -2 (means 1 and 2): mean_j q = 1 + 1 + 2 = 4 and 1 - 2 + 4 = 3;
    v = 1.5 and -1.5; penalty = ((1.5 - 4)^2 + (-1.5 - 3)^2) / 2 = (6.25 + 20.25) / 2 = 13.25.
    Gradients: d/dpsi = mean 2 (v - qbar) [1, x] = [(-5 - 9) / 2, (-5 + 18) / 2] = [-7, 6.5];
    d/dphi = -mean 2 (v - qbar) [1, x, ubar] = [7, -6.5, (5 + 18) / 2 = 11.5]."""
    q = make_q_critic("linear", 1, 1, dtype=F64)
    q.set_phi([1.0, 1.0, 2.0])
    v = make_v_critic("linear", 1, dtype=F64)
    v.set_phi([0.5, 1.0])
    obs = torch.tensor([[1.0], [-2.0]], dtype=F64)
    act = torch.tensor([[3.0], [0.0]], dtype=F64)
    torch.testing.assert_close(advantage(q, v, obs, act), torch.tensor([6.5, 0.5], dtype=F64))
    samples = torch.tensor([[[0.0], [-1.0]], [[1.0], [1.0]], [[2.0], [6.0]]], dtype=F64)  # (M=3, N=2, 1)
    pen = consistency_penalty(q, v, obs, samples)
    assert pen.item() == pytest.approx(13.25)
    pen.backward()
    torch.testing.assert_close(v.phi.grad, torch.tensor([-7.0, 6.5], dtype=F64))
    torch.testing.assert_close(q.phi.grad, torch.tensor([7.0, -6.5, 11.5], dtype=F64))
    q.zero_grad()
    v.zero_grad()
    consistency_penalty(q, v, obs, samples, detach="q").backward()
    assert q.phi.grad is None and v.phi.grad is not None
    with pytest.raises(ValueError, match="sampled_actions must have shape"):
        consistency_penalty(q, v, obs, samples[:, :1])


def test_quadratic_parameterisation_and_kinds():
    z = torch.randn(5, 3, dtype=F64)
    M = torch.randn(4, 4, dtype=F64)
    v = make_v_critic("quadratic", 3, dtype=F64)
    v.set_phi(M)
    Ms = 0.5 * (M + M.T)
    zt = torch.cat([torch.ones(5, 1, dtype=F64), z], 1)
    torch.testing.assert_close(v(z), torch.einsum("ni,ij,nj->n", zt, Ms, zt))
    torch.testing.assert_close(v.phi_matrix().detach(), Ms)
    assert quadratic_features(z).shape == (5, 10)
    for kind in CRITIC_KINDS:
        q = make_q_critic(kind, 3, 2, dtype=F64)
        assert q(torch.randn(4, 7, 3, dtype=F64), torch.randn(4, 7, 2, dtype=F64)).shape == (4, 7)
    q = make_q_critic("mlp", 3, 2, hidden_sizes=(16, 16, 16), activation="relu")
    assert sum(isinstance(mod, torch.nn.ReLU) for mod in q.modules()) == 3
    with pytest.raises(ValueError, match=r"unknown critic kind 'cubic'.*'linear', 'quadratic', 'mlp'"):
        make_q_critic("cubic", 3, 2)
    with pytest.raises(ValueError, match="not linear in its parameters"):
        lstd_v(make_v_critic("mlp", 2), torch.zeros(3, 2), torch.zeros(3), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="unknown TD target"):
        v_td_loss(make_v_critic("linear", 2), torch.zeros(3, 2), torch.zeros(3), torch.zeros(3, 2), target="full")
    with pytest.raises(ValueError, match="q critic expects"):
        make_q_critic("linear", 3, 2)(torch.zeros(4, 3), torch.zeros(4, 3))


def test_batch_next_actions_and_least_squares_fit():
    act = torch.arange(12, dtype=F64).reshape(2, 3, 2)
    nact, valid = batch_next_actions(act)
    torch.testing.assert_close(nact[:, :2], act[:, 1:])
    assert valid.tolist() == [[True, True, False], [True, True, False]]
    final = torch.full((2, 2), -1.0, dtype=F64)
    nact, valid = batch_next_actions(act, final)
    torch.testing.assert_close(nact[:, 2], final)
    assert valid.all()
    # plain regression recovers a quadratic exactly
    z = torch.randn(50, 2, dtype=F64)
    y = 1.0 + z[:, 0] - 2 * z[:, 0] * z[:, 1] + 0.5 * z[:, 1] ** 2
    v = make_v_critic("quadratic", 2, dtype=F64)
    least_squares_fit(v, y, z)
    torch.testing.assert_close(v(z).detach(), y, rtol=1e-9, atol=1e-9)


def test_advantage_actor_loss_is_the_masked_mean_of_minus_a_log_pi():
    logp = torch.tensor([[-1.0, -2.0, -3.0], [-0.5, -1.5, -9.0]], requires_grad=True)
    adv = torch.tensor([[2.0, -1.0, 4.0], [1.0, 3.0, 100.0]], requires_grad=True)
    mask = torch.tensor([[True, True, True], [True, True, False]])
    loss, mean, std = advantage_actor_loss(logp, adv, mask)
    # -(2*-1 + -1*-2 + 4*-3 + 1*-0.5 + 3*-1.5) / 5 = -(-2 + 2 - 12 - 0.5 - 4.5) / 5 = 17 / 5
    assert loss.item() == pytest.approx(17 / 5)
    assert mean.item() == pytest.approx(9 / 5)
    valid = torch.tensor([2.0, -1.0, 4.0, 1.0, 3.0])
    assert std.item() == pytest.approx(valid.std(unbiased=False).item())
    loss.backward()
    assert adv.grad is None  # the advantages are constants for the actor
    torch.testing.assert_close(logp.grad, -torch.where(mask, adv.detach(), torch.zeros(())) / 5)
    normalized, _, _ = advantage_actor_loss(logp.detach(), adv, mask, normalize=True)
    assert normalized.item() == pytest.approx(17 / 5 / std.item())


def test_clipped_surrogate_first_step_is_the_8_17_gradient():
    """At theta = theta_old (ratio 1) the clipped surrogate's gradient in the log-probabilities
    equals advantage_actor_loss's, i.e. minus the (8.17) estimate."""
    logp = torch.tensor([-1.0, -2.0, -0.5, -3.0], requires_grad=True)
    adv = torch.tensor([2.0, -1.0, 0.5, 3.0])
    loss, clip_fraction = clipped_surrogate_loss(logp, logp.detach(), adv, 0.2)
    loss.backward()
    reference = logp.detach().clone().requires_grad_(True)
    advantage_actor_loss(reference, adv)[0].backward()
    torch.testing.assert_close(logp.grad, reference.grad)
    assert loss.item() == pytest.approx(-adv.mean().item())
    assert clip_fraction.item() == 0.0


def test_clipped_surrogate_stops_the_gradient_outside_the_trust_region():
    """ratio = exp(logp - old): a sample with a > 0 and ratio > 1 + eps (or a < 0 and ratio <
    1 - eps) gives no gradient; inside the region the gradient is -ratio a / N."""
    old = torch.zeros(4)
    logp = torch.log(torch.tensor([1.5, 0.5, 1.1, 0.9])).requires_grad_(True)
    adv = torch.tensor([1.0, -1.0, 1.0, -2.0])
    loss, clip_fraction = clipped_surrogate_loss(logp, old, adv, 0.2)
    loss.backward()
    ratio = logp.detach().exp()
    expected = torch.tensor([0.0, 0.0, -ratio[2] * 1.0 / 4, -ratio[3] * -2.0 / 4])
    torch.testing.assert_close(logp.grad, expected)
    assert clip_fraction.item() == pytest.approx(0.5)
    # min(1.5, 1.2) + min(0.5 * -1, 0.8 * -1) + 1.1 + min(0.9 * -2, 0.8 * -2)
    assert loss.item() == pytest.approx(-(1.2 - 0.8 + 1.1 - 1.8) / 4)
    unclipped, _ = clipped_surrogate_loss(logp.detach(), old, adv, None)
    assert unclipped.item() == pytest.approx(-(ratio * adv).mean().item())
    with pytest.raises(ValueError, match="clip_range must be > 0"):
        clipped_surrogate_loss(logp, old, adv, 0.0)


def test_importance_ratio_caps_an_overflowing_ratio_and_keeps_a_gradient():
    """A log-ratio of 100 overflows exp in float32 (inf, then NaN gradients even on the clipped
    branch); capped, rho = e^20 with the gradient rescaled, and rho below the cap is untouched."""
    old = torch.zeros(3)
    logp = torch.tensor([100.0, 0.1, -3.0], requires_grad=True)
    adv = torch.tensor([-1.0, 1.0, 2.0])
    raw, _ = clipped_surrogate_loss(logp, old, adv, 0.2, max_log_ratio=None)
    raw.backward()
    assert not torch.isfinite(raw) and not torch.isfinite(logp.grad).all()  # the failure the cap prevents
    logp.grad = None
    loss, _ = clipped_surrogate_loss(logp, old, adv, 0.2)
    loss.backward()
    big = math.exp(MAX_LOG_RATIO)
    # sample 0: a < 0 picks the unclipped rho a = e^20 * -1; sample 1 is inside the region;
    # sample 2 (a > 0, rho < 1 - eps) is not clipped by min and keeps rho a
    rho1, rho2 = math.exp(0.1), math.exp(-3.0)
    assert loss.item() == pytest.approx(-(-big + rho1 + 2 * rho2) / 3, rel=1e-6)
    torch.testing.assert_close(logp.grad, torch.tensor([big / 3, -rho1 / 3, -2 * rho2 / 3]))
    torch.testing.assert_close(importance_ratio(logp, old)[1:], logp.detach()[1:].exp())
    with pytest.raises(ValueError, match="max_log_ratio must be > 0 or None; got 0"):
        clipped_surrogate_loss(logp, old, adv, 0.2, max_log_ratio=0)


def test_target_losses_are_the_mse_and_train_the_critic_only():
    torch.manual_seed(0)
    q, v = make_q_critic("mlp", 3, 2, hidden_sizes=[8]), make_v_critic("mlp", 3, hidden_sizes=[8])
    obs = torch.randn(5, 3, requires_grad=True)
    actions, targets = torch.randn(5, 2), torch.randn(5)
    lq, lv = q_target_loss(q, obs, actions, targets), v_target_loss(v, obs, targets)
    torch.testing.assert_close(lq, ((q(obs, actions) - targets) ** 2).mean())
    torch.testing.assert_close(lv, ((v(obs) - targets) ** 2).mean())
    (lq + lv).backward()
    assert obs.grad is None
    assert all(p.grad is not None for p in list(q.parameters()) + list(v.parameters()))
    mask = torch.tensor([1.0, 1.0, 0.0, 0.0, 1.0])
    masked = v_target_loss(v, obs, targets, mask)
    torch.testing.assert_close(masked, ((v(obs) - targets)[mask > 0] ** 2).mean())
