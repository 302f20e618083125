"""pg_ext.torchrl: the losses (modeled on TorchRL's loss tests), the population methods and the trainers.

Run alone: ``pytest tests/test_torchrl.py`` (the learning tests are marked slow).
"""

from __future__ import annotations

import runpy
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule
from torch import nn
from torch.distributions import Independent, Normal
from torchrl.envs import RewardScaling, Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor, TanhNormal, ValueOperator

from pg_ext.core.configs import PG_DEFAULTS
from pg_ext.core.critics import advantage, consistency_penalty, q_td_loss, v_td_loss
from pg_ext.core.population import EvaluationError
from pg_ext.core.score import TrajectoryBatch, make_log_prob_fn, policy_gradient, policy_parameters
from pg_ext.envs import DEAN, make_torchrl_env
from pg_ext.torchrl import (
    CEM,
    LSRS,
    PGLoss,
    PGTrainer,
    QVACLoss,
    QVACOptimizationStepper,
    QVACTrainer,
    TrajectoryLayoutError,
    make_batched_env,
)

torch.set_num_threads(1)
pytestmark = [
    pytest.mark.filterwarnings("ignore:.*experimental/prototype feature:UserWarning"),
    pytest.mark.filterwarnings("ignore:split_trajs=True produces:UserWarning"),
    pytest.mark.filterwarnings("ignore:total_frames .* is not exactly divisible:UserWarning"),
]

OPTIMAL_COST = -DEAN.exact_return(DEAN.optimal_gain(), 0.0)
D_OBS, D_ACT = 3, 2


# ------------------------------------------------------------------------------------
# fixtures: networks built the usual TorchRL way, and batches with trajectory structure
# ------------------------------------------------------------------------------------


