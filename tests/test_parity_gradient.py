"""The SB3 and TorchRL faces of PG and QVAC agree: the same defaults (core's configs), and on
the same batch of trajectories, with the same weights, the same gradient / update.

Each test lays one set of segments (observations, actions, rewards, ends) out for each
framework: as the SB3 algorithm's :class:`~pg_ext.sb3.pg.EpisodeBuffer` and as a TorchRL
TensorDict of rows (one segment per row with a padding mask, as ``split_trajs=True`` gives;
or, for QVAC, episodes back to back in a row, as a batched env's collector gives). The
TorchRL actor and critics are native modules holding copies of the SB3 networks' weights.
Both sides run with their defaults. The relative differences are printed (``pytest -s``).
"""

import copy
import inspect

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.modules import ProbabilisticActor
from torchrl.trainers.algorithms.on_policy import OnPolicyTrainer

from pg_ext.core.configs import (
    FORM_OF_RETURNS,
    PG_DEFAULTS,
    PG_TORCHRL_NAMES,
    QVAC_DEFAULTS,
    QVAC_TORCHRL_NAMES,
    PGConfig,
    QVACConfig,
)
from pg_ext.core.score import set_ascent_grad
from pg_ext.sb3.pg import PG, Segment
from pg_ext.sb3.qvac import QVAC
from pg_ext.torchrl import PGLoss, PGTrainer, QVACLoss, QVACOptimizationStepper, QVACTrainer

torch.set_num_threads(1)

RTOL = 1e-5
OBS_DIM, ACT_DIM = 3, 1  # Pendulum's

# (length, terminated, complete): terminations and time limits mixed, lengths unequal (padding)
SEGMENTS = [(6, True, True), (9, False, True), (4, True, True), (9, False, True)]


def _env():
    return DummyVecEnv([lambda: gym.make("Pendulum-v1")])


def _segments(spec, seed=0, env_index=None):
    rng = np.random.default_rng(seed)
    out = []
    for i, (L, terminated, complete) in enumerate(spec):
        out.append(Segment(obs=rng.normal(size=(L, OBS_DIM)), actions=rng.normal(size=(L, ACT_DIM)),
                           rewards=rng.normal(size=L), final_obs=rng.normal(size=OBS_DIM), terminated=terminated,
                           complete=complete, counted=True, env_index=i if env_index is None else env_index[i]))
    return out


def _fill(model, segments):
    model.rollout_buffer.reset()
    for s in segments:
        model.rollout_buffer.add_segment(s)


def _rows(segments, rows):
    """A TorchRL batch ``(n_rows, T)`` holding ``segments`` in ``rows`` (lists of indices: the
    segments of a row follow each other in it), padded and masked in ``("collector", "mask")``."""
    T = max(sum(len(segments[i]) for i in row) for row in rows)
    n = len(rows)
    f = lambda *shape: torch.zeros(n, T, *shape)  # noqa: E731
    obs, act, nobs, rew = f(OBS_DIM), f(ACT_DIM), f(OBS_DIM), f(1)
    done, term, mask = (torch.zeros(n, T, 1, dtype=torch.bool) for _ in range(3))
    for r, row in enumerate(rows):
        k = 0
        for i in row:
            s = segments[i]
            L = len(s)
            t = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
            obs[r, k:k + L], act[r, k:k + L], rew[r, k:k + L, 0] = t(s.obs), t(s.actions), t(s.rewards)
            nobs[r, k:k + L] = torch.cat([t(s.obs[1:]), t(s.final_obs)[None]])
            done[r, k + L - 1], term[r, k + L - 1] = s.complete, s.terminated
            mask[r, k:k + L] = True
            k += L
    return TensorDict({"observation": obs, "action": act, ("collector", "mask"): mask[..., 0],
                       "next": {"observation": nobs, "reward": rew, "done": done, "terminated": term}},
                      batch_size=[n, T])


class _Gaussian(nn.Module):
    """The SB3 actor's N(mean_net(x), exp(log_std)^2) as TorchRL's (loc, scale), on copied weights."""

    def __init__(self, policy):
        super().__init__()
        self.mean_net = copy.deepcopy(policy.mean_net)
        self.log_std = nn.Parameter(policy.log_std.detach().clone())

    def forward(self, obs):
        loc = self.mean_net(obs)
        return loc, self.log_std.exp().expand_as(loc)


class _Column(nn.Module):
    """A core critic (output ``(...)``) as a TorchRL value network (output ``(..., 1)``), on a copy."""

    def __init__(self, critic):
        super().__init__()
        self.critic = copy.deepcopy(critic)

    def forward(self, *inputs):
        return self.critic(*inputs).unsqueeze(-1)


