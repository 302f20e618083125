"""Deterministic policies for the population methods (CEM, LSRS) on Stable-Baselines3.

A search method optimises one flat parameter vector theta. These policies make that
vector an SB3 ``BasePolicy``: ``predict``, ``get_parameters``/``set_parameters``,
``save``/``load`` work as for any SB3 policy, and the flat vector maps to the module's
parameters in ``parameters()`` order, which is the order of
:class:`pg_ext.core.population.TorchPolicyHead` and, for the linear policy, of
:class:`pg_ext.core.population.LinearPolicyHead` (``W.ravel()`` row-major, then ``b``).

So the learner can evaluate a whole population without torch, a policy builds the
batched head the hot loop uses (:meth:`SearchPolicy.make_head`): the numpy
``LinearPolicyHead`` when the actor is one linear layer without squashing, a vmapped
``TorchPolicyHead`` of the actor otherwise.

Actions:

- ``Discrete``: the argmax of the ``n`` outputs;
- ``Box`` (flat), ``squash_output=False`` (the default): the outputs are the actions,
  clipped to the bounds where they are finite (the LQR task has unbounded controls, so
  infinite bounds are allowed and leave the output as it is);
- ``Box``, ``squash_output=True``: ``low + (tanh(out) + 1) (high - low) / 2``, which needs
  finite bounds. The rescaling is part of the module, so the actor's output is already in
  the env's units (and SB3's ``predict`` only clips, a no-op there).

The observation normalisation of ARS V2 is part of the policy too: buffers ``obs_mean``
and ``obs_std`` (identity until the learner sets them), saved with the parameters, so a
loaded policy predicts what the learner evaluated.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from pg_ext.core.population import LinearPolicyHead, TorchPolicyHead, make_linear_head


class _TanhToBounds(nn.Module):
    """out -> low + (tanh(out) + 1) (high - low) / 2: squashing into finite Box bounds."""

    def __init__(self, low: np.ndarray, high: np.ndarray):
        super().__init__()
        self.register_buffer("low", th.as_tensor(low, dtype=th.float32))
        self.register_buffer("high", th.as_tensor(high, dtype=th.float32))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.low + 0.5 * (th.tanh(x) + 1.0) * (self.high - self.low)


def _actor_sizes(observation_space: spaces.Space, action_space: spaces.Space, owner: str) -> tuple[int, int]:
    """(obs_dim, out_dim) of the actor; ValueError naming the space for anything else."""
    if not (isinstance(observation_space, spaces.Box) and len(observation_space.shape) == 1):
        raise ValueError(f"{owner} needs a flat Box observation space; got {observation_space}")
    if isinstance(action_space, spaces.Discrete):
        return observation_space.shape[0], int(action_space.n)
    if isinstance(action_space, spaces.Box) and len(action_space.shape) == 1:
        return observation_space.shape[0], action_space.shape[0]
    raise ValueError(f"{owner} supports Box (flat) and Discrete action spaces; got {action_space}")


def _bounds(action_space: spaces.Box) -> tuple[np.ndarray, np.ndarray] | None:
    low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
    return (low, high) if np.isfinite(low).all() and np.isfinite(high).all() else None


class SearchPolicy(BasePolicy):
    """A deterministic MLP actor u = f_theta((x - mu) / sigma) whose parameters are searched, not trained.

    :param observation_space: a flat ``Box``
    :param action_space: a flat ``Box`` or ``Discrete``
    :param net_arch: hidden layer sizes, e.g. ``[64, 64]``; ``[]`` is a linear policy. A
        dict with a ``"pi"`` key (SB3's actor-critic form) uses its ``"pi"`` entry.
    :param activation_fn: activation after each hidden layer
    :param bias: whether the layers have biases
    :param squash_output: Box actions only: squash with tanh into the (finite) bounds
        instead of clipping to them
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        bias: bool = True,
        squash_output: bool = False,
    ):
        # SB3's own squashing (predict unscales from [-1, 1]) stays off: the actor already
        # outputs env units, so predict's clipping is all that is left to do.
        super().__init__(observation_space, action_space, squash_output=False)
        obs_dim, out_dim = _actor_sizes(observation_space, action_space, type(self).__name__)
        if isinstance(net_arch, dict):
            net_arch = net_arch.get("pi", [])
        self.net_arch = [64, 64] if net_arch is None else list(net_arch)
        self.activation_fn = activation_fn
        self.bias = bias
        self.discrete = isinstance(action_space, spaces.Discrete)
        self.squash = bool(squash_output) and not self.discrete
        layers = create_mlp(obs_dim, out_dim, self.net_arch, activation_fn, with_bias=bias)
        if self.squash:
            bounds = _bounds(action_space)
            if bounds is None:
                raise ValueError(f"squash_output=True needs finite action bounds; got {action_space}")
            layers.append(_TanhToBounds(*bounds))
        self.actor = nn.Sequential(*layers)
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_std", th.ones(obs_dim))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            bias=self.bias,
            squash_output=self.squash,
        )

    @property
    def is_linear(self) -> bool:
        """One linear layer, no squashing: the hot loop can use numpy's ``LinearPolicyHead``."""
        return not self.net_arch and not self.squash

    @property
    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, obs: th.Tensor) -> th.Tensor:
        x = preprocess_obs(obs, self.observation_space)
        out = self.actor((x - self.obs_mean) / self.obs_std)
        return out.argmax(dim=1) if self.discrete else out

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        # the policy is deterministic: ``deterministic`` changes nothing
        return self(observation)

    # ---- the flat vector the searchers optimise ---------------------------------------

    def get_flat_parameters(self) -> np.ndarray:
        """theta as float64, in ``parameters()`` order (the heads' order)."""
        return self.parameters_to_vector().astype(np.float64)

    def set_flat_parameters(self, theta: np.ndarray) -> None:
        """Copy theta into the module (cast to its float32)."""
        theta = np.asarray(theta)
        if theta.shape != (self.n_params,):
            raise ValueError(f"{type(self).__name__} has {self.n_params} parameters; got a vector of shape {theta.shape}")
        self.load_from_vector(theta)

    def set_observation_normalization(self, mean: np.ndarray | None, std: np.ndarray | None) -> None:
        """The (x - mean) / std the policy applies first; None: the identity."""
        with th.no_grad():
            if mean is None:
                self.obs_mean.zero_()
                self.obs_std.fill_(1.0)
            else:
                self.obs_mean.copy_(th.as_tensor(mean, dtype=self.obs_mean.dtype))
                self.obs_std.copy_(th.as_tensor(std, dtype=self.obs_std.dtype))

    def make_head(self) -> LinearPolicyHead | TorchPolicyHead:
        """The batched policy of the hot loop (normalisation excluded: the evaluator applies it)."""
        if self.is_linear:
            return make_linear_head(self.observation_space, self.action_space, bias=self.bias)
        bounds = None if self.discrete or self.squash else _bounds(self.action_space)
        low, high = bounds if bounds is not None else (None, None)
        return TorchPolicyHead(self.actor, discrete=self.discrete, low=low, high=high)


class LinearPolicy(SearchPolicy):
    """u = W (x - mu) / sigma (+ b): ARS's linear policy; no bias by default.

    With ``normalize_observations=False`` in the learner, theta is ``W.ravel()``, so on
    ``lqr/dean`` theta reshaped to (3, 3) is the gain K of u = K x.

    :param observation_space: a flat ``Box``
    :param action_space: a flat ``Box`` or ``Discrete``
    :param bias: add a learned bias b
    :param squash_output: Box actions only: tanh into the (finite) bounds instead of clipping
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space, bias: bool = False,
                 squash_output: bool = False):
        super().__init__(observation_space, action_space, net_arch=[], bias=bias, squash_output=squash_output)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        del data["net_arch"], data["activation_fn"]
        return data


class MlpPolicy(SearchPolicy):
    """A deterministic MLP actor, ``net_arch=[64, 64]`` with tanh activations by default.

    Honours ``policy_kwargs=dict(net_arch=..., activation_fn=...)`` as SB3's policies do
    (a ``dict(pi=..., vf=...)`` net_arch uses its ``pi`` part; there is no critic).
    Box actions are clipped to the bounds unless ``squash_output=True``.
    """
