"""Stochastic actor policies for the likelihood-ratio methods (PG, QVAC) on Stable-Baselines3.

The score-function estimators of :mod:`pg_ext.core.score` differentiate log u_theta(u | x)
with respect to the policy's parameters, one trajectory at a time (``torch.func``). So the
policy here is an actor and nothing else: ``forward(obs)`` returns a
``torch.distributions.Distribution`` over actions, which is what
:func:`pg_ext.core.score.make_log_prob_fn` expects, and its trainable parameters are
exactly the parameters the gradient is taken of. Critics (the value baseline of PG, the
q and v of QVAC) belong to the algorithm, not to the policy.

Actions:

- ``Box`` (flat): a diagonal Gaussian N(mu_theta(x), diag(sigma^2)) with a
  state-independent learned ``log_std``, as SB3's ``DiagGaussianDistribution``. Samples are
  unbounded; the algorithm clips them to the bounds before ``env.step`` and keeps the
  unclipped sample for the likelihood, as SB3's A2C/PPO do.
- ``Discrete``: a categorical over the ``n`` logits. Actions travel as a float column
  ``(..., 1)`` (the layout of :class:`pg_ext.core.score.TrajectoryBatch`);
  :class:`CategoricalActions` reads them back as indices.

Sampling during a rollout takes an explicit ``torch.Generator`` (:meth:`ActorPolicy.sample`),
so an algorithm can save and restore its random stream and continue training exactly
after ``load``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from ._env import check_spaces

__all__ = ["ActorPolicy", "CategoricalActions", "LinearActorPolicy", "MlpActorPolicy"]


class CategoricalActions(th.distributions.Categorical):
    """A categorical distribution whose ``log_prob`` takes the action as a float column ``(..., 1)``.

    :class:`pg_ext.core.score.TrajectoryBatch` stores actions as ``(n, T, m)`` floats; for a
    Discrete space m = 1 and the entry is the index. ``log_prob`` returns ``(...)``.
    """

    def log_prob(self, value: th.Tensor) -> th.Tensor:
        if value.dim() > 0 and value.shape[-1] == 1 and value.shape[:-1] == self.batch_shape:
            value = value.squeeze(-1)
        return super().log_prob(value.long())


class ActorPolicy(BasePolicy):
    """A stochastic actor u_theta(. | x): Gaussian (Box actions) or categorical (Discrete actions).

    :param observation_space: a flat ``Box``
    :param action_space: a flat ``Box`` (Gaussian) or ``Discrete`` (categorical)
    :param lr_schedule: learning rate schedule; the optimizer starts at ``lr_schedule(1)``
    :param net_arch: hidden layer sizes of the mean (or logits) network, e.g. ``[64, 64]``;
        ``[]`` is linear. SB3's actor-critic form ``dict(pi=[...], vf=[...])`` is accepted:
        ``pi`` builds the actor, ``vf`` (and ``qf``) is kept as :attr:`critic_arch` for the
        algorithm's critics
    :param activation_fn: activation after each hidden layer
    :param log_std_init: initial log standard deviation (Box actions)
    :param ortho_init: orthogonal initialisation as in SB3's A2C/PPO (hidden layers gain
        sqrt(2), the output layer 0.01), biases zero
    :param bias: whether the layers have biases
    :param optimizer_class: the optimizer of the actor's parameters
    :param optimizer_kwargs: its keyword arguments, the learning rate excluded
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        log_std_init: float = 0.0,
        ortho_init: bool = True,
        bias: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        super().__init__(observation_space, action_space, optimizer_class=optimizer_class,
                         optimizer_kwargs=optimizer_kwargs, squash_output=False)
        check_spaces(type(self).__name__, observation_space, action_space)
        self.net_arch = [64, 64] if net_arch is None else net_arch
        if isinstance(self.net_arch, dict):
            pi_arch = list(self.net_arch.get("pi", []))
            critic_arch = self.net_arch.get("qf", self.net_arch.get("vf"))
        else:
            pi_arch, critic_arch = list(self.net_arch), None
        #: hidden sizes the algorithm's MLP critics use when ``net_arch`` is a dict with
        #: ``vf`` (or ``qf``); None: the algorithm's default
        self.critic_arch = None if critic_arch is None else list(critic_arch)
        self.activation_fn = activation_fn
        self.log_std_init = float(log_std_init)
        self.ortho_init = ortho_init
        self.bias = bias
        self.discrete = isinstance(action_space, spaces.Discrete)
        obs_dim = int(observation_space.shape[0])
        out_dim = int(action_space.n) if self.discrete else int(action_space.shape[0])
        self.obs_dim, self.out_dim = obs_dim, out_dim
        #: width of an action in a trajectory batch: m for Box, 1 (the index) for Discrete
        self.action_dim = 1 if self.discrete else out_dim
        self.mean_net = nn.Sequential(*create_mlp(obs_dim, out_dim, pi_arch, activation_fn, with_bias=bias))
        if not self.discrete:
            self.log_std = nn.Parameter(th.full((out_dim,), self.log_std_init))
        if ortho_init:
            linears = [m for m in self.mean_net if isinstance(m, nn.Linear)]
            for i, layer in enumerate(linears):
                self.init_weights(layer, gain=0.01 if i == len(linears) - 1 else float(np.sqrt(2)))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            log_std_init=self.log_std_init,
            ortho_init=self.ortho_init,
            bias=self.bias,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            # the optimizer's learning rate comes back with its state dict; this only builds it
            lr_schedule=self._dummy_schedule,
        )
        data.pop("normalize_images", None)
        return data

    # ---- the distribution ---------------------------------------------------------------

    def forward(self, obs: th.Tensor) -> th.distributions.Distribution:
        """u_theta(. | x) for a batch of observations: the object ``make_log_prob_fn`` reads."""
        out = self.mean_net(preprocess_obs(obs, self.observation_space))
        if self.discrete:
            return CategoricalActions(logits=out, validate_args=False)
        std = self.log_std.exp().expand_as(out)
        return th.distributions.Independent(th.distributions.Normal(out, std, validate_args=False), 1)

    def mode(self, obs: th.Tensor) -> th.Tensor:
        """The deterministic action: the mean (Box) or the most likely index (Discrete)."""
        out = self.mean_net(preprocess_obs(obs, self.observation_space))
        return out.argmax(dim=-1) if self.discrete else out

    @th.no_grad()
    def sample(self, obs: th.Tensor, generator: th.Generator | None = None, n_samples: int | None = None) -> th.Tensor:
        """Draw u ~ u_theta(. | x) with ``generator`` (on the CPU; noise is moved to the policy's device).

        :param obs: ``(B, obs_dim)``
        :param generator: the random stream; None: torch's global one
        :param n_samples: draw ``(n_samples, B, ...)`` instead of ``(B, ...)``
        :return: ``(B, m)`` float (Box) or ``(B,)`` long (Discrete), with a leading
            ``n_samples`` axis if given
        """
        shape = () if n_samples is None else (int(n_samples),)
        out = self.mean_net(preprocess_obs(obs, self.observation_space))
        if self.discrete:
            # inverse-CDF sampling: one uniform per draw (cheaper than multinomial for a few classes)
            cdf = th.softmax(out.double(), dim=-1).cumsum(-1).cpu()
            u = th.rand((*shape, out.shape[0], 1), generator=generator, dtype=cdf.dtype)
            idx = (cdf.expand(*shape, *cdf.shape) <= u).sum(-1).clamp_(max=self.out_dim - 1)
            return idx.to(out.device)
        noise = th.randn((*shape, *out.shape), generator=generator, dtype=out.dtype).to(out.device)
        return out + self.log_std.exp() * noise

    def encode_actions(self, actions: th.Tensor) -> th.Tensor:
        """Actions as a critic's input: themselves (Box) or one-hot vectors (Discrete).

        ``actions``: ``(..., m)`` floats as stored in a batch, or ``(...)`` indices for Discrete.
        """
        if not self.discrete:
            return actions
        idx = actions.squeeze(-1) if actions.dim() > 0 and actions.shape[-1] == 1 and actions.is_floating_point() \
            else actions
        return nn.functional.one_hot(idx.long(), self.out_dim).to(th.get_default_dtype())

    @property
    def critic_action_dim(self) -> int:
        """Width of :meth:`encode_actions`' output: m (Box) or n (Discrete)."""
        return self.out_dim

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if deterministic:
            return self.mode(observation)
        return self.sample(observation)


