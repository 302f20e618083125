"""pg_ext.sb3.PG and pg_ext.sb3.QVAC as SB3 algorithms: what is particular to them (runs of each
option, rollouts, resumed training, VecNormalize, the glue adding no math, bad hyperparameters,
learning). The SB3 contract they share with CEM and LSRS is in test_sb3_contract.py.
"""

import copy
import os

import numpy as np
import pytest
import torch
from helpers_sb3 import CARTPOLE, PENDULUM, CountingCallback, state_equal
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    EvalCallback,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecNormalize

from pg_ext.core.critics import advantage
from pg_ext.core.returns import reward_to_go
from pg_ext.core.score import (
    TrajectoryBatch,
    make_log_prob_fn,
    policy_gradient,
    policy_parameters,
    weighted_trajectory_scores,
)
from pg_ext.envs import make_vec_env
from pg_ext.sb3.ac_policies import LinearActorPolicy
from pg_ext.sb3.pg import PG
from pg_ext.sb3.qvac import QVAC

torch.set_num_threads(1)

TINY = dict(n_steps=40, n_critic_epochs=2, critic_batch_size=64)


def _env(task=PENDULUM, n_envs=2, seed=0):
    return make_vec_env(task, n_envs, seed=seed)


def _flat(model):
    return torch.cat([p.detach().reshape(-1) for p in model.policy.parameters()]).clone()


# --------------------------------------------------------------------------- runs


@pytest.mark.parametrize("task", [PENDULUM, CARTPOLE])
@pytest.mark.parametrize("baseline", ["none", "mean", "optimal", "value"])
def test_pg_runs(task, baseline):
    model = PG("MlpPolicy", _env(task), baseline=baseline, seed=0, **TINY)
    model.learn(200)
    assert model.num_timesteps >= 200
    assert np.isfinite(_flat(model).numpy()).all()
    assert model.rollout_buffer.n_episodes >= 2


@pytest.mark.parametrize("task", [PENDULUM, CARTPOLE])
def test_pg_trajectory_returns(task):
    model = PG("MlpPolicy", _env(task), baseline="optimal", returns="trajectory", seed=0, **TINY)
    model.learn(200)
    assert np.isfinite(_flat(model).numpy()).all()


@pytest.mark.parametrize("task", [PENDULUM, CARTPOLE])
@pytest.mark.parametrize("critic", ["mlp", "linear", "quadratic"])
def test_qvac_runs(task, critic):
    model = QVAC("MlpPolicy", _env(task), critic=critic, consistency_coef=0.5, seed=0, **TINY)
    model.learn(200)
    assert model.num_timesteps >= 200
    assert model.q_critic.kind == model.v_critic.kind == critic
    for m in (model.policy, model.q_critic, model.v_critic):
        assert all(torch.isfinite(p).all() for p in m.parameters())


@pytest.mark.parametrize("task", [PENDULUM, CARTPOLE])
def test_qvac_step_rollouts_are_exact_and_carry_episodes_over(task):
    """rollout="steps": every rollout is exactly n_steps VecEnv steps, one on_step each, and
    the next rollout starts where the last one stopped (no reset between updates)."""
    n_envs, n_steps = 2, 7
    model = QVAC("MlpPolicy", _env(task, n_envs), rollout="steps", n_steps=n_steps, n_critic_epochs=1, seed=0)
    counter = CountingCallback()
    starts = []

    class FirstObs(BaseCallback):
        def _on_rollout_start(self) -> None:
            starts.append(np.array(self.model._last_obs, copy=True))

        def _on_step(self) -> bool:
            return True

    model.learn(5 * n_steps * n_envs, callback=CallbackList([counter, FirstObs()]))
    assert model.num_timesteps == 5 * n_steps * n_envs  # no overshoot: no episode is waited for
    assert counter.steps == 5 * n_steps and counter.rollouts == 5 and model._n_updates == 5
    assert model.rollout_buffer.size() == n_steps * n_envs
    last = model.rollout_buffer.segments
    # the buffer's pieces per env add up to n_steps; a piece that did not end is uncounted
    for i in range(n_envs):
        assert sum(len(s) for s in last if s.env_index == i) == n_steps
    assert not any(s.counted for s in last if not s.complete)
    if task == PENDULUM:  # 200-step episodes: none starts and ends within 7 steps
        assert not any(s.counted for s in last)
    # carried over: rollout k+1 starts from rollout k's last observation, not from a reset
    assert not np.array_equal(starts[1], starts[2])
    reset_model = QVAC("MlpPolicy", _env(task, n_envs), n_steps=n_steps, n_critic_epochs=1, seed=0)
    reset_model.learn(2 * n_steps * n_envs)
    assert reset_model.num_timesteps > 2 * n_steps * n_envs  # episodes mode waits for the episodes' ends


