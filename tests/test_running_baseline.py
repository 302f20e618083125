"""The running estimate of the baselines (issue #20): b from the earlier batches' decayed sums.

Core's arithmetic against hand formulas, the estimate's expectation against the LQR's exact
gradient, the signal-fraction statistic on rows of known signal, and the two
faces: SB3 PG keeps the history across updates and in its saved file, TorchRL's PGLoss in its
state_dict, and both give the same gradients on the same batches.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from pg_ext.core.configs import PG_DEFAULTS, PGConfig
from pg_ext.core.score import (
    BaselineHistory,
    LinearGaussianPolicy,
    TrajectoryBatch,
    make_log_prob_fn,
    optimal_baseline,
    policy_gradient,
    policy_parameters,
    scores_and_weighted_scores,
    step_weights,
)
from pg_ext.diagnostics import LQRSimulator
from pg_ext.diagnostics.signal import estimator_rows, signal_fraction, signal_fraction_interval, signal_ratio_interval
from pg_ext.envs import DEAN


def _batch(gen: torch.Generator, n=4, T=10, lengths=None, dtype=torch.float64):
    obs, act, rew = (torch.randn(n, T, d, generator=gen, dtype=dtype) for d in (3, 2, 1))
    mask = None
    if lengths is not None:
        mask = (torch.arange(T)[None] < torch.as_tensor(lengths)[:, None]).to(dtype)
    return TrajectoryBatch(obs, act, rew[..., 0], mask, dtype=dtype)


@pytest.fixture()
def policy():
    torch.manual_seed(0)
    pol = LinearGaussianPolicy(3, 2, 0.5, learn_std=True, dtype=torch.float64)
    with torch.no_grad():
        pol.K.normal_()
    return make_log_prob_fn(pol), policy_parameters(pol)


def _moments(lp, params, batch, gamma=0.99):
    w = step_weights(batch, "reward_to_go", gamma, False)
    S, H = scores_and_weighted_scores(lp, params, batch.obs, batch.actions, w, batch.mask)
    return (H * S).sum(0), (S * S).sum(0), H, S


def test_the_first_batch_uses_its_own_estimate_then_the_decayed_history(policy):
    lp, params = policy
    gen = torch.Generator().manual_seed(1)
    batches = [_batch(gen) for _ in range(3)]
    opts = dict(baseline="optimal", form="reward_to_go", gamma=0.99, state_discount=False, optimal_offset="none")
    first = policy_gradient(lp, params, batches[0], optimal_estimate="running", history_decay=0.5, **opts)
    own = policy_gradient(lp, params, batches[0], optimal_estimate="batch", **opts)
    torch.testing.assert_close(first.grad, own.grad)
    history = first.history
    sums = [_moments(lp, params, b) for b in batches]
    for k in (1, 2):
        pg = policy_gradient(lp, params, batches[k], optimal_estimate="running", history=history,
                             history_decay=0.5, **opts)
        num = sum(0.5 ** (k - 1 - j) * sums[j][0] for j in range(k))
        den = sum(0.5 ** (k - 1 - j) * sums[j][1] for j in range(k))
        b = num / den
        torch.testing.assert_close(pg.baseline, b)
        H, S = sums[k][2], sums[k][3]
        torch.testing.assert_close(pg.grad, (H - b * S).mean(0))
        history = pg.history
    # the history holds the batches' own sums: decay 0 is the previous batch's in-batch b_i
    prev = policy_gradient(lp, params, batches[1], optimal_estimate="running", history_decay=0.0, **opts).history
    pg = policy_gradient(lp, params, batches[2], optimal_estimate="running", history=prev, history_decay=0.0, **opts)
    torch.testing.assert_close(pg.baseline, optimal_baseline(sums[1][2], sums[1][3]))


def test_the_running_mean_is_the_earlier_batches_mean_per_step_over_their_alive_trajectories(policy):
    lp, params = policy
    gen = torch.Generator().manual_seed(2)
    a = _batch(gen, T=6, lengths=[6, 3, 5, 6])
    b = _batch(gen, T=8, lengths=[8, 2, 8, 4])  # a longer batch than the history's
    c = _batch(gen, T=8)
    opts = dict(baseline="mean", form="reward_to_go", gamma=0.9, mean_estimate="running", history_decay=0.8)
    h = policy_gradient(lp, params, a, **opts).history
    h = policy_gradient(lp, params, b, history=h, **opts).history
    pg = policy_gradient(lp, params, c, history=h, **opts)
    wa, wb = (step_weights(x, "reward_to_go", 0.9, True) for x in (a, b))
    ma, mb = a.step_mask(), b.step_mask()
    pad = torch.nn.functional.pad
    tot = 0.8 * pad(wa.sum(0), (0, 2)) + wb.sum(0)
    cnt = 0.8 * pad(ma.sum(0), (0, 2)) + mb.sum(0)
    torch.testing.assert_close(pg.baseline[0], tot / cnt)


def test_running_estimates_refuse_a_missing_decay_and_another_policys_history(policy):
    lp, params = policy
    batch = _batch(torch.Generator().manual_seed(3))
    with pytest.raises(ValueError, match="needs history_decay"):
        policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="running")
    with pytest.raises(ValueError, match="history_decay must be in"):
        policy_gradient(lp, params, batch, baseline="mean", mean_estimate="running", history_decay=1.5)
    other = BaselineHistory(torch.ones(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="history has 3 entries; this policy has 8"):
        policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="running", history=other,
                        history_decay=0.9)
    with pytest.raises(ValueError, match="baseline_decay must be"):
        PGConfig(baseline_decay=1.5)


def _lqr_batches(K, sigma, n_batches, n=4, seed=0):
    sim = LQRSimulator(DEAN, sigma)
    rng = np.random.default_rng(seed)
    for _ in range(n_batches):
        out = sim.rollouts(K, sim.draw(n, rng), record=True)
        yield TrajectoryBatch(out["obs"], out["actions"], out["rewards"], dtype=torch.float64)


def _lqr_policy(K, sigma):
    pol = LinearGaussianPolicy(DEAN.state_dim, DEAN.action_dim, sigma, gain=K, dtype=torch.float64)
    return make_log_prob_fn(pol), policy_parameters(pol)


def test_on_the_lqr_the_running_optimal_baseline_is_unbiased():
    # frozen K = 0.5 K*, 4 trajectories per batch (the suite's count), 400 batches
    K, sigma = 0.5 * DEAN.optimal_gain(), 0.3
    lp, params = _lqr_policy(K, sigma)
    estimators = {"running": {"baseline": "optimal", "optimal_estimate": "running"}}
    G = estimator_rows(_lqr_batches(K, sigma, 410), lp, params, gamma=1.0, estimators=estimators,
                       history_decay=0.9, warmup=10)
    assert G["running"].shape == (400, K.size)
    truth = DEAN.exact_gradient(K, sigma).ravel()
    mean, se = G["running"].mean(0), G["running"].std(0, ddof=1) / np.sqrt(400)
    # unbiased: every coordinate within 4 standard errors of the exact gradient
    assert np.all(np.abs(mean - truth) < 4 * se), (mean - truth) / se


def test_signal_fraction_matches_its_definition_on_known_rows():
    rng = np.random.default_rng(0)
    signal = np.array([3.0, 4.0])  # |E g|^2 = 25; noise variance 1 per coordinate: E|g|^2 = 27
    G = signal + rng.standard_normal((20000, 2))
    f, ci = signal_fraction_interval(G)
    assert abs(f - 25 / 27) < ci and ci < 0.01
    assert signal_fraction(np.vstack([np.ones((3, 2)), np.ones((3, 2))])) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="B >= 3"):
        signal_fraction(np.ones((2, 4)))
    # the block jackknife: blocks of 1 are the plain one; correlated rows widen the interval
    _, plain = signal_fraction_interval(G[:3000])
    _, blocks = signal_fraction_interval(np.repeat(G[:1000], 3, axis=0), block=30)
    assert blocks > 1.3 * plain, (blocks, plain)
    with pytest.raises(ValueError, match="at least 3 blocks"):
        signal_fraction_interval(G[:30], block=11)
    with pytest.raises(ValueError, match="reference's signal fraction is not positive"):
        signal_ratio_interval(G[:50], rng.standard_normal((50, 2)) * 100 - np.vstack([np.zeros((49, 2)), [[1e4, 0]]]))
    with pytest.raises(ValueError, match="same batches"):
        signal_ratio_interval(np.ones((4, 2)), np.ones((5, 2)))


# --------------------------------------------------------------------------------- the faces


def _pendulum_pg(**kw):
    from pg_ext.sb3 import PG

    return PG("MlpPolicy", "classic/Pendulum-v1", n_steps=200, seed=0, baseline="optimal",
              baseline_estimate="running", **kw)


def test_sb3_pg_keeps_the_history_across_updates_and_in_its_file(tmp_path):
    pytest.importorskip("gymnasium")
    from pg_ext.sb3 import PG

    # one episode per update: only the first update, with no history, has a zero gradient
    with pytest.warns(UserWarning, match="zero gradient") as caught:
        straight = _pendulum_pg()
        straight.learn(800)
    assert sum("zero gradient" in str(w.message) for w in caught) == 1
    assert straight.baseline_history is not None and straight.baseline_decay == PG_DEFAULTS.baseline_decay
    with pytest.warns(UserWarning, match="zero gradient"):
        model = _pendulum_pg()
        model.learn(400)
    model.save(tmp_path / "pg.zip")
    loaded = PG.load(tmp_path / "pg.zip", env=model.get_env())
    torch.testing.assert_close(loaded.baseline_history.numerator, model.baseline_history.numerator)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # resumes with the saved history: no zero-gradient warning
        loaded.learn(400, reset_num_timesteps=False)
    for a, b in zip(straight.policy.parameters(), loaded.policy.parameters()):
        torch.testing.assert_close(a, b)


def test_torchrl_pgloss_keeps_the_history_in_its_state_dict_and_matches_sb3():
    pytest.importorskip("torchrl")
    from test_parity_gradient import SEGMENTS, _assert_close, _env, _fill, _rows, _sb3_grads, _segments, _torchrl_actor

    from pg_ext.core.score import set_ascent_grad
    from pg_ext.sb3 import PG
    from pg_ext.torchrl import PGLoss

    model = PG("MlpPolicy", _env(), baseline="optimal", baseline_estimate="running", seed=0)
    actor, head = _torchrl_actor(model.policy)
    loss = PGLoss(actor, baseline="optimal", optimal_estimate="running")
    for batch_index in range(3):  # three batches: the second and third read the history
        segments = _segments(SEGMENTS, seed=batch_index)
        _fill(model, segments)
        pg = model.policy_gradient(model.rollout_batch())
        model.baseline_history = pg.history
        set_ascent_grad(model.policy, pg.grad)
        head.zero_grad()
        loss(_rows(segments, [[i] for i in range(len(segments))]))["loss_objective"].backward()
        _assert_close(f"running optimal baseline, batch {batch_index}",
                      {n: p.grad for n, p in head.named_parameters()}, _sb3_grads(model.policy))
    fresh = PGLoss(actor, baseline="optimal", optimal_estimate="running")
    assert fresh.baseline_history is None
    fresh.load_state_dict(loss.state_dict())
    torch.testing.assert_close(fresh.baseline_history.numerator, loss.baseline_history.numerator)
    # with the per-step mean it is fitted on (the default reward-to-go optimal baseline)
    for a, b in ((fresh.baseline_history.offset.numerator, loss.baseline_history.offset.numerator),
                 (fresh.baseline_history.offset.denominator, loss.baseline_history.offset.denominator)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # a state_dict saved before the running baseline existed loads strictly, with no history
    old = {k: v for k, v in loss.state_dict().items() if not k.endswith("_extra_state")}
    fresh.load_state_dict(old)
    assert fresh.baseline_history is None
    with pytest.raises(ValueError, match="estimate 'independent' needs a second batch"):
        PGLoss(actor, baseline="optimal", optimal_estimate="independent")


def test_pgtrainer_refuses_a_running_baseline_with_several_steps_per_batch():
    pytest.importorskip("torchrl")
    from test_parity_gradient import _env, _torchrl_actor

    from pg_ext.sb3 import PG
    from pg_ext.torchrl import PGLoss, PGTrainer

    actor, head = _torchrl_actor(PG("MlpPolicy", _env(), seed=0).policy)
    loss = PGLoss(actor, baseline="optimal", optimal_estimate="running")
    with pytest.raises(ValueError, match="running baseline estimate needs optim_steps_per_batch=1"):
        PGTrainer(collector=None, total_frames=1000, loss_module=loss, optimizer=torch.optim.Adam(head.parameters()),
                  optim_steps_per_batch=2)


def test_the_optimal_baseline_is_fitted_on_top_of_the_running_per_step_mean():
    """Reward-to-go, no values: b_k + b_i, the per-step running mean (its own history, the optimal
    history's offset) with the running b_i fitted to what it leaves -- core's default, the same as
    giving that mean as the batch's values; the plain constant stays reachable (optimal_offset="none")."""
    from pg_ext.diagnostics.signal import SIGNAL_ESTIMATORS

    K, sigma = 0.5 * DEAN.optimal_gain(), 0.3
    lp, params = _lqr_policy(K, sigma)
    batches = list(_lqr_batches(K, sigma, 3))
    names = ("optimal (running)", "constant b_i (running)")
    G = estimator_rows(batches, lp, params, gamma=1.0, estimators={n: SIGNAL_ESTIMATORS[n] for n in names},
                       history_decay=0.5, warmup=0)
    common = dict(form="reward_to_go", gamma=1.0, state_discount=False, history_decay=0.5)
    # by hand: the per-step mean of the two earlier batches (decayed) as values, then b_i on top of it
    means, optimal, plain, core = None, None, None, None
    for batch in batches:
        m = policy_gradient(lp, params, batch, baseline="mean", mean_estimate="running", history=means, **common)
        means = m.history
        with_values = TrajectoryBatch(batch.obs, batch.actions, batch.rewards, values=m.baseline, dtype=torch.float64)
        pg = policy_gradient(lp, params, with_values, baseline="optimal", optimal_estimate="running",
                             history=optimal, **common)
        optimal = pg.history
        ours = policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="running", history=core,
                               **common)
        core = ours.history
        # the offset's history is the mean's, step for step
        torch.testing.assert_close(core.offset.numerator, means.numerator, rtol=1e-12, atol=0)
        constant = policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="running",
                                   history=plain, optimal_offset="none", **common)
        plain = constant.history
        assert plain.offset is None
    np.testing.assert_allclose(ours.grad.numpy(), pg.grad.numpy(), rtol=1e-10)
    np.testing.assert_allclose(G["optimal (running)"][-1], pg.grad.numpy(), rtol=1e-10)
    np.testing.assert_allclose(G["constant b_i (running)"][-1], constant.grad.numpy(), rtol=1e-10)
    # the offset changes the estimate (this LQR's reward-to-go falls along the episode)
    assert np.linalg.norm(ours.grad.numpy() - constant.grad.numpy()) > 1e-3 * np.linalg.norm(constant.grad.numpy())
    # the values of the third batch are the first two batches' per-step mean, decayed
    w = [step_weights(b, "reward_to_go", 1.0, False) for b in batches[:2]]
    torch.testing.assert_close(m.baseline[0], (0.5 * w[0].sum(0) + w[1].sum(0)) / (0.5 * 4 + 4))


