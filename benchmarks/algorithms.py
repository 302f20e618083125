"""How each algorithm of the suite is trained and evaluated: one runner per framework.

Every runner takes (algorithm, task, seed, budget, evaluation schedule) and returns a
learning curve of deterministic evaluations, the env steps it took and its wall time
(evaluation excluded). SB3 algorithms, the frameworks' and ours alike, share one runner:
ours are drop-in SB3 classes, so the same code trains PPO and LSRS.
"""

from __future__ import annotations

import importlib
import math
import time
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Callable

import numpy as np

from pg_ext.core.configs import PG_DEFAULTS

from .config import hyperparameters, resolve_policy_kwargs, split_variant
from .zoo_settings import with_schedules


@dataclass
class RunOutcome:
    """What one training run produced."""

    curve: list[tuple[int, float]]  # (env steps, mean deterministic eval return)
    final_return: float
    final_return_std: float
    timesteps: int
    train_seconds: float
    eval_seconds: float
    config: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EvalSchedule:
    """Evaluate every ``every`` env steps with ``episodes`` episodes; ``final_episodes`` at the end."""

    every: int
    episodes: int = 3
    final_episodes: int = 5


# --------------------------------------------------------------------------------------
# SB3 (the frameworks' PPO/A2C, sb3-contrib ARS, and pg_ext.sb3's classes)
# --------------------------------------------------------------------------------------

_SB3_CLASSES = {
    "sb3/PPO": ("stable_baselines3", "PPO", {}),
    "sb3/A2C": ("stable_baselines3", "A2C", {}),
    "sb3contrib/ARS": ("sb3_contrib", "ARS", {}),
    "sb3/LSRS": ("pg_ext.sb3", "LSRS", {}),
    # ablation: ARS V2's per-iteration frozen state statistics replaced by SB3's VecNormalize,
    # which updates its statistics at every step (what sb3-contrib ARS does)
    "sb3/LSRS-vecnormalize": ("pg_ext.sb3", "LSRS", {"normalize_observations": False, "normalize": "obs"}),
    "sb3/CEM": ("pg_ext.sb3", "CEM", {}),
    "sb3/PG-none": ("pg_ext.sb3", "PG", {"baseline": "none"}),
    "sb3/PG-mean": ("pg_ext.sb3", "PG", {"baseline": "mean"}),
    "sb3/PG-optimal": ("pg_ext.sb3", "PG", {"baseline": "optimal"}),
    "sb3/PG-value": ("pg_ext.sb3", "PG", {"baseline": "value"}),
    "sb3/QVAC": ("pg_ext.sb3", "QVAC", {}),
}


def _sb3_class(algorithm: str):
    module, name, fixed = _SB3_CLASSES[split_variant(algorithm)[0]]
    try:
        return getattr(importlib.import_module(module), name), fixed
    except (ImportError, AttributeError) as err:
        raise RuntimeError(f"{algorithm}: {module}.{name} is not available ({err})") from err


def sb3_setup(task_id: str, hyperparameters: dict[str, Any], seed: int, eval_seed: int):
    """(training VecEnv, evaluation VecEnv, policy, the class's keywords) from a hyperparameter file's plain data:
    ``n_envs`` copies seeded from ``seed``, VecNormalize as ``normalize`` says (True: observations and rewards,
    the latter discounted by ``normalize_gamma``; "obs": observations only), ``policy_kwargs``' activation
    names as torch classes and the zoo's ``lin_<x>`` as schedules."""
    from stable_baselines3.common.vec_env import VecNormalize

    from pg_ext.envs import make_vec_env

    hp = dict(hyperparameters)
    n_envs = int(hp.pop("n_envs", 1))
    normalize = hp.pop("normalize", False)
    normalize_gamma = hp.pop("normalize_gamma", 0.99)  # the reward normaliser's discount (VecNormalize's default)
    policy = hp.pop("policy", "MlpPolicy")
    if "policy_kwargs" in hp:
        hp["policy_kwargs"] = resolve_policy_kwargs(hp["policy_kwargs"])
    env = make_vec_env(task_id, n_envs=n_envs, seed=seed)
    eval_env = make_vec_env(task_id, n_envs=1, seed=eval_seed)
    if normalize:
        env = VecNormalize(env, norm_obs=True, norm_reward=normalize != "obs", gamma=normalize_gamma)
        eval_env = VecNormalize(eval_env, norm_obs=True, norm_reward=False, training=False)
    return env, eval_env, policy, with_schedules(hp)


