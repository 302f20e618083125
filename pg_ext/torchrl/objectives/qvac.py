"""TorchRL's :class:`QVACLoss`: Q-plus-V advantage actor-critic, (8.13)-(8.18).

None of the math lives here: the TD losses, the advantage and the consistency penalty are
:mod:`pg_ext.core.critics`'; this module moves tensors between TensorDicts and those
functions (the shared checks and wrappers are ``_common``'s).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModuleBase
from tensordict.utils import NestedKey

from pg_ext.core.configs import QVAC_DEFAULTS as _QVAC
from pg_ext.core.critics import (
    advantage,
    advantage_actor_loss,
    batch_next_actions,
    clipped_surrogate_loss,
    normalize_advantages,
    qvac_critic_losses,
    segment_ends,
)
from pg_ext.core.returns import lambda_returns
from pg_ext.core.validation import validate_qvac_hyperparameters

from ._common import (_as_trajectories, _ChapterLoss, _check_batch, _check_probabilistic_actor, _entropy_bonus, _Entry,
                      _Features, _flag, _float_dtype, _is_discrete_actor, _key_str, _next, _QFunction, _scalar_per_step,
                      _step_entries, _sum_to, _unique, _ValueFunction)

__all__ = ["QVACLoss"]


class QVACLoss(_ChapterLoss):
    """Q-plus-V advantage actor-critic, 8.5: q fitted by (8.14), v by (8.16), advantage a = q - v (8.17, 8.18).

    Outputs:

    - ``loss_objective``: minus the sum over valid steps of a(x_k, u_k) log u_theta(u_k | x_k),
      divided by the number of segments (see :meth:`actor_loss`), with a = q - v from
      :func:`pg_ext.core.critics.advantage` (detached), whose gradient is minus (8.17)'s
      estimate; it reaches the actor only;
    - ``loss_qvalue``: :func:`pg_ext.core.critics.q_td_loss`, (8.14), with the next action
      u_{k+1} taken from the batch (the on-policy, SARSA-style target of the chapter); where
      the batch has no next action (the last step of a row, or an episode boundary inside
      a row) it is sampled from the actor at the next observation, so a truncated
      episode still bootstraps; after a termination nothing bootstraps;
    - ``loss_value``: :func:`pg_ext.core.critics.v_td_loss`, (8.16);
    - with ``critic_target="lambda"`` both critics regress instead on the TD(lambda) targets of
      :func:`pg_ext.core.returns.lambda_returns` (trace ``lmbda``, bootstrapped with v, without
      gradient), the SB3 QVAC's ``critic_target="lambda"``: :meth:`transitions` computes them
      once per batch, with v as it stands then (as the SB3 QVAC does before its fit;
      :class:`~pg_ext.torchrl.QVACOptimizationStepper` takes its critic passes on them);
      :meth:`critic_loss` on a whole batch computes them at each call, with v as it stands
      (as TorchRL's losses compute their value targets), the same on a batch's first step;
    - ``loss_consistency`` (when ``consistency_coeff > 0``): ``consistency_coeff`` times
      :func:`pg_ext.core.critics.consistency_penalty`, (v(x) - mean_j q(x, u_j))^2 with
      ``consistency_samples`` actions u_j ~ u_theta(. | x): the chapter's way of imposing
      E_u[a(x, u)] = 0 (8.15) on partly fitted critics.

    The critic losses reach the critics only; the actor loss reaches the actor only.
    ``critic_loss`` and ``actor_loss`` give the two groups separately, so the chapter's
    order -- fit the critics a few warm-started steps, then step the actor -- is a loop
    over them (:class:`pg_ext.torchrl.QVACTrainer` does it).

    Batch layout: time along the last batch dimension (a collector's ``(num_envs, T)`` or
    ``(T,)`` output, episodes may follow each other within a row: the done flags mark
    the boundaries; ``split_trajs=True`` padding is honoured through the ``mask`` key).
    A batch out of time order (checked on ``step_count``, when present) raises
    :class:`TrajectoryLayoutError`, since u_{k+1} must come from the step after u_k.

    Bad batches are refused before any math, as :class:`PGLoss` refuses them: a missing
    action, ``("next", reward)``, ``("next", done)``, ``("next", terminated)`` or network
    input (at x_k or x_{k+1}) raises ``KeyError`` naming the configured key; an empty batch,
    an action whose shape is not the actor's, or a non-finite value (on any step, padding
    included: the TD losses read it) raises ``ValueError``.

    QVAC needs a continuous action space: q is a function of [x; u] (8.5). A discrete
    actor raises ``ValueError``.

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy.
        qvalue_network (TensorDictModule): q(x, u), e.g.
            ``ValueOperator(net, in_keys=["observation", "action"])`` writing ``"state_action_value"``.
        value_network (TensorDictModule): v(x), e.g. ``ValueOperator(net, in_keys=["observation"])``.

    The keyword arguments' defaults are :class:`pg_ext.core.configs.QVACConfig`'s, shared with the SB3
    :class:`~pg_ext.sb3.QVAC` (SB3's names in :data:`~pg_ext.core.configs.QVAC_TORCHRL_NAMES`).

    Keyword Args:
        consistency_coeff (float): weight of the consistency penalty (0 disables it; SB3 QVAC's
            ``consistency_coef``). Defaults to 0 (off).
        consistency_samples (int): actions sampled per state for it (SB3's
            ``n_consistency_samples``). Defaults to 8.
        consistency_detach (str, optional): ``None`` (both critics move), ``"q"`` (only v) or ``"v"``.
        gamma (float): discount factor. Defaults to 0.99.
        qvalue_coeff, value_coeff (float): weights of the TD losses.
        td_target (str): ``"semi_gradient"`` (default) or ``"residual"``.
        critic_target (str): ``"td"`` (default), the one-step targets of (8.14)/(8.16), or
            ``"lambda"``, TD(lambda) targets for both critics (SB3 QVAC's ``critic_target``).
        lmbda (float): lambda of ``critic_target="lambda"``, in [0, 1] (SB3 QVAC's
            ``gae_lambda``). Defaults to 0.95.
        normalize_advantage (bool): divide the advantage by its std over the batch (not centred).
        clip_epsilon (float, optional): the actor's loss on :meth:`transitions` minibatches
            (:meth:`surrogate_loss`) is PPO's clipped surrogate of (8.17) with this clip
            range; ``None`` leaves the ratio unclipped. Defaults to ``None``.
        entropy_coeff (float): weight of the entropy bonus in the actor's losses (TorchRL's
            ``entropy_coeff``, the SB3 QVAC's ``ent_coef``). Defaults to 0 (none).
        samples_mc_entropy (int): draws for the entropy's Monte-Carlo estimate where the
            distribution has no closed form (a TanhNormal). Defaults to 1.

    Minibatches. ``loss_qvalue``/``loss_value`` are means over the valid steps, so they can be
    taken on any subset of them once u_{k+1} is fixed: :meth:`transitions` flattens a batch
    to its valid steps ``(N,)`` with u_{k+1} (and, after :meth:`add_advantage`, the
    advantage and the sampling log-probability) stored under ``"qvac"``;
    :meth:`minibatch_critic_loss` and :meth:`surrogate_loss` take any index subset of it.
    :class:`pg_ext.torchrl.QVACOptimizationStepper` with ``minibatch_size`` uses them for
    shuffled minibatch epochs, as PPO does.
    """

    @dataclass
    class _AcceptedKeys(_ChapterLoss._AcceptedKeys):
        """Configurable tensordict keys of :class:`QVACLoss` (``set_keys(name=key)``): those of
        :class:`PGLoss` (``value`` is v's output) and

        Attributes:
            state_action_value (NestedKey): q's output. Defaults to ``"state_action_value"``.
        """

        state_action_value: NestedKey = "state_action_value"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: ProbabilisticTensorDictSequential, qvalue_network: TensorDictModuleBase,
                 value_network: TensorDictModuleBase, *, consistency_coeff: float = _QVAC.consistency_coef,
                 consistency_samples: int = _QVAC.n_consistency_samples,
                 consistency_detach: str | None = _QVAC.consistency_detach, gamma: float = _QVAC.gamma,
                 qvalue_coeff: float = _QVAC.qvalue_coeff, value_coeff: float = _QVAC.value_coeff,
                 td_target: str = _QVAC.td_target, critic_target: str = _QVAC.critic_target,
                 lmbda: float = _QVAC.gae_lambda, normalize_advantage: bool = _QVAC.normalize_advantage,
                 clip_epsilon: float | None = _QVAC.clip_range, entropy_coeff: float = _QVAC.ent_coef,
                 samples_mc_entropy: int = _QVAC.samples_mc_entropy):
        _check_probabilistic_actor(actor_network, "QVACLoss")
        # every hyperparameter is checked by core (pg_ext.core.validation), as for the SB3 QVAC
        hp = validate_qvac_hyperparameters(
            "QVACLoss", consistency_coeff=consistency_coeff, consistency_samples=consistency_samples,
            consistency_detach=consistency_detach, gamma=gamma, qvalue_coeff=qvalue_coeff, value_coeff=value_coeff,
            td_target=td_target, critic_target=critic_target, lmbda=lmbda, normalize_advantage=normalize_advantage,
            clip_epsilon=clip_epsilon,
            entropy_coeff=entropy_coeff, samples_mc_entropy=samples_mc_entropy)
        self._init_loss(hp, actor_network=actor_network, qvalue_network=qvalue_network, value_network=value_network)
        discrete, why = _is_discrete_actor(actor_network, self.tensor_keys.action)
        if discrete:
            raise ValueError(f"QVACLoss needs a continuous action space (q is a function of [x; u], 8.5); the actor "
                             f"is discrete ({why})")
        self._check_critics()

    def _check_critics(self) -> None:
        a = self.tensor_keys.action
        if a not in self.qvalue_network.in_keys:
            raise ValueError(f"QVACLoss's qvalue_network is q(x, u): its in_keys {self.qvalue_network.in_keys} must "
                             f"include the action key {_key_str(a)!r}")
        if a in self.value_network.in_keys:
            raise ValueError(f"QVACLoss's value_network is v(x): its in_keys must not include the action key "
                             f"{_key_str(a)!r}")

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        if "action" in kwargs and hasattr(self, "qvalue_network"):
            self._check_critics()

    @property
    def in_keys(self):
        k = self.tensor_keys
        keys = [k.action, ("next", k.reward), ("next", k.done), ("next", k.terminated)]
        for net in (self.actor_network, self.qvalue_network, self.value_network):
            keys += [key for key in net.in_keys if key != k.action]
            keys += [("next", key) for key in net.in_keys if key != k.action]
        return list(dict.fromkeys(keys))

    @property
    def out_keys(self):
        return ["loss_objective", "loss_qvalue", "loss_value",
                *(["loss_consistency"] if self.consistency_coeff > 0 else []),
                *(["loss_entropy", "entropy"] if self.entropy_coeff > 0 else []), "advantage_mean", "advantage_std"]

    # -- pieces

    def _batch_entries(self) -> list[_Entry]:
        """The entries the loss reads: the action, the reward, the done and terminated flags, and
        the networks' inputs at x_k and at x_{k+1} (the critics bootstrap there, and u_{k+1} is
        sampled there where the batch has none)."""
        k = self.tensor_keys
        inputs = [key for net in (self.actor_network, self.qvalue_network, self.value_network)
                  for key in net.in_keys if key != k.action]
        return _unique([*_step_entries(k, terminated=True),
                        *(_Entry(key, "observation (a network input)") for key in inputs),
                        *(_Entry(_next(key), "next observation (a network input)") for key in inputs)])

    def _check(self, td: TensorDictBase) -> None:
        _check_batch(td, self._batch_entries(), actor=self.actor_network, action_key=self.tensor_keys.action,
                     mask_key=self.tensor_keys.mask, loss_name="QVACLoss", reads_padding=True)

    def _prepare(self, tensordict: TensorDictBase) -> dict:
        """Everything the four losses share, computed once per batch (rows of consecutive steps)."""
        self._check(tensordict)
        td, mask = _as_trajectories(tensordict, self.tensor_keys, loss_name="QVACLoss", whole_episodes=False)
        return self._parts(td, mask)

    def _parts(self, td: TensorDictBase, mask: torch.Tensor) -> dict:
        """The batch's tensors as core's functions take them, for ``(n, T)`` rows or ``(N,)`` transitions."""
        k = self.tensor_keys
        action = td.get(k.action)
        if not action.dtype.is_floating_point:
            raise ValueError(f"QVACLoss needs continuous actions (q is a function of [x; u], 8.5); the batch's "
                             f"{_key_str(k.action)!r} has dtype {action.dtype}")
        if action.requires_grad:
            raise RuntimeError(f"the stored {_key_str(k.action)!r} requires grad")
        action_shape = action.shape[td.batch_dims:]
        dtype = _float_dtype(self.qvalue_network)
        critic_keys = list(dict.fromkeys([key for key in self.qvalue_network.in_keys if key != k.action]
                                         + list(self.value_network.in_keys)))
        features = _Features.of(td, critic_keys)
        nxt = td.get("next")
        q = _QFunction(self.qvalue_network, features, k.action, action_shape, k.state_action_value)
        v = _ValueFunction(self.value_network, features, k.value)
        actions = action.reshape(*td.batch_size, -1).to(dtype)
        done = _flag(nxt, k.done)
        terminated = _flag(nxt, k.terminated)
        return {
            "td": td, "mask": mask, "q": q, "v": v, "obs": features.cat(td, dtype), "next_obs": features.cat(nxt, dtype),
            "actions": actions, "action_shape": action_shape, "rewards": _scalar_per_step(nxt, k.reward, "the reward"),
            "done": done, "terminated": terminated,
        }

    def _actor_td(self, td: TensorDictBase) -> TensorDictBase:
        return td.select(*self.actor_network.in_keys, strict=True)

    @torch.no_grad()
    def _sample_actions(self, td: TensorDictBase, shape=()) -> torch.Tensor:
        dist = self.actor_network.get_dist(self._actor_td(td))
        u = dist.sample(shape)
        return u.reshape(*u.shape[: len(shape) + td.batch_dims], -1)

    def _next_actions(self, p: dict) -> torch.Tensor:
        """u_{k+1} for (8.14): the batch's next action, or one sampled at x_{k+1} where the batch has none."""
        td, mask, done = p["td"], p["mask"], p["done"]
        sampled = self._sample_actions(td.get("next")).to(p["actions"].dtype)
        shifted, _ = batch_next_actions(p["actions"], sampled[:, -1])
        # a row may hold several episodes: each segment's last step takes the sampled action
        return torch.where(segment_ends(done, mask)[..., None], sampled, shifted)

    @torch.no_grad()
    def _lambda_targets(self, p: dict) -> torch.Tensor:
        """TD(lambda) targets of time-ordered rows (:func:`pg_ext.core.returns.lambda_returns`), bootstrapped
        with v as it stands; every segment's last step bootstraps from v at its final observation."""
        next_v = p["v"](p["next_obs"]).to(p["rewards"].dtype)
        return lambda_returns(p["rewards"], next_v, segment_ends(p["done"], p["mask"]),
                              p["terminated"] & p["mask"], self.gamma, self.lmbda)

    def _critic_losses(self, p: dict, next_actions: torch.Tensor | None = None,
                       targets: torch.Tensor | None = None) -> dict:
        m = p["mask"].to(p["obs"].dtype)
        term = p["terminated"] & p["mask"]
        one_step = self.critic_target == "td"
        if one_step and next_actions is None:
            next_actions = self._next_actions(p)
        if not one_step and targets is None:
            targets = self._lambda_targets(p)
        valid = p["mask"]
        losses = qvac_critic_losses(
            p["q"], p["v"], p["obs"], p["actions"], p["rewards"], p["next_obs"], next_actions, term, self.gamma,
            targets=None if one_step else targets.to(m.dtype), target=self.td_target, mask=m,
            qvalue_coeff=self.qvalue_coeff, value_coeff=self.value_coeff,
            consistency_coeff=self.consistency_coeff, consistency_obs=p["obs"][valid],
            consistency_detach=self.consistency_detach,
            sample_actions=lambda: self._sample_actions(p["td"][valid], (self.consistency_samples,)).to(m.dtype))
        out = {"loss_qvalue": losses.q, "loss_value": losses.v}
        if losses.consistency is not None:
            out["loss_consistency"] = losses.consistency
        return out

    def _actor_losses(self, p: dict) -> dict:
        with torch.no_grad():
            adv = advantage(p["q"], p["v"], p["obs"], p["actions"])
        # summed over each segment's steps, averaged over the segments: the SB3 QVAC's scale (core's)
        loss, mean, std = advantage_actor_loss(self._log_prob(p["td"]), adv, p["mask"],
                                               normalize=self.normalize_advantage,
                                               ends=segment_ends(p["done"], p["mask"]))
        return {"loss_objective": loss, "advantage_mean": mean, "advantage_std": std,
                **self._entropy_losses(p["td"], p["mask"])}

    def _entropy_losses(self, td: TensorDictBase, mask: torch.Tensor | None = None) -> dict:
        return _entropy_bonus(self.actor_network, td, mask, self.entropy_coeff, self.samples_mc_entropy)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        p = self._prepare(tensordict)
        return TensorDict({**self._actor_losses(p), **self._critic_losses(p)}, batch_size=[])

    def critic_loss(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_qvalue``, ``loss_value`` and ``loss_consistency``: gradients reach the critics only."""
        return TensorDict(self._critic_losses(self._prepare(tensordict)), batch_size=[])

    def actor_loss(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_objective`` (and advantage statistics) with the current critics: gradients reach the actor only.

        The loss sums each segment's steps (an episode's stretch within a row: rows may hold
        several episodes, the done flags mark them) and averages over the segments, the
        scale of (8.11), of the SB3 PG and of the SB3 :class:`~pg_ext.sb3.QVAC`'s single step
        (:func:`pg_ext.core.critics.advantage_actor_loss` with ``ends``), so on the same batch
        both QVACs take the same gradient. :meth:`surrogate_loss` is a mean over steps, as
        the SB3 QVAC's surrogate steps are."""
        return TensorDict(self._actor_losses(self._prepare(tensordict)), batch_size=[])

    # -- minibatches of transitions

    @torch.no_grad()
    def transitions(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The batch's valid steps as one flat TensorDict ``(N,)``, each with what its critic target
        needs from the time-ordered batch, so the transitions can then be shuffled.

        With ``critic_target="td"``: its u_{k+1} for (8.14), chosen as :meth:`critic_loss` chooses
        it (the batch's next action, or one sampled at x_{k+1} at a boundary), under
        ``("qvac", "next_action")``. With ``"lambda"``: its TD(lambda) target, with v as it stands
        now, under ``("qvac", "target")``.
        """
        p = self._prepare(tensordict)
        flat = p["td"][p["mask"]]
        if self.critic_target == "td":
            flat.set(("qvac", "next_action"), self._next_actions(p)[p["mask"]])
        else:
            flat.set(("qvac", "target"), self._lambda_targets(p)[p["mask"]])
        return flat

    def _flat_parts(self, flat: TensorDictBase) -> dict:
        needed = ("qvac", "next_action") if self.critic_target == "td" else ("qvac", "target")
        if needed not in flat.keys(True):
            raise KeyError(f"QVACLoss's minibatch losses take the output of QVACLoss.transitions(batch) (no "
                           f"{needed!r}: made with another critic_target?)")
        self._check(flat)
        return self._parts(flat, torch.ones(flat.batch_size, dtype=torch.bool, device=flat.device))

    def minibatch_critic_loss(self, flat: TensorDictBase) -> TensorDictBase:
        """:meth:`critic_loss` on transitions (a subset of :meth:`transitions`' output): the means
        of (8.14), (8.16) and the consistency penalty over those steps."""
        p = self._flat_parts(flat)
        if self.critic_target == "td":
            return TensorDict(self._critic_losses(p, next_actions=flat.get(("qvac", "next_action")).to(
                p["actions"].dtype)), batch_size=[])
        return TensorDict(self._critic_losses(p, targets=flat.get(("qvac", "target"))), batch_size=[])

    @torch.no_grad()
    def add_advantage(self, flat: TensorDictBase) -> TensorDictBase:
        """Store a = q - v (8.18) with the critics as they stand (divided by its std over all of
        ``flat`` with ``normalize_advantage``) and the actor's log-probability of each action, the
        fixed data of :meth:`surrogate_loss`'s steps, under ``("qvac", "advantage" | "log_prob")``."""
        p = self._flat_parts(flat)
        adv = advantage(p["q"], p["v"], p["obs"], p["actions"])
        if self.normalize_advantage:
            adv = normalize_advantages(adv, p["mask"])
        flat.set(("qvac", "advantage"), adv)
        flat.set(("qvac", "log_prob"), self._log_prob(flat))
        return flat

    def _log_prob(self, td: TensorDictBase) -> torch.Tensor:
        dist = self.actor_network.get_dist(self._actor_td(td))
        return _sum_to(dist.log_prob(td.get(self.tensor_keys.action)), td.batch_dims)

    def surrogate_loss(self, flat: TensorDictBase) -> TensorDictBase:
        """``loss_objective``: the surrogate of (8.17) (:func:`pg_ext.core.critics.clipped_surrogate_loss`;
        its ratio clipped to ``clip_epsilon`` when that is set) on transitions with :meth:`add_advantage`'s data; at the
        sampling parameters its gradient is (8.17)'s estimate. Also ``clip_fraction`` and ``approx_kl``."""
        if ("qvac", "advantage") not in flat.keys(True):
            raise KeyError("QVACLoss.surrogate_loss takes transitions after QVACLoss.add_advantage(transitions)")
        log_prob, old = self._log_prob(flat), flat.get(("qvac", "log_prob"))
        loss, clip_fraction = clipped_surrogate_loss(log_prob, old, flat.get(("qvac", "advantage")),
                                                     self.clip_epsilon)
        return TensorDict({"loss_objective": loss, "clip_fraction": clip_fraction,
                           "approx_kl": (old - log_prob).mean().detach(), **self._entropy_losses(flat)},
                          batch_size=[])