class MlpActorPolicy(ActorPolicy):
    """:class:`ActorPolicy` with an MLP, ``net_arch=[64, 64]`` and tanh activations by default
    (SB3's ``MlpPolicy`` of A2C/PPO, without the value head)."""


class LinearActorPolicy(ActorPolicy):
    """u ~ N(K x, diag(sigma^2)), K learned, no bias by default: the chapter's Gaussian
    controller (8.4.1) with a learned log-std (logits = K x for Discrete actions).

    On ``lqr/dean`` the parameters (``named_parameters()`` order, the order of
    :func:`pg_ext.core.score.policy_parameters`) are ``log_std`` then ``mean_net.0.weight`` = K,
    so the gain can be held against the Riccati solution. Zero-initialised K (no
    orthogonal init), as the chapter's random search starts.

    :param observation_space: a flat ``Box``
    :param action_space: a flat ``Box`` or ``Discrete``
    :param lr_schedule: learning rate schedule
    :param log_std_init: initial log standard deviation
    :param bias: add a learned offset to the mean
    :param optimizer_class: the optimizer of the actor's parameters
    :param optimizer_kwargs: its keyword arguments, the learning rate excluded
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        log_std_init: float = 0.0,
        bias: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ):
        # the actor-critic keyword ``net_arch`` may come as dict(vf=[...]) for the critics
        net_arch = kwargs.pop("net_arch", None)
        critic = net_arch if isinstance(net_arch, dict) else None
        # a linear controller starts at K = 0 and has no activation: these two are accepted and unused
        kwargs.pop("ortho_init", None)
        kwargs.pop("activation_fn", None)
        if kwargs:
            raise TypeError(f"LinearActorPolicy got unexpected keyword arguments {sorted(kwargs)}")
        arch: list[int] | dict[str, list[int]] = [] if critic is None else {**critic, "pi": []}
        super().__init__(observation_space, action_space, lr_schedule, net_arch=arch, log_std_init=log_std_init,
                         ortho_init=False, bias=bias, optimizer_class=optimizer_class,
                         optimizer_kwargs=optimizer_kwargs)
        with th.no_grad():
            for p in self.mean_net.parameters():
                p.zero_()

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        del data["activation_fn"], data["ortho_init"]
        return data
