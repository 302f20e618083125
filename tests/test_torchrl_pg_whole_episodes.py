"""TorchRL PG trains on whole episodes (issue #20, item 4).

Modeled on TorchRL's loss tests (``test/objectives``): a ``_create_mock_*`` actor and a
sequential mock batch ``(batch, T)``. :class:`~pg_ext.torchrl.PGLoss` refuses a row that the
end of the batch cut before its episode ended (none of its estimators bootstraps there: the
return (8.8) and the reward-to-go (8.12) would be partial sums, and the mean and optimal
baselines pool them over the rows); :class:`~pg_ext.torchrl.PGTrainer` drops such rows and
``PGTrainer.from_env`` refuses, at construction, a ``frames_per_batch`` that cannot hold whole
episodes; the suite's torchrl/PG settings give whole-episode batches on every task it runs.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor, ValueOperator

from benchmarks.config import hyperparameters
from benchmarks.suites import SUITES
from pg_ext.core.score import TrajectoryBatch, make_log_prob_fn, policy_gradient, policy_parameters
from pg_ext.envs import get_task
from pg_ext.torchrl import PGLoss, PGTrainer, TrajectoryLayoutError, make_batched_env

torch.set_num_threads(1)
pytestmark = [
    pytest.mark.filterwarnings("ignore:.*experimental/prototype feature:UserWarning"),
    pytest.mark.filterwarnings("ignore:split_trajs=True produces:UserWarning"),
]

OBS_DIM, ACT_DIM = 3, 2
VARIANTS = [("optimal", "whole"), ("optimal", "reward_to_go"), ("mean", "whole"), ("mean", "reward_to_go"),
            ("none", "whole"), ("none", "reward_to_go"), ("value", "reward_to_go")]
CUT = "needs whole episodes; row 1 ends at step 3 without an episode end"


def _create_mock_actor():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(OBS_DIM, 8), nn.Tanh(), nn.Linear(8, 2 * ACT_DIM))
    module = TensorDictModule(nn.Sequential(net, NormalParamExtractor()), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=Normal), net


def _create_mock_value():
    torch.manual_seed(1)
    return ValueOperator(MLP(in_features=OBS_DIM, out_features=1, num_cells=[8]), in_keys=["observation"])


def _create_seq_mock_data(batch=5, T=8, lengths=(8, 4, 6, 8, 2), cut=()):
    """(batch, T) trajectories, one per row, padded after ``lengths`` (a split_trajs layout);
    rows in ``cut`` end where the batch did, without a done flag, as a collector leaves the
    episode each env still has running."""
    g = torch.Generator().manual_seed(0)
    lengths = torch.as_tensor(lengths)
    done = torch.zeros(batch, T, 1, dtype=torch.bool)
    done[torch.arange(batch), lengths - 1] = True
    terminated = done.clone()
    for i in cut:
        done[i, lengths[i] - 1] = terminated[i, lengths[i] - 1] = False
    return TensorDict({
        "observation": torch.randn(batch, T, OBS_DIM, generator=g),
        "action": torch.randn(batch, T, ACT_DIM, generator=g),
        "step_count": torch.arange(T).expand(batch, T)[..., None].clone(),
        ("collector", "mask"): torch.arange(T)[None, :] < lengths[:, None],
        "next": {"observation": torch.randn(batch, T, OBS_DIM, generator=g),
                 "reward": torch.randn(batch, T, 1, generator=g),
                 "done": done, "terminated": terminated, "truncated": torch.zeros_like(done)},
    }, batch_size=[batch, T])


def _loss(baseline, form, **kwargs):
    actor, net = _create_mock_actor()
    critic = _create_mock_value() if baseline == "value" else None
    return PGLoss(actor, critic, baseline=baseline, form=form, **kwargs), net


def _grad(loss, net, td):
    for p in net.parameters():
        p.grad = None
    out = loss(td)
    out["loss_objective"].backward()
    return out.detach(), torch.cat([p.grad.reshape(-1) for p in net.parameters()])


# ------------------------------------------------------------------------------------ the loss


@pytest.mark.parametrize("baseline,form", VARIANTS)
def test_a_row_cut_by_the_end_of_the_batch_is_refused(baseline, form):
    loss, _ = _loss(baseline, form)
    td = _create_seq_mock_data(cut=[1])
    with pytest.raises(TrajectoryLayoutError, match=rf"PGLoss\(baseline='{baseline}'\) {CUT} \('next.done' is "
                                                    r"False there\).*frames_per_batch a multiple of num_envs x"):
        loss(td)
    assert isinstance(TrajectoryLayoutError(), ValueError)
    if baseline == "value":
        with pytest.raises(TrajectoryLayoutError, match=CUT):
            loss.value_loss(td)
    # a row without padding cut at the last column: a batched env's row, (n_envs, T)
    with pytest.raises(TrajectoryLayoutError, match="row 0 ends at step 7 without an episode end"):
        loss(_create_seq_mock_data(cut=[0]))


@pytest.mark.parametrize("baseline,form", VARIANTS)
def test_allow_partial_trajectories_accepts_cut_rows(baseline, form):
    loss, _ = _loss(baseline, form, allow_partial_trajectories=True)
    out = loss(_create_seq_mock_data(cut=[1, 3]))
    assert torch.isfinite(out["loss_objective"])


def test_an_episode_truncated_by_the_time_limit_is_whole():
    """TorchRL marks a time-limit end truncated and done (not terminated): a whole episode."""
    loss, _ = _loss("optimal", "reward_to_go")
    td = _create_seq_mock_data()
    td["next", "terminated"][0, 7] = False
    td["next", "truncated"][0, 7] = True
    loss(td)


@pytest.mark.parametrize("baseline,form", VARIANTS)
def test_a_batch_of_whole_episodes_gives_the_same_loss_as_before(baseline, form):
    """The check changes nothing on whole episodes: the loss equals the one that skips it
    (allow_partial_trajectories=True), bit for bit, and its gradient is core's estimate."""
    td = _create_seq_mock_data()
    loss, net = _loss(baseline, form)
    out, grad = _grad(loss, net, td)
    ref_loss, ref_net = _loss(baseline, form, allow_partial_trajectories=True)
    ref_out, ref_grad = _grad(ref_loss, ref_net, td)
    assert set(out.keys()) == set(ref_out.keys())
    assert all(torch.equal(out[k], ref_out[k]) for k in out.keys())
    assert torch.equal(grad, ref_grad)

    class Head(nn.Module):
        def __init__(self):
            super().__init__()
            self.net, self.extract = net, NormalParamExtractor()

        def forward(self, x):
            loc, scale = self.extract(self.net(x))
            return torch.distributions.Independent(Normal(loc, scale), 1)

    head = Head()
    values = None
    if baseline == "value":
        values = loss.critic_network(td.clone())["state_value"].squeeze(-1).detach()
    batch = TrajectoryBatch(td["observation"], td["action"], td["next", "reward"].squeeze(-1),
                            td["collector", "mask"].float(), values)
    core = policy_gradient(make_log_prob_fn(head), policy_parameters(head), batch, baseline=baseline, form=form,
                           gamma=loss.gamma, state_discount=loss.state_discount)
    torch.testing.assert_close(-grad, core.grad, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------------------ the trainer


def _pendulum_actor():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 2), NormalParamExtractor())
    return ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                              distribution_class=Normal)