def run_sb3(algorithm: str, task_id: str, seed: int, budget: int, schedule: EvalSchedule) -> RunOutcome:
    """Train an SB3-style class on ``make_vec_env(task_id)`` with an evaluation callback."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecNormalize, sync_envs_normalization


    torch.set_num_threads(1)
    cls, fixed = _sb3_class(algorithm)
    hp = {**hyperparameters(algorithm, task_id), **fixed}
    config = dict(hp)
    env, eval_env, policy, hp = sb3_setup(task_id, hp, seed, seed + 10_000)
    normalize = isinstance(env, VecNormalize)
    model = cls(policy, env, seed=seed, verbose=0, **hp)
    if split_variant(algorithm)[0].startswith("sb3/PG-"):
        # PG's step and a Gaussian's initial std come from PGConfig where the file is silent; they changed (issue #20)
        config.setdefault("learning_rate", float(model.lr_schedule(1.0)))
        if model.policy.kind == "gaussian":
            config.setdefault("log_std_init", float(model.policy.log_std_init))

    curve: list[tuple[int, float]] = []
    timers = {"eval": 0.0}

    def evaluate(episodes: int) -> tuple[float, float]:
        start = time.perf_counter()
        if normalize:
            sync_envs_normalization(model.get_env(), eval_env)
        mean, std = evaluate_policy(model, eval_env, n_eval_episodes=episodes, deterministic=True)
        timers["eval"] += time.perf_counter() - start
        return float(mean), float(std)

    class Curve(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next_eval = schedule.every

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                curve.append((int(self.num_timesteps), evaluate(schedule.episodes)[0]))
                while self.next_eval <= self.num_timesteps:
                    self.next_eval += schedule.every
            return True

    curve.append((0, evaluate(schedule.episodes)[0]))
    eval_before = timers["eval"]
    start = time.perf_counter()
    model.learn(total_timesteps=budget, callback=Curve())
    # the evaluations made inside learn() are not training time
    elapsed = time.perf_counter() - start - (timers["eval"] - eval_before)
    final_mean, final_std = evaluate(schedule.final_episodes)
    curve.append((int(model.num_timesteps), final_mean))
    env.close()
    eval_env.close()
    return RunOutcome(curve, final_mean, final_std, int(model.num_timesteps), elapsed, timers["eval"], config)


# --------------------------------------------------------------------------------------
# TorchRL (the framework's PPO and A2C trainers; pg_ext.torchrl's parts)
# --------------------------------------------------------------------------------------


def _continuous_action_spec(env):
    """(action spec, observation size, action size, one sub-env's low and high bounds) of a TorchRL env with a
    continuous action space (ValueError otherwise). One sub-env's bounds: a batched env's spec has a leading
    batch axis that must not reach TanhNormal, which broadcasts low/high against (batch, time, act_dim) samples."""
    import torch

    spec = env.action_spec
    if not hasattr(spec, "space") or spec.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"the TorchRL runners need a continuous action space; got {type(spec).__name__}")
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], spec.shape[-1]
    return spec, obs_dim, act_dim, spec.space.low.reshape(-1, act_dim)[0], spec.space.high.reshape(-1, act_dim)[0]


def _torchrl_actor_critic(env, hidden: list[int], initial_scale: float = 1.0):
    """An MLP TanhNormal actor and an MLP value critic, built the way TorchRL's examples do; the
    actor's scale is ``initial_scale`` where its net outputs 0 (NormalParamExtractor's biased softplus)."""
    import torch
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

    spec, obs_dim, act_dim, low, high = _continuous_action_spec(env)
    actor_net = torch.nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=hidden, activation_class=torch.nn.Tanh),
        NormalParamExtractor(scale_mapping=f"biased_softplus_{initial_scale}"),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high}, return_log_prob=True,
    )
    critic = ValueOperator(
        MLP(in_features=obs_dim, out_features=1, num_cells=hidden, activation_class=torch.nn.Tanh),
        in_keys=["observation"],
    )
    return actor, critic


def torchrl_reference_models(env, hidden: list[int], scale_lb: float | None = None):
    """The actor and critic TorchRL's own MuJoCo PPO and A2C examples build (sota-implementations/ppo and
    /a2c, utils_mujoco.py): tanh MLPs, orthogonal weights (gain 1 for the actor, 0.01 for the critic) and zero
    biases, the actor's loc only with a state-independent scale (AddStateIndependentNormalScale), a TanhNormal
    without tanh on the loc."""
    import torch
    from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
    from torchrl.envs import ExplorationType
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

    spec, obs_dim, act_dim, low, high = _continuous_action_spec(env)

    def mlp(out_features: int, gain: float):
        net = MLP(in_features=obs_dim, out_features=out_features, num_cells=hidden, activation_class=torch.nn.Tanh)
        for layer in net.modules():
            if isinstance(layer, torch.nn.Linear):
                torch.nn.init.orthogonal_(layer.weight, gain)
                layer.bias.data.zero_()
        return net

    scale = AddStateIndependentNormalScale(act_dim, **({} if scale_lb is None else {"scale_lb": scale_lb}))
    actor = ProbabilisticActor(
        TensorDictModule(torch.nn.Sequential(mlp(act_dim, 1.0), scale), in_keys=["observation"],
                         out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high, "tanh_loc": False}, return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )
    critic = ValueOperator(mlp(1, 0.01), in_keys=["observation"])
    return actor, critic


def normalize_torchrl_observations(env, decay: float, eps: float, clip: float):
    """Append TorchRL's running observation normalisation and a clip to ``env`` (as TorchRL's MuJoCo examples
    wrap their envs: VecNorm, then ClipTransform to [-clip, clip]); returns the env and a function giving the
    evaluation's transform: the statistics as they stand, frozen, and the same clip."""
    from torchrl.envs import ClipTransform, Compose, VecNormV2

    vecnorm = VecNormV2(in_keys=["observation"], decay=decay, eps=eps)
    env.append_transform(vecnorm)
    env.append_transform(ClipTransform(in_keys=["observation"], low=-clip, high=clip))

    def frozen():
        return Compose(vecnorm.frozen_copy(), ClipTransform(in_keys=["observation"], low=-clip, high=clip))

    return env, frozen