class _GaussianHead(nn.Module):
    """The same network as a plain policy for core's estimator: forward(obs) -> Independent Normal."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net
        self.extract = NormalParamExtractor()

    def forward(self, x):
        loc, scale = self.extract(self.net(x))
        return Independent(Normal(loc, scale), 1)


def _actor(obs_dim=D_OBS, act_dim=D_ACT, action_key="action", out=None, scale_lb=None):
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(obs_dim, 8), nn.Tanh(), nn.Linear(8, 2 * act_dim))
    module = TensorDictModule(nn.Sequential(net, NormalParamExtractor()), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    actor = ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=Normal,
                               out_keys=[action_key], return_log_prob=False)
    return actor, net


def _value(out_key="state_value", obs_dim=D_OBS):
    torch.manual_seed(1)
    return ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[8]), in_keys=["observation"],
                         out_keys=[out_key])


def _qvalue(out_key="state_action_value", action_key="action"):
    torch.manual_seed(2)
    return ValueOperator(MLP(in_features=D_OBS + D_ACT, out_features=1, num_cells=[8]),
                         in_keys=["observation", action_key], out_keys=[out_key])


def _batch(n=6, T=9, *, lengths=None, keys=None, seed=0):
    """(n, T) trajectories: one episode per row, ending (terminated) at its last valid step."""
    k = {"action": "action", "reward": "reward", "done": "done", "terminated": "terminated",
         "mask": ("collector", "mask"), **(keys or {})}
    g = torch.Generator().manual_seed(seed)
    lengths = torch.full((n,), T) if lengths is None else torch.as_tensor(lengths)
    mask = torch.arange(T)[None, :] < lengths[:, None]
    done = torch.zeros(n, T, 1, dtype=torch.bool)
    done[torch.arange(n), lengths - 1] = True
    td = TensorDict({
        "observation": torch.randn(n, T, D_OBS, generator=g),
        k["action"]: torch.randn(n, T, D_ACT, generator=g),
        "step_count": torch.arange(T).expand(n, T)[..., None].clone(),
        k["mask"]: mask,
        "next": {"observation": torch.randn(n, T, D_OBS, generator=g),
                 k["reward"]: torch.randn(n, T, 1, generator=g),
                 k["done"]: done, k["terminated"]: done.clone()},
    }, batch_size=[n, T])
    return td


def _grads(module):
    return torch.cat([p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel()) for p in module.parameters()])


def _zero(*modules):
    for m in modules:
        for p in m.parameters():
            p.grad = None


def _moved(module) -> bool:
    return any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in module.parameters())


# ------------------------------------------------------------------------------------
# PGLoss
# ------------------------------------------------------------------------------------


@pytest.mark.parametrize("baseline,form", [("optimal", "whole"), ("optimal", "reward_to_go"), ("mean", "whole"),
                                           ("none", "reward_to_go"), ("value", "reward_to_go")])
def test_pg_gradient_equals_the_core_estimator(baseline, form):
    actor, net = _actor()
    critic = _value() if baseline == "value" else None
    td = _batch(lengths=[9, 9, 5, 7, 9, 3])
    loss = PGLoss(actor, critic, baseline=baseline, form=form, gamma=0.9)
    out = loss(td)
    _zero(actor)
    out["loss_objective"].backward()

    head = _GaussianHead(net)
    mask = td["collector", "mask"].float()
    values = critic(td.clone())["state_value"].squeeze(-1).detach() if critic is not None else None
    batch = TrajectoryBatch(td["observation"], td["action"], td["next", "reward"].squeeze(-1), mask, values)
    ref = policy_gradient(make_log_prob_fn(head), policy_parameters(head), batch, baseline=baseline, form=form,
                          gamma=0.9, state_discount=loss.state_discount)
    torch.testing.assert_close(-_grads(net), ref.grad, rtol=1e-5, atol=1e-6)
    # the value is -J-hat, the mean discounted return
    R = (td["next", "reward"].squeeze(-1) * mask * 0.9 ** torch.arange(9)).sum(-1).mean()
    torch.testing.assert_close(out["loss_objective"], -R)


def test_pg_gradient_with_a_discrete_actor_equals_the_core_estimator():
    torch.manual_seed(0)
    logits = nn.Linear(D_OBS, 4)
    actor = ProbabilisticActor(TensorDictModule(logits, ["observation"], ["logits"]), in_keys=["logits"],
                               distribution_class=OneHotCategorical)
    td = _batch()
    td["action"] = nn.functional.one_hot(torch.randint(4, td.shape), 4).float()
    out = PGLoss(actor, baseline="optimal")(td)
    out["loss_objective"].backward()

    class Head(nn.Module):
        def __init__(self):
            super().__init__()
            self.logits = logits

        def forward(self, x):
            return torch.distributions.OneHotCategorical(logits=self.logits(x))

    head = Head()
    batch = TrajectoryBatch(td["observation"], td["action"], td["next", "reward"].squeeze(-1))
    # PGLoss's defaults are core's PGConfig's (the SB3 PG's): the reward-to-go, no gamma^k state discount
    ref = policy_gradient(make_log_prob_fn(head), policy_parameters(head), batch, baseline="optimal", gamma=0.99,
                          form=PG_DEFAULTS.form, state_discount=PG_DEFAULTS.state_discount)
    torch.testing.assert_close(-_grads(logits), ref.grad, rtol=1e-5, atol=1e-6)


def test_pg_keys_outputs_and_set_keys_renames():
    actor, _ = _actor(action_key="act")
    critic = _value(out_key="v")
    loss = PGLoss(actor, critic, baseline="value", form="reward_to_go")
    assert loss.tensor_keys.action == "act"  # taken from the actor
    loss.set_keys(reward="rew", done="fin", terminated="term", value="v", mask="valid")
    td = _batch(keys={"action": "act", "reward": "rew", "done": "fin", "terminated": "term", "mask": "valid"},
                lengths=[9, 4, 9, 9, 9, 9])
    out = loss(td)
    assert set(out.keys()) == {"loss_objective", "loss_value", "return_mean"} == set(loss.out_keys)
    assert all(out[k].shape == () for k in out.keys())
    assert {"act", ("next", "rew"), ("next", "fin"), ("next", "term"), "observation"} <= set(loss.in_keys)

    actor2, _ = _actor()
    ref = PGLoss(actor2, _value(), baseline="value", form="reward_to_go")(
        _batch(lengths=[9, 4, 9, 9, 9, 9]))
    torch.testing.assert_close(out["loss_objective"], ref["loss_objective"])
    torch.testing.assert_close(out["loss_value"], ref["loss_value"])
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(nonsense="x")


def test_pg_actor_loss_moves_only_the_actor_and_value_loss_only_the_critic():
    actor, _ = _actor()
    critic = _value()
    loss = PGLoss(actor, critic, baseline="value", form="reward_to_go")
    td = _batch()
    loss(td)["loss_objective"].backward()
    assert _moved(actor) and not _moved(critic)
    _zero(actor, critic)
    loss(td)["loss_value"].backward()
    assert _moved(critic) and not _moved(actor)
    # value_loss gives loss_value alone
    torch.testing.assert_close(loss.value_loss(td)["loss_value"], loss(td)["loss_value"])


def test_pg_optimal_baseline_rejects_batches_without_trajectory_structure():
    actor, _ = _actor()
    loss = PGLoss(actor, baseline="optimal")
    td = _batch()
    with pytest.raises(TrajectoryLayoutError, match=r"flat batch.*split_trajs=True"):
        loss(td.reshape(-1))  # e.g. replay-buffer samples
    two_episodes = td.clone()
    two_episodes["next", "done"][0, 3] = True
    with pytest.raises(TrajectoryLayoutError, match="row 0 holds more than one"):
        loss(two_episodes)
    shuffled = td.clone()
    shuffled = shuffled[:, torch.randperm(9, generator=torch.Generator().manual_seed(3))]
    with pytest.raises(TrajectoryLayoutError, match="not in time order"):
        loss(shuffled)
    mid = td[:, 2:].clone()
    with pytest.raises(TrajectoryLayoutError, match="middle of an episode"):
        loss(mid)
    PGLoss(actor, baseline="optimal", allow_partial_trajectories=True)(mid)  # accepted when asked for
    # a collector's split_trajs output (padded rows + mask) is the documented layout
    loss(_batch(lengths=[9, 2, 5, 9, 1, 9]))


def test_pg_argument_errors():
    actor, _ = _actor()
    with pytest.raises(ValueError, match="needs a critic_network"):
        PGLoss(actor, baseline="value")
    with pytest.raises(ValueError, match="form='reward_to_go'"):
        PGLoss(actor, _value(), baseline="value", form="whole")
    with pytest.raises(ValueError, match="probabilistic actor"):
        PGLoss(TensorDictModule(nn.Linear(3, 2), ["observation"], ["action"]))
    with pytest.raises(ValueError, match="value estimator"):
        PGLoss(actor).make_value_estimator("GAE")
    loss = PGLoss(actor).make_value_estimator(gamma=0.5)
    assert loss.gamma == 0.5


# ------------------------------------------------------------------------------------
# QVACLoss
# ------------------------------------------------------------------------------------


def test_qvac_output_entries_and_gradients_reach_the_right_networks():
    actor, _ = _actor()
    q, v = _qvalue(), _value()
    loss = QVACLoss(actor, q, v, consistency_coeff=0.5)
    td = _batch(lengths=[9, 5, 9, 9, 2, 9])
    out = loss(td)
    assert {"loss_objective", "loss_qvalue", "loss_value", "loss_consistency"} <= set(out.keys())
    assert set(out.keys()) == set(loss.out_keys)
    expected = {"loss_objective": (True, False, False), "loss_qvalue": (False, True, False),
                "loss_value": (False, False, True), "loss_consistency": (False, True, True)}
    for key, moved in expected.items():
        _zero(actor, q, v)
        loss(td)[key].backward()
        assert (_moved(actor), _moved(q), _moved(v)) == moved, key
    assert set(loss.critic_loss(td).keys()) == {"loss_qvalue", "loss_value", "loss_consistency"}
    assert "loss_objective" in loss.actor_loss(td).keys()


def test_qvac_losses_are_the_core_ones():
    """With a near-deterministic actor the sampled actions are its mean: compare each entry with core."""
    torch.manual_seed(0)
    lin = nn.Linear(D_OBS, D_ACT)
    net = nn.Sequential(lin, AddStateIndependentNormalScale(D_ACT, scale_mapping="exp", init_value=-14.0))
    actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               distribution_class=Normal)
    q, v = _qvalue(), _value()
    loss = QVACLoss(actor, q, v, consistency_coeff=1.0, consistency_samples=2, gamma=0.9)
    td = _batch(lengths=[9, 5, 9, 9, 2, 9])
    td["next", "terminated"][:] = False  # truncations: every step bootstraps, through u_{k+1}
    td["next", "terminated"][1, 4] = True  # but this one
    out = loss(td)

    def qf(x, u):
        return q(TensorDict({"observation": x, "action": u}, x.shape[:-1]))["state_action_value"].squeeze(-1)

    def vf(x):
        return v(TensorDict({"observation": x}, x.shape[:-1]))["state_value"].squeeze(-1)

    class QM(nn.Module):
        def __init__(self):
            super().__init__()
            self.q = q

        def forward(self, x, u):
            return qf(x, u)

    class VM(nn.Module):
        def __init__(self):
            super().__init__()
            self.v = v

        def forward(self, x):
            return vf(x)

    obs, act, nobs = td["observation"], td["action"], td["next", "observation"]
    mask = td["collector", "mask"]
    r = td["next", "reward"].squeeze(-1)
    term = td["next", "terminated"].squeeze(-1)
    with torch.no_grad():
        mean_next = lin(nobs)
    nxt = torch.cat([act[:, 1:], mean_next[:, -1:]], dim=1)
    last = mask & ~torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], 1)
    nxt = torch.where((last | td["next", "done"].squeeze(-1))[..., None], mean_next, nxt)
    ref_q = q_td_loss(QM(), obs, act, r, nobs, nxt, term, 0.9, mask=mask.float())
    ref_v = v_td_loss(VM(), obs, r, nobs, term, 0.9, mask=mask.float())
    torch.testing.assert_close(out["loss_qvalue"], ref_q, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out["loss_value"], ref_v, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        samples = lin(obs[mask]).expand(2, -1, -1)
    torch.testing.assert_close(out["loss_consistency"], consistency_penalty(QM(), VM(), obs[mask], samples),
                               rtol=1e-4, atol=1e-5)
    # the actor loss does not sample: compare it with a unit scale
    with torch.no_grad():
        for p in net[1].parameters():
            p.fill_(0.0)
    a = advantage(QM(), VM(), obs, act).detach()
    logp = Normal(lin(obs), 1.0).log_prob(act).sum(-1)
    # summed over each segment, averaged over the segments (one episode per row here: the rows)
    torch.testing.assert_close(loss.actor_loss(td)["loss_objective"], -(logp * a)[mask].sum() / td.shape[0],
                               rtol=1e-5, atol=1e-6)


def test_qvac_set_keys_renames_are_honoured():
    actor, _ = _actor(action_key="act")
    torch.manual_seed(2)  # as _qvalue()
    q = ValueOperator(MLP(in_features=D_OBS + D_ACT, out_features=1, num_cells=[8]), in_keys=["observation", "act"],
                      out_keys=["qq"])
    loss = QVACLoss(actor, q, _value(out_key="vv"), consistency_coeff=0.1)
    loss.set_keys(state_action_value="qq", value="vv", reward="rew", terminated="term", done="fin")
    td = _batch(keys={"action": "act", "reward": "rew", "terminated": "term", "done": "fin"})
    torch.manual_seed(5)
    out = loss(td)
    actor2, _ = _actor()
    ref_loss = QVACLoss(actor2, _qvalue(), _value(), consistency_coeff=0.1)
    torch.manual_seed(5)  # the same sampled next actions and consistency samples
    ref = ref_loss(_batch())
    for key in ("loss_objective", "loss_qvalue", "loss_value", "loss_consistency"):
        torch.testing.assert_close(out[key], ref[key])
    assert {"act", ("next", "rew"), ("next", "term")} <= set(loss.in_keys)


def test_qvac_rejects_a_discrete_actor_and_a_critic_without_the_action():
    torch.manual_seed(0)
    discrete = ProbabilisticActor(TensorDictModule(nn.Linear(D_OBS, 4), ["observation"], ["logits"]),
                                  in_keys=["logits"], distribution_class=OneHotCategorical)
    with pytest.raises(ValueError, match=r"QVACLoss needs a continuous action space.*OneHotCategorical"):
        QVACLoss(discrete, _qvalue(), _value())
    actor, _ = _actor()
    with pytest.raises(ValueError, match="must include the action key"):
        QVACLoss(actor, _value(), _value())
    env = make_batched_env("classic/CartPole-v1", 2)
    with pytest.raises(ValueError, match=r"QVAC needs a continuous action space.*OneHot"):
        QVACTrainer.from_env(env, actor=discrete, qvalue=_qvalue(), value=_value(), total_frames=10)
    env.close()


def test_qvac_takes_rows_with_several_episodes_but_not_shuffled_time():
    actor, _ = _actor()
    loss = QVACLoss(actor, _qvalue(), _value())
    td = _batch()
    td["next", "done"][0, 3] = True  # a batched env's row: an episode ends, the next one starts
    td["step_count"][0, 4:] = torch.arange(5)[:, None]
    loss(td)
    loss(td[0])  # an unbatched env's (T,) output
    with pytest.raises(TrajectoryLayoutError, match="not in time order"):
        loss(td.reshape(-1)[torch.randperm(54, generator=torch.Generator().manual_seed(0))])


def _near_deterministic_actor():
    """A linear-Gaussian actor with scale e^-14: sampled next actions are its mean, so losses that sample compare exactly."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(D_OBS, D_ACT), AddStateIndependentNormalScale(D_ACT, scale_mapping="exp",
                                                                                 init_value=-14.0))
    return ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                              distribution_class=Normal), net