@pytest.fixture
def pendulum():
    """2 batched Pendulum envs: episodes of 200 steps (the env's StepCounter)."""
    env = make_batched_env("classic/Pendulum-v1", 2, seed=0)
    yield env
    if not env.is_closed:
        env.close()


def test_from_env_refuses_a_frames_per_batch_that_cannot_hold_whole_episodes(pendulum):
    with pytest.raises(ValueError, match=r"frames_per_batch=300 cannot hold whole episodes: PGLoss\(baseline="
                                         r"'optimal'\) needs them, and 2 env\(s\) with episodes of up to 200 steps.*"
                                         r"multiple of 2 x 200 = 400 frames.*pass frames_per_batch=400"):
        PGTrainer.from_env(pendulum, actor=_pendulum_actor(), total_frames=600, frames_per_batch=300,
                           progress_bar=False)
    for baseline in ("none", "mean"):  # every baseline's returns are sums to the episode's end
        with pytest.raises(ValueError, match="frames_per_batch=600 cannot hold whole episodes"):
            PGTrainer.from_env(pendulum, actor=_pendulum_actor(), total_frames=600, frames_per_batch=600,
                               baseline=baseline, progress_bar=False)


def test_from_env_refuses_the_suites_old_setting_on_a_1000_step_task():
    """The issue's case: 8 envs x 1000-step episodes in 4000-frame batches (half episodes)."""
    env = make_batched_env("mujoco/Swimmer-v5", 8, seed=0)
    try:
        with pytest.raises(ValueError, match=r"frames_per_batch=4000 cannot hold whole episodes.*each env's row of "
                                             r"500 steps would end mid-episode.*frames_per_batch=8000"):
            PGTrainer.from_env(env, actor=_pendulum_actor(), total_frames=8000, frames_per_batch=4000,
                               progress_bar=False)
    finally:
        env.close()


@pytest.mark.parametrize("collector_kwargs,split_trajs,match", [
    ({"reset_at_each_iter": False}, True, "reset_at_each_iter=False carries episodes over"),
    ({"set_truncated": True}, True, "set_truncated=True marks the end of every batch as an episode end"),
    ({}, False, r"split_trajs=False .* must be num_envs x the episode length, 2 x 200 = 400; got 800"),
])
def test_from_env_refuses_collection_that_cuts_episodes(pendulum, collector_kwargs, split_trajs, match):
    with pytest.raises(ValueError, match=match):
        PGTrainer.from_env(pendulum, actor=_pendulum_actor(), total_frames=800, frames_per_batch=800,
                           split_trajs=split_trajs, collector_kwargs=collector_kwargs, progress_bar=False)


