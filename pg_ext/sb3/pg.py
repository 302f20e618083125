"""REINFORCE with a baseline, (8.8), (8.9), (8.11), 8.3.1, on Stable-Baselines3: :class:`PG`.

PG is an :class:`~pg_ext.sb3.episodic.EpisodicOnPolicyAlgorithm`: its rollouts are whole
episodes (why, and how they are collected: :mod:`pg_ext.sb3.episodic`). This module
re-exports the episodic pieces (:class:`EpisodicOnPolicyAlgorithm`, :class:`EpisodeBuffer`,
:class:`Segment`, :class:`TorchRNG`) under their old import path.
"""

from __future__ import annotations

import inspect
import warnings
from typing import Any

import torch as th
from gymnasium import spaces
from typing_extensions import Unpack
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from pg_ext.core.configs import FORM_OF_RETURNS
from pg_ext.core.configs import PG_DEFAULTS as _PG
from pg_ext.core.critics import make_v_critic, v_td_loss
from pg_ext.core.validation import validate_pg_hyperparameters
from pg_ext.core.score import (
    BaselineHistory,
    PolicyGradient,
    TrajectoryBatch,
    make_log_prob_fn,
    policy_gradient,
    policy_parameters,
)

from ._env import SB3Arguments
from .ac_policies import ActorPolicy
from .episodic import ACTOR_SPACES_DOC, ACTOR_SB3_PARAMS_DOC, EpisodeBuffer, EpisodicOnPolicyAlgorithm, Segment, TorchRNG

__all__ = ["PG", "EpisodeBuffer", "EpisodicOnPolicyAlgorithm", "Segment", "TorchRNG"]


def _takes(policy_class: type, name: str) -> bool:
    """``policy_class(...)`` accepts the keyword ``name`` (by name or through ``**kwargs``)."""
    parameters = inspect.signature(policy_class.__init__).parameters
    return name in parameters or any(p.kind is p.VAR_KEYWORD for p in parameters.values())