def test_qvac_minibatch_critic_losses_are_means_over_the_transitions():
    actor, _ = _near_deterministic_actor()
    loss = QVACLoss(actor, _qvalue(), _value(), consistency_coeff=0.0, gamma=0.9)
    td = _batch(lengths=[9, 5, 9, 9, 2, 9])
    td["next", "terminated"][:] = False  # truncations: the boundary steps bootstrap through a sampled u_{k+1}
    flat = loss.transitions(td)
    assert flat.batch_size == (43,) and ("qvac", "next_action") in flat.keys(True)
    whole = loss.critic_loss(td)
    on_all = loss.minibatch_critic_loss(flat)
    idx = torch.randperm(43, generator=torch.Generator().manual_seed(0))
    parts = [loss.minibatch_critic_loss(flat[idx[:10]]), loss.minibatch_critic_loss(flat[idx[10:]])]
    for key in ("loss_qvalue", "loss_value"):
        torch.testing.assert_close(on_all[key], whole[key], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close((10 * parts[0][key] + 33 * parts[1][key]) / 43, whole[key], rtol=1e-5, atol=1e-6)
    with pytest.raises(KeyError, match=r"QVACLoss.transitions"):
        loss.minibatch_critic_loss(td.reshape(-1))
    with pytest.raises(KeyError, match="add_advantage"):
        loss.surrogate_loss(flat)


@pytest.mark.parametrize("normalize", [False, True])
def test_qvac_surrogate_first_step_is_the_gradient_of_8_17(normalize):
    """At the sampling parameters the clipped surrogate's gradient is actor_loss's, (8.17)'s estimate, up to
    the scale: the surrogate averages over steps, actor_loss over segments (as the SB3 QVAC's do)."""
    actor, _ = _actor()
    loss = QVACLoss(actor, _qvalue(), _value(), normalize_advantage=normalize, clip_epsilon=0.2)
    td = _batch(lengths=[9, 5, 9, 9, 2, 9])
    _zero(actor)
    loss.actor_loss(td)["loss_objective"].backward()
    n_segments, n_steps = td.shape[0], int(td["collector", "mask"].sum())  # one episode per row
    reference = _grads(actor) * n_segments / n_steps
    flat = loss.add_advantage(loss.transitions(td))
    _zero(actor)
    out = loss.surrogate_loss(flat)
    out["loss_objective"].backward()
    torch.testing.assert_close(_grads(actor), reference, rtol=1e-5, atol=1e-7)
    assert float(out["clip_fraction"]) == 0.0 and abs(float(out["approx_kl"])) < 1e-6
    with torch.no_grad():  # move the actor: ratios leave [0.8, 1.2] and get clipped
        for p in actor.parameters():
            p.add_(0.5)
    assert float(loss.surrogate_loss(flat)["clip_fraction"]) > 0.0
    with pytest.raises(ValueError, match="clip_epsilon must be > 0 or None; got 0"):
        QVACLoss(actor, _qvalue(), _value(), clip_epsilon=0)


def test_qvac_stepper_repeated_actor_steps_importance_weight_the_old_samples():
    """With actor_steps > 1 the later whole-batch steps follow the surrogate's ratio-weighted
    gradient (as SB3's QVAC with n_actor_epochs > 1), not (8.17)'s plain estimate again."""
    from types import SimpleNamespace

    def fresh():
        torch.manual_seed(0)
        actor, _ = _actor()
        loss = QVACLoss(actor, _qvalue(), _value(), consistency_coeff=0.0)
        trainer = SimpleNamespace(loss_module=loss, clip_grad_norm=True, clip_norm=None,
                                  compute_loss=lambda data, method: getattr(loss, method)(data))
        return actor, loss, [torch.optim.SGD(actor.parameters(), lr=0.5)], trainer

    td = _batch(lengths=[9, 5, 9, 9, 2, 9])
    actor, loss, (sgd,), trainer = fresh()
    stepper = QVACOptimizationStepper(sgd, torch.optim.SGD(loss.qvalue_network.parameters(), lr=0.1),
                                      critic_steps=0, actor_steps=2)
    out = stepper.step(trainer, td)
    assert float(out["approx_kl"]) != 0.0  # the second step's ratio is not 1
    stepped = [p.detach().clone() for p in actor.parameters()]

    for ratio_weighted in (True, False):
        ref_actor, ref_loss, (ref_sgd,), _ = fresh()
        flat = ref_loss.add_advantage(ref_loss.transitions(td))
        for _ in range(2):
            ref_sgd.zero_grad()
            objective = ref_loss.surrogate_loss(flat) if ratio_weighted else ref_loss.actor_loss(td)
            objective["loss_objective"].backward()
            ref_sgd.step()
        same = all(torch.allclose(a, b, rtol=1e-5, atol=1e-6) for a, b in zip(stepped, ref_actor.parameters()))
        assert same == ratio_weighted


def test_qvac_stepper_fixes_the_lambda_targets_once_per_batch():
    """With critic_target="lambda" every critic pass, whole-batch too, regresses on the targets of v
    as it stood before the first pass (as the SB3 QVAC's fit), not on targets recomputed per step."""
    from types import SimpleNamespace

    def fresh():
        torch.manual_seed(0)
        actor, _ = _actor()
        loss = QVACLoss(actor, _qvalue(), _value(), critic_target="lambda", lmbda=0.9)
        trainer = SimpleNamespace(loss_module=loss, clip_grad_norm=False, clip_norm=None,
                                  compute_loss=lambda data, method: getattr(loss, method)(data))
        critics = [*loss.qvalue_network.parameters(), *loss.value_network.parameters()]
        return loss, torch.optim.SGD(critics, lr=0.2), trainer

    td = _batch(lengths=[9, 5, 9, 9, 2, 9])
    loss, sgd, trainer = fresh()
    QVACOptimizationStepper(torch.optim.SGD(loss.actor_network.parameters(), lr=0.0), sgd, critic_steps=3,
                            actor_steps=0).step(trainer, td)
    stepped = [p.detach().clone() for p in loss.value_network.parameters()]
    for fixed in (True, False):
        ref, ref_sgd, _ = fresh()
        flat = ref.transitions(td)
        for _ in range(3):
            ref_sgd.zero_grad()
            losses = ref.minibatch_critic_loss(flat) if fixed else ref.critic_loss(td)
            (losses["loss_qvalue"] + losses["loss_value"]).backward()
            ref_sgd.step()
        same = all(torch.allclose(a, b, rtol=1e-5, atol=1e-7) for a, b in zip(stepped, ref.value_network.parameters()))
        assert same == fixed


def _mean_normal_entropy(actor_net, td, mask) -> torch.Tensor:
    """The policy's entropy by hand: sum_i (1/2) log(2 pi e sigma_i^2) per step, averaged over the valid steps."""
    _, scale = NormalParamExtractor()(actor_net(td["observation"]))
    per_step = (0.5 * torch.log(2 * torch.pi * torch.e * scale**2)).sum(-1)
    return (per_step * mask).sum() / mask.sum()


@pytest.mark.parametrize("loss_name", ["PGLoss", "QVACLoss"])
def test_entropy_bonus_is_minus_coeff_times_the_mean_entropy_and_moves_only_the_actor(loss_name):
    actor, net = _actor()
    q, v = _qvalue(), _value()
    lengths = [9, 5, 9, 9, 2, 9]
    td = _batch(lengths=lengths)
    mask = (torch.arange(9)[None, :] < torch.tensor(lengths)[:, None]).float()
    make = {"PGLoss": lambda **kw: PGLoss(actor, v, baseline="value", form="reward_to_go", **kw),
            "QVACLoss": lambda **kw: QVACLoss(actor, q, v, consistency_coeff=0.0, **kw)}[loss_name]
    plain, bonus = make(), make(entropy_coeff=0.1)
    assert "loss_entropy" not in plain(td).keys() and "loss_entropy" not in plain.out_keys
    out = bonus(td)
    assert set(out.keys()) == set(bonus.out_keys) >= {"loss_entropy", "entropy"}
    expected = _mean_normal_entropy(net, td, mask)
    torch.testing.assert_close(out["entropy"], expected.detach())
    torch.testing.assert_close(out["loss_entropy"], -0.1 * expected)
    torch.testing.assert_close(out["loss_objective"], plain(td)["loss_objective"])  # the estimate is untouched
    _zero(actor, q, v)
    out["loss_entropy"].backward()
    assert _moved(actor) and not _moved(q) and not _moved(v)
    with pytest.raises(ValueError, match=f"{loss_name}: entropy_coeff must be >= 0; got -1"):
        make(entropy_coeff=-1)
    with pytest.raises(ValueError, match=f"{loss_name}: samples_mc_entropy must be >= 1; got 0"):
        make(entropy_coeff=0.1, samples_mc_entropy=0)


def test_qvac_entropy_bonus_rides_with_every_actor_loss_and_reaches_the_stepper():
    actor, _net = _actor()
    loss = QVACLoss(actor, _qvalue(), _value(), consistency_coeff=0.0, entropy_coeff=0.05, clip_epsilon=0.2)
    td = _batch(lengths=[9, 5, 9, 9, 2, 9])
    flat = loss.add_advantage(loss.transitions(td))
    on_batch, on_transitions = loss.actor_loss(td), loss.surrogate_loss(flat)
    torch.testing.assert_close(on_transitions["loss_entropy"], on_batch["loss_entropy"])
    assert "loss_entropy" not in loss.critic_loss(td).keys()
    # the stepper's actor step descends on it too: it sums every loss_* entry
    stepper = QVACOptimizationStepper(torch.optim.SGD(actor.parameters(), lr=0.1),
                                      torch.optim.SGD(loss.qvalue_network.parameters(), lr=0.1), critic_steps=1)
    from types import SimpleNamespace
    trainer = SimpleNamespace(loss_module=loss, clip_grad_norm=True, clip_norm=None,
                              compute_loss=lambda data, method: getattr(loss, method)(data))
    assert {"loss_entropy", "entropy"} <= set(stepper.step(trainer, td).keys())


def test_entropy_of_a_tanh_normal_is_estimated_by_reparameterised_samples():
    """TanhNormal has no closed-form entropy: the loss uses -mean log u(u_j | x) over samples,
    which must match H(Normal) + E[log(1 - tanh(z)^2)] (the change of variables) and carry a gradient."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(D_OBS, 2 * D_ACT), NormalParamExtractor())
    actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               distribution_class=TanhNormal, distribution_kwargs={"low": -1.0, "high": 1.0})
    td = _batch(n=2, T=3)
    loss = QVACLoss(actor, _qvalue(), _value(), consistency_coeff=0.0, entropy_coeff=1.0,
                    samples_mc_entropy=20_000)
    out = loss.actor_loss(td)
    with torch.no_grad():
        loc, scale = net(td["observation"])
        z = Normal(loc, scale).sample((20_000,), )
        by_hand = (Normal(loc, scale).entropy() + torch.log1p(-torch.tanh(z) ** 2).mean(0)).sum(-1).mean()
    torch.testing.assert_close(out["entropy"], by_hand, atol=0.02, rtol=0.0)
    _zero(actor)
    out["loss_entropy"].backward()
    assert _moved(actor)


def test_qvac_trainer_minibatch_passes_take_one_step_per_minibatch():
    env = make_batched_env("classic/Pendulum-v1", 2, seed=0)
    actor = _pendulum_actor()
    torch.manual_seed(0)
    q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
    v = ValueOperator(MLP(in_features=3, out_features=1, num_cells=[16]), in_keys=["observation"])
    trainer = QVACTrainer.from_env(env, actor=actor, qvalue=q, value=v, total_frames=256, frames_per_batch=128,
                                   critic_steps=2, actor_steps=3, minibatch_size=48,
                                   loss_kwargs={"clip_epsilon": 0.2}, progress_bar=False, seed=0)
    counts = {"actor": 0, "critic": 0}
    stepper = trainer.optimization_stepper
    for name, opt in (("actor", stepper.actor_optimizer), ("critic", stepper.critic_optimizer)):
        step = opt.step

        def counted(*a, _step=step, _name=name, **kw):
            counts[_name] += 1
            return _step(*a, **kw)

        opt.step = counted
    trainer.train()
    # 2 batches of 128 transitions, minibatches of 48: 3 steps per pass
    assert counts == {"critic": 2 * 2 * 3, "actor": 2 * 3 * 3}
    with pytest.raises(ValueError, match="minibatch_size must be >= 1 or None; got 0"):
        QVACTrainer.from_env(make_batched_env("classic/Pendulum-v1", 2), actor=actor, qvalue=q, value=v,
                             total_frames=256, frames_per_batch=128, minibatch_size=0, progress_bar=False)


# ------------------------------------------------------------------------------------
# CEM and LSRS on a TorchRL env
# ------------------------------------------------------------------------------------


def _linear_policy():
    lin = nn.Linear(3, 3, bias=False)
    nn.init.zeros_(lin.weight)
    return TensorDictModule(lin, in_keys=["observation"], out_keys=["action"]), lin


def _cost(lin) -> float:
    return -DEAN.exact_return(lin.weight.detach().double().numpy(), 0.0)


@pytest.fixture(scope="module")
def lqr32():
    env = make_batched_env("lqr/dean", 32)
    yield env
    env.close()


def test_lsrs_reaches_ten_percent_of_the_optimal_lqr_cost(lqr32):
    """lqr/dean, a batched env of 32 (the whole population at once), ARS step: 16 directions, top 8,
    sigma 0.01, alpha 0.005, common random numbers. Budget 48k frames (15 populations);
    the bar is 1.1 x the Riccati optimum's cost."""
    policy, lin = _linear_policy()
    lsrs = LSRS(policy, lqr32, n_directions=16, n_top=8, noise_std=0.01, step_size=0.005, common_random_numbers=True,
                normalize_observations=False, seed=0, progress_bar=False)
    assert _cost(lin) > 5 * OPTIMAL_COST
    out = lsrs.train(48_000)
    assert out is policy and lsrs.collected_frames == 48_000
    assert _cost(lin) < 1.10 * OPTIMAL_COST  # the user's module is the trained policy
    np.testing.assert_allclose(lin.weight.detach().double().numpy().ravel(), lsrs.searcher.theta, rtol=1e-6)


def test_cem_reaches_ten_percent_of_the_optimal_lqr_cost(lqr32):
    """lqr/dean, batched env of 32, elite rule: 16 samples, elite 0.25, init std 0.03, Z_0 1e-5, one
    episode per sample, common random numbers (every sample of a population under the same env
    seeds: without them one noisy episode per sample ranks noise draws, and the cost wanders above
    the bar). Budget 96k frames (60 populations); the bar is 1.1 x the Riccati optimum's cost."""
    policy, lin = _linear_policy()
    cem = CEM(policy, lqr32, population_size=16, init_std=0.03, elite=0.25, extra_noise=1e-5,
              extra_noise_decay=1e-7, common_random_numbers=True, normalize_observations=False, seed=0,
              progress_bar=False)
    cem.train(96_000)
    assert _cost(lin) < 1.10 * OPTIMAL_COST
    np.testing.assert_allclose(lin.weight.detach().double().numpy().ravel(), cem.searcher.mean, rtol=1e-6)


@pytest.mark.parametrize("cls", [LSRS, CEM])
def test_state_dict_round_trip_resumes_the_same_run(cls, tmp_path):
    kw = (dict(n_directions=4, noise_std=0.01, step_size=0.005, common_random_numbers=True) if cls is LSRS
          else dict(population_size=8, init_std=0.03, extra_noise=1e-5))
    env = make_batched_env("lqr/dean", 8)
    frames = 6 * 800
    policy_a, lin_a = _linear_policy()
    a = cls(policy_a, env, seed=3, progress_bar=False, **kw)
    a.train(frames)

    policy_b, _ = _linear_policy()
    b = cls(policy_b, env, seed=3, progress_bar=False, **kw)
    b.train(frames // 2)
    torch.save(b.state_dict(), tmp_path / "search.pt")

    policy_c, lin_c = _linear_policy()
    c = cls(policy_c, make_batched_env("lqr/dean", 8), seed=99, progress_bar=False, **kw)
    c.load_state_dict(torch.load(tmp_path / "search.pt", weights_only=True))
    assert c.collected_frames == frames // 2 and c.seed != c.searcher.seed == 3
    c.train(frames)
    assert c.searcher.iteration == a.searcher.iteration == 6
    torch.testing.assert_close(lin_c.weight, lin_a.weight, rtol=0, atol=0)
    env.close()


def test_the_population_is_a_batch_dimension_and_gives_what_one_env_gives():
    """The same population on a batched env (8 at a time, vmapped parameters) and on one unbatched
    env reused per candidate: the same returns, because every episode is reset with its job's seed."""
    policy, lin = _linear_policy()
    with torch.no_grad():
        lin.weight.copy_(torch.as_tensor(DEAN.optimal_gain()) * 0.5)
    # zero_policy=False: the search starts at the policy's gain (the default, zero_policy=True, would zero it)
    batched = CEM(policy, make_batched_env("lqr/dean", 8), population_size=8, init_std=0.05, seed=1,
                  zero_policy=False, progress_bar=False)
    single = CEM(policy, make_torchrl_env("lqr/dean"), population_size=8, init_std=0.05, seed=1, zero_policy=False,
                 progress_bar=False)
    population, seeds = batched.searcher.ask()
    r_batched = batched.evaluate(population, seeds)
    r_single = single.evaluate(population, seeds)
    np.testing.assert_allclose(r_batched.returns, r_single.returns, rtol=1e-5)
    np.testing.assert_allclose(r_batched.obs_stats.mean, r_single.obs_stats.mean, rtol=1e-5, atol=1e-6)
    assert r_batched.timesteps == r_single.timesteps == 800
    # and the returns are the candidates' own: the one with the optimal-ish gain beats the rest on average
    assert len(set(np.round(r_batched.returns, 6))) == 8


def test_a_probabilistic_actor_normalised_observations_logger_and_progress_bar(tmp_path):
    from torchrl.record.loggers import CSVLogger

    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 3), AddStateIndependentNormalScale(3))
    actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               distribution_class=TanhNormal, distribution_kwargs={"low": -5.0, "high": 5.0})
    logger = CSVLogger("lsrs", log_dir=str(tmp_path))
    lsrs = LSRS(actor, make_batched_env("lqr/dean", 8), n_directions=4, normalize_observations=True, seed=0,
                logger=logger, progress_bar=True)
    assert lsrs.observation_norm() is None or lsrs.searcher.iteration == 0
    lsrs.train(2 * 800)
    norm = lsrs.observation_norm()
    np.testing.assert_allclose(norm.loc.numpy(), lsrs.searcher.normalizer().mean, rtol=1e-6)
    logged = {p.stem for p in (tmp_path / "lsrs").rglob("*.csv")}
    assert {"train/return_mean", "train/iteration"} <= {f"train/{s}" for s in logged} | logged
    # the searched parameters include the learned scale: 9 + 3 + 3
    assert lsrs.searcher.theta.shape == (15,)