def test_the_optimal_baseline_on_the_batch_mean_and_its_history_round_trip():
    """With the batch estimate the offset is the batch's own per-step mean; the whole form and a
    batch with values keep the plain constant; a history with its offset survives cpu() and a TorchRL
    extra state, and one saved without an offset loads as one that starts it afresh."""
    from pg_ext.core.score import BaselineHistory, mean_baseline_weights

    K, sigma = 0.5 * DEAN.optimal_gain(), 0.3
    lp, params = _lqr_policy(K, sigma)
    batch = next(iter(_lqr_batches(K, sigma, 1)))
    common = dict(form="reward_to_go", gamma=1.0, state_discount=False)
    ours = policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="batch", **common)
    mean = mean_baseline_weights(step_weights(batch, "reward_to_go", 1.0, False), batch.step_mask())
    by_hand = policy_gradient(lp, params, TrajectoryBatch(batch.obs, batch.actions, batch.rewards,
                                                          values=step_weights(batch, "reward_to_go", 1.0, False) - mean,
                                                          dtype=torch.float64),
                              baseline="optimal", optimal_estimate="batch", **common)
    np.testing.assert_allclose(ours.grad.numpy(), by_hand.grad.numpy(), rtol=1e-10)
    whole = [policy_gradient(lp, params, batch, baseline="optimal", form="whole", optimal_offset=o).grad
             for o in ("mean", "none")]
    torch.testing.assert_close(whole[0], whole[1], rtol=0, atol=0)
    with pytest.raises(ValueError, match="unknown optimal_offset 'mea'"):
        policy_gradient(lp, params, batch, baseline="optimal", optimal_offset="mea", **common)

    h = policy_gradient(lp, params, batch, baseline="optimal", optimal_estimate="running", history_decay=0.9,
                        **common).history
    for copy in (h.cpu(), BaselineHistory.from_state(h.as_state())):
        for a, b in ((copy.numerator, h.numerator), (copy.offset.numerator, h.offset.numerator),
                     (copy.offset.denominator, h.offset.denominator)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    old = BaselineHistory.from_state({"numerator": h.numerator, "denominator": h.denominator})
    assert old.offset is None and BaselineHistory.from_state(None) is None


def test_the_per_step_optimal_baseline_against_a_hand_loop(policy):
    """b_ik = sum_j psi_jik^2 w_jk / sum_j psi_jik^2 from the earlier batches' decayed sums (the first: its own),
    then (1/n) sum_j sum_k psi_jik (w_jk - b_ik); with psi^2 alike across trajectories it is the per-step mean."""
    from torch.func import grad

    from pg_ext.core.score import ParamLayout
    from pg_ext.core.score import per_step_optimal_gradient, step_scores

    lp, params = policy
    gen = torch.Generator().manual_seed(5)
    first, second = _batch(gen), _batch(gen)
    layout = ParamLayout.of(params)
    psi = step_scores(lp, params, second)
    for j in (0, 3):
        for k in (0, 9):
            o, a = second.obs[j, k][None], second.actions[j, k][None]
            hand = grad(lambda p, o=o, a=a: lp(p, o, a)[0])(params)
            torch.testing.assert_close(psi[j, k], layout.flatten(hand), rtol=1e-12, atol=1e-12)
    g1, history = per_step_optimal_gradient(lp, params, first, gamma=0.99, state_discount=False, history=None,
                                            decay=0.9)
    g2, history2 = per_step_optimal_gradient(lp, params, second, gamma=0.99, state_discount=False, history=history,
                                             decay=0.9)
    w1, w2 = (step_weights(b, "reward_to_go", 0.99, False) for b in (first, second))
    psi1 = step_scores(lp, params, first)
    num, den = (psi1 ** 2 * w1[..., None]).sum(0), (psi1 ** 2).sum(0)
    torch.testing.assert_close(g1, (psi1 * (w1[..., None] - num / den)).sum(1).mean(0))
    expected = torch.zeros_like(g2)
    for j in range(second.n):
        for k in range(second.horizon):
            expected += psi[j, k] * (w2[j, k] - num[k] / den[k])
    torch.testing.assert_close(g2, expected / second.n)
    torch.testing.assert_close(history2.numerator, 0.9 * num + (psi ** 2 * w2[..., None]).sum(0))
    # a baseline equal for every parameter: the per-step running mean's gradient
    mean = policy_gradient(lp, params, second, baseline="mean", mean_estimate="running", form="reward_to_go",
                           gamma=0.99, state_discount=False, history_decay=0.9,
                           history=BaselineHistory(w1.sum(0), torch.full((first.horizon,), float(first.n),
                                                                        dtype=w1.dtype)))
    flat = BaselineHistory((w1.sum(0) / first.n)[:, None].expand_as(num).contiguous(), torch.ones_like(num))
    g_mean_like, _ = per_step_optimal_gradient(lp, params, second, gamma=0.99, state_discount=False, history=flat,
                                               decay=0.9)
    torch.testing.assert_close(g_mean_like, mean.grad)


def test_a_history_made_without_the_offset_starts_afresh_with_a_warning():
    """A running optimal history without the per-step mean's (an older save, or optimal_offset="none")
    holds sums of the raw reward-to-go: the offset estimate does not use it, but restarts from the batch
    (and the other way round); the leave-one-out estimate keeps the plain constant; the result's
    ``offset`` is the per-step mean the constant sits on."""
    from pg_ext.core.score import mean_baseline_weights

    K, sigma = 0.5 * DEAN.optimal_gain(), 0.3
    lp, params = _lqr_policy(K, sigma)
    first, second = list(_lqr_batches(K, sigma, 2))
    common = dict(baseline="optimal", form="reward_to_go", gamma=1.0, state_discount=False, history_decay=0.9,
                  optimal_estimate="running")
    plain = policy_gradient(lp, params, first, optimal_offset="none", **common).history
    fresh = policy_gradient(lp, params, second, **common)
    with pytest.warns(UserWarning, match="made without the per-step mean offset"):
        restarted = policy_gradient(lp, params, second, history=plain, **common)
    torch.testing.assert_close(restarted.grad, fresh.grad, rtol=0, atol=0)
    centred = policy_gradient(lp, params, first, **common).history
    with pytest.warns(UserWarning, match="made with the per-step mean offset"):
        policy_gradient(lp, params, second, history=centred, optimal_offset="none", **common)
    w = step_weights(second, "reward_to_go", 1.0, False)
    torch.testing.assert_close(fresh.offset, w - mean_baseline_weights(w, second.step_mask()))
    loo = {o: policy_gradient(lp, params, second, baseline="optimal", form="reward_to_go", gamma=1.0,
                              state_discount=False, optimal_estimate="leave_one_out", optimal_offset=o).grad
           for o in ("mean", "none")}
    torch.testing.assert_close(loo["mean"], loo["none"], rtol=0, atol=0)