def test_qvac_rollout_mode_is_saved(tmp_path):
    model = QVAC("MlpPolicy", _env(), rollout="steps", n_steps=5, n_critic_epochs=1, seed=0)
    model.learn(50)
    model.save(tmp_path / "qvac")
    loaded = QVAC.load(tmp_path / "qvac", env=_env())
    assert loaded.rollout == "steps" and loaded.whole_episodes is False
    obs = _env().reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    loaded.learn(20)
    assert loaded.num_timesteps == 20


def test_qvac_rejects_an_unknown_rollout():
    with pytest.raises(ValueError, match="rollout 'segments'"):
        QVAC("MlpPolicy", _env(), rollout="segments")


@pytest.mark.parametrize("cls", [PG, QVAC])
@pytest.mark.parametrize("task", [PENDULUM, CARTPOLE])
def test_entropy_bonus_and_clipping(cls, task):
    model = cls("MlpPolicy", _env(task), ent_coef=0.01, max_grad_norm=0.5, seed=0, **TINY)
    model.learn(200)
    assert np.isfinite(_flat(model).numpy()).all()


def test_linear_policy_on_lqr():
    model = PG("LinearPolicy", _env("lqr/dean", 2), baseline="mean", **TINY, seed=0)
    assert isinstance(model.policy, LinearActorPolicy)
    names = [n for n, _ in model.policy.named_parameters()]
    assert names == ["log_std", "mean_net.0.weight"]  # u ~ N(K x, sigma^2): no bias
    assert model.policy.mean_net[0].weight.shape == (3, 3)
    assert torch.count_nonzero(model.policy.mean_net[0].weight) == 0
    model.learn(300)
    assert np.isfinite(_flat(model).numpy()).all()
    QVAC("LinearPolicy", _env("lqr/dean", 2), critic="quadratic", **TINY, seed=0).learn(200)
    assert PG("LinearPolicy", "lqr/dean", **TINY).n_envs == 1  # a task id as the env