def test_search_bad_inputs_and_a_nan_reward_named():
    policy, _ = _linear_policy()
    env = make_torchrl_env("lqr/dean")
    with pytest.raises(ValueError, match="no observation 'pixels'"):
        LSRS(policy, env, observation_key="pixels")
    with pytest.raises(ValueError, match="not the env's action key"):
        LSRS(TensorDictModule(nn.Linear(3, 3), ["observation"], ["u"]), env)
    with pytest.raises(ValueError, match="TensorDictModule policy"):
        CEM(nn.Linear(3, 3), env)
    nan_env = make_torchrl_env("lqr/dean").append_transform(RewardScaling(loc=float("nan"), scale=1.0))
    cem = CEM(policy, nan_env, population_size=2, seed=0, progress_bar=False, task="lqr/dean")
    with pytest.raises(EvaluationError, match=r"lqr/dean: non-finite reward nan at step 0 of candidate 0 \(seed \d+\)"):
        cem.train(100)


class _RecordActions(Transform):
    """Keeps every action the search writes into the env (the step's input, before the env sees it)."""

    def __init__(self):
        super().__init__()
        self.actions = []

    def _inv_call(self, tensordict):
        self.actions.append(tensordict.get("action").clone())
        return tensordict


def _cartpole_scores_policy():
    """A linear policy writing act_dim = 2 scores, as the SB3 LinearPolicy does on a Discrete space."""
    lin = nn.Linear(4, 2, bias=False)
    nn.init.zeros_(lin.weight)
    return TensorDictModule(lin, in_keys=["observation"], out_keys=["action"])