def _torchrl_actor(policy):
    head = _Gaussian(policy)
    actor = ProbabilisticActor(TensorDictModule(head, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               distribution_class=Normal, out_keys=["action"])
    return actor, head


def _value(critic):
    return TensorDictModule(_Column(critic), in_keys=["observation"], out_keys=["state_value"])


def _qvalue(critic):
    return TensorDictModule(_Column(critic), in_keys=["observation", "action"], out_keys=["state_action_value"])


def _relative_difference(a: dict, b: dict) -> float:
    """||a - b|| / ||b|| over all the named tensors together."""
    assert set(a) == set(b), (sorted(a), sorted(b))
    num = sum(float((a[k] - b[k]).pow(2).sum()) for k in a)
    den = sum(float(b[k].pow(2).sum()) for k in b)
    return (num / den) ** 0.5


def _assert_close(name: str, got: dict, expected: dict) -> None:
    rel = _relative_difference(got, expected)
    norm = sum(float(v.pow(2).sum()) for v in expected.values()) ** 0.5
    print(f"\n{name}: relative difference {rel:.3e} (||grad|| {norm:.3e})")
    assert rel < RTOL
    for k in expected:
        torch.testing.assert_close(got[k], expected[k], rtol=RTOL, atol=RTOL * float(expected[k].abs().max()) + 1e-12)


def _sb3_grads(policy) -> dict:
    return {n: p.grad.detach().clone() for n, p in policy.named_parameters() if p.requires_grad}


# --------------------------------------------------------------------------------- defaults


def _default(path: str):
    """The default of ``"Class.argument"`` or ``"Class.from_env.argument"`` on the TorchRL side."""
    classes = {"PGLoss": PGLoss, "PGTrainer": PGTrainer, "QVACLoss": QVACLoss, "QVACTrainer": QVACTrainer,
               "QVACOptimizationStepper": QVACOptimizationStepper, "OnPolicyTrainer": OnPolicyTrainer}
    *where, arg = path.split(".")
    fn = classes[where[0]].from_env if where[1:] == ["from_env"] else classes[where[0]].__init__
    params = inspect.signature(fn).parameters
    if arg not in params:  # a trainer's own option, handed to OnPolicyTrainer through **kwargs
        params = inspect.signature(OnPolicyTrainer.__init__).parameters
    return params[arg].default


@pytest.mark.parametrize("config, names, sb3", [(PG_DEFAULTS, PG_TORCHRL_NAMES, PG),
                                                (QVAC_DEFAULTS, QVAC_TORCHRL_NAMES, QVAC)])
def test_the_torchrl_and_sb3_defaults_are_the_configs(config, names, sb3):
    sb3_params = inspect.signature(sb3.__init__).parameters
    for field in type(config).__dataclass_fields__:
        value = getattr(config, field)
        if field in sb3_params:
            assert sb3_params[field].default == value, field
        for path in names.get(field, ()):
            expected = FORM_OF_RETURNS[value] if field == "returns" else value
            assert _default(path) == expected, (field, path)


def test_the_configs_check_their_fields_with_cores_rules():
    with pytest.raises(ValueError, match="PG: state_discount must be True or False; got 'yes'"):
        PGConfig(state_discount="yes")
    with pytest.raises(ValueError, match="QVAC: n_consistency_samples must be"):
        QVACConfig(n_consistency_samples=0)
    assert type(QVACConfig(n_critic_epochs=np.int64(3)).n_critic_epochs) is int


# --------------------------------------------------------------------------------- PG


@pytest.mark.parametrize("baseline", ["none", "mean", "optimal", "value"])
def test_pg_gives_the_same_gradient_in_sb3_and_torchrl(baseline):
    model = PG("MlpPolicy", _env(), baseline=baseline, seed=0)
    segments = _segments(SEGMENTS)
    _fill(model, segments)
    pg = model.policy_gradient(model.rollout_batch())
    set_ascent_grad(model.policy, pg.grad)
    expected = _sb3_grads(model.policy)

    actor, head = _torchrl_actor(model.policy)
    critic = _value(model.v_critic) if baseline == "value" else None
    loss = PGLoss(actor, critic, baseline=baseline)
    loss(_rows(segments, [[i] for i in range(len(segments))]))["loss_objective"].backward()
    got = {n: p.grad for n, p in head.named_parameters()}
    _assert_close(f"PG baseline={baseline!r}", got, expected)
    if baseline != "value":  # the test tells the forms apart: TorchRL's old defaults did not agree
        head.zero_grad()
        PGLoss(actor, baseline=baseline, form="whole", state_discount=True)(
            _rows(segments, [[i] for i in range(len(segments))]))["loss_objective"].backward()
        assert _relative_difference({n: p.grad for n, p in head.named_parameters()}, expected) > 1e-2


# --------------------------------------------------------------------------------- QVAC

LAYOUTS = {
    # one segment per row, padded (Collector(split_trajs=True))
    "split": (SEGMENTS, [[0], [1], [2], [3]]),
    # a batched env's rows: an episode, then the next one cut by the batch's end; a whole one
    "back_to_back": ([(5, True, True), (4, False, False), (9, False, True)], [[0, 1], [2]]),
}


def _qvac(**kw):
    return QVAC("MlpPolicy", _env(), seed=0, **kw)


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("normalize_advantage", [False, True])
def test_qvac_gives_the_same_actor_gradient_in_sb3_and_torchrl(layout, normalize_advantage):
    spec, rows = LAYOUTS[layout]
    model = _qvac(normalize_advantage=normalize_advantage)
    segments = _segments(spec, seed=1)
    _fill(model, segments)
    grad_J, _ = model.actor_gradient(model.advantage_weights())
    set_ascent_grad(model.policy, grad_J)
    expected = _sb3_grads(model.policy)

    actor, head = _torchrl_actor(model.policy)
    loss = QVACLoss(actor, _qvalue(model.q_critic), _value(model.v_critic), normalize_advantage=normalize_advantage)
    loss.actor_loss(_rows(segments, rows))["loss_objective"].backward()
    got = {n: p.grad for n, p in head.named_parameters()}
    _assert_close(f"QVAC actor, layout={layout}, normalize_advantage={normalize_advantage}", got, expected)


CRITIC_LAYOUTS = {
    # every segment terminates, so no next action is sampled (the two sides draw from different streams)
    "td": ([(6, True, True), (9, True, True), (4, True, True)], [[0], [1], [2]]),
    # TD(lambda) samples nothing: rows of two episodes, one cut by the batch's end, bootstrap from v
    "lambda": (LAYOUTS["back_to_back"][0], LAYOUTS["back_to_back"][1]),
}


@pytest.mark.parametrize("critic_target", list(CRITIC_LAYOUTS))
def test_qvac_takes_the_same_critic_step_in_sb3_and_torchrl(critic_target):
    # one SGD pass on the whole batch (it is smaller than critic_batch_size) on each side
    spec, rows = CRITIC_LAYOUTS[critic_target]
    model = _qvac(n_critic_epochs=1, critic_target=critic_target, gae_lambda=0.8)
    segments = _segments(spec, seed=2)
    _fill(model, segments)
    q, v = _qvalue(model.q_critic), _value(model.v_critic)
    before = {f"q.{n}": p.detach().clone() for n, p in model.q_critic.named_parameters()}
    before.update({f"v.{n}": p.detach().clone() for n, p in model.v_critic.named_parameters()})
    model.q_optimizer = torch.optim.SGD(model.q_critic.parameters(), lr=0.1)
    model.v_optimizer = torch.optim.SGD(model.v_critic.parameters(), lr=0.1)
    model._fit_critics()
    expected = {f"q.{n}": p.detach() - before[f"q.{n}"] for n, p in model.q_critic.named_parameters()}
    expected.update({f"v.{n}": p.detach() - before[f"v.{n}"] for n, p in model.v_critic.named_parameters()})

    actor, _ = _torchrl_actor(model.policy)
    loss = QVACLoss(actor, q, v, critic_target=critic_target, lmbda=0.8)
    params = [*q.parameters(), *v.parameters()]
    optimizer = torch.optim.SGD(params, lr=0.1)
    batch = _rows(segments, rows)
    losses = loss.critic_loss(batch)
    # the flat transitions' minibatch loss on all of them is the whole batch's loss (targets fixed before)
    flat = loss.minibatch_critic_loss(loss.transitions(batch))
    for key in ("loss_qvalue", "loss_value"):
        torch.testing.assert_close(flat[key], losses[key], rtol=1e-6, atol=1e-9)
    sum(val for k, val in losses.items() if k.startswith("loss_")).backward()
    optimizer.step()
    got = {f"q.{n}": p.detach() - before[f"q.{n}"] for n, p in q.module.critic.named_parameters()}
    got.update({f"v.{n}": p.detach() - before[f"v.{n}"] for n, p in v.module.critic.named_parameters()})
    _assert_close(f"QVAC critic step (parameter change), critic_target={critic_target!r}", got, expected)


def test_transitions_made_for_one_critic_target_are_refused_by_the_other():
    model = _qvac()
    segments = _segments(CRITIC_LAYOUTS["td"][0], seed=2)
    actor, _ = _torchrl_actor(model.policy)
    one_step = QVACLoss(actor, _qvalue(model.q_critic), _value(model.v_critic))
    lam = QVACLoss(actor, _qvalue(model.q_critic), _value(model.v_critic), critic_target="lambda")
    with pytest.raises(KeyError, match="no \\('qvac', 'target'\\): made with another critic_target"):
        lam.minibatch_critic_loss(one_step.transitions(_rows(segments, CRITIC_LAYOUTS["td"][1])))
    with pytest.raises(ValueError, match="lmbda must be in"):
        QVACLoss(actor, _qvalue(model.q_critic), _value(model.v_critic), critic_target="lambda", lmbda=1.5)