def test_from_env_builds_whole_episode_batches_and_the_opt_out(pendulum):
    trainer = PGTrainer.from_env(pendulum, actor=_pendulum_actor(), total_frames=800, frames_per_batch=800,
                                 progress_bar=False)
    trainer.train()
    assert trainer.collected_frames == 800 and trainer.discarded_frames == 0 and trainer._optim_count == 1
    env = make_batched_env("classic/Pendulum-v1", 2, seed=0)
    partial = PGTrainer.from_env(env, actor=_pendulum_actor(), total_frames=300, frames_per_batch=300,
                                 loss_kwargs={"allow_partial_trajectories": True}, progress_bar=False)
    partial.train()  # asked for: cut episodes are trained on
    assert partial.collected_frames == 300 and partial.discarded_frames == 0


def test_the_trainer_drops_the_rows_cut_by_the_end_of_the_batch(pendulum):
    """With split_trajs=True and early terminations, each env's last episode of a batch is
    usually cut; the trainer's update sees the whole ones only, as if they were the batch."""
    trainer = PGTrainer.from_env(pendulum, actor=_pendulum_actor(), total_frames=400, frames_per_batch=400,
                                 progress_bar=False)
    whole = _create_seq_mock_data()
    assert trainer._process_optim_batch_hook(whole) is whole  # nothing cut: the batch itself
    td = _create_seq_mock_data(cut=[1, 4])
    assert trainer._process_batch_hook(td) is td  # once per collected batch: counts the cut rows' frames
    for _ in range(3):  # every optimisation step (epochs, steps per batch) drops them, none counts them again
        kept = trainer._process_optim_batch_hook(td)
    assert kept.batch_size == (3, 8) and trainer.discarded_frames == 4 + 2
    assert torch.equal(kept["observation"], td["observation"][[0, 2, 3]])
    everything_cut = _create_seq_mock_data(cut=range(5))
    assert trainer._process_optim_batch_hook(everything_cut) is everything_cut  # the loss refuses it
    with pytest.raises(TrajectoryLayoutError, match="row 0 ends at step 7"):
        _loss("optimal", "reward_to_go")[0](everything_cut)
    trainer.collector.shutdown()


def test_the_trainer_trains_on_an_env_whose_episodes_end_early():
    """CartPole's episodes terminate early: every batch (2 envs x 500 steps, reset at each
    batch) ends mid-episode in some env; training goes on, on the whole episodes."""
    env = make_batched_env("classic/CartPole-v1", 2, seed=0)
    torch.manual_seed(0)
    actor = ProbabilisticActor(TensorDictModule(nn.Linear(4, 2), ["observation"], ["logits"]), in_keys=["logits"],
                               distribution_class=OneHotCategorical, spec=env.action_spec)
    seen = []
    trainer = PGTrainer.from_env(env, actor=actor, total_frames=2000, frames_per_batch=1000, progress_bar=False)
    trainer.register_op("process_optim_batch", lambda batch: seen.append(batch.clone()))
    trainer.train()
    assert trainer.collected_frames == 2000 and trainer._optim_count == 2 and trainer.discarded_frames > 0
    for batch in seen:  # what the loss got: one whole episode per row
        mask = batch["collector", "mask"]
        last = mask & ~torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], 1)
        assert bool(batch["next", "done"].squeeze(-1)[last].all()) and int(last.sum()) == batch.shape[0]
    assert sum(int(b["collector", "mask"].sum()) for b in seen) + trainer.discarded_frames == 2000


# ------------------------------------------------------------------------------------ the suite


def _suite_tasks() -> list[str]:
    """Every suite's tasks: torchrl/PG runs on any of them with --algos (the quick suite has no torchrl/PG)."""
    return sorted({task for suite in SUITES.values() for task in suite.tasks})


@pytest.mark.parametrize("task", _suite_tasks())
def test_the_suites_torchrl_pg_batches_are_whole_episodes(task):
    """frames_per_batch from the YAML (benchmarks.config.hyperparameters) is a multiple of
    n_envs x the task's horizon, so each env's row holds whole episodes and from_env accepts it."""
    hp = hyperparameters("torchrl/PG", task)
    n_envs, frames = int(hp.get("n_envs", 1)), int(hp["frames_per_batch"])
    horizon = get_task(task).horizon
    assert frames % (n_envs * horizon) == 0, (task, frames, n_envs, horizon)
    assert frames // n_envs >= horizon


def test_the_suite_covers_the_issues_tasks():
    assert {"classic/Pendulum-v1", "mujoco/HalfCheetah-v5", "mujoco/Hopper-v5", "mujoco/Swimmer-v5",
            "dmc/cartpole-swingup", "dmc/cheetah-run"} <= set(_suite_tasks())