@pytest.mark.parametrize("cls,kw", [(LSRS, dict(n_directions=4, noise_std=0.1, step_size=0.05)),
                                    (CEM, dict(population_size=8, init_std=0.5, elite=0.25))])
def test_search_on_cartpole_acts_with_the_argmax_written_one_hot(cls, kw):
    """CartPole's OneHot action spec: the policy's 2 outputs are scores, the action their argmax as a
    one-hot vector (OneHot.project would read them as probabilities and sample). 5 populations of
    8 on a batched env of 8; the returns rise."""
    record = _RecordActions()
    env = make_batched_env("classic/CartPole-v1", 8).append_transform(record)
    search = cls(_cartpole_scores_policy(), env, seed=0, progress_bar=False, **kw)
    infos = [search.iteration() for _ in range(5)]
    spec = env.full_action_spec["action"]
    actions = torch.stack(record.actions)
    assert actions.shape[1:] == spec.shape == (8, 2) and actions.dtype == spec.dtype
    assert all(spec.is_in(a) for a in actions) and bool((actions.sum(-1) == 1).all())
    assert set(actions.argmax(-1).flatten().tolist()) == {0, 1}
    returns = [info["return_mean"] for info in infos]
    assert all(np.isfinite(returns)) and returns[-1] > returns[0]
    env.close()