class PG(EpisodicOnPolicyAlgorithm):
    __doc__ = """REINFORCE, the likelihood-ratio policy gradient, with a baseline (chapter 8.3, 8.3.1, 8.4).

    The defaults are :class:`pg_ext.core.configs.PGConfig`'s, which the TorchRL
    ``PGLoss``/``PGTrainer`` share.

    Each update collects whole episodes (see :mod:`pg_ext.sb3.episodic`) and takes one step of the
    actor's optimizer along the estimate of grad J from :func:`pg_ext.core.score.policy_gradient`:

    - ``returns="trajectory"``: (8.8) with the summed score (8.9),
      (1/n) sum_i (R(tau^i) - b) sum_k grad log u_theta(u_k^i | x_k^i);
    - ``returns="reward_to_go"``: (8.11) with the single-trajectory estimate of q (8.12),
      (1/n) sum_i sum_k (sum_{l >= k} gamma^(l-k) r_l - b) grad log u_theta(u_k^i | x_k^i);

    and the baseline b of 8.3.1: ``"none"``; ``"mean"``, the batch mean return (example 1);
    ``"optimal"``, the per-parameter b_i = E[g_i(tau)^2 R(tau)] / E[g_i(tau)^2] (example 2;
    its control-variate analogue for reward-to-go, fitted there on top of the per-step mean
    baseline, b_k + b_i, :func:`~pg_ext.core.score.optimal_offset_weights`, except with the
    leave-one-out estimate, which keeps the plain constant); ``"value"``, a fitted v(x) (8.16),
    fitted after each update by SGD on the TD loss (8.16), warm-started, ``"reward_to_go"``
    only. The values used in an update come from the critic *before* it sees that
    update's episodes, which keeps the baseline independent of them.

    A batch-estimated mean or optimal baseline needs at least two episodes per update (with
    one, it equals the episode's own return and the estimate is zero); the default running
    estimate reads the earlier updates' episodes, so only its first update needs two.

    """ + ACTOR_SPACES_DOC + """
    (:meth:`~pg_ext.sb3.ac_policies.ActorPolicy.flat_obs`: one-hot ``Discrete`` entries, a
    ``Dict``'s entries concatenated). The v critic reads the flat observation. A Gaussian
    policy (Box actions) starts at log std :class:`~pg_ext.core.configs.PGConfig`'s
    ``log_std_init``, -1 (std 0.37 in action units), unless ``policy_kwargs`` sets
    ``log_std_init`` (SB3's own policies start at 0); the default is not written into
    ``policy_kwargs``.

    Rollouts are whole episodes, so PG needs episodes that end (a termination or a
    ``TimeLimit``): an env whose episodes never end raises ``RuntimeError`` after
    100,000 VecEnv steps of waiting. And ``learn(n)`` ends with the last rollout's
    episodes, so ``num_timesteps`` may pass ``n`` (SB3's ``test_set_env`` asserts
    ``num_timesteps == 64`` after ``learn(64)``; that does not hold here).

    :param policy: ``"MlpPolicy"``, ``"MultiInputPolicy"`` (Dict observations), ``"CnnPolicy"``
        (images), ``"LinearPolicy"`` (u ~ N(K x, sigma^2), no bias; for ``lqr/dean``) or an
        :class:`~pg_ext.sb3.ac_policies.ActorPolicy` class
    :param env: the environment: a VecEnv, a gym env, a gymnasium id or a pg_ext task id
    :param learning_rate: the actor's learning rate (Adam by default), or a schedule
        (PGConfig's 3e-3 with the initial std below: at 1e-2 the suite's tasks drove the mean
        actions past the action bounds, ``python -m benchmarks.pg_saturation``)
    :param n_steps: VecEnv steps per update after which no new episode is counted; the
        episodes in progress run to their end, so an update holds at least
        ``n_steps * n_envs`` env steps of whole episodes
    :param gamma: discount factor of R(tau) and of the reward-to-go
    :param baseline: ``"optimal"``, ``"mean"``, ``"none"`` or ``"value"``
    :param returns: ``"reward_to_go"`` (8.11, 8.12) or ``"trajectory"`` (8.8)
    :param baseline_estimate: how the mean/optimal baselines are estimated:
        ``"batch"`` (the chapter's, from the same episodes), ``"leave_one_out"`` (episode
        j's from the others; unbiased), ``"running"`` (the default: from the earlier updates'
        episodes, decayed by ``baseline_decay``; unbiased given the past; the first update uses
        its own, see :class:`pg_ext.core.score.BaselineHistory`)
    :param baseline_decay: the running estimate's memory: an earlier update's episodes weigh
        ``baseline_decay ** age`` (about ``1 / (1 - baseline_decay)`` updates)
    :param state_discount: weigh step k by gamma^k, the discounted state visitation of
        (8.11); False (the usual practice) weighs every step alike
    :param ent_coef: weight of the policy's entropy added to the ascent direction
    :param max_grad_norm: clip the actor's gradient to this norm (None: no clipping)
    :param critic: the v critic of ``baseline="value"``: ``"mlp"``, ``"linear"`` or ``"quadratic"``
    :param critic_learning_rate: its Adam learning rate
    :param n_critic_epochs: SGD passes over the rollout per update, for the v critic
    :param critic_batch_size: minibatch size of the critic's SGD
    :param critic_kwargs: passed to :func:`pg_ext.core.critics.make_v_critic` (``hidden_sizes``,
        ``activation``); by default the ``vf`` entry of a dict ``net_arch``, else [64, 64]
    """ + ACTOR_SB3_PARAMS_DOC

    # the running baseline's decayed sums of the earlier updates (None until the first update)
    baseline_history: BaselineHistory | None = None

    def __init__(
        self,
        policy: str | type[ActorPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = _PG.learning_rate,
        n_steps: int = _PG.n_steps,
        gamma: float = _PG.gamma,
        baseline: str = _PG.baseline,
        returns: str = _PG.returns,
        baseline_estimate: str = _PG.baseline_estimate,
        baseline_decay: float = _PG.baseline_decay,
        state_discount: bool = _PG.state_discount,
        ent_coef: float = _PG.ent_coef,
        max_grad_norm: float | None = _PG.max_grad_norm,
        critic: str = _PG.critic,
        critic_learning_rate: float = _PG.critic_learning_rate,
        n_critic_epochs: int = _PG.n_critic_epochs,
        critic_batch_size: int = _PG.critic_batch_size,
        critic_kwargs: dict[str, Any] | None = None,
        # SB3's own arguments (policy_kwargs, seed, device, ...; defaults: SB3_ARGUMENT_DEFAULTS)
        **sb3_arguments: Unpack[SB3Arguments],
    ):
        arguments = self._init_method(locals(), sb3_arguments)
        if arguments["_init_setup_model"]:
            self._setup_model()

    def _check_combinations(self, hyperparameters: dict[str, Any]) -> None:
        if hyperparameters["baseline"] == "value" and hyperparameters["returns"] != "reward_to_go":
            raise ValueError("PG: baseline='value' subtracts v(x_k) from the reward-to-go; use returns='reward_to_go'")

    @property
    def form(self) -> str:
        """The ``form`` of :func:`policy_gradient`: ``"whole"`` or ``"reward_to_go"``."""
        return FORM_OF_RETURNS[self.returns]

    def _policy_arguments(self) -> dict[str, Any]:
        """``policy_kwargs`` with a Gaussian policy's ``log_std_init`` defaulting to PGConfig's (checked by
        core's rule when given); the default is not written into ``policy_kwargs``, so that a model saved with
        the user's own ``policy_kwargs`` loads with them."""
        arguments = super()._policy_arguments()
        if "log_std_init" in arguments:
            validate_pg_hyperparameters("PG", log_std_init=arguments["log_std_init"])
        elif isinstance(self.action_space, spaces.Box) and _takes(self.policy_class, "log_std_init"):
            arguments["log_std_init"] = _PG.log_std_init
        return arguments

    def _setup_critics(self) -> None:
        self.v_critic = None
        self.v_optimizer = None
        if self.baseline == "value":
            self.v_critic, self.v_optimizer = self._make_critic(make_v_critic, self.policy.obs_dim)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        if self.baseline == "value":
            state_dicts += ["v_critic", "v_optimizer"]
        return state_dicts, variables

    def rollout_batch(self) -> TrajectoryBatch:
        """The last rollout's counted episodes as a :class:`TrajectoryBatch`, with ``values``
        from the v critic as it stands for ``baseline="value"``."""
        values = None
        if self.baseline == "value":
            with th.no_grad():
                values = self.v_critic(self.rollout_buffer.padded(True)["obs"])
        return self.rollout_buffer.trajectory_batch(values)

    def policy_gradient(self, batch: TrajectoryBatch) -> PolicyGradient:
        """The estimate of grad J on ``batch``: :func:`pg_ext.core.score.policy_gradient` with this
        algorithm's baseline, form and discount, nothing added. A running baseline reads
        ``baseline_history`` (the earlier updates'); :meth:`train` stores the result's."""
        return policy_gradient(
            make_log_prob_fn(self.policy), policy_parameters(self.policy), batch,
            baseline=self.baseline, form=self.form, gamma=self.gamma,
            optimal_estimate=self.baseline_estimate, mean_estimate=self.baseline_estimate,
            state_discount=self.state_discount,
            history=self.baseline_history, history_decay=self.baseline_decay,
        )

    def train(self) -> None:
        """One update: the gradient estimate on the last rollout, one ascent step, then the v
        critic's TD fit (8.16) for ``baseline="value"``."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        batch = self.rollout_batch()
        # a baseline from the same single episode is its own return; a running one reads earlier episodes
        own_batch = self.baseline_estimate != "running" or self.baseline_history is None
        if batch.n < 2 and self.baseline in ("mean", "optimal") and own_batch:
            warnings.warn(f"PG: an update with {batch.n} episode and baseline={self.baseline!r} has a zero gradient; "
                          "raise n_steps or n_envs", stacklevel=2)
        pg = self.policy_gradient(batch)
        # the running baseline's sums including this update's episodes, saved with the model's
        # data (on the CPU, so that a file loads on any device; core moves them where it reads them)
        h = pg.history
        self.baseline_history = None if h is None else h.cpu()
        real = batch.step_mask() > 0
        info = self._ascent_step(pg.grad, pg.layout, batch.obs[real])
        info.update(n_episodes=batch.n, batch_steps=int(real.sum()))
        if pg.baseline is not None:
            b = pg.baseline
            info["baseline"] = float(b[real].mean()) if b.shape == real.shape else float(b.mean())
            if pg.offset is not None:  # "optimal" on top of the per-step mean (or values): b_k + b_i
                info["baseline"] += float(pg.offset[real].mean())
        if self.baseline == "value":
            info.update(self._fit_value())
        self._n_updates += 1
        info["n_updates"] = self._n_updates
        self._record(info)

    def _fit_value(self) -> dict[str, float]:
        tr = self._transitions(counted_only=False)

        def step(idx: th.Tensor) -> dict[str, float]:
            loss = v_td_loss(self.v_critic, tr["obs"][idx], tr["rewards"][idx], tr["next_obs"][idx],
                             tr["terminated"][idx], self.gamma)
            self.v_optimizer.zero_grad()
            loss.backward()
            self.v_optimizer.step()
            return {"value_loss": loss.detach()}

        return self._sgd_epochs(len(tr["rewards"]), step)