def torchrl_evaluate(env, policy, episodes: int, seed: int) -> tuple[float, float]:
    """Mean and std of the return of ``episodes`` deterministic rollouts (the distribution's mode)."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    returns = []
    env.set_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(10_000, policy, break_when_any_done=True)
            returns.append(float(rollout["next", "reward"].sum()))
    return float(np.mean(returns)), float(np.std(returns))


class BatchedEvaluation:
    """Deterministic evaluation episodes of a task side by side: ``episodes`` sub-envs of
    :func:`pg_ext.torchrl.make_batched_env`, sub-env i reset with ``seed + i``, each one's first
    episode counted. The same returns as ``episodes`` rollouts one after the other, in one
    TorchRL step per time step instead of one per episode step: TorchRL's per-step overhead
    dominated the TorchRL runs' evaluations (see the records' eval times in benchmarks/results)."""

    NAME = "batched"  # written into the run records' config (earlier TorchRL records: sequential rollouts)

    def __init__(self, task_id: str, seed: int):
        self.task_id = task_id
        self.seed = int(seed)
        self._envs: dict[int, Any] = {}

    def env(self, episodes: int):
        from pg_ext.torchrl import make_batched_env

        if episodes not in self._envs:
            self._envs[episodes] = make_batched_env(self.task_id, episodes)
        return self._envs[episodes]

    def __call__(self, policy, episodes: int, transform=None) -> tuple[float, float]:
        """Mean and std of the returns (``transform``: e.g. the search's ObservationNorm, put in front of the policy)."""
        import torch
        from torchrl.envs import TransformedEnv
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        env = self.env(episodes)
        if transform is not None:
            env = TransformedEnv(env, transform)
        td = env.reset(seed=[self.seed + i for i in range(episodes)])
        returns = torch.zeros(episodes, dtype=torch.float64)
        running = torch.ones(episodes, dtype=torch.bool)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            while bool(running.any()):  # the task's StepCounter ends every episode at its horizon
                td, next_td = env.step_and_maybe_reset(policy(td))
                reward = td.get(("next", env.reward_key)).reshape(episodes).double()
                returns += torch.where(running, reward, torch.zeros_like(reward))
                running &= ~td.get(("next", "done")).reshape(episodes)
                td = next_td
        return float(returns.mean()), float(returns.std(unbiased=False))

    def close(self) -> None:
        for env in self._envs.values():
            env.close()


def _run_torchrl_trainer(trainer, actor, seed: int, task_id: str, schedule: EvalSchedule,
                         config: dict, eval_transform=None) -> RunOutcome:
    """``eval_transform``: a function giving the evaluation env's transform (e.g. frozen observation statistics)."""
    curve: list[tuple[int, float]] = []
    timers = {"eval": 0.0}
    state = {"next": schedule.every}
    evaluation = BatchedEvaluation(task_id, seed + 10_000)

    def evaluate(episodes: int) -> tuple[float, float]:
        start = time.perf_counter()
        out = evaluation(actor, episodes, None if eval_transform is None else eval_transform())
        timers["eval"] += time.perf_counter() - start
        return out

    def maybe_evaluate():
        frames = int(trainer.collected_frames)
        if frames >= state["next"]:
            curve.append((frames, evaluate(schedule.episodes)[0]))
            while state["next"] <= frames:
                state["next"] += schedule.every

    curve.append((0, evaluate(schedule.episodes)[0]))
    trainer.register_op("post_steps", maybe_evaluate)
    eval_before = timers["eval"]
    start = time.perf_counter()
    trainer.train()
    elapsed = time.perf_counter() - start - (timers["eval"] - eval_before)
    final_mean, final_std = evaluate(schedule.final_episodes)
    evaluation.close()
    frames = int(trainer.collected_frames)
    curve.append((frames, final_mean))
    return RunOutcome(curve, final_mean, final_std, frames, elapsed, timers["eval"],
                      {**config, "evaluation": BatchedEvaluation.NAME})


def _torchrl_setup(algorithm: str, task_id: str, seed: int):
    """One thread, the seed, the hyperparameters, the task's env (observations normalised as the file's
    ``observation_norm`` says) and TorchRL's reference actor and critic; the evaluation's transform."""
    import torch

    from pg_ext.envs import make_torchrl_env

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    hp = hyperparameters(algorithm, task_id)
    env = make_torchrl_env(task_id, seed=seed)
    eval_transform = None
    if hp.get("observation_norm"):
        norm = hp["observation_norm"]
        env, eval_transform = normalize_torchrl_observations(env, float(norm["decay"]), float(norm["eps"]),
                                                             float(norm["clip"]))
    actor, critic = torchrl_reference_models(env, list(hp["hidden"]), hp.get("scale_lb"))
    return hp, env, actor, critic, eval_transform


def _clipping(hp: dict[str, Any]) -> dict[str, Any]:
    """TorchRL trainers' gradient clipping: ``clip_grad_norm: false`` means none at all (a trainer with a
    ``clip_norm`` but ``clip_grad_norm=False`` clips each gradient value instead; PPOTrainer.from_env sets 1.0)."""
    if hp.get("clip_grad_norm", True):
        return {"clip_grad_norm": True, **({"clip_norm": float(hp["clip_norm"])} if "clip_norm" in hp else {})}
    return {"clip_grad_norm": False, "clip_norm": None}


def _annealed(optimizer, updates: int):
    """A scheduler taking the learning rate linearly to 0 over ``updates`` optimizer steps (TorchRL's examples'
    ``anneal_lr``)."""
    import torch

    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: max(0.0, 1.0 - step / updates))


