"""Trainers for :class:`~pg_ext.torchrl.PGLoss` and :class:`~pg_ext.torchrl.QVACLoss`, in the style of
``torchrl.trainers.algorithms``.

Both subclass TorchRL's :class:`~torchrl.trainers.algorithms.OnPolicyTrainer` (collection,
hooks, logging, checkpointing, progress bar), without its GAE hook and replay buffer: the
losses compute the chapter's advantages themselves, and each update sees the whole
collected batch, which the likelihood-ratio estimator (whole trajectories) and the TD
losses (u_{k+1} from the next step) need. ``from_env`` builds the standard parts from an
env, an actor and the critics, as :meth:`~torchrl.trainers.algorithms.PPOTrainer.from_env` does.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.envs.common import EnvBase
from torchrl.trainers.algorithms.on_policy import OnPolicyTrainer
from torchrl.trainers.trainers import DefaultOptimizationStepper, OptimizationStepper

from pg_ext.core.configs import PG_DEFAULTS as _PG
from pg_ext.core.configs import QVAC_DEFAULTS as _QVAC
from pg_ext.core.critics import uses_clipped_surrogate
from pg_ext.core.validation import validate_pg_hyperparameters, validate_qvac_hyperparameters

from .objectives import PGLoss, QVACLoss
from .objectives._common import _flag, _next, _unfinished_rows

__all__ = ["PGTrainer", "QVACOptimizationStepper", "QVACTrainer"]


def _env_keys(env: EnvBase, trainer_kwargs: dict) -> dict:
    """Action, reward, done and terminated keys from the env unless given (as PPOTrainer.from_env does)."""
    trainer_kwargs.setdefault("action_key", env.action_key)
    trainer_kwargs.setdefault("reward_key", env.reward_key)
    trainer_kwargs.setdefault("episode_reward_key", trainer_kwargs["reward_key"])
    reward_key = trainer_kwargs["reward_key"]
    path = reward_key if isinstance(reward_key, tuple) else (reward_key,)
    for name in ("done", "terminated"):
        candidate = (*path[:-1], name)
        trainer_kwargs.setdefault(f"{name}_key", candidate if candidate in env.full_done_spec.keys(True, True) else name)
    trainer_kwargs.setdefault("frame_skip", 1)
    return trainer_kwargs


def _no_gae(kwargs: dict, name: str) -> dict:
    for key in ("add_gae", "gae", "replay_buffer"):
        if kwargs.get(key) not in (None, False):
            raise ValueError(f"{name} computes its advantage in the loss on the whole batch; {key}= is not supported")
    kwargs["add_gae"] = False
    kwargs.pop("gae", None)
    kwargs.pop("replay_buffer", None)
    return kwargs


def _clipping(kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The gradient-clipping options among a trainer's keyword arguments, for core's checks
    (a negative ``clip_norm`` would flip the gradient's sign, as SB3's ``max_grad_norm`` would)."""
    return {name: kwargs[name] for name in ("clip_norm", "clip_grad_norm") if name in kwargs}


def _clip(params, clip_grad_norm: bool, clip_norm: float | None) -> float:
    params = [p for p in params if p.grad is not None]
    if not params:
        return 0.0
    if clip_grad_norm and clip_norm is not None:
        return float(nn.utils.clip_grad_norm_(params, clip_norm))
    norm = float(torch.stack([p.grad.detach().pow(2).sum() for p in params]).sum().sqrt())
    if clip_norm is not None:
        nn.utils.clip_grad_value_(params, clip_norm)
    return norm