def test_search_writes_indices_for_a_categorical_spec_and_takes_a_one_hot_actor():
    from torchrl.envs import GymEnv

    record = _RecordActions()
    env = GymEnv("CartPole-v1", categorical_action_encoding=True).append_transform(record)  # Categorical, shape ()
    lsrs = LSRS(_cartpole_scores_policy(), env, n_directions=2, noise_std=0.1, seed=0, progress_bar=False)
    info = lsrs.iteration()
    assert np.isfinite(info["return_mean"])
    actions = torch.stack(record.actions)
    assert actions.shape[1:] == () and set(actions.tolist()) <= {0, 1}
    # a OneHotCategorical actor acts with its mode, a one-hot vector: its own argmax
    torch.manual_seed(0)
    actor = ProbabilisticActor(TensorDictModule(nn.Linear(4, 2), ["observation"], ["logits"]), in_keys=["logits"],
                               distribution_class=OneHotCategorical)
    assert np.isfinite(CEM(actor, make_batched_env("classic/CartPole-v1", 2), population_size=2, seed=0,
                           progress_bar=False).iteration()["return_mean"])


def test_search_refuses_a_discrete_policy_of_the_wrong_width_and_multi_discrete_specs():
    from torchrl.data import MultiOneHot

    env = make_batched_env("classic/CartPole-v1", 2)
    wrong = TensorDictModule(nn.Linear(4, 1), in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match=r"LSRS: the env's action 'action' is discrete \(OneHot over 2 actions, "
                                         r"spec shape \(2, 2\)\), so the policy must output 2 scores per env.*"
                                         r"it wrote shape \(2, 1\)"):
        LSRS(wrong, env, n_directions=1, seed=0, progress_bar=False).iteration()
    env.close()

    from pg_ext.torchrl.search import _ActionWriter

    with pytest.raises(ValueError, match=r"CEM acts on continuous, OneHot and Categorical action specs.*MultiOneHot"):
        _ActionWriter(MultiOneHot(nvec=[2, 3]), "CEM", "action")