def run_torchrl_ppo(algorithm: str, task_id: str, seed: int, budget: int, schedule: EvalSchedule) -> RunOutcome:
    from torchrl.trainers import LRSchedulerHook
    from torchrl.trainers.algorithms import PPOTrainer

    hp, env, actor, critic, eval_transform = _torchrl_setup(algorithm, task_id, seed)
    frames, minibatch, epochs = int(hp["frames_per_batch"]), int(hp["minibatch_size"]), int(hp["num_epochs"])
    trainer = PPOTrainer.from_env(
        env, actor=actor, critic=critic, total_frames=budget, frames_per_batch=frames, minibatch_size=minibatch,
        learning_rate=float(hp["learning_rate"]), num_epochs=epochs, progress_bar=False, seed=seed,
        enable_logging=False, **_clipping(hp),
        loss_kwargs={k: hp[k] for k in ("clip_epsilon", "entropy_coeff", "critic_coeff", "loss_critic_type",
                                        "normalize_advantage") if k in hp},
        gae_kwargs={k: hp[k] for k in ("gamma", "lmbda", "average_gae") if k in hp},
    )
    for group in trainer.optimizer.param_groups:
        group["eps"] = float(hp.get("adam_eps", group["eps"]))
    if hp.get("anneal_lr"):
        updates = max(1, budget // frames) * epochs * max(1, frames // minibatch)
        LRSchedulerHook(_annealed(trainer.optimizer, updates), interval="optim").register(trainer)
    return _run_torchrl_trainer(trainer, actor, seed, task_id, schedule, hp, eval_transform)


def run_torchrl_a2c(algorithm: str, task_id: str, seed: int, budget: int, schedule: EvalSchedule) -> RunOutcome:
    import torch
    from torchrl.collectors import Collector
    from torchrl.objectives import A2CLoss
    from torchrl.objectives.value import GAE
    from torchrl.trainers.algorithms import A2CTrainer

    hp, env, actor, critic, eval_transform = _torchrl_setup(algorithm, task_id, seed)
    frames_per_batch = int(hp["frames_per_batch"])
    collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=budget)
    loss = A2CLoss(actor_network=actor, critic_network=critic,
                   **{k: hp[k] for k in ("entropy_coeff", "critic_coeff", "loss_critic_type") if k in hp})
    # the example's advantage: GAE without standardising it over the batch (the trainer's own GAE averages)
    gae = GAE(value_network=critic, average_gae=bool(hp.get("average_gae", False)),
              **{k: hp[k] for k in ("gamma", "lmbda") if k in hp})
    trainer = A2CTrainer(
        collector=collector, total_frames=budget, frame_skip=1, optim_steps_per_batch=1, loss_module=loss,
        optimizer=torch.optim.Adam(loss.parameters(), lr=float(hp["learning_rate"])), batch_size=frames_per_batch,
        progress_bar=False, seed=seed, enable_logging=False, gae=gae, **_clipping(hp),
    )
    return _run_torchrl_trainer(trainer, actor, seed, task_id, schedule, hp, eval_transform)


