"""Policies evaluated in batch for a population: parameters (n, p) and observations (n, d) -> actions.

A *head* turns a population's parameter rows into actions for a pool of envs:
:class:`LinearPolicyHead` (one numpy matmul per step) and :class:`TorchPolicyHead`
(copies of a torch module, each with its own flat parameter vector, run in one batched
forward per step). ``head.pool(n)`` gives ``n`` slots, each loaded with one candidate's
parameters; the heads are picklable, so worker processes receive them.

A head reads the flat observation vectors x (:func:`pg_ext.core.spaces.observation_encoder`
makes them from any supported observation space; the evaluators apply it) and hands back
env actions: its :class:`~pg_ext.core.spaces.ActionDecoder` turns the outputs into them
(clipped Box actions of the space's shape, argmaxes for Discrete and MultiDiscrete, bits
for MultiBinary). :func:`make_linear_head` builds a linear head for gymnasium spaces.
Re-exported by :mod:`pg_ext.core.population`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .spaces import ActionDecoder, action_decoder, box_decoder, discrete_decoder, observation_encoder

__all__ = ["LinearPolicyHead", "TorchPolicyHead", "make_linear_head"]

# ------------------------------------------------------------------------------------
# Policies evaluated in batch: parameters (n, p) and observations (n, d) -> actions
# ------------------------------------------------------------------------------------


def _default_decoder(n_outputs: int, discrete: bool, low, high) -> ActionDecoder:
    """The decoder of a head given only ``discrete`` / ``low`` / ``high``: a Discrete argmax or a flat clipped Box."""
    return discrete_decoder(n_outputs) if discrete else box_decoder(n_outputs, low, high)


class _PoolHead:
    """A batched policy head: ``pool(n)`` holds n slots' parameters; ``actions`` for one-off rows."""

    def actions(self, params: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """Actions of policies ``params[i]`` at observations ``obs[i]``."""
        pool = self.pool(params.shape[0])
        for i, row in enumerate(params):
            pool.load(i, row)
        return pool.actions(slice(None), obs)


@dataclass(frozen=True)
class LinearPolicyHead(_PoolHead):
    """A batch of linear policies u = W x (+ b), W of shape (act_dim, obs_dim).

    The flat parameter vector is ``W.ravel()`` (row-major) followed by ``b`` when
    ``bias``. ``act_dim`` is the number of outputs, which ``decoder`` turns into actions;
    without one, continuous actions are clipped to ``[low, high]`` where given, and with
    ``discrete`` the action is the argmax of the ``act_dim`` outputs.
    """

    obs_dim: int
    act_dim: int
    bias: bool = False
    discrete: bool = False
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    decoder: ActionDecoder | None = None

    def __post_init__(self) -> None:
        if self.decoder is None:
            object.__setattr__(self, "decoder", _default_decoder(self.act_dim, self.discrete, self.low, self.high))
        elif self.decoder.n_outputs != self.act_dim:
            raise ValueError(f"the decoder reads {self.decoder.n_outputs} outputs; the head has act_dim={self.act_dim}")

    @property
    def n_params(self) -> int:
        return self.act_dim * self.obs_dim + (self.act_dim if self.bias else 0)

    def pool(self, n: int) -> _LinearPool:
        """Weights for a pool of n envs, loaded per env when it starts a job."""
        return _LinearPool(self, n)



class _LinearPool:
    """The pool's weights as one (n, act_dim, obs_dim) array: one matmul per step."""

    def __init__(self, head: LinearPolicyHead, n: int):
        self.head = head
        self.weights = np.zeros((n, head.act_dim, head.obs_dim))
        self.bias = np.zeros((n, head.act_dim)) if head.bias else None

    def load(self, i: int, params: np.ndarray) -> None:
        h = self.head
        self.weights[i] = params[: h.act_dim * h.obs_dim].reshape(h.act_dim, h.obs_dim)
        if self.bias is not None:
            self.bias[i] = params[h.act_dim * h.obs_dim :]

    def actions(self, rows, obs: np.ndarray) -> np.ndarray:
        out = np.matmul(self.weights[rows], obs[:, :, None])[:, :, 0]
        if self.bias is not None:
            out += self.bias[rows]
        return self.head.decoder.decode(out)


def _numpy_activation(layer):
    """The numpy twin of an elementwise torch activation, or None when there is none here."""
    name = type(layer).__name__
    if name == "Tanh":
        return np.tanh
    if name == "ReLU":
        return lambda x: np.maximum(x, 0.0)
    if name == "LeakyReLU":
        slope = layer.negative_slope
        return lambda x: np.where(x > 0, x, slope * x)
    if name == "ELU":
        alpha = layer.alpha
        return lambda x: np.where(x > 0, x, alpha * np.expm1(np.minimum(x, 0.0)))
    if name == "Sigmoid":
        return lambda x: 0.5 * (1.0 + np.tanh(0.5 * x))
    if name == "SiLU":
        return lambda x: x * 0.5 * (1.0 + np.tanh(0.5 * x))
    if name == "Identity":
        return lambda x: x
    return None


class TorchPolicyHead(_PoolHead):
    """A batch of copies of one torch module, each with its own flat parameter vector.

    ``module(obs) -> action`` must be deterministic (e.g. the mean of a Gaussian policy);
    ``decoder`` turns its outputs into actions; without one, discrete modules output logits
    and the action is their argmax, Box actions are clipped to ``[low, high]`` when given. The flat vector is the
    module's parameters in ``named_parameters`` order (``parameters_to_vector``).

    Actions for the whole pool come from one batched forward per step, the weights stacked
    once per job. For an ``nn.Sequential`` of ``Linear`` layers and the common elementwise
    activations (Tanh, ReLU, LeakyReLU, ELU, Sigmoid, SiLU, Identity) the forward is a
    chain of batched numpy matmuls in the module's dtype: on a CPU, at these small sizes,
    numpy's batched matmul costs less per call than ``torch.baddbmm`` (``benchmarks/throughput.py``
    measures the pool's rate), and no torch call is made per step.
    Any other module runs through ``torch.func.vmap`` of ``functional_call`` under ``no_grad``.
    """

    def __init__(self, module, discrete: bool = False, low: np.ndarray | None = None, high: np.ndarray | None = None,
                 decoder: ActionDecoder | None = None):
        import torch

        self.module = module
        self.discrete = discrete if decoder is None else decoder.discrete
        self.low, self.high = low, high
        self._names = [name for name, _ in module.named_parameters()]
        self._shapes = [tuple(p.shape) for _, p in module.named_parameters()]
        self._sizes = [p.numel() for _, p in module.named_parameters()]
        self._dtype = next(module.parameters()).dtype
        self.sequential = isinstance(module, torch.nn.Sequential) and all(
            isinstance(layer, torch.nn.Linear) or _numpy_activation(layer) is not None for layer in module
        )
        if decoder is None:
            outputs = [p for name, p in module.named_parameters() if name.endswith("weight")]
            n_outputs = int(outputs[-1].shape[0]) if outputs else 0
            decoder = _default_decoder(n_outputs, discrete, low, high)
        self.decoder = decoder

    @property
    def n_params(self) -> int:
        return sum(self._sizes)

    def flat_parameters(self) -> np.ndarray:
        """The module's current parameters as one float64 vector (the order ``actions`` uses)."""
        return np.concatenate([p.detach().cpu().double().numpy().ravel() for p in self.module.parameters()])

    def pool(self, n: int) -> _TorchPool:
        return _TorchPool(self, n)



class _TorchPool:
    """Stacked parameters (n, *shape) of a pool of copies of one module."""

    def __init__(self, head: TorchPolicyHead, n: int):
        import torch

        self.head = head
        self._offsets = np.cumsum([0, *head._sizes])
        if head.sequential:
            # numpy in the module's own dtype (float32 for a default module: also the faster)
            self._np_dtype = torch.empty((), dtype=head._dtype).numpy().dtype
            self.stacked = [np.zeros((n, *shape), dtype=self._np_dtype) for shape in head._shapes]
            self._layers = [layer if isinstance(layer, torch.nn.Linear) else _numpy_activation(layer)
                            for layer in head.module]
        else:
            self.stacked = [torch.zeros((n, *shape), dtype=head._dtype) for shape in head._shapes]
            module = head.module

            def call(params, obs):
                return torch.func.functional_call(module, params, (obs,))

            self._vmapped = torch.func.vmap(call)

    def load(self, i: int, params: np.ndarray) -> None:
        import torch

        flat = params if self.head.sequential else torch.as_tensor(params, dtype=self.head._dtype)
        for k, shape in enumerate(self.head._shapes):
            self.stacked[k][i] = flat[self._offsets[k] : self._offsets[k + 1]].reshape(shape)

    def actions(self, rows, obs: np.ndarray) -> np.ndarray:
        head = self.head
        params = self.stacked if isinstance(rows, slice) else [p[rows] for p in self.stacked]
        if head.sequential:
            out = self._numpy_forward(params, obs)
        else:
            import torch

            with torch.no_grad():
                out = self._vmapped(dict(zip(head._names, params)), torch.as_tensor(obs, dtype=head._dtype))
                out = out.double().numpy().reshape(out.shape[0], -1)
        return head.decoder.decode(out)

    def _numpy_forward(self, params, obs: np.ndarray) -> np.ndarray:
        import torch

        x = obs.astype(self._np_dtype)[:, :, None]
        k = 0
        for layer in self._layers:
            if isinstance(layer, torch.nn.Linear):
                x = np.matmul(params[k], x)
                if layer.bias is not None:
                    x += params[k + 1][:, :, None]
                    k += 2
                else:
                    k += 1
            else:
                x = layer(x)
        return x[:, :, 0].astype(np.float64)


def make_linear_head(observation_space, action_space, bias: bool = False) -> LinearPolicyHead:
    """A :class:`LinearPolicyHead` for gymnasium spaces: x of the observation space's encoding
    (:func:`~pg_ext.core.spaces.observation_encoder`), one output per action entry, Discrete
    index or MultiBinary bit, or per MultiDiscrete entry's value (:func:`~pg_ext.core.spaces.action_decoder`).

    ``ValueError`` names a space :mod:`pg_ext.core.spaces` does not take.
    """
    from gymnasium import spaces

    obs_dim = observation_encoder(observation_space).dim
    decoder = action_decoder(action_space)
    if isinstance(action_space, spaces.Discrete):
        return LinearPolicyHead(obs_dim, decoder.n_outputs, bias=bias, discrete=True, decoder=decoder)
    return LinearPolicyHead(obs_dim, decoder.n_outputs, bias=bias, low=decoder.low, high=decoder.high,
                            discrete=decoder.discrete, decoder=decoder)