def test_policy_kwargs_like_sb3():
    kw = dict(net_arch=dict(pi=[32], vf=[16]), activation_fn=torch.nn.ReLU, log_std_init=-1.0)
    model = QVAC("MlpPolicy", _env(), policy_kwargs=kw, seed=0, **TINY)
    linears = [m for m in model.policy.mean_net if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [32, 1]
    assert any(isinstance(m, torch.nn.ReLU) for m in model.policy.mean_net)
    assert torch.allclose(model.policy.log_std, torch.full((1,), -1.0))
    assert [m.out_features for m in model.q_critic.net if isinstance(m, torch.nn.Linear)] == [16, 1]
    assert [m.out_features for m in model.v_critic.net if isinstance(m, torch.nn.Linear)] == [16, 1]
    pg = PG("MlpPolicy", _env(), baseline="value", policy_kwargs=dict(net_arch=[8, 8]), seed=0, **TINY)
    assert [m.out_features for m in pg.policy.mean_net if isinstance(m, torch.nn.Linear)] == [8, 8, 1]


def test_rollouts_are_whole_episodes():
    env = _env(CARTPOLE, 3)
    model = PG("MlpPolicy", env, baseline="mean", seed=0, n_steps=30)
    model.learn(1)
    buf = model.rollout_buffer
    counted = buf.select(True)
    assert counted and all(s.complete for s in counted)
    # every env's counted episodes cover its first 30 steps at least
    for i in range(3):
        assert sum(len(s) for s in counted if s.env_index == i) >= 30
    batch = buf.trajectory_batch()
    assert batch.n == len(counted)
    assert torch.equal(batch.mask.sum(1).long(), torch.tensor([len(s) for s in counted]))
    # the Monitor's episode lengths are the completed episodes' lengths
    lengths = sorted(len(s) for s in buf.segments if s.complete)
    assert sorted(int(e["l"]) for e in model.ep_info_buffer) == lengths
    assert model.num_timesteps == 3 * max(sum(len(s) for s in buf.segments if s.env_index == i) for i in range(3))


# --------------------------------------------------------------------------- save / load
# (the round trip, set_env, get/set_parameters, callbacks, logging, bad spaces, NaN rewards:
# test_sb3_contract.py)


@pytest.mark.parametrize("cls,kwargs", [(PG, dict(baseline="value")), (PG, dict(baseline="optimal")),
                                        (QVAC, dict(consistency_coef=0.1))])
@pytest.mark.parametrize("task", [PENDULUM, CARTPOLE])
def test_continued_training_equals_uninterrupted(tmp_path, cls, kwargs, task):
    def fresh():
        return cls("MlpPolicy", _env(task, 2, seed=3), seed=7, **kwargs, **TINY)

    first = fresh()
    first.learn(1)  # exactly one update
    n1 = first.num_timesteps
    first.save(tmp_path / "half.zip")
    straight = fresh()
    straight.learn(n1 + 1)  # the same update, then a second one, in one call
    assert first._n_updates == 1 and straight._n_updates == 2
    resumed = cls.load(tmp_path / "half.zip", env=_env(task, 2, seed=3))
    resumed.learn(1, reset_num_timesteps=False)
    assert resumed._n_updates == 2 and resumed.num_timesteps == straight.num_timesteps
    for name, state in straight.get_parameters().items():
        assert state_equal(state, resumed.get_parameters()[name]), name
    obs = _env(task).reset()
    np.testing.assert_array_equal(straight.predict(obs, deterministic=True)[0],
                                  resumed.predict(obs, deterministic=True)[0])


# --------------------------------------------------------------------------- VecNormalize


@pytest.mark.parametrize("cls", [PG, QVAC])
def test_vec_normalize(tmp_path, cls):
    env = VecNormalize(_env(PENDULUM, 2), gamma=0.99)
    model = cls("MlpPolicy", env, seed=0, **TINY)
    model.learn(300)
    assert model.get_vec_normalize_env() is env
    assert env.obs_rms.count > 300
    model.save(tmp_path / "m.zip")
    env.save(str(tmp_path / "vn.pkl"))
    venv = VecNormalize.load(str(tmp_path / "vn.pkl"), _env(PENDULUM, 2))
    loaded = cls.load(tmp_path / "m.zip", env=venv)
    loaded.learn(100, reset_num_timesteps=False)


# --------------------------------------------------------------------------- the glue adds no math


def _manual_batch(buffer, values=None):
    """The counted episodes padded by hand, straight from the stored segments."""
    segs = [s for s in buffer.segments if s.counted]
    T = max(len(s) for s in segs)
    n, d, m = len(segs), segs[0].obs.shape[1], segs[0].actions.shape[1]
    obs, act, rew, mask = np.zeros((n, T, d)), np.zeros((n, T, m)), np.zeros((n, T)), np.zeros((n, T))
    for i, s in enumerate(segs):
        L = len(s)
        obs[i, :L], act[i, :L], rew[i, :L], mask[i, :L] = s.obs, s.actions, s.rewards, 1
    return TrajectoryBatch(obs, act, rew, mask, values, dtype=torch.float32)


@pytest.mark.parametrize("task", [PENDULUM, CARTPOLE])
@pytest.mark.parametrize("baseline,returns", [("none", "reward_to_go"), ("mean", "trajectory"),
                                              ("optimal", "trajectory"), ("optimal", "reward_to_go"),
                                              ("value", "reward_to_go")])
def test_pg_update_is_core_policy_gradient(task, baseline, returns):
    lr = 0.01
    model = PG("MlpPolicy", _env(task), baseline=baseline, returns=returns, learning_rate=lr, seed=0,
               policy_kwargs=dict(optimizer_class=torch.optim.SGD), **TINY)
    model.learn(200)  # warm the critic so the value baseline is not zero
    model._setup_learn(0, None)
    assert model.collect_rollouts(model.env, model._init_callback(None), model.rollout_buffer, model.n_steps)
    values = None
    if baseline == "value":
        with torch.no_grad():
            values = model.v_critic(_manual_batch(model.rollout_buffer).obs)
    batch = _manual_batch(model.rollout_buffer, values)
    expected = policy_gradient(make_log_prob_fn(model.policy), policy_parameters(model.policy), batch,
                               baseline=baseline, form="whole" if returns == "trajectory" else "reward_to_go",
                               gamma=model.gamma, state_discount=False,
                               # the default running estimate reads the earlier updates' history
                               optimal_estimate=model.baseline_estimate, mean_estimate=model.baseline_estimate,
                               history=model.baseline_history, history_decay=model.baseline_decay)
    before = _flat(model)
    model.train()
    torch.testing.assert_close(_flat(model) - before, lr * expected.grad, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("normalize", [False, True])
@pytest.mark.parametrize("task", [PENDULUM, CARTPOLE])
def test_qvac_update_is_core_advantage_gradient(task, normalize):
    lr = 0.01
    model = QVAC("MlpPolicy", _env(task), learning_rate=lr, seed=0, consistency_coef=0.1,
                 normalize_advantage=normalize, policy_kwargs=dict(optimizer_class=torch.optim.SGD), **TINY)
    model.learn(200)
    model._setup_learn(0, None)
    assert model.collect_rollouts(model.env, model._init_callback(None), model.rollout_buffer, model.n_steps)
    before_policy = copy.deepcopy(model.policy)
    q_before = copy.deepcopy(model.q_critic.state_dict())
    before = _flat(model)
    model.train()
    assert not state_equal(q_before, model.q_critic.state_dict())  # the critics were fitted first
    # (8.17) with the fitted critics, on every stored segment, by hand
    segs = model.rollout_buffer.segments
    T = max(len(s) for s in segs)
    obs = torch.zeros(len(segs), T, segs[0].obs.shape[1])
    act = torch.zeros(len(segs), T, segs[0].actions.shape[1])
    mask = torch.zeros(len(segs), T)
    for i, s in enumerate(segs):
        obs[i, :len(s)], act[i, :len(s)], mask[i, :len(s)] = torch.as_tensor(s.obs), torch.as_tensor(s.actions), 1
    u = act if task == PENDULUM else torch.nn.functional.one_hot(act[..., 0].long(), 2).float()
    with torch.no_grad():
        a = advantage(model.q_critic, model.v_critic, obs, u) * mask
    if normalize:  # divided by the population std over the real steps, not centred
        real = a[mask > 0]
        a = a / (real - real.mean()).pow(2).mean().sqrt()
    g = weighted_trajectory_scores(make_log_prob_fn(before_policy), policy_parameters(before_policy), obs, act, a)
    torch.testing.assert_close(_flat(model) - before, lr * g.mean(0), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("task", [PENDULUM, CARTPOLE])
def test_qvac_surrogate_first_step_is_the_step_mean_of_8_17(task):
    """n_actor_epochs=1 on the whole rollout with a clip_range: one step at ratio 1, whose
    gradient is (8.17) averaged over the N real steps (not the n segments): with SGD,
    delta theta = lr (1/N) sum_i sum_k a_ik grad log u_theta(u_ik | x_ik)."""
    lr = 0.01
    model = QVAC("MlpPolicy", _env(task), learning_rate=lr, seed=0, critic_target="lambda", clip_range=0.2,
                 policy_kwargs=dict(optimizer_class=torch.optim.SGD), **TINY)
    model.learn(200)
    model._setup_learn(0, None)
    assert model.collect_rollouts(model.env, model._init_callback(None), model.rollout_buffer, model.n_steps)
    before_policy = copy.deepcopy(model.policy)
    before = _flat(model)
    model.train()
    p = model.advantage_weights()  # the critics as fitted by that update; the advantage it used
    g = weighted_trajectory_scores(make_log_prob_fn(before_policy), policy_parameters(before_policy), p["obs"],
                                   p["actions"], p["advantage"])
    n_real = float(p["mask"].sum())
    torch.testing.assert_close(_flat(model) - before, lr * g.sum(0) / n_real, rtol=1e-4, atol=1e-6)
    assert model.logger.name_to_value["train/clip_fraction"] == 0.0  # one step: ratio 1 throughout


@pytest.mark.parametrize("lam", [0.0, 1.0])
def test_qvac_lambda_targets_bootstrap_at_cuts_and_stop_at_terminations(lam):
    """critic_target="lambda" on CartPole's whole episodes (which terminate) and Pendulum's
    cut segments: lam = 0 gives r + gamma (1 - term) v(x'); lam = 1 gives each terminated
    episode's discounted reward-to-go (8.12), with no bootstrap."""
    for task in (CARTPOLE, PENDULUM):
        model = QVAC("MlpPolicy", _env(task), rollout="steps" if task == PENDULUM else "episodes", seed=0,
                     critic_target="lambda", gae_lambda=lam, gamma=0.9, **TINY)
        model.learn(100)
        tr = model._transitions(counted_only=False)
        targets = model.lambda_targets(tr)
        with torch.no_grad():
            next_v = model.v_critic(tr["next_obs"])
        if lam == 0.0:
            expected = tr["rewards"] + 0.9 * (~tr["terminated"]).float() * next_v
            torch.testing.assert_close(targets, expected)
            continue
        ends = torch.nonzero(tr["ends"]).flatten().tolist()
        start = 0
        for end in ends:
            seg = slice(start, end + 1)
            expected = torch.as_tensor(reward_to_go(tr["rewards"][seg].numpy(), 0.9))
            if not tr["terminated"][end]:  # a cut: gamma^(L-k) v(final obs) on top
                expected = expected + 0.9 ** torch.arange(end + 1 - start, 0, -1) * next_v[end]
            torch.testing.assert_close(targets[seg], expected.to(targets.dtype))
            start = end + 1
        assert start == len(targets)
        if task == CARTPOLE:
            assert tr["terminated"].any()


def test_qvac_surrogate_options_are_saved_and_logged(tmp_path):
    model = QVAC("MlpPolicy", _env(), critic_target="lambda", gae_lambda=0.8, n_actor_epochs=3, actor_batch_size=16,
                 clip_range=0.1, seed=0, **TINY)
    model.learn(100)
    for key in ("train/clip_fraction", "train/approx_kl", "train/entropy", "train/std"):
        assert np.isfinite(model.logger.name_to_value[key]), key
    model.save(tmp_path / "qvac")
    loaded = QVAC.load(tmp_path / "qvac", env=_env())
    assert (loaded.critic_target, loaded.gae_lambda, loaded.n_actor_epochs, loaded.actor_batch_size,
            loaded.clip_range) == ("lambda", 0.8, 3, 16, 0.1)
    obs = _env().reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("kwargs, message", [
    (dict(critic_target="mc"), "unknown critic_target 'mc'"),
    (dict(gae_lambda=1.5), "gae_lambda must be in"),
    (dict(n_actor_epochs=0), "n_actor_epochs must be >= 1; got 0"),
    (dict(actor_batch_size=0), "actor_batch_size must be >= 1 or None; got 0"),
    (dict(clip_range=0.0), "clip_range must be > 0"),
])
def test_qvac_names_bad_surrogate_options(kwargs, message):
    with pytest.raises(ValueError, match=message):
        QVAC("MlpPolicy", _env(), **kwargs)


# --------------------------------------------------------------------------- bad input


def test_bad_hyperparameters():
    with pytest.raises(ValueError, match="baseline"):
        PG("MlpPolicy", _env(), baseline="median")
    with pytest.raises(ValueError, match="reward_to_go"):
        PG("MlpPolicy", _env(), baseline="value", returns="trajectory")
    with pytest.raises(ValueError, match="critic"):
        QVAC("MlpPolicy", _env(), critic="cubic")
    with pytest.raises(ValueError, match="ActorPolicy"):
        from pg_ext.sb3.policies import MlpPolicy as SearchMlp
        PG(SearchMlp, _env())


# --------------------------------------------------------------------------- learning


@pytest.mark.slow
def test_pg_solves_cartpole():
    """PG (optimal baseline, reward-to-go) solves CartPole-v1: mean return >= 475 over 10
    deterministic episodes of a fresh env, within 150k env steps (8 envs, n_steps 250,
    Adam 1e-2). Training stops once an EvalCallback sees a 10-episode mean >= 490."""
    env = make_vec_env(CARTPOLE, 8, seed=0)
    stop = StopTrainingOnRewardThreshold(reward_threshold=490, verbose=0)
    eval_cb = EvalCallback(make_vec_env(CARTPOLE, 1, seed=100), callback_on_new_best=stop, eval_freq=1000,
                           n_eval_episodes=10, deterministic=True, verbose=0)
    model = PG("MlpPolicy", env, baseline="optimal", learning_rate=1e-2, n_steps=250, seed=0)
    model.learn(150_000, callback=eval_cb)
    mean, _ = evaluate_policy(model, make_vec_env(CARTPOLE, 1, seed=200), n_eval_episodes=10, deterministic=True)
    assert mean >= 475, (mean, model.num_timesteps)


def test_qvac_learns_lqr():
    """QVAC with quadratic critics (exact for LQR) and the linear policy u ~ N(K x, sigma^2) on
    lqr/dean: the exact return J(K) of the learned gain is better than -30 after 8000 env steps
    (K = 0: -64.2; the Riccati optimum: -11.9)."""
    from pg_ext.envs import DEAN

    model = QVAC("LinearPolicy", make_vec_env("lqr/dean", 4, seed=0), learning_rate=0.01, n_steps=100,
                 critic="quadratic", critic_learning_rate=0.01, consistency_coef=1.0,
                 policy_kwargs=dict(log_std_init=-1.0), seed=0)
    model.learn(8000)
    gain = model.policy.mean_net[0].weight.detach().double().numpy()
    assert DEAN.exact_return(gain, 0.0) > -30.0


@pytest.mark.slow
def test_qvac_learns_pendulum():
    """QVAC with the chapter's critics (MLP q by (8.14), v by (8.16), 10 epochs of 64-sample SGD)
    and an actor that takes 10 passes of 64-sample clipped-surrogate steps per rollout (PPO's
    update sizes: 4 envs x 1024 steps, Adam 1e-3, gamma 0.9) on Pendulum-v1: mean over 10
    deterministic episodes >= -400 after 49,152 env steps (12 updates); the untrained policy is
    far below the bar. With one (8.17) step per rollout (the defaults) QVAC does not learn
    Pendulum in 1M steps: the clipped-surrogate passes are what this test needs. Measured
    returns: README and benchmarks/results/."""
    model = QVAC("MlpPolicy", make_vec_env(PENDULUM, 4, seed=0), gamma=0.9, rollout="steps", n_steps=1024,
                 n_critic_epochs=10, critic_batch_size=64, critic_learning_rate=1e-3, learning_rate=1e-3,
                 n_actor_epochs=10, actor_batch_size=64, clip_range=0.2, max_grad_norm=0.5,
                 normalize_advantage=True, policy_kwargs=dict(log_std_init=0.0), seed=0)
    model.learn(49_152)
    mean, _ = evaluate_policy(model, make_vec_env(PENDULUM, 1, seed=1000), n_eval_episodes=10, deterministic=True)
    assert mean >= -400, mean


def test_example_script_runs_unchanged(tmp_path):
    """examples/sb3_pg_qvac.py, written for PPO, with PG and QVAC swapped in (tiny budget)."""
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), os.pardir, "examples", "sb3_pg_qvac.py")
    spec = importlib.util.spec_from_file_location("sb3_pg_qvac_example", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    for cls in (PG, QVAC):
        workdir = tmp_path / cls.__name__
        workdir.mkdir()
        assert np.isfinite(example.train_and_evaluate(cls, "CartPole-v1", 600, str(workdir)))
        assert (workdir / "model.zip").exists() and (workdir / "vecnormalize.pkl").exists()