def _linear_policy_module(env):
    """A TensorDictModule u = W x (no bias), the LinearPolicy of the search methods."""
    import torch
    from tensordict.nn import TensorDictModule

    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    return TensorDictModule(torch.nn.Linear(obs_dim, act_dim, bias=False), in_keys=["observation"],
                            out_keys=["action"])


def run_torchrl_search(algorithm: str, task_id: str, seed: int, budget: int, schedule: EvalSchedule) -> RunOutcome:
    """pg_ext.torchrl's LSRS or CEM: ``train`` up to each evaluation point, then evaluate."""
    import torch

    from pg_ext.torchrl import CEM, LSRS, make_batched_env

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    hp = hyperparameters(algorithm, task_id)
    n_envs = int(hp.pop("n_envs", 8))
    env = make_batched_env(task_id, n_envs, seed=seed)
    policy = _linear_policy_module(env)
    cls = LSRS if split_variant(algorithm)[0] == "torchrl/LSRS" else CEM
    search = cls(policy, env, seed=seed, zero_policy=True, progress_bar=False, task=task_id, **hp)
    evaluation = BatchedEvaluation(task_id, seed + 10_000)
    curve: list[tuple[int, float]] = []
    timers = {"train": 0.0, "eval": 0.0}

    def evaluate(episodes: int) -> tuple[float, float]:
        start = time.perf_counter()
        out = evaluation(policy, episodes, search.observation_norm())
        timers["eval"] += time.perf_counter() - start
        return out

    curve.append((0, evaluate(schedule.episodes)[0]))
    target = 0
    while search.collected_frames < budget:
        target = min(budget, target + schedule.every)
        start = time.perf_counter()
        search.train(target)
        timers["train"] += time.perf_counter() - start
        curve.append((int(search.collected_frames), evaluate(schedule.episodes)[0]))
    final_mean, final_std = evaluate(schedule.final_episodes)
    evaluation.close()
    curve.append((int(search.collected_frames), final_mean))
    return RunOutcome(curve, final_mean, final_std, int(search.collected_frames), timers["train"], timers["eval"],
                      {**hp, "n_envs": n_envs, "evaluation": BatchedEvaluation.NAME})