# ------------------------------------------------------------------------------------
# trainers
# ------------------------------------------------------------------------------------


def _pendulum_actor(hidden=None):
    torch.manual_seed(0)
    body = MLP(in_features=3, out_features=1, num_cells=hidden, activation_class=nn.Tanh) if hidden else nn.Linear(3, 1)
    net = nn.Sequential(body, AddStateIndependentNormalScale(1, scale_mapping="exp", init_value=0.0))
    return ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                              distribution_class=Normal)


def _deterministic_return(actor, task="classic/Pendulum-v1", n=16, steps=200, seed=1000) -> float:
    env = make_batched_env(task, n)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(steps, actor, auto_reset=False, break_when_any_done=False,
                         tensordict=env.reset(seed=[seed + i for i in range(n)]))
    env.close()
    return float(td["next", "reward"].sum(-2).mean())


def test_trainers_build_from_env_run_and_checkpoint():
    env = make_batched_env("classic/Pendulum-v1", 2)
    pg = PGTrainer.from_env(env, actor=_pendulum_actor(), total_frames=800, frames_per_batch=400, progress_bar=False)
    pg.train()
    assert pg.collected_frames == 800 and pg._optim_count == 2
    env = make_batched_env("classic/Pendulum-v1", 2)
    actor = _pendulum_actor()
    torch.manual_seed(0)
    q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
    v = ValueOperator(MLP(in_features=3, out_features=1, num_cells=[16]), in_keys=["observation"])
    qv = QVACTrainer.from_env(env, actor=actor, qvalue=q, value=v, total_frames=256, frames_per_batch=128,
                              critic_steps=2, progress_bar=False)
    state = qv.state_dict()  # the stepper's two optimizers are checkpointed with the trainer
    assert {"actor_optimizer", "critic_optimizer"} <= set(state["optimization_stepper"])
    qv.load_state_dict(state)
    qv.train()
    assert qv.collected_frames == 256


