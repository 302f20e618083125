"""Q-plus-V advantage actor-critic, (8.13)-(8.18), on Stable-Baselines3: :class:`QVAC`."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from typing_extensions import Unpack
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from pg_ext.core.configs import QVAC_DEFAULTS as _QVAC
from pg_ext.core.critics import advantage, clipped_surrogate_loss, make_q_critic, make_v_critic, \
    normalize_advantages, qvac_critic_losses, uses_clipped_surrogate
from pg_ext.core.returns import lambda_returns
from pg_ext.core.score import ParamLayout, make_log_prob_fn, policy_parameters, weighted_trajectory_scores
from pg_ext.core.validation import validate_qvac_hyperparameters

from ._env import SB3Arguments
from .ac_policies import GAUSSIAN, ActorPolicy
from .episodic import ACTOR_SPACES_DOC, ACTOR_SB3_PARAMS_DOC, EpisodicOnPolicyAlgorithm

__all__ = ["QVAC"]


class QVAC(EpisodicOnPolicyAlgorithm):
    __doc__ = """Actor-critic with separately fitted q and v critics and the advantage a = q - v (chapter 8.5, 8.5.1).

    The defaults are :class:`pg_ext.core.configs.QVACConfig`'s, which the TorchRL
    ``QVACLoss``/``QVACTrainer`` share.

    Each update follows the chapter's actor-critic loop:

    1. sample with the current policy u_theta: whole episodes (``rollout="episodes"``, see
       :mod:`pg_ext.sb3.episodic`; ``n_steps`` per env, the episodes in progress run to their
       end, the env is reset for each update) or exactly ``n_steps`` per env carrying on
       from the last update (``rollout="steps"``, as A2C does: many more updates per env
       step, the critics' targets bootstrap at the cut);
    2. fit the critics to them, warm-started from the previous update, with
       ``n_critic_epochs`` passes of minibatch SGD (Adam) on

       - (8.14) for q: (q(x_k, u_k) - r_k - gamma q(x_{k+1}, u_{k+1}))^2, the next action
         u_{k+1} taken from the batch (:func:`pg_ext.core.critics.q_td_loss`);
       - (8.16) for v: (v(x_k) - r_k - gamma v(x_{k+1}))^2 (:func:`pg_ext.core.critics.v_td_loss`);
       - optionally ``consistency_coef`` times (v(x) - (1/M) sum_j q(x, u_j))^2 with
         u_j ~ u_theta(. | x), M = ``n_consistency_samples``: the (8.15) constraint that
         makes E_u[a(x, u)] = 0 (8.18) when the fits are not solved to completion
         (:func:`pg_ext.core.critics.consistency_penalty`);

       both bootstrap through the time limit (and the rollout's end) and not through a
       termination; a segment's last next action is sampled from the policy.
       ``critic_target="lambda"`` fits both critics instead to the TD(lambda) targets of
       :func:`pg_ext.core.returns.lambda_returns` (bootstrapped with v, computed once per
       update before the fit): ``gae_lambda = 0`` is the one-step target
       r + gamma v(x') of (8.16) for both, larger values mix in the sampled rewards of the
       rest of the segment (the chapter's 8.6 item 3: the fits are not solved to
       completion, and one-step targets propagate reward information one step per fit);
    3. step the actor along (8.17), (1/n) sum_i sum_k a(x_k^i, u_k^i) grad log u_theta(u_k^i | x_k^i)
       with a = q - v (:func:`pg_ext.core.critics.advantage`, after the fit), summed per
       segment by :func:`pg_ext.core.score.weighted_trajectory_scores` and averaged over the
       rollout's n segments. Steps are weighted alike (no gamma^k state discount).
       With ``n_actor_epochs > 1`` or a ``clip_range`` the actor instead takes
       ``n_actor_epochs`` passes of minibatch steps on PPO's clipped surrogate of (8.17)
       (:func:`pg_ext.core.critics.clipped_surrogate_loss`; its first step's gradient is
       (8.17)'s, averaged over steps rather than segments): several steps per batch with a
       trust region, the remedy the chapter's 8.6 items 4-5 point to.

    On ``classic/Pendulum-v1`` one (8.17) step per rollout (the defaults) did not learn in
    100k-1M steps; ``n_actor_epochs=10``, ``actor_batch_size=64``, ``clip_range=0.2`` with the
    same critics does (``test_qvac_learns_pendulum`` in ``tests/test_sb3_pg_qvac.py``), and so
    does ``critic_target="lambda"`` with them.

    QVAC owns its critics ``q_critic`` and ``v_critic`` and their optimizers ``q_optimizer``
    and ``v_optimizer``; all four are saved and loaded with the model.

    """ + ACTOR_SPACES_DOC + """
    (:meth:`~pg_ext.sb3.ac_policies.ActorPolicy.flat_obs`: one-hot ``Discrete`` entries, a
    ``Dict``'s entries concatenated). The critics read the flat observation; q(x, u) reads
    the action as :meth:`~pg_ext.sb3.ac_policies.ActorPolicy.encode_actions` gives it: a
    ``Box`` action flattened, a ``Discrete`` one one-hot, a ``MultiDiscrete`` one as one one-hot
    vector per dimension, concatenated, a ``MultiBinary`` one as its bits.

    With ``rollout="episodes"`` (the default) QVAC needs episodes that end (a termination or a
    ``TimeLimit``; an env whose episodes never end raises ``RuntimeError`` after 100,000
    VecEnv steps of waiting; ``rollout="steps"`` takes it), and ``learn(n)`` ends with the
    last rollout's episodes, so ``num_timesteps`` may pass ``n`` (SB3's ``test_set_env``
    asserts ``num_timesteps == 64`` after ``learn(64)``; that does not hold in that mode).

    :param policy: ``"MlpPolicy"``, ``"MultiInputPolicy"`` (Dict observations), ``"CnnPolicy"``
        (images), ``"LinearPolicy"`` or an :class:`~pg_ext.sb3.ac_policies.ActorPolicy` class
    :param env: the environment: a VecEnv, a gym env, a gymnasium id or a pg_ext task id
    :param learning_rate: the actor's learning rate (Adam by default), or a schedule
    :param n_steps: VecEnv steps per update; with ``rollout="episodes"`` the episodes in
        progress then run to their end
    :param rollout: ``"episodes"`` (whole episodes from a reset; continued training after
        ``load`` is bit-identical) or ``"steps"`` (fixed ``n_steps`` rollouts across episodes;
        the env's state is not saved, so continued training after ``load`` is not)
    :param gamma: discount factor of the TD targets
    :param critic: parameterisation of both critics: ``"mlp"``, ``"linear"`` (phi^T [1; x; u])
        or ``"quadratic"`` ([1 x u] Phi [1 x u]^T, exact for LQR)
    :param critic_learning_rate: the critics' Adam learning rate
    :param n_critic_epochs: SGD passes over the rollout's transitions per update
    :param critic_batch_size: minibatch size of the critics' SGD
    :param normalize_advantage: divide the advantages by their std over the rollout
        (:func:`pg_ext.core.critics.advantage_moments`; not centred, a step-size choice)
    :param critic_target: ``"td"``, the one-step targets of (8.14)/(8.16), or ``"lambda"``,
        TD(lambda) targets bootstrapped with v for both critics
    :param gae_lambda: lambda of ``critic_target="lambda"``, in [0, 1]
    :param n_actor_epochs: passes of actor steps over each rollout; 1 with no ``clip_range``
        is the single (8.17) step
    :param actor_batch_size: minibatch size of those steps (None: the whole rollout)
    :param clip_range: PPO's epsilon for the clipped surrogate (None: unclipped ratio)
    :param consistency_coef: weight of the consistency penalty (0: off)
    :param n_consistency_samples: actions M sampled per state for the penalty
    :param critic_kwargs: passed to :func:`pg_ext.core.critics.make_q_critic` and
        ``make_v_critic`` (``hidden_sizes``, ``activation``); by default the ``qf``/``vf``
        entry of a dict ``net_arch``, else [64, 64]
    :param ent_coef: weight of the policy's entropy added to the ascent direction
    :param max_grad_norm: clip the actor's gradient to this norm (None: no clipping)
    """ + ACTOR_SB3_PARAMS_DOC

    _algorithm_name: ClassVar[str] = "QVAC"  # what save() records and load() checks
    _validate: ClassVar = staticmethod(validate_qvac_hyperparameters)

    def __init__(
        self,
        policy: str | type[ActorPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = _QVAC.learning_rate,
        n_steps: int = _QVAC.n_steps,
        rollout: str = _QVAC.rollout,
        gamma: float = _QVAC.gamma,
        critic: str = _QVAC.critic,
        critic_learning_rate: float = _QVAC.critic_learning_rate,
        n_critic_epochs: int = _QVAC.n_critic_epochs,
        critic_batch_size: int = _QVAC.critic_batch_size,
        normalize_advantage: bool = _QVAC.normalize_advantage,
        critic_target: str = _QVAC.critic_target,
        gae_lambda: float = _QVAC.gae_lambda,
        n_actor_epochs: int = _QVAC.n_actor_epochs,
        actor_batch_size: int | None = _QVAC.actor_batch_size,
        clip_range: float | None = _QVAC.clip_range,
        consistency_coef: float = _QVAC.consistency_coef,
        n_consistency_samples: int = _QVAC.n_consistency_samples,
        critic_kwargs: dict[str, Any] | None = None,
        ent_coef: float = _QVAC.ent_coef,
        max_grad_norm: float | None = _QVAC.max_grad_norm,
        # SB3's own arguments (policy_kwargs, seed, device, ...; defaults: SB3_ARGUMENT_DEFAULTS)
        **sb3_arguments: Unpack[SB3Arguments],
    ):
        arguments = self._init_method(locals(), sb3_arguments)
        self.whole_episodes = rollout == "episodes"
        if arguments["_init_setup_model"]:
            self._setup_model()

    def _setup_critics(self) -> None:
        obs_dim, act_dim = self.policy.obs_dim, self.policy.critic_action_dim
        self.q_critic, self.q_optimizer = self._make_critic(make_q_critic, obs_dim, act_dim)
        self.v_critic, self.v_optimizer = self._make_critic(make_v_critic, obs_dim)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "q_critic", "v_critic", "q_optimizer", "v_optimizer"], variables

    # ---- the update ----------------------------------------------------------------------

    def lambda_targets(self, tr: dict[str, th.Tensor]) -> th.Tensor:
        """TD(lambda) targets of the flat transitions ``tr`` (see :meth:`_transitions`),
        bootstrapped with v as it stands (:func:`pg_ext.core.returns.lambda_returns`)."""
        with th.no_grad():
            next_v = self.v_critic(tr["next_obs"])
        return lambda_returns(tr["rewards"], next_v, tr["ends"], tr["terminated"], self.gamma, self.gae_lambda)

    def _fit_critics(self) -> dict[str, float]:
        """Warm-started SGD on (8.14) + (8.16), or on TD(lambda) targets (``critic_target``), plus
        the consistency penalty, over the rollout."""
        one_step = self.critic_target == "td"
        tr = self._transitions(counted_only=False, next_actions=one_step)
        enc = self.policy.encode_actions
        u = enc(tr["actions"])
        if one_step:
            u_next = enc(tr["next_actions"])
        else:
            targets = self.lambda_targets(tr)

        def step(idx: th.Tensor) -> dict[str, th.Tensor]:
            obs = tr["obs"][idx]
            losses = qvac_critic_losses(
                self.q_critic, self.v_critic, obs, u[idx], tr["rewards"][idx], tr["next_obs"][idx],
                u_next[idx] if one_step else None, tr["terminated"][idx], self.gamma,
                targets=None if one_step else targets[idx], consistency_coeff=self.consistency_coef,
                sample_actions=lambda: enc(self.policy.sample(obs, self.rng.generator,
                                                              n_samples=self.n_consistency_samples)))
            out = {"q_loss": losses.q.detach(), "v_loss": losses.v.detach()}
            if losses.penalty is not None:
                out["consistency"] = losses.penalty.detach()
            self.q_optimizer.zero_grad()
            self.v_optimizer.zero_grad()
            losses.total.backward()
            self.q_optimizer.step()
            self.v_optimizer.step()
            return out

        return self._sgd_epochs(len(tr["rewards"]), step)

    def advantage_weights(self) -> dict[str, th.Tensor]:
        """The rollout's segments, padded (see :meth:`EpisodeBuffer.padded`), with ``advantage``
        (n, T): a = q - v (8.17, 8.18) from the critics as they stand (divided by its std with
        ``normalize_advantage``), zero on padding."""
        p = self.rollout_buffer.padded(counted_only=False)
        with th.no_grad():
            a = advantage(self.q_critic, self.v_critic, p["obs"], self.policy.encode_actions(p["actions"]))
        if self.normalize_advantage:
            a = normalize_advantages(a, p["mask"] > 0)
        p["advantage"] = a * p["mask"]
        return p

    def actor_gradient(self, p: dict[str, th.Tensor]) -> tuple[th.Tensor, ParamLayout]:
        """The estimate of grad J (8.17) on the padded segments ``p`` of :meth:`advantage_weights`:
        the mean over segments of sum_k a_k grad log u_theta(u_k | x_k)."""
        params = policy_parameters(self.policy)
        scores = weighted_trajectory_scores(make_log_prob_fn(self.policy), params, p["obs"], p["actions"],
                                            p["advantage"])
        return scores.mean(0), ParamLayout.of(params)

    def _surrogate_steps(self, obs: th.Tensor, actions: th.Tensor, advantages: th.Tensor) -> dict[str, float]:
        """``n_actor_epochs`` shuffled passes of minibatch steps on the clipped surrogate of (8.17)
        (:func:`pg_ext.core.critics.clipped_surrogate_loss`), the advantages held fixed."""
        with th.no_grad():
            old_log_probs = self.policy(obs).log_prob(actions)
        params = [p for p in self.policy.parameters() if p.requires_grad]

        def step(idx: th.Tensor) -> dict[str, th.Tensor]:
            dist = self.policy(obs[idx])
            loss, clip_fraction = clipped_surrogate_loss(dist.log_prob(actions[idx]), old_log_probs[idx],
                                                         advantages[idx], self.clip_range)
            if self.ent_coef:
                loss = loss - self.ent_coef * dist.entropy().mean()
            self.policy.optimizer.zero_grad()
            loss.backward()
            norm = th.nn.utils.clip_grad_norm_(params, self.max_grad_norm or float("inf"))
            self.policy.optimizer.step()
            return {"clip_fraction": clip_fraction, "policy_grad_norm": norm}

        info = self._sgd_epochs(len(advantages), step, self.n_actor_epochs, self.actor_batch_size or len(advantages))
        with th.no_grad():
            dist = self.policy(obs)
            info.update(entropy=float(dist.entropy().mean()),
                        approx_kl=float((old_log_probs - dist.log_prob(actions)).mean()))
        if self.policy.kind == GAUSSIAN:
            info["std"] = float(self.policy.log_std.exp().mean().detach())
        return info

    def train(self) -> None:
        """One update: fit q and v (8.14, 8.16, or TD(lambda)), then one actor step along (8.17),
        or ``n_actor_epochs`` passes on its clipped surrogate."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        info = self._fit_critics()
        p = self.advantage_weights()
        real = p["mask"] > 0
        if not uses_clipped_surrogate(self.n_actor_epochs, self.clip_range):
            grad_J, layout = self.actor_gradient(p)
            info.update(self._ascent_step(grad_J, layout, p["obs"][real]))
        else:
            info.update(self._surrogate_steps(p["obs"][real], p["actions"][real], p["advantage"][real]))
        a = p["advantage"][real]
        info.update(advantage_mean=float(a.mean()), advantage_std=float(a.std()) if a.numel() > 1 else 0.0,
                    n_episodes=self.rollout_buffer.n_episodes, batch_steps=int(real.sum()))
        self._n_updates += 1
        info["n_updates"] = self._n_updates
        self._record(info)