def run_torchrl_pg_qvac(algorithm: str, task_id: str, seed: int, budget: int, schedule: EvalSchedule) -> RunOutcome:
    """pg_ext.torchrl's PGTrainer or QVACTrainer, built with their ``from_env``."""
    import torch
    from torchrl.modules import MLP, ValueOperator

    from pg_ext.envs import make_torchrl_env
    from pg_ext.torchrl import PGTrainer, QVACTrainer, make_batched_env

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    hp = hyperparameters(algorithm, task_id)
    hidden = list(hp.pop("hidden", [64, 64]))
    n_envs = int(hp.pop("n_envs", 1))
    is_pg = split_variant(algorithm)[0] == "torchrl/PG"
    # PG's actor starts at PGConfig's std (or the row's log_std_init), as SB3 PG's Gaussian does; QVAC's at 1
    initial_scale = math.exp(float(hp.pop("log_std_init", PG_DEFAULTS.log_std_init))) if is_pg else 1.0
    env = make_batched_env(task_id, n_envs, seed=seed) if n_envs > 1 else make_torchrl_env(task_id, seed=seed)
    actor, critic = _torchrl_actor_critic(env, hidden, initial_scale)
    common = dict(total_frames=budget, progress_bar=False, seed=seed, enable_logging=False)
    if is_pg:
        trainer = PGTrainer.from_env(env, actor=actor, critic=None, **common, **hp)
    else:
        obs_dim = env.observation_spec["observation"].shape[-1]
        act_dim = env.action_spec.shape[-1]
        qvalue = ValueOperator(MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=hidden,
                                   activation_class=torch.nn.Tanh), in_keys=["observation", "action"],
                               out_keys=["state_action_value"])
        trainer = QVACTrainer.from_env(env, actor=actor, qvalue=qvalue, value=critic, **common, **hp)
    config = {**hp, "n_envs": n_envs, "hidden": hidden}
    if is_pg:  # the step and initial scale PGConfig gave where the file is silent (they changed: issue #20)
        config.update(learning_rate=float(trainer.optimizer.param_groups[0]["lr"]), initial_scale=initial_scale)
    return _run_torchrl_trainer(trainer, actor, seed, task_id, schedule, config)


# --------------------------------------------------------------------------------------
# The random-action floor
# --------------------------------------------------------------------------------------


def run_random(algorithm: str, task_id: str, seed: int, budget: int, schedule: EvalSchedule) -> RunOutcome:
    """Uniformly random actions: evaluated once; nothing is trained."""
    from pg_ext.envs import make_gym_env

    env = make_gym_env(task_id, seed=seed + 10_000)
    env.action_space.seed(seed)
    start = time.perf_counter()
    returns = []
    for _ in range(schedule.final_episodes):
        env.reset()
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    mean = float(np.mean(returns))
    return RunOutcome([(0, mean), (budget, mean)], mean, float(np.std(returns)), 0, 0.0,
                      time.perf_counter() - start, {})


RUNNERS: dict[str, Callable[..., RunOutcome]] = {
    **{name: run_sb3 for name in _SB3_CLASSES},
    "torchrl/PPO": run_torchrl_ppo,
    "torchrl/A2C": run_torchrl_a2c,
    "torchrl/LSRS": run_torchrl_search,
    "torchrl/CEM": run_torchrl_search,
    "torchrl/PG": run_torchrl_pg_qvac,
    "torchrl/QVAC": run_torchrl_pg_qvac,
    "random": run_random,
}


# what sb3_setup reads from a hyperparameter file, beside the class's own keywords
_SB3_SETUP_KEYS = ("n_envs", "normalize", "normalize_gamma", "policy")
# what the runners set themselves: an ablation of them would clash with the runner's own value
_RUNNER_SET = ("seed", "verbose", "_init_setup_model", "env", "policy", "self")
# the TorchRL rows whose ``loss_kwargs`` go to a pg_ext loss: its keywords are the settings there
_TORCHRL_LOSSES = {"torchrl/PG": "PGLoss", "torchrl/QVAC": "QVACLoss"}
# ... and whose other settings go to a pg_ext trainer's from_env, or to run_torchrl_pg_qvac itself
_TORCHRL_TRAINERS = {"torchrl/PG": "PGTrainer", "torchrl/QVAC": "QVACTrainer"}
_TORCHRL_RUNNER_KEYS = {"torchrl/PG": ("n_envs", "hidden", "log_std_init"), "torchrl/QVAC": ("n_envs", "hidden")}
# the from_env arguments run_torchrl_pg_qvac builds or fixes itself
_TORCHRL_BUILT = ("actor", "critic", "qvalue", "value", "total_frames", "progress_bar", "enable_logging")


