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
from torchrl.envs.common import EnvBase
from torchrl.trainers.algorithms.on_policy import OnPolicyTrainer
from torchrl.trainers.trainers import DefaultOptimizationStepper, OptimizationStepper

from pg_ext.core.configs import PG_DEFAULTS as _PG
from pg_ext.core.configs import QVAC_DEFAULTS as _QVAC
from pg_ext.core.critics import uses_clipped_surrogate
from pg_ext.core.validation import validate_pg_hyperparameters, validate_qvac_hyperparameters

from .objectives import PGLoss, QVACLoss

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
    """

    _algo_name = "PG"
    _default_num_epochs = 1

    def __init__(self, *, collector, total_frames: int, loss_module, optimizer, optim_steps_per_batch: int = 1,
                 **kwargs: Any):
        validate_pg_hyperparameters(type(self).__name__, total_frames=total_frames,
                                    optim_steps_per_batch=optim_steps_per_batch, **_clipping(kwargs))
        kwargs = _no_gae(kwargs, type(self).__name__)
        super().__init__(collector=collector, total_frames=total_frames, loss_module=loss_module, optimizer=None,
                         optim_steps_per_batch=optim_steps_per_batch, frame_skip=kwargs.pop("frame_skip", 1), **kwargs)
        # TorchRL's replacement of the deprecated optimizer hook: sum of loss_* entries, one step
        self.optimizer = optimizer
        self.optimization_stepper = DefaultOptimizationStepper()
        self.optimization_stepper.register(self)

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

        Args:
            env (EnvBase): the env (batched or not); the collector owns it and training closes it.
            actor (TensorDictModuleBase): a probabilistic actor (``ProbabilisticActor``).
            critic (TensorDictModuleBase, optional): v(x) for ``baseline="value"``.
            total_frames (int): env transitions to collect.
            frames_per_batch (int): transitions per update; a multiple of num_envs x the
                episode length keeps every trajectory whole (a trajectory cut by the end of
                the batch is kept as a shorter one).
            baseline (str): :class:`~pg_ext.torchrl.PGLoss`'s baseline. Defaults to
                :class:`~pg_ext.core.configs.PGConfig`'s, ``"optimal"``.
            learning_rate (float): Adam's step for the actor. Defaults to ``PGConfig``'s
                ``learning_rate``, 1e-2 (the SB3 PG's).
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
        flat = trainer.compute_loss(sub_batch, method="transitions") if surrogate else None
        critic_data, critic_method = (flat, "minibatch_critic_loss") if minibatched else (sub_batch, "critic_loss")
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
