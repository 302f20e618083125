"""TorchRL's :class:`PGLoss`: REINFORCE with the chapter's baselines, (8.8)-(8.12), 8.3.1.

None of the math lives here: the gradient is :func:`pg_ext.core.score.policy_gradient`'s
estimate and the critic's TD loss :func:`pg_ext.core.critics.v_td_loss`; this module moves
tensors between TensorDicts and those functions (the shared checks and wrappers are ``_common``'s).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModuleBase
from torch.func import functional_call

from pg_ext.core.configs import PG_DEFAULTS as _PG
from pg_ext.core.critics import (
    v_td_loss,
)
from pg_ext.core.returns import discounted_return
from pg_ext.core.score import BaselineHistory, TrajectoryBatch, policy_gradient, policy_parameters
from pg_ext.core.validation import validate_pg_hyperparameters

from ._common import (_ActorLogProb, _as_trajectories, _ChapterLoss, _check_batch, _check_probabilistic_actor,
                      _entropy_bonus, _Entry, _Features, _flag, _float_dtype, _key_str, _next,
                      _no_distribution_validation, _scalar_per_step, _step_entries, _unique, _ValueFunction)

__all__ = ["PGLoss"]


class PGLoss(_ChapterLoss):
    """REINFORCE with a baseline: the likelihood-ratio policy gradient (8.8)-(8.12) with the baselines of 8.3.1.

    ``loss_objective`` is a surrogate whose gradient with respect to the actor's
    parameters is minus :func:`pg_ext.core.score.policy_gradient`'s estimate of grad J on
    the batch (minus, for minimisation), so any torch optimizer stepping on it climbs J;
    its *value* is minus the batch's mean discounted return, -J-hat (8.5). With a critic,
    ``loss_value`` is the TD loss (8.16) of v (:func:`pg_ext.core.critics.v_td_loss`).

    Batch layout. The estimator works on whole trajectories: the batch must have time
    as its last batch dimension and one trajectory per row, shape ``(n_trajectories, T)``
    (leading dimensions beyond two are flattened into rows). Two ways to collect it:

    - a batched env of ``n`` copies, ``Collector(..., reset_at_each_iter=True)`` and
      ``frames_per_batch`` a multiple of ``n`` x the episode length (each row is one
      env's episode); or
    - ``Collector(..., split_trajs=True)``, which pads each trajectory to its own row
      and marks the padding in ``("collector", "mask")`` (read through ``set_keys(mask=...)``).

    A flat batch (replay-buffer samples, an unbatched env's output), a row with more
    than one episode, or a row out of time order (checked on the ``step_count`` entry of
    :class:`~torchrl.envs.StepCounter`, when present) raises
    :class:`TrajectoryLayoutError`. This holds for every baseline (the returns are sums
    along rows), and matters most for ``"optimal"``, whose per-parameter baseline is
    built from per-trajectory scores g(tau).

    Every row must also be a *whole* episode, whatever the baseline and form: none of the
    estimators bootstraps where a row stops, so a row cut by the end of the batch (its last
    valid step has no ``("next", done)`` flag) would enter with a partial return R(tau)
    (8.8) and partial reward-to-go sums (8.12), and with ``"mean"``/``"optimal"`` bias the
    baseline every row shares. Such a row, and a row that starts mid-episode (step count
    not 0), raise :class:`TrajectoryLayoutError` unless ``allow_partial_trajectories=True``.
    An episode truncated by the env's time limit is whole (TorchRL marks it ``truncated``
    and ``done``); a collector's ``set_truncated=True`` marks the batch's own cut the same
    way, so it must not be used to collect for this loss. :class:`~pg_ext.torchrl.PGTrainer`
    checks ``frames_per_batch`` against the env's horizon at construction and drops the
    episodes an early termination leaves cut at the end of a batch.

    Bad batches are refused before any math, as :class:`QVACLoss` refuses them: a missing
    entry (the action, ``("next", reward)``, ``("next", done)``; with a critic also its
    inputs at x_{k+1} and ``("next", terminated)``) raises ``KeyError`` naming the configured
    key; an empty batch, an action whose shape is not the actor's, or a non-finite value
    on a valid step (and, with a critic, on padding too: its TD loss reads it) raises
    ``ValueError``.

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy u_theta(u | x), e.g. a
            :class:`~torchrl.modules.ProbabilisticActor`; continuous or discrete actions.
        critic_network (TensorDictModule, optional): v(x), e.g. a
            :class:`~torchrl.modules.ValueOperator` writing ``"state_value"``; needed by
            ``baseline="value"`` (and usable under ``"optimal"`` with
            ``form="reward_to_go"``, where the per-parameter baseline is fitted on top of v).

    The keyword arguments' defaults are :class:`pg_ext.core.configs.PGConfig`'s, shared with the SB3
    :class:`~pg_ext.sb3.PG` (SB3's names in :data:`~pg_ext.core.configs.PG_TORCHRL_NAMES`).

    Keyword Args:
        baseline (str): ``"optimal"`` (default; b_i = E[g_i^2 R] / E[g_i^2], 8.3.1 example 2; with
            ``"reward_to_go"`` and no critic, fitted on top of the per-step mean, b_k + b_i, unless
            ``optimal_estimate`` is ``"leave_one_out"`` or ``"independent"``),
            ``"mean"`` (the batch mean return, example 1), ``"none"`` or ``"value"`` (v(x_k), 8.17).
        form (str): ``"reward_to_go"`` (default; (8.11) with the single-trajectory q estimate
            (8.12)) or ``"whole"`` (R(tau) weights every step, (8.8)); SB3 PG's ``returns``
            (``"trajectory"`` is ``"whole"``). ``"value"`` needs ``"reward_to_go"``.
        gamma (float): discount factor. Defaults to 0.99.
        optimal_estimate (str): where the optimal baseline comes from: ``"batch"``,
            ``"leave_one_out"`` (unbiased), ``"independent"`` or ``"running"`` (the earlier
            batches' decayed sums, unbiased given the past; the first batch uses its own) --
            see :func:`~pg_ext.core.score.policy_gradient`.
        mean_estimate (str): the same choice for the mean baseline. Both default to SB3
            PG's ``baseline_estimate``, ``"running"``.
        baseline_decay (float): a ``"running"`` estimate's memory: a batch ``age`` calls ago
            weighs ``baseline_decay ** age``. The history (:attr:`baseline_history`, a
            :class:`~pg_ext.core.score.BaselineHistory`) lives on the loss and is saved in its
            ``state_dict``; every ``forward`` adds its batch to it, so call the loss once per
            batch (set ``loss.baseline_history = None`` to forget it).
        state_discount (bool): keep the gamma^k of the discounted visitation in (8.11).
            Defaults to ``False`` (every step weighs alike, the usual practice).
        value_coeff (float): weight of ``loss_value``.
        td_target (str): ``"semi_gradient"`` (default) or ``"residual"`` TD target for v.
        allow_partial_trajectories (bool): accept rows that are not whole episodes: rows that
            start mid-episode or end where the batch ends, before their episode does (their
            returns are then partial sums). Defaults to ``False``.
        entropy_coeff (float): weight of an entropy bonus, ``loss_entropy`` = -entropy_coeff x
            the policy's mean entropy over the valid steps (TorchRL's ``entropy_coeff``, SB3's
            ``ent_coef``; not in the chapter's estimate). Defaults to 0 (no ``loss_entropy``).
        samples_mc_entropy (int): draws for the entropy's Monte-Carlo estimate where the
            distribution has no closed form (a TanhNormal). Defaults to 1.

    The keys (``set_keys``): ``action``, ``reward``, ``done``, ``terminated``, ``value``
    (the critic's output), ``mask`` (valid steps), ``step_count``.

    Examples:
        >>> actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ...                            in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> loss = PGLoss(actor, baseline="optimal")
        >>> out = loss(batch)   # batch: (n_trajectories, T)
        >>> out["loss_objective"].backward()
    """

    def __init__(self, actor_network: ProbabilisticTensorDictSequential, critic_network: TensorDictModuleBase | None = None,
                 *, baseline: str = _PG.baseline, form: str = _PG.form, gamma: float = _PG.gamma,
                 optimal_estimate: str = _PG.baseline_estimate, mean_estimate: str = _PG.baseline_estimate,
                 baseline_decay: float = _PG.baseline_decay, state_discount: bool = _PG.state_discount,
                 value_coeff: float = _PG.value_coeff,
                 td_target: str = _PG.td_target, allow_partial_trajectories: bool = _PG.allow_partial_trajectories,
                 entropy_coeff: float = _PG.ent_coef, samples_mc_entropy: int = _PG.samples_mc_entropy):
        # every hyperparameter is checked by core (pg_ext.core.validation), as for the SB3 PG
        hp = validate_pg_hyperparameters(
            "PGLoss", baseline=baseline, form=form, gamma=gamma, optimal_estimate=optimal_estimate,
            mean_estimate=mean_estimate, baseline_decay=baseline_decay, state_discount=state_discount,
            value_coeff=value_coeff, td_target=td_target,
            allow_partial_trajectories=allow_partial_trajectories, entropy_coeff=entropy_coeff,
            samples_mc_entropy=samples_mc_entropy)
        if baseline == "value" and critic_network is None:
            raise ValueError("PGLoss(baseline='value') needs a critic_network v(x)")
        if "independent" in (optimal_estimate if baseline == "optimal" else None,
                             mean_estimate if baseline == "mean" else None):
            raise ValueError(f"PGLoss(baseline={baseline!r}): estimate 'independent' needs a second batch the loss "
                             "does not get; use 'batch', 'leave_one_out' or 'running'")
        if baseline == "value" and form != "reward_to_go":
            raise ValueError("PGLoss(baseline='value') subtracts v(x_k) from the reward-to-go: use form='reward_to_go'")
        if critic_network is not None and baseline in ("none", "mean"):
            raise ValueError(f"PGLoss(baseline={baseline!r}) does not use a critic; pass critic_network only with "
                             "baseline='value' (or 'optimal' with form='reward_to_go')")
        if critic_network is not None and baseline == "optimal" and form != "reward_to_go":
            raise ValueError("the optimal baseline on top of a critic's v(x_k) needs form='reward_to_go'")
        _check_probabilistic_actor(actor_network, "PGLoss")
        self._init_loss(hp, actor_network=actor_network, critic_network=critic_network)
        if critic_network is not None and self.tensor_keys.action in critic_network.in_keys:
            raise ValueError("PGLoss's critic is a state value v(x); its in_keys must not include the action key "
                             f"{_key_str(self.tensor_keys.action)!r}")

    # the running baseline's decayed sums of the earlier batches (None until the first forward)
    baseline_history: BaselineHistory | None = None

    def get_extra_state(self) -> dict:
        h = self.baseline_history
        return {"baseline_history": None if h is None else h.as_state()}

    def set_extra_state(self, state: dict) -> None:
        self.baseline_history = BaselineHistory.from_state(state.get("baseline_history"))

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        # a state_dict from before the running baseline has no history: load it as "none yet"
        state_dict.setdefault(prefix + "_extra_state", {"baseline_history": None})
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)

    @property
    def in_keys(self):
        k = self.tensor_keys
        keys = [k.action, ("next", k.reward), ("next", k.done), ("next", k.terminated), *self.actor_network.in_keys]
        if self.critic_network is not None:
            keys += [*self.critic_network.in_keys, *[("next", key) for key in self.critic_network.in_keys]]
        return list(dict.fromkeys(keys))

    @property
    def out_keys(self):
        return ["loss_objective", *(["loss_value"] if self.critic_network is not None else []),
                *(["loss_entropy", "entropy"] if self.entropy_coeff > 0 else []), "return_mean"]

    # -- pieces

    def _batch_entries(self) -> list[_Entry]:
        """The entries the loss reads: the action, the actor's inputs, the reward and the done
        flag; with a critic, its inputs at x_k and x_{k+1} and the terminated flag (the TD target)."""
        critic = self.critic_network
        entries = [*_step_entries(self.tensor_keys, terminated=critic is not None),
                   *(_Entry(key, "actor input") for key in self.actor_network.in_keys)]
        if critic is not None:
            entries += [*(_Entry(key, "critic input") for key in critic.in_keys),
                        *(_Entry(_next(key), "next critic input") for key in critic.in_keys)]
        return _unique(entries)

    def _trajectories(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        _check_batch(tensordict, self._batch_entries(), actor=self.actor_network, action_key=self.tensor_keys.action,
                     mask_key=self.tensor_keys.mask, loss_name="PGLoss",
                     reads_padding=self.critic_network is not None)  # core zeroes padding for the gradient
        return _as_trajectories(tensordict, self.tensor_keys, loss_name=f"PGLoss(baseline={self.baseline!r})",
                                whole_episodes=True, allow_partial=self.allow_partial_trajectories)

    def _values(self, td: TensorDictBase) -> tuple[_ValueFunction, torch.Tensor, torch.Tensor]:
        """The critic as core's v(x) on flat features, with the features of x_k and x_{k+1}."""
        features = _Features.of(td, self.critic_network.in_keys)
        v = _ValueFunction(self.critic_network, features, self.tensor_keys.value)
        dtype = _float_dtype(self.critic_network)
        return v, features.cat(td, dtype), features.cat(td.get("next"), dtype)

    def log_prob_module(self, td: TensorDictBase) -> tuple[_ActorLogProb, torch.Tensor, torch.Tensor]:
        """The actor as core's ``log_prob_fn`` module for this batch, with its flat observations and actions."""
        features = _Features.of(td, self.actor_network.in_keys)
        action = td.get(self.tensor_keys.action)
        if action.requires_grad:
            raise RuntimeError(f"the stored {_key_str(self.tensor_keys.action)!r} requires grad")
        module = _ActorLogProb(self.actor_network, features, action.shape[td.batch_dims:], action.dtype)
        dtype = _float_dtype(self.actor_network)
        obs = features.cat(td, dtype)
        actions = action.reshape(*td.batch_size, -1).to(dtype)
        return module, obs, actions

    def trajectory_batch(self, tensordict: TensorDictBase) -> tuple[TrajectoryBatch, _ActorLogProb, TensorDictBase]:
        """The batch as core's :class:`~pg_ext.core.score.TrajectoryBatch` (checked layout), the
        actor's log-likelihood module, and the ``(n, T)`` TensorDict."""
        td, mask = self._trajectories(tensordict)
        module, obs, actions = self.log_prob_module(td)
        rewards = _scalar_per_step(td.get("next"), self.tensor_keys.reward, "the reward")
        values = None
        if self.critic_network is not None:
            with torch.no_grad():
                v, obs_v, _ = self._values(td)
                values = v(obs_v)
        batch = TrajectoryBatch(obs, actions, rewards, mask.to(obs.dtype), values, dtype=obs.dtype)
        return batch, module, td

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch, module, td = self.trajectory_batch(tensordict)
        params = policy_parameters(module)
        if not params:
            raise ValueError("PGLoss: the actor has no trainable parameters")

        def log_prob_fn(p, obs, actions):
            return functional_call(module, dict(p), (obs, actions), strict=False)

        with _no_distribution_validation():
            pg = policy_gradient(log_prob_fn, params, batch, baseline=self.baseline, form=self.form, gamma=self.gamma,
                                 optimal_estimate=self.optimal_estimate, mean_estimate=self.mean_estimate,
                                 state_discount=self.state_discount, history=self.baseline_history,
                                 history_decay=self.baseline_decay)
        self.baseline_history = pg.history
        live = [p for _, p in module.named_parameters() if p.requires_grad]
        flat = torch.cat([p.reshape(-1) for p in live])
        J = discounted_return(batch.rewards, self.gamma).mean()
        # gradient: -grad J-hat from core; value: -J-hat (the surrogate term is zero-valued)
        loss_objective = -(pg.grad.detach().to(flat.dtype) * (flat - flat.detach())).sum() - J.detach()
        out = TensorDict({"loss_objective": loss_objective, "return_mean": J.detach()}, batch_size=[])
        if self.critic_network is not None:
            out.set("loss_value", self.value_coeff * self._value_loss(td, batch.mask))
        out.update(_entropy_bonus(self.actor_network, td, batch.mask, self.entropy_coeff, self.samples_mc_entropy))
        return out

    def _value_loss(self, td: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        v, obs, next_obs = self._values(td)
        k = self.tensor_keys
        rewards = _scalar_per_step(td.get("next"), k.reward, "the reward")
        terminated = _flag(td.get("next"), k.terminated)
        return v_td_loss(v, obs, rewards, next_obs, terminated & mask.bool(), self.gamma, target=self.td_target,
                         mask=mask)

    def value_loss(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Only ``loss_value``, the TD loss (8.16) of the critic."""
        if self.critic_network is None:
            raise ValueError("PGLoss has no critic_network")
        td, mask = self._trajectories(tensordict)
        return TensorDict({"loss_value": self.value_coeff * self._value_loss(td, mask.float())}, batch_size=[])