def _episode_horizon(env: EnvBase) -> int | None:
    """The longest episode ``env`` runs: the smallest of its ``StepCounter`` s' ``max_steps``
    (``make_batched_env`` and ``make_torchrl_env`` put one at the task's horizon) and its
    gymnasium env's ``spec.max_episode_steps`` (a time limit); None where the env says neither."""
    horizons = []
    while isinstance(env, TransformedEnv):
        transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
        horizons += [t.max_steps for t in transforms if isinstance(t, StepCounter) and t.max_steps is not None]
        env = env.base_env
    gym_env = getattr(env, "_env", None)
    for candidate in (gym_env, *(getattr(gym_env, "envs", None) or [])[:1]):
        steps = getattr(getattr(candidate, "spec", None), "max_episode_steps", None)
        if steps is not None:
            horizons.append(steps)
    return int(min(horizons)) if horizons else None


def _check_whole_episode_batches(env: EnvBase, frames_per_batch: int, collector_options: Mapping[str, Any],
                                 loss_name: str) -> None:
    """ValueError, before the collector is built, where its batches cannot be whole episodes
    (what :class:`~pg_ext.torchrl.PGLoss` needs): ``frames_per_batch`` must be a multiple of
    num_envs x the env's horizon (exactly that with ``split_trajs=False``, one episode per
    env's row), with ``reset_at_each_iter=True`` and without ``set_truncated``."""
    fix = "or loss_kwargs={'allow_partial_trajectories': True} to train on cut episodes"
    if collector_options.get("set_truncated"):
        raise ValueError(f"PGTrainer.from_env: collector set_truncated=True marks the end of every batch as an episode "
                         f"end, so {loss_name} could not tell an episode cut there from a whole one; leave it False, "
                         f"{fix}")
    if not collector_options["reset_at_each_iter"]:
        raise ValueError(f"PGTrainer.from_env: reset_at_each_iter=False carries episodes over from one batch to the "
                         f"next, so the batches' rows start and end mid-episode, and {loss_name} needs whole "
                         f"episodes; leave reset_at_each_iter=True, pass collector_kwargs={{'trajs_per_batch': n}} "
                         f"(whole episodes only), {fix}")
    horizon = _episode_horizon(env)
    if horizon is None:
        return  # the env does not say; the loss refuses cut rows when they come
    n_envs = max(1, int(env.batch_size.numel()))
    per = n_envs * horizon
    if frames_per_batch % per:
        rounded = -(-frames_per_batch // per) * per
        raise ValueError(
            f"PGTrainer.from_env: frames_per_batch={frames_per_batch} cannot hold whole episodes: {loss_name} "
            f"needs them, and {n_envs} env(s) with episodes of up to {horizon} steps (the env's StepCounter / "
            f"time limit) fill whole episodes only in a multiple of {n_envs} x {horizon} = {per} frames (each "
            f"env's row of {frames_per_batch // n_envs} steps would end mid-episode, and the update would see "
            f"only the episodes' first steps); pass frames_per_batch={rounded}, {fix}")
    if not collector_options["split_trajs"] and frames_per_batch != per:
        raise ValueError(
            f"PGTrainer.from_env: with split_trajs=False each env's row is one trajectory for {loss_name}, so "
            f"frames_per_batch must be num_envs x the episode length, {n_envs} x {horizon} = {per}; got "
            f"{frames_per_batch} (rows of several episodes); pass split_trajs=True or frames_per_batch={per}")


class PGTrainer(OnPolicyTrainer):
    """REINFORCE with the chapter's baselines (:class:`~pg_ext.torchrl.PGLoss`, 8.3) as a TorchRL trainer.

    .. note:: TorchRL marks its algorithm trainers experimental; this one inherits that.

    An :class:`~torchrl.trainers.algorithms.OnPolicyTrainer` that takes one optimizer step
    per collected batch (``optim_steps_per_batch=1``, ``num_epochs=1``, through TorchRL's
    ``DefaultOptimizationStepper``: the sum of the ``loss_*`` entries) on the whole batch
    -- the likelihood-ratio estimate needs whole trajectories, so there is no replay buffer
    and no minibatching -- and no GAE (the loss's baseline is the chapter's). The
    collector must deliver the layout :class:`~pg_ext.torchrl.PGLoss` documents;
    :meth:`from_env` sets that up. Other keyword arguments are the ``OnPolicyTrainer``'s
    (logger, progress bar, checkpointing, ``clip_norm``, telemetry, ...).

    Whole episodes. Unless the loss has ``allow_partial_trajectories=True``, the trainer
    drops, before the update, the rows whose episode the end of the batch cut (last valid
    step without a ``("next", done)`` flag): with ``split_trajs=True`` and an env whose
    episodes can terminate early (Hopper), each env's last episode of a batch is usually
    cut there. This is what TorchRL's own ``Collector(trajs_per_batch=...,
    reset_at_each_iter=True)`` does with the episodes a reset interrupts. Their steps are
    counted in ``collected_frames`` (the env ran them) and in ``discarded_frames``. A
    batch whose every row is cut goes to the loss as it is, which refuses it. Dropping them
    leans the sample towards short episodes (a long one is likelier to be the one running
    when the batch ends): the first episode of each env's row is unbiased, later ones are
    kept only if they end in time.
    """

    _algo_name = "PG"
    _default_num_epochs = 1

    def __init__(self, *, collector, total_frames: int, loss_module, optimizer, optim_steps_per_batch: int = 1,
                 **kwargs: Any):
        validate_pg_hyperparameters(type(self).__name__, total_frames=total_frames,
                                    optim_steps_per_batch=optim_steps_per_batch, **_clipping(kwargs))
        kwargs = _no_gae(kwargs, type(self).__name__)
        baseline = getattr(loss_module, "baseline", None)
        estimate = {"optimal": getattr(loss_module, "optimal_estimate", None),
                    "mean": getattr(loss_module, "mean_estimate", None)}.get(baseline)
        running = estimate == "running"
        if running and optim_steps_per_batch != 1:
            # each loss call adds its batch to the running history: a second step on the same batch
            # would count it twice and read it in its own baseline
            raise ValueError(f"{type(self).__name__}: a running baseline estimate needs optim_steps_per_batch=1 "
                             f"(each loss call adds its batch to the history); got {optim_steps_per_batch}")
        super().__init__(collector=collector, total_frames=total_frames, loss_module=loss_module, optimizer=None,
                         optim_steps_per_batch=optim_steps_per_batch, frame_skip=kwargs.pop("frame_skip", 1), **kwargs)
        # TorchRL's replacement of the deprecated optimizer hook: sum of loss_* entries, one step
        self.optimizer = optimizer
        self.optimization_stepper = DefaultOptimizationStepper()
        self.optimization_stepper.register(self)
        self.discarded_frames = 0
        if isinstance(loss_module, PGLoss) and not loss_module.allow_partial_trajectories:
            # counted once per collected batch; dropped at every optimisation step (epochs, steps per batch)
            self.register_op("batch_process", self._count_cut_frames)
            self.register_op("process_optim_batch", self._whole_episodes)

    def _cut_rows(self, batch: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor] | None:
        """The batch as rows and which of them the end of the batch cut; None where nothing is dropped:
        no row is cut, every row is, or it has no rows (the loss refuses a flat batch, naming the layout it needs)."""
        keys = self.loss_module.tensor_keys
        if batch.batch_dims < 2 or _next(keys.done) not in batch.keys(True):
            return None
        rows = batch.reshape(-1, batch.shape[-1])
        cut = _unfinished_rows(rows, keys)
        return None if not bool(cut.any()) or bool(cut.all()) else (rows, cut)

    def _count_cut_frames(self, batch: TensorDictBase) -> TensorDictBase:
        found = self._cut_rows(batch)
        if found is not None:
            rows, cut = found
            self.discarded_frames += int(_flag(rows, self.loss_module.tensor_keys.mask, default=True)[cut].sum())
        return batch

    def _whole_episodes(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` without its rows cut by the end of the batch (see the class docstring)."""
        found = self._cut_rows(batch)
        return batch if found is None else found[0][~found[1]]

    @classmethod
    def from_env(cls, env: EnvBase, *, actor: TensorDictModuleBase, critic: TensorDictModuleBase | None = None,
                 total_frames: int, frames_per_batch: int, baseline: str = _PG.baseline,
                 learning_rate: float = _PG.learning_rate, value_learning_rate: float | None = _PG.critic_learning_rate,
                 split_trajs: bool = True,
                 loss_kwargs: Mapping[str, Any] | None = None, collector_kwargs: Mapping[str, Any] | None = None,
                 **trainer_kwargs: Any) -> PGTrainer:
        """Build a PG trainer from an env, an actor and (for ``baseline="value"``) a critic.

        Constructs a :class:`~torchrl.collectors.Collector` that resets the env at every
        batch (``reset_at_each_iter=True``) and splits the batch into trajectories
        (``split_trajs=True``: one padded row per episode, the layout
        :class:`~pg_ext.torchrl.PGLoss` needs), a :class:`~pg_ext.torchrl.PGLoss` and
        Adam. With ``split_trajs=False`` the rows are the env's batch dimension, which is
        whole episodes only when no episode ends early and ``frames_per_batch`` is
        num_envs x the episode length.

        :class:`~pg_ext.torchrl.PGLoss` trains on whole episodes (a row cut by the end
        of the batch is refused, or dropped by the trainer), so unless ``loss_kwargs``
        sets ``allow_partial_trajectories=True`` (or ``collector_kwargs`` sets
        ``trajs_per_batch``, TorchRL's collection of whole episodes), the batches are
        checked here, before anything is collected: ``frames_per_batch`` must be a
        multiple of num_envs x the env's horizon (its ``StepCounter``'s ``max_steps``, or
        its gymnasium time limit; exactly num_envs x the horizon with
        ``split_trajs=False``), with ``reset_at_each_iter=True`` and no
        ``set_truncated``. ValueError otherwise, with the rounded-up ``frames_per_batch``:
        a batch of 4000 frames from 8 envs of 1000-step episodes would train on the first
        500 steps of every episode only.

        Args:
            env (EnvBase): the env (batched or not); the collector owns it and training closes it.
            actor (TensorDictModuleBase): a probabilistic actor (``ProbabilisticActor``).
            critic (TensorDictModuleBase, optional): v(x) for ``baseline="value"``.
            total_frames (int): env transitions to collect.
            frames_per_batch (int): transitions per update, a multiple of num_envs x the
                episode length (see above).
            baseline (str): :class:`~pg_ext.torchrl.PGLoss`'s baseline. Defaults to
                :class:`~pg_ext.core.configs.PGConfig`'s, ``"optimal"``.
            learning_rate (float): Adam's step for the actor. Defaults to ``PGConfig``'s
                ``learning_rate``, 3e-3 (the SB3 PG's). The actor is yours: SB3 PG's Gaussian starts at
                log std ``PGConfig.log_std_init``, -1, which a state-independent
                ``AddStateIndependentNormalScale(..., init_value=PG_DEFAULTS.log_std_init)`` matches
                (docs/examples/torchrl_pg.py).
            value_learning_rate (float, optional): Adam's step for the critic. Defaults to
                ``PGConfig``'s ``critic_learning_rate``, 1e-3; ``None``: ``learning_rate``.
            split_trajs (bool): see above. Defaults to ``True``.
            loss_kwargs (Mapping, optional): more :class:`~pg_ext.torchrl.PGLoss` arguments
                (``form``, ``gamma``, ``optimal_estimate``, ...).
            collector_kwargs (Mapping, optional): more ``Collector`` arguments.
            **trainer_kwargs: ``OnPolicyTrainer`` options (``logger``, ``progress_bar``,
                ``clip_norm``, ``seed``, ...). Keys default to the env's.
        """
        # core checks the hyperparameters before anything is built (PGLoss its own, __init__ the trainer's)
        validate_pg_hyperparameters(cls.__name__, total_frames=total_frames, frames_per_batch=frames_per_batch,
                                    learning_rate=learning_rate, value_learning_rate=value_learning_rate,
                                    split_trajs=split_trajs, **_clipping(trainer_kwargs))
        trainer_kwargs = _env_keys(env, dict(trainer_kwargs))
        loss_options = dict(loss_kwargs or {})
        # the form, the discount and the rest default to PGConfig's, in PGLoss
        if "gamma" in trainer_kwargs:
            loss_options.setdefault("gamma", trainer_kwargs.pop("gamma"))
        loss = PGLoss(actor, critic, baseline=baseline, **loss_options)
        loss.set_keys(**{name: trainer_kwargs[f"{name}_key"] for name in ("action", "reward", "done", "terminated")})
        groups = [{"params": list(actor.parameters()), "lr": learning_rate}]
        if critic is not None:
            actor_ids = {id(p) for p in actor.parameters()}
            groups.append({"params": [p for p in critic.parameters() if id(p) not in actor_ids],
                           "lr": value_learning_rate or learning_rate})
        optimizer = torch.optim.Adam(groups)
        collector_options = dict(collector_kwargs or {})
        collector_options.setdefault("split_trajs", split_trajs)
        collector_options.setdefault("reset_at_each_iter", True)
        collector_options.setdefault("auto_register_policy_transforms", True)
        if not loss.allow_partial_trajectories and collector_options.get("trajs_per_batch") is None:
            _check_whole_episode_batches(env, frames_per_batch, collector_options, f"PGLoss(baseline={baseline!r})")
        collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=total_frames,
                              **collector_options)
        try:
            return cls(collector=collector, total_frames=total_frames, loss_module=loss, optimizer=optimizer,
                       **trainer_kwargs)
        except Exception:
            collector.shutdown()
            raise


class QVACOptimizationStepper(OptimizationStepper):
    """The chapter's actor-critic iteration (8.5) on one batch: fit the critics, then step the actor.

    ``critic_steps`` warm-started passes on ``loss_qvalue + loss_value (+ loss_consistency)``
    with ``critic_optimizer`` (the critics keep their weights from the previous batch),
    then ``actor_steps`` passes on the actor's loss with ``actor_optimizer``, whose
    advantage q - v uses the critics just fitted.

    A pass is one step on the whole batch (the chapter's form), or, with ``minibatch_size``,
    one shuffled pass of steps on minibatches of the batch's transitions
    (:meth:`~pg_ext.torchrl.QVACLoss.transitions`), as PPO takes its epochs. With one
    whole-batch actor step and no clip range, the actor's loss is (8.17)'s,
    ``QVACLoss.actor_loss``. Otherwise (``minibatch_size``, ``actor_steps > 1`` or the
    loss's ``clip_epsilon``) it is the surrogate ``QVACLoss.surrogate_loss`` of the
    advantages and log-probabilities fixed after the critic passes (its ratio clipped when
    ``clip_epsilon`` is set): its first step is (8.17)'s, and the importance ratio keeps
    the later steps on samples of the earlier policy estimates of the same gradient, as the
    SB3 :class:`~pg_ext.sb3.QVAC` does with ``n_actor_epochs > 1``; repeating (8.17)'s
    plain estimate on those samples would not be. Gradients are clipped with the trainer's
    ``clip_grad_norm``/``clip_norm``. Returns the last critic losses, the last actor loss,
    both gradient norms and, for the surrogate, ``clip_fraction`` and ``approx_kl``.

    With the loss's ``critic_target="lambda"`` the critic passes always take the batch's
    transitions (whole, or in minibatches), whose TD(lambda) targets are computed once per
    batch before the first pass, as the SB3 QVAC computes them before its fit.
    """

    def __init__(self, actor_optimizer: torch.optim.Optimizer, critic_optimizer: torch.optim.Optimizer, *,
                 critic_steps: int = _QVAC.n_critic_epochs, actor_steps: int = _QVAC.n_actor_epochs,
                 minibatch_size: int | None = _QVAC.minibatch_size):
        hp = validate_qvac_hyperparameters(type(self).__name__, critic_steps=critic_steps, actor_steps=actor_steps,
                                           minibatch_size=minibatch_size)
        self.actor_optimizer = actor_optimizer
        self.critic_optimizer = critic_optimizer
        self.critic_steps = hp["critic_steps"]
        self.actor_steps = hp["actor_steps"]
        self.minibatch_size = hp["minibatch_size"]

    @staticmethod
    def _params(optimizer):
        return [p for group in optimizer.param_groups for p in group["params"]]

    def _descend(self, trainer, optimizer, losses: TensorDictBase, out: TensorDictBase, norm_name: str) -> None:
        """One optimizer step on the sum of the ``loss_*`` entries of ``losses``, recorded in ``out``."""
        optimizer.zero_grad()
        sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
        gn = _clip(self._params(optimizer), trainer.clip_grad_norm, trainer.clip_norm)
        optimizer.step()
        out.update(losses.detach())
        out.set(norm_name, torch.tensor(gn))

    def _pass(self, data: TensorDictBase) -> list[TensorDictBase]:
        """One pass over ``data``: the data whole, or, with ``minibatch_size``, its transitions in
        shuffled minibatches (a whole-batch step needs no shuffle: its loss is a mean)."""
        if self.minibatch_size is None:
            return [data]
        order = torch.randperm(data.batch_size[0])
        return [data[order[i:i + self.minibatch_size]] for i in range(0, len(order), self.minibatch_size)]

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        out = TensorDict({}, batch_size=[])
        minibatched = self.minibatch_size is not None
        surrogate = uses_clipped_surrogate(self.actor_steps, getattr(trainer.loss_module, "clip_epsilon", None),
                                           minibatched)
        # TD(lambda) targets are fixed per batch (as the SB3 QVAC fixes them before its fit): on the
        # transitions, whole or in minibatches, never recomputed by a whole-batch critic_loss per step
        fixed_targets = getattr(trainer.loss_module, "critic_target", "td") == "lambda"
        flat = trainer.compute_loss(sub_batch, method="transitions") if surrogate or fixed_targets else None
        critic_data, critic_method = ((flat, "minibatch_critic_loss") if minibatched or fixed_targets
                                      else (sub_batch, "critic_loss"))
        for _ in range(self.critic_steps):
            for data in self._pass(critic_data):
                losses = trainer.compute_loss(data, method=critic_method)
                self._descend(trainer, self.critic_optimizer, losses, out, "grad_norm_critic")
        if surrogate and self.actor_steps:
            flat = trainer.compute_loss(flat, method="add_advantage")
        actor_data, actor_method = (flat, "surrogate_loss") if surrogate else (sub_batch, "actor_loss")
        for _ in range(self.actor_steps):
            for data in self._pass(actor_data):
                losses = trainer.compute_loss(data, method=actor_method)
                self._descend(trainer, self.actor_optimizer, losses, out, "grad_norm_actor")
        self.actor_optimizer.zero_grad()
        self.critic_optimizer.zero_grad()
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict:
            self.actor_optimizer.load_state_dict(state_dict["actor_optimizer"])
            self.critic_optimizer.load_state_dict(state_dict["critic_optimizer"])


class QVACTrainer(OnPolicyTrainer):
    """Q-plus-V advantage actor-critic (:class:`~pg_ext.torchrl.QVACLoss`, 8.5) as a TorchRL trainer.

    .. note:: TorchRL marks its algorithm trainers experimental; this one inherits that.

    An :class:`~torchrl.trainers.algorithms.OnPolicyTrainer` whose optimisation step is a
    :class:`QVACOptimizationStepper`: per collected batch, ``critic_steps`` warm-started
    steps on the critics' TD losses (8.14), (8.16) (and the consistency penalty), then
    ``actor_steps`` steps on (8.17) with the fitted critics -- the chapter's three-step
    actor-critic loop. No GAE, no replay buffer: each step's data is the batch just
    collected, whole and in time order, or, with ``minibatch_size``, a shuffled minibatch of
    its transitions. Other keyword arguments are the ``OnPolicyTrainer``'s.

    Args:
        collector: a TorchRL collector (``torchrl.collectors.Collector``).
        total_frames (int): env transitions to collect.
        loss_module (QVACLoss): the loss.
        actor_optimizer, critic_optimizer (torch.optim.Optimizer): one for the actor's
            parameters, one for the critics'.
        critic_steps (int): critic passes per batch (SB3 QVAC's ``n_critic_epochs``). Defaults to 10.
        actor_steps (int): actor passes per batch (SB3's ``n_actor_epochs``). Defaults to 1.
        minibatch_size (int, optional): transitions per step within a pass (``None``: one
            whole-batch step per pass); see :class:`QVACOptimizationStepper`.

    The defaults are :class:`pg_ext.core.configs.QVACConfig`'s, shared with the SB3
    :class:`~pg_ext.sb3.QVAC` (names mapped in :data:`~pg_ext.core.configs.QVAC_TORCHRL_NAMES`).
    """

    _algo_name = "QVAC"
    _default_num_epochs = 1

    def __init__(self, *, collector, total_frames: int, loss_module: QVACLoss, actor_optimizer: torch.optim.Optimizer,
                 critic_optimizer: torch.optim.Optimizer, critic_steps: int = _QVAC.n_critic_epochs,
                 actor_steps: int = _QVAC.n_actor_epochs, minibatch_size: int | None = _QVAC.minibatch_size,
                 **kwargs: Any):
        if kwargs.get("optimizer") is not None:
            raise ValueError("QVACTrainer takes actor_optimizer and critic_optimizer, not optimizer=")
        validate_qvac_hyperparameters(type(self).__name__, total_frames=total_frames, critic_steps=critic_steps,
                                      actor_steps=actor_steps, minibatch_size=minibatch_size,
                                      optim_steps_per_batch=kwargs.get("optim_steps_per_batch", 1),
                                      **_clipping(kwargs))
        kwargs.pop("optimizer", None)
        kwargs = _no_gae(kwargs, type(self).__name__)
        super().__init__(collector=collector, total_frames=total_frames, loss_module=loss_module, optimizer=None,
                         optim_steps_per_batch=kwargs.pop("optim_steps_per_batch", 1),
                         frame_skip=kwargs.pop("frame_skip", 1), **kwargs)
        self.optimization_stepper = QVACOptimizationStepper(actor_optimizer, critic_optimizer,
                                                            critic_steps=critic_steps, actor_steps=actor_steps,
                                                            minibatch_size=minibatch_size)
        self.optimization_stepper.register(self)

    @classmethod
    def from_env(cls, env: EnvBase, *, actor: TensorDictModuleBase, qvalue: TensorDictModuleBase,
                 value: TensorDictModuleBase, total_frames: int, frames_per_batch: int = 1024,
                 actor_learning_rate: float = _QVAC.learning_rate, critic_learning_rate: float = _QVAC.critic_learning_rate,
                 critic_steps: int = _QVAC.n_critic_epochs, actor_steps: int = _QVAC.n_actor_epochs,
                 minibatch_size: int | None = _QVAC.minibatch_size,
                 loss_kwargs: Mapping[str, Any] | None = None,
                 collector_kwargs: Mapping[str, Any] | None = None, **trainer_kwargs: Any) -> QVACTrainer:
        """Build a QVAC trainer from an env, an actor, a q critic and a v critic.

        Constructs a :class:`~torchrl.collectors.Collector` (its batches are in time order,
        ``(num_envs, T)``), a :class:`~pg_ext.torchrl.QVACLoss` and two Adam optimizers.

        Args:
            env (EnvBase): the env (continuous actions); the collector owns it.
            actor (TensorDictModuleBase): a probabilistic actor.
            qvalue (TensorDictModuleBase): q(x, u), in_keys including the action key.
            value (TensorDictModuleBase): v(x).
            total_frames (int): env transitions to collect.
            frames_per_batch (int): transitions per iteration. Defaults to 1024.
            actor_learning_rate (float): Adam's step for the actor (SB3's ``learning_rate``). Defaults to 1e-3.
            critic_learning_rate (float): Adam's step for q and v. Defaults to 1e-3.
            critic_steps (int): critic passes per batch (SB3's ``n_critic_epochs``). Defaults to 10.
            actor_steps (int): actor passes per batch (SB3's ``n_actor_epochs``). Defaults to 1.
            minibatch_size (int, optional): transitions per step within a pass; ``None``
                (default) takes one whole-batch step per pass, the chapter's form.
            loss_kwargs (Mapping, optional): more :class:`~pg_ext.torchrl.QVACLoss` arguments
                (``clip_epsilon`` for PPO's clipped surrogate, ``normalize_advantage``, ...).
            collector_kwargs (Mapping, optional): more ``Collector`` arguments.
            **trainer_kwargs: ``OnPolicyTrainer`` options (``logger``, ``progress_bar``,
                ``clip_norm``, ``seed``, ...). Keys default to the env's.
        """
        # core checks the hyperparameters before anything is built (QVACLoss its own, __init__ the trainer's)
        validate_qvac_hyperparameters(cls.__name__, total_frames=total_frames, frames_per_batch=frames_per_batch,
                                      actor_learning_rate=actor_learning_rate,
                                      critic_learning_rate=critic_learning_rate, critic_steps=critic_steps,
                                      actor_steps=actor_steps, minibatch_size=minibatch_size,
                                      **_clipping(trainer_kwargs))
        spec = env.full_action_spec[env.action_key]
        if getattr(spec, "domain", "continuous") != "continuous":
            raise ValueError(f"QVAC needs a continuous action space (q is a function of [x; u], 8.5); the env's "
                             f"action spec is {type(spec).__name__} (domain {spec.domain!r})")
        trainer_kwargs = _env_keys(env, dict(trainer_kwargs))
        loss_options = dict(loss_kwargs or {})
        # the discount and the rest default to QVACConfig's, in QVACLoss
        if "gamma" in trainer_kwargs:
            loss_options.setdefault("gamma", trainer_kwargs.pop("gamma"))
        loss = QVACLoss(actor, qvalue, value, **loss_options)
        loss.set_keys(**{name: trainer_kwargs[f"{name}_key"] for name in ("action", "reward", "done", "terminated")})
        actor_params = list(actor.parameters())
        actor_ids = {id(p) for p in actor_params}
        critic_params = list({id(p): p for p in [*qvalue.parameters(), *value.parameters()]
                              if id(p) not in actor_ids}.values())
        actor_optimizer = torch.optim.Adam(actor_params, lr=actor_learning_rate)
        critic_optimizer = torch.optim.Adam(critic_params, lr=critic_learning_rate)
        collector_options = dict(collector_kwargs or {})
        collector_options.setdefault("auto_register_policy_transforms", True)
        collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=total_frames,
                              **collector_options)
        try:
            return cls(collector=collector, total_frames=total_frames, loss_module=loss,
                       actor_optimizer=actor_optimizer, critic_optimizer=critic_optimizer, critic_steps=critic_steps,
                       actor_steps=actor_steps, minibatch_size=minibatch_size, **trainer_kwargs)
        except Exception:
            collector.shutdown()
            raise