@pytest.mark.slow
def test_pg_trainer_improves_a_linear_policy_on_pendulum():
    """classic/Pendulum-v1, PGTrainer.from_env: optimal baseline, whole-trajectory returns (8.8),
    gamma 1, a linear-Gaussian policy (random init, torch seed 0), 8 envs, one update per 1600
    frames (8 whole episodes), Adam 1e-2. Budget 128k frames.
    The bar: the deterministic return (16 seeded episodes) rises by more than 200.
    Caveat: PG on Pendulum is slow; from other inits the same budget gives far less, and from
    the zero policy no improvement."""
    actor = _pendulum_actor()
    before = _deterministic_return(actor)
    env = make_batched_env("classic/Pendulum-v1", 8, seed=0)
    t = time.perf_counter()
    trainer = PGTrainer.from_env(env, actor=actor, total_frames=128_000, frames_per_batch=1600, baseline="optimal",
                                 learning_rate=1e-2, loss_kwargs={"form": "whole", "gamma": 1.0},
                                 progress_bar=False, seed=0)
    trainer.train()
    after = _deterministic_return(actor)
    print(f"PG pendulum: {before:.0f} -> {after:.0f} in {time.perf_counter() - t:.1f} s")
    assert after > before + 200


@pytest.mark.slow
def test_qvac_trainer_improves_on_cartpole_swingup():
    """dmc/cartpole-swingup, QVACTrainer.from_env: MLP(32) Gaussian actor, ReLU 64x64 q and v,
    gamma 0.99, normalised advantage, consistency penalty 0.1 (2 samples), 10 critic steps
    (Adam 3e-3) then 1 actor step (Adam 1e-3) per 1024-frame batch, 8 envs. Budget 48k frames.
    The bar: the deterministic return (8 seeded episodes) rises by 40 and to at least 120, and the
    training return per episode of the last 8 batches beats the first 8's (seed 0; other seeds
    can start higher and end lower)."""
    torch.manual_seed(0)
    env = make_batched_env("dmc/cartpole-swingup", 8, seed=0)
    body = MLP(in_features=5, out_features=1, num_cells=[32], activation_class=nn.Tanh)
    actor = ProbabilisticActor(
        TensorDictModule(nn.Sequential(body, AddStateIndependentNormalScale(1, scale_mapping="exp", init_value=0.0)),
                         ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"], distribution_class=Normal)
    q = ValueOperator(MLP(in_features=6, out_features=1, num_cells=[64, 64], activation_class=nn.ReLU),
                      in_keys=["observation", "action"])
    v = ValueOperator(MLP(in_features=5, out_features=1, num_cells=[64, 64], activation_class=nn.ReLU),
                      in_keys=["observation"])
    before = _deterministic_return(actor, "dmc/cartpole-swingup", n=8, steps=1000)
    rewards = []
    t = time.perf_counter()
    trainer = QVACTrainer.from_env(env, actor=actor, qvalue=q, value=v, total_frames=48_000, frames_per_batch=1024,
                                   actor_learning_rate=1e-3, critic_learning_rate=3e-3, critic_steps=10,
                                   loss_kwargs={"gamma": 0.99, "normalize_advantage": True, "consistency_coeff": 0.1,
                                                "consistency_samples": 2},
                                   progress_bar=False, seed=0)
    trainer.register_op("pre_steps_log", lambda batch: rewards.append(float(batch["next", "reward"].mean()) * 1000))
    trainer.train()
    after = _deterministic_return(actor, "dmc/cartpole-swingup", n=8, steps=1000)
    first, last = np.mean(rewards[:8]), np.mean(rewards[-8:])
    print(f"QVAC cartpole-swingup: {before:.0f} -> {after:.0f}, training {first:.0f} -> {last:.0f}, "
          f"{time.perf_counter() - t:.1f} s")
    assert after > max(before + 40, 120)
    assert last > first


@pytest.mark.slow
def test_qvac_trainer_with_clipped_minibatch_passes_learns_pendulum():
    """classic/Pendulum-v1, QVACTrainer.from_env with the settings of the SB3 QVAC that learns it
    (test_qvac_learns_pendulum): the chapter's one-step critics (8.14), (8.16) and 10 passes of
    64-transition steps on the clipped surrogate of (8.17) (clip 0.2) for both the critics and
    the actor per 4096-frame batch (4 envs), Adam 1e-3, gamma 0.9, normalised advantage,
    gradient norm clipped at 0.5; the benchmarks' TanhNormal actor and 64x64 tanh critics.
    Budget 32,768 frames; the bar is a deterministic mean return >= -400 (10 episodes, eval seed
    1000)."""
    from benchmarks.algorithms import _torchrl_actor_critic, torchrl_evaluate

    torch.manual_seed(0)
    env = make_batched_env("classic/Pendulum-v1", 4, seed=0)
    actor, v = _torchrl_actor_critic(env, [64, 64])
    q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[64, 64], activation_class=nn.Tanh),
                      in_keys=["observation", "action"])
    trainer = QVACTrainer.from_env(env, actor=actor, qvalue=q, value=v, total_frames=32_768, frames_per_batch=4096,
                                   actor_learning_rate=1e-3, critic_learning_rate=1e-3, critic_steps=10,
                                   actor_steps=10, minibatch_size=64, clip_norm=0.5,
                                   loss_kwargs={"gamma": 0.9, "normalize_advantage": True, "clip_epsilon": 0.2,
                                                "consistency_coeff": 0.0},
                                   progress_bar=False, seed=0, enable_logging=False)
    t = time.perf_counter()
    trainer.train()
    score, _ = torchrl_evaluate(make_torchrl_env("classic/Pendulum-v1"), actor, 10, 1000)
    print(f"TorchRL QVAC pendulum: {score:.1f} after 32,768 frames, {time.perf_counter() - t:.1f} s")
    assert score >= -400


def test_example_runs_with_its_tiny_default_budget(monkeypatch, capsys):
    path = Path(__file__).resolve().parents[1] / "examples" / "torchrl_qvac.py"
    monkeypatch.setattr(sys, "argv", [str(path), "--total-frames", "256", "--frames-per-batch", "128"])
    runpy.run_path(str(path), run_name="__main__")
    assert "return" in capsys.readouterr().out