def _keywords(fn) -> set[str]:
    import inspect

    return {name for name, parameter in inspect.signature(fn).parameters.items()
            if parameter.kind not in (parameter.VAR_KEYWORD, parameter.VAR_POSITIONAL)} - set(_RUNNER_SET)


def _settings_known(base: str) -> set[str]:
    """The settings an ablation of ``base`` may change: an SB3 row's class keywords (its own and SB3's) and
    sb3_setup's keys; any row's keys that its hyperparameter file names somewhere; never the ones the
    runner sets itself (the seed, ...) or the row fixes (``sb3/PG-mean``'s baseline)."""
    from .config import _load

    known: set[str] = set()
    try:
        _, data = _load(base)
        for block in [data.get("default") or {}, *(data.get("tasks") or {}).values()]:
            known.update(block)
    except ValueError:
        pass
    if base in _SB3_CLASSES:
        from pg_ext.sb3._env import SB3_ARGUMENT_DEFAULTS
        from pg_ext.sb3._population_glue import SEARCH_ARGUMENT_DEFAULTS

        cls, fixed = _sb3_class(base)
        known.update(_keywords(cls.__init__), SB3_ARGUMENT_DEFAULTS, SEARCH_ARGUMENT_DEFAULTS, _SB3_SETUP_KEYS)
        known -= set(fixed)
    if base in _TORCHRL_TRAINERS:
        import pg_ext.torchrl as pg_torchrl

        known.update(_keywords(getattr(pg_torchrl, _TORCHRL_TRAINERS[base]).from_env), _TORCHRL_RUNNER_KEYS[base])
        known -= set(_TORCHRL_BUILT)
    return known - set(_RUNNER_SET)


def _refuse_unknown(algorithm: str, where: str, names, known: set[str], elsewhere: dict[str, str]) -> None:
    import difflib

    for name in names:
        if name in known:
            continue
        if name in elsewhere:
            raise ValueError(f"{algorithm!r}: {name} {elsewhere[name]}")
        close = difflib.get_close_matches(name, sorted(known), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"{algorithm!r}: {where} has no setting {name!r}{hint}")


def check_variant(algorithm: str) -> None:
    """Refuse an ablation that names a setting its algorithm does not have or that its runner sets itself
    (a typo would otherwise fail every run in its worker, or, for the built-in TorchRL rows, be ignored);
    a TorchRL PG/QVAC row's ``loss_kwargs`` are checked against its loss's keywords."""
    base, changed = split_variant(algorithm)
    if not changed:
        return
    loss_keywords: set[str] = set()
    if base in _TORCHRL_LOSSES:
        import pg_ext.torchrl as pg_torchrl

        loss_keywords = _keywords(getattr(pg_torchrl, _TORCHRL_LOSSES[base]).__init__)
    if base in _SB3_CLASSES:
        fixed = _SB3_CLASSES[base][2]
        for name in changed:
            if name in fixed:
                raise ValueError(f"{algorithm!r}: {base} fixes {name}={fixed[name]!r}; ablate "
                                 f"{_SB3_CLASSES[base][1]} through a row that does not fix it")
    elsewhere = {name: f"is a setting of {_TORCHRL_LOSSES[base]}: write loss_kwargs={{{name}: ...}}"
                 for name in loss_keywords}
    elsewhere.update({name: "is set by the runner (the seed: --seeds)" for name in _RUNNER_SET})
    _refuse_unknown(algorithm, base, changed, _settings_known(base), elsewhere)
    if loss_keywords and isinstance(changed.get("loss_kwargs"), dict):
        _refuse_unknown(algorithm, f"{base}'s loss_kwargs ({_TORCHRL_LOSSES[base]})", changed["loss_kwargs"],
                        loss_keywords, {})


def known_algorithms() -> list[str]:
    return list(RUNNERS)


def get_runner(algorithm: str) -> Callable[..., RunOutcome]:
    """The runner of ``algorithm``, or of an ablation's base algorithm (``sb3/QVAC[critic_target=lambda]``)."""
    base = split_variant(algorithm)[0]
    if base not in RUNNERS:
        raise ValueError(f"unknown algorithm {base!r}; known: {', '.join(known_algorithms())}")
    check_variant(algorithm)
    return RUNNERS[base]
