"""Population methods on a TorchRL ``EnvBase``: :class:`CEM` (8.7) and :class:`LSRS` (8.6).

The search itself -- which parameter vectors to try, and the update from their returns --
is :mod:`pg_ext.core.searchers`' ask/tell (:class:`~pg_ext.core.searchers.CEMSearcher`,
:class:`~pg_ext.core.searchers.LSRSSearcher`). This module rolls the asked population out
on the user's TorchRL env with the user's ``TensorDictModule`` policy and hands the
returns back as a :class:`~pg_ext.core.population.PopulationResult`.

How the population is batched. Each candidate's episode is a *job*
(:func:`pg_ext.core.population.make_jobs`); jobs run in chunks of ``B`` =
``env.batch_size.numel()`` at a time, one job per sub-env:

- the policy's parameters are batched with ``torch.func``: the trainable entries of
  ``TensorDict.from_module(policy)`` are stacked to a ``(B, ...)`` TensorDict (buffers
  and frozen parameters expanded), and every step is one
  ``torch.vmap(lambda p, td: p.to_module(policy) ... policy(td))`` call over the ``B``
  sub-envs;
- the env is the user's, batched or not: a batched env (``SerialEnv``, ``ParallelEnv``,
  a ``GymWrapper`` around a gymnasium vector env -- :func:`make_batched_env` builds one
  in-process) steps all ``B`` sub-envs at once; an unbatched env (``B = 1``) is reused
  for one candidate after the other, without ``vmap``. A population whose size is a
  multiple of ``B`` keeps every sub-env busy.

Actions: a continuous policy output is projected into the action spec's bounds; for a
discrete spec (``OneHot``, as TorchRL encodes gymnasium's ``Discrete``, or ``Categorical``)
the policy outputs one score per action and the env gets their argmax, one-hot or as an
index, as the SB3 :class:`~pg_ext.sb3.CEM`/:class:`~pg_ext.sb3.LSRS` act (``_ActionWriter``).

The fast path. Where the env is a ``GymWrapper`` around a gymnasium ``SyncVectorEnv``
(``frame_skip`` 1, no pixels or info readers, Box observation and action) whose only
transforms are ``DoubleToFloat`` and at most one ``StepCounter`` -- what
:func:`make_batched_env` builds -- and the policy reads the observation only and acts on a
continuous spec, stepping the sub-envs directly is all the TorchRL env does; the
population then runs on them through the core pool, :func:`pg_ext.core.population.evaluate_jobs`
(each sub-env takes the next job when its episode ends), with the observation, reward and
action cast as ``GymWrapper``/``DoubleToFloat`` cast them and the action projected as
``spec.project`` does (``_fast_path`` lists the conditions). Results are those of the
generic path, bit for bit (tests/test_torchrl_speed_paths.py); the fast path is about 3.5x
faster on HalfCheetah with 8 envs, near the SB3 classes' rate. Everything else takes the
generic TensorDict rollout below. A linear policy (one ``nn.Linear``) is evaluated on both
paths by the ``torch.bmm`` that ``vmap`` of ``F.linear`` runs, checked against the vmapped
call once per batch size.

On a Ray cluster (``backend="ray"``). The fast path is also what makes the population
portable: :class:`pg_ext.core.ray_backend.RayEvaluator`'s actors each build gymnasium envs
from ``worker_env``, wrap them in the same ``_CastSubEnv`` casts (the TorchRL env's dtypes)
and run the same policy head (``_ActorHead``: the fast path's, sent once per actor), so the
same seed gives the same parameters as the local path; only the population (base vector,
scale, noise indices), the env seeds and the normaliser go out, and per episode a return, a
length and the state moments come back. An env the fast path does not cover is refused
with ``backend="ray"``, naming the condition it fails.

A sub-env whose episode ends is reset by ``step_and_maybe_reset`` and idles (its steps are
not counted) until the chunk is done. Every job's episode starts from a reset seeded with
the job's seed, as the core evaluators do, so results depend on (seed, iteration, theta)
only: for gym-backed envs through ``reset(seed=...)`` (a list for a vector env,
``list_of_kwargs`` for ``SerialEnv``/``ParallelEnv``); for other envs (dm-control) through
``set_seed`` before each chunk's reset -- exact per job for an unbatched env, one seed per
chunk for a batched one (common random numbers are then not imposed, and a warning says so).
"""

from __future__ import annotations

import functools
import time
import warnings
import dataclasses
from typing import Any, ClassVar, TypedDict

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from typing_extensions import Unpack
from torchrl.data import Binary, Categorical, MultiCategorical, MultiOneHot, OneHot
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.libs.gym import GymWrapper
from torchrl.envs.utils import ExplorationType, set_exploration_type

from pg_ext.core.evaluators import ENVS_PER_WORKER
from pg_ext.core.jobs import FLOAT32_MAX, describe_reward, representable
from pg_ext.core.population import (
    EpisodeAccumulator,
    JobResult,
    Normalizer,
    Population,
    PopulationResult,
    WorkerTimeLimit,
    env_factory,
    assemble,
    evaluate_jobs,
    make_jobs,
    run_iteration,
    solution_of,
)
from pg_ext.core.ray_backend import BACKENDS, RayEvaluator, check_address, require_ray
from pg_ext.core.score import ParamLayout, policy_parameters
from pg_ext.core.searchers import CEMConfig, CEMSearcher, LSRSConfig, LSRSSearcher
from pg_ext.core.validation import keyword_arguments

__all__ = ["CEM", "LSRS", "make_batched_env"]


# --------------------------------------------------------------------------------- envs


def make_batched_env(task_id: str, num_envs: int, seed: int | None = None) -> EnvBase:
    """``num_envs`` copies of a pg_ext task stepped together in this process, as one TorchRL env.

    A :class:`~torchrl.envs.GymWrapper` around gymnasium's ``SyncVectorEnv`` of
    :func:`pg_ext.envs.make_gym_env` (autoreset disabled: TorchRL resets done sub-envs),
    with ``DoubleToFloat`` and a ``StepCounter`` at the task's horizon, the transforms of
    :func:`pg_ext.envs.make_torchrl_env`. Cheaper per step than a ``SerialEnv`` of
    ``make_torchrl_env`` copies for small simulators (one TorchRL call steps them all),
    and every sub-env can be reset with its own seed.

    :param task_id: a registered id, see :func:`pg_ext.envs.list_tasks`
    :param num_envs: number of copies (the env's batch size)
    :param seed: seed of the first reset (sub-env i gets ``seed + i``)
    """
    import gymnasium as gym
    from torchrl.envs import Compose, DoubleToFloat, StepCounter

    from pg_ext.envs import get_task, make_gym_env

    spec = get_task(task_id)
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1; got {num_envs}")
    vec = gym.vector.SyncVectorEnv([functools.partial(make_gym_env, task_id) for _ in range(num_envs)],
                                   autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    env = TransformedEnv(GymWrapper(vec), Compose(DoubleToFloat(), StepCounter(max_steps=spec.horizon)))
    if seed is not None:
        env.reset(seed=[int(seed) + i for i in range(num_envs)])
    return env


def _base_env(env: EnvBase) -> EnvBase:
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def _env_name(env: EnvBase) -> str:
    base = _base_env(env)
    if isinstance(base, BatchedEnvBase):  # its workers may not be started: do not probe them
        return f"{type(base).__name__}({base.num_workers})"
    for attr in ("env_name", "_env_name"):
        try:
            name = getattr(base, attr, None)
        except Exception:  # noqa: BLE001 - a name for messages only
            name = None
        if isinstance(name, str):
            return name
    spec = getattr(getattr(base, "_env", None), "spec", None)
    if getattr(spec, "id", None):
        return spec.id
    return type(base).__name__


class _SeededReset:
    """Reset every sub-env of a TorchRL env with its own seed, where the env allows it (see the module doc)."""

    def __init__(self, env: EnvBase, n_envs: int):
        self.env = env
        self.n_envs = n_envs
        base = _base_env(env)
        if isinstance(base, GymWrapper):
            self.mode = "seed"
        elif isinstance(base, BatchedEnvBase):
            self.mode = "list_of_kwargs"  # tried once; falls back to set_seed
        else:
            self.mode = "set_seed"
        self._checked = self.mode != "list_of_kwargs"

    @property
    def per_job(self) -> bool:
        """Whether each sub-env gets exactly its job's seed."""
        return self.mode != "set_seed" or self.n_envs == 1

    def __call__(self, seeds: list[int]) -> TensorDictBase:
        env, batched = self.env, self.env.batch_dims > 0
        if self.mode == "seed":
            return env.reset(seed=seeds if batched else seeds[0])
        if self.mode == "list_of_kwargs":
            try:
                td = env.reset(list_of_kwargs=[{"seed": s} for s in seeds])
                self._checked = True
                return td
            except Exception as err:
                if self._checked:
                    raise
                warnings.warn(f"the sub-envs of {type(_base_env(env)).__name__} do not take reset(seed=...) "
                              f"({err!r}); seeding each chunk of the population with set_seed instead")
                self.mode = "set_seed"
                self._checked = True
        env.set_seed(int(seeds[0]))
        return env.reset()


# --------------------------------------------------------------------------------- the policy, batched


class _BatchedPolicy:
    """The user's policy with a flat parameter vector per sub-env, evaluated with one vmapped call per step.

    The flat vector is the policy's trainable parameters in ``named_parameters`` order
    (:class:`pg_ext.core.score.ParamLayout` of :func:`pg_ext.core.score.policy_parameters`).
    """

    def __init__(self, policy: TensorDictModuleBase):
        self.policy = policy
        params = policy_parameters(policy)
        if not params:
            raise ValueError(f"the policy {type(policy).__name__} has no trainable parameters to search over")
        self.layout = ParamLayout.of(params)
        self._template = TensorDict.from_module(policy).detach().flatten_keys(".")
        missing = set(self.layout.names) - set(self._template.keys())
        if missing:
            raise ValueError(f"parameters {sorted(missing)} of the policy are not found by TensorDict.from_module")
        self.dtype = next(iter(params.values())).dtype
        self._vmapped = torch.vmap(self._call, (0, 0))
        from tensordict.nn import TensorDictModule

        # one nn.Linear reading one key: batched steps take the torch.bmm that vmap(F.linear) runs (see __call__)
        self.linear = (type(policy) is TensorDictModule and type(policy.module) is torch.nn.Linear
                       and len(policy.in_keys) == 1 and len(policy.out_keys) == 1)
        self._exact: dict[int, bool] = {}  # batch size -> the bmm gave the vmapped call's bits

    def __getstate__(self) -> dict[str, Any]:  # pickled to Ray actors (backend="ray"): vmap is rebuilt there
        return {k: v for k, v in self.__dict__.items() if k != "_vmapped"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._vmapped = torch.vmap(self._call, (0, 0))

    def _call(self, params: TensorDictBase, td: TensorDictBase) -> TensorDictBase:
        with params.to_module(self.policy):
            return self.policy(td)

    def _linear(self, params: TensorDictBase, td: TensorDictBase) -> TensorDictBase | None:
        """The vmapped nn.Linear as one ``torch.bmm`` of (1, d) rows by the transposed weights -- what vmap of
        ``F.linear`` computes, without its per-call cost -- checked bit for bit against the vmapped call once per
        batch size (a mismatch keeps that size on vmap). None where it does not apply."""
        x = td.get(self.policy.in_keys[0], None)
        module = params.get("module", None)
        if x is None or x.dim() != 2 or module is None:
            return None
        weight, bias = module.get("weight"), module.get("bias", None)
        if x.dtype != weight.dtype:
            return None
        out = torch.bmm(x[:, None], weight.transpose(1, 2))[:, 0]
        if bias is not None:
            out = out + bias
        exact = self._exact.get(x.shape[0])
        if exact is None:
            ref = self._vmapped(params, td)
            value = ref.get(self.policy.out_keys[0])
            exact = self._exact[x.shape[0]] = value.dtype == out.dtype and bool(torch.equal(value, out))
            return ref
        if not exact:
            return None
        td.set(self.policy.out_keys[0], out)
        return td

    def flat(self) -> np.ndarray:
        """The policy's current parameters as one float64 vector."""
        return self.layout.flatten(policy_parameters(self.policy)).double().cpu().numpy()

    @torch.no_grad()
    def write(self, theta: np.ndarray) -> None:
        """Copy a flat vector into the policy's parameters (the trained policy is the user's module)."""
        named = dict(self.policy.named_parameters())
        for name, value in self.layout.unflatten(torch.as_tensor(theta)).items():
            named[name].copy_(value.to(named[name]))

    def stacked(self, rows: np.ndarray) -> TensorDictBase:
        """A ``(B, ...)`` parameter TensorDict for ``rows`` (B, p)."""
        flat = torch.as_tensor(rows, dtype=self.dtype)
        td = self._template.expand(flat.shape[0]).clone()
        for name, value in self.layout.unflatten(flat).items():
            td.set(name, value.to(td.get(name).dtype))
        return td.unflatten_keys(".")

    def __call__(self, params: TensorDictBase, td: TensorDictBase, batched: bool) -> TensorDictBase:
        if batched and self.linear:
            out = self._linear(params, td)
            if out is not None:
                return out
        if batched:
            return self._vmapped(params, td)
        with params[0].to_module(self.policy):
            return self.policy(td)


# --------------------------------------------------------------------------------- actions


class _ActionWriter:
    """The policy's output as an action of the env's action spec.

    Continuous specs (``Bounded``, ``Unbounded``): the output is the action, projected
    into the spec's bounds (``spec.project``).

    Discrete specs are acted on as the SB3 :class:`~pg_ext.sb3.CEM` and
    :class:`~pg_ext.sb3.LSRS` act on a ``Discrete`` space: the policy outputs ``n``
    scores, one per action, and the action is their argmax, written in the spec's own
    encoding -- a one-hot vector for ``OneHot`` (TorchRL's encoding of gymnasium's
    ``Discrete``, e.g. CartPole) or an index for ``Categorical``. ``spec.project`` cannot
    be used there: ``OneHot.project`` reads an output that is not one-hot as probabilities
    and samples from them (``torch.multinomial``), which fails on negative scores and
    would make the deterministic rollouts random. A one-hot output (the mode of a
    ``OneHotCategorical`` actor) is its own argmax, and a ``Categorical`` spec also takes
    integer indices in its own shape (the mode of a ``Categorical`` actor), so such
    actors act unchanged. Multi-discrete and binary specs are refused.
    """

    def __init__(self, spec, owner: str, action_key: NestedKey):
        self.spec = spec
        self.owner = owner
        self.action_key = action_key
        if isinstance(spec, (MultiOneHot, MultiCategorical, Binary)):
            raise ValueError(f"{owner} acts on continuous, OneHot and Categorical action specs; the env's action "
                             f"{action_key!r} has a {type(spec).__name__} spec of shape {tuple(spec.shape)}")
        if isinstance(spec, OneHot):
            self.kind, self.n = "one_hot", int(spec.space.n)
        elif isinstance(spec, Categorical):
            self.kind, self.n = "categorical", int(spec.space.n)
        elif getattr(spec, "domain", None) == "discrete":
            raise ValueError(f"{owner} acts on continuous, OneHot and Categorical action specs; the env's action "
                             f"{action_key!r} has a discrete {type(spec).__name__} spec")
        else:
            self.kind, self.n = "continuous", None

    def __call__(self, out: torch.Tensor) -> torch.Tensor:
        if self.kind == "continuous":
            return self.spec.project(out)
        spec, n = self.spec, self.n
        count = spec.shape.numel() // (n if self.kind == "one_hot" else 1)  # actions in this call: one per env
        if self.kind == "categorical" and not out.is_floating_point() and out.numel() == count:
            return out.reshape(spec.shape).to(spec.dtype)  # already indices
        if out.shape[-1:] != (n,) or out.numel() != count * n:
            encoded = "a one-hot vector" if self.kind == "one_hot" else "an index"
            raise ValueError(f"{self.owner}: the env's action {self.action_key!r} is discrete "
                             f"({type(spec).__name__} over {n} actions, spec shape {tuple(spec.shape)}), so the "
                             f"policy must output {n} scores per env, whose argmax is the action (written as "
                             f"{encoded}); it wrote shape {tuple(out.shape)}")
        index = out.argmax(-1)  # a one-hot output is its own argmax
        if self.kind == "one_hot":
            index = torch.nn.functional.one_hot(index, n)
        return index.reshape(spec.shape).to(spec.dtype)


# --------------------------------------------------------------------------------- the fast path: the core pool


class _CastSubEnv:
    """One sub-env of a gymnasium ``SyncVectorEnv``, its outputs cast as the TorchRL env casts them.

    What :class:`~torchrl.envs.GymWrapper` and its ``DoubleToFloat`` would hand the search:
    the observation in the TorchRL observation spec's dtype, the reward rounded to the
    TorchRL reward spec's dtype (float32 for a gymnasium Box env: TorchRL's reward spec),
    and the action passed in the base env's action dtype. The interface is the one
    :func:`pg_ext.core.population.evaluate_jobs` uses: ``observation_space``,
    ``reset(seed=)`` and ``step``.
    """

    __slots__ = ("_action_dtype", "_obs_dtype", "_round_reward", "env", "observation_space")

    def __init__(self, env, observation_space, obs_dtype, reward_dtype, action_dtype):
        self.env = env
        self.observation_space = observation_space
        self._obs_dtype = obs_dtype
        self._round_reward = None if reward_dtype == np.float64 else reward_dtype.type
        self._action_dtype = action_dtype

    @property
    def action_space(self):
        return self.env.action_space

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return np.asarray(obs, dtype=self._obs_dtype), info

    def close(self) -> None:
        self.env.close()

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action.astype(self._action_dtype, copy=False))
        reward = float(reward)
        if self._round_reward is not None:
            if -FLOAT32_MAX <= reward <= FLOAT32_MAX:  # cannot overflow the cast
                reward = float(self._round_reward(reward))
            else:  # overflows to inf (or stays nan), as torch's cast does, without numpy's warning
                with np.errstate(over="ignore", invalid="ignore"):
                    reward = float(self._round_reward(reward))
        return np.asarray(obs, dtype=self._obs_dtype), reward, terminated, truncated, info


class _PolicyHead:
    """The user's policy as a :func:`~pg_ext.core.population.evaluate_jobs` head (``pool(n)``).

    The parameters of the pool's slots are stacked with :meth:`_BatchedPolicy.stacked`
    (the generic path's float cast), and each step's actions come from one batched call:
    for a ``TensorDictModule`` around one ``nn.Linear`` reading the observation, one
    ``torch.matmul`` -- what ``vmap`` of ``F.linear`` runs -- checked once per batch size
    against the vmapped policy (bit for bit; a mismatch keeps that size on ``vmap``);
    otherwise the vmapped policy itself, on a one-entry TensorDict. The action is then
    projected into the spec's bounds as ``spec.project`` does (``torch.clamp``; an
    ``Unbounded`` spec casts to its dtype).
    """

    def __init__(self, policy: _BatchedPolicy, obs_key: NestedKey, obs_shape: torch.Size, obs_dtype: torch.dtype,
                 action_key: NestedKey, spec, linear: bool):
        self.policy, self.obs_key, self.obs_shape = policy, obs_key, obs_shape
        self.action_key = action_key
        self.linear = linear
        from torchrl.data import Bounded

        self.bounded = isinstance(spec, Bounded)
        self.dtype = spec.dtype
        if self.bounded:  # the same bounds in every sub-env (checked by _fast_path): one row of them
            self.low, self.high = spec.space.low[0], spec.space.high[0]
            self.low_np, self.high_np = self.low.numpy(), self.high.numpy()
        self.obs_np = torch.empty((), dtype=obs_dtype).numpy().dtype
        self.exact: dict[int, bool] = {}  # batch size -> the matmul equals the vmapped policy

    def pool(self, n: int) -> _PolicyPool:
        return _PolicyPool(self, n)


class _PolicyPool:
    def __init__(self, head: _PolicyHead, n: int):
        self.head = head
        self.rows = np.zeros((n, head.policy.layout.size))
        self.params: TensorDictBase | None = None
        self.weight = self.bias = None

    def load(self, i: int, params: np.ndarray) -> None:
        self.rows[i] = params
        self.params = None  # restacked at the next step (loads come at job starts only)

    def _stack(self) -> None:
        self.params = self.head.policy.stacked(self.rows)
        if self.head.linear:
            module = self.params.get("module")
            self.weight = module.get("weight").transpose(1, 2)
            self.bias = module.get("bias", None)

    def _vmapped(self, rows, x: torch.Tensor) -> torch.Tensor:
        params = self.params if isinstance(rows, slice) else self.params[torch.as_tensor(rows)]
        td = TensorDict({self.head.obs_key: x.reshape(x.shape[0], *self.head.obs_shape)}, batch_size=x.shape[:1])
        return self.head.policy(params, td, True).get(self.head.action_key)

    def actions(self, rows, obs: np.ndarray) -> np.ndarray:
        h = self.head
        if self.params is None:
            self._stack()
        x = torch.from_numpy(obs.astype(h.obs_np, copy=False))
        m = x.shape[0]
        if h.linear and h.exact.get(m, True):
            index = None if isinstance(rows, slice) else torch.as_tensor(rows)
            w = self.weight if index is None else self.weight[index]
            out = torch.bmm(x[:, None], w)[:, 0]  # vmap(F.linear): (1, d) @ (d, a) per row
            if self.bias is not None:
                out = out + (self.bias if index is None else self.bias[index])
            if m not in h.exact:  # once per batch size: bit for bit what the vmapped policy gives
                vmapped = self._vmapped(rows, x)
                h.exact[m] = vmapped.dtype == out.dtype and bool(torch.equal(out, vmapped.reshape(out.shape)))
                out = vmapped
        else:
            out = self._vmapped(rows, x)
        out = out.reshape(m, -1)
        if out.dtype != h.dtype:  # as spec.project: clamp (promoting) or cast
            out = torch.clamp(out, h.low, h.high) if h.bounded else out.to(h.dtype)
            return out.numpy()
        out = out.numpy()
        if h.bounded:  # torch.clamp's values (nan stays nan), on the numpy array
            np.minimum(out, h.high_np, out=out)
            np.maximum(out, h.low_np, out=out)
        return out


def _transforms(env: EnvBase) -> list | None:
    """The transforms between ``env`` and its base env, outermost last; None if one is not a plain list."""
    from torchrl.envs import Compose

    out = []
    while isinstance(env, TransformedEnv):
        stack, flat = [env.transform], []
        while stack:
            t = stack.pop(0)
            if type(t) is Compose:
                stack = list(t.transforms) + stack
            else:
                flat.append(t)
        out = flat + out
        env = env.base_env
    return out


@dataclasses.dataclass
class _FastPath:
    """What the fast path needs from the TorchRL env: the gymnasium vector env, the casts, the head, the horizon."""

    vec: Any  # the gymnasium SyncVectorEnv
    obs_dtype: np.dtype  # the TorchRL observation spec's
    reward_dtype: np.dtype  # the TorchRL reward spec's
    action_dtype: np.dtype  # the base env's action spec's
    head: _PolicyHead
    horizon: int | None

    def subenv(self, env) -> _CastSubEnv:
        """A gymnasium env (one of ``vec``'s, or one a Ray actor built) cast as the TorchRL env casts its sub-envs."""
        return _CastSubEnv(env, env.observation_space, self.obs_dtype, self.reward_dtype, self.action_dtype)


def _fast_path(search: _PopulationSearch) -> _FastPath | str:
    """The fast path's pieces, or why it does not apply (a clause for messages).

    It applies when stepping the sub-envs directly is what the TorchRL env would do:

    - the base env is a :class:`~torchrl.envs.GymWrapper` (``frame_skip`` 1, no pixels, no
      info readers) around a gymnasium ``SyncVectorEnv`` (as :func:`make_batched_env`
      builds) with a ``Box`` observation, read as ``"observation"``, and a ``Box`` action;
    - the only transforms are ``DoubleToFloat`` and at most one ``StepCounter`` (the
      horizon), exactly those types;
    - the policy reads the observation only (``in_keys == [observation_key]``), with
      floating parameters of the action spec's dtype, and the action spec is continuous
      (``Bounded`` with the same bounds in every sub-env, or ``Unbounded``).

    Everything else -- other transforms, ``SerialEnv``/``ParallelEnv``, dm-control, discrete
    actions, unbatched envs -- takes the generic TensorDict path (``_rollout``).
    """
    from torchrl.data import Bounded, Unbounded
    from torchrl.envs import DoubleToFloat, StepCounter

    env = search.env
    base = _base_env(env)
    vec = _sync_vector_env(search)
    if isinstance(vec, str):
        return vec
    transforms = _transforms(env)
    others = [type(t).__name__ for t in transforms if type(t) not in (DoubleToFloat, StepCounter)]
    if others:
        return f"the env has the transforms {others} besides DoubleToFloat and one StepCounter"
    counters = [t for t in transforms if type(t) is StepCounter]
    if len(counters) > 1:
        return f"the env has {len(counters)} StepCounters, not one"
    policy = search.policy
    if list(policy.in_keys) != [search.observation_key]:
        return f"the policy reads {list(policy.in_keys)}, not the observation {search.observation_key!r} only"
    spec = search._action_spec
    if search._to_action.kind != "continuous" or not isinstance(spec, (Bounded, Unbounded)) or len(spec.shape) != 2:
        return f"the action spec is a {type(spec).__name__} of shape {tuple(spec.shape)}, not a continuous vector"
    if not search._policy.dtype.is_floating_point or search._policy.dtype != spec.dtype:
        return f"the policy's parameters are {search._policy.dtype}, not the action spec's {spec.dtype}"
    if isinstance(spec, Bounded):
        low, high = spec.space.low, spec.space.high
        if not (bool((low == low[:1]).all()) and bool((high == high[:1]).all())):
            return "the sub-envs' action bounds differ"
    if search.env.reward_key != "reward" or tuple(env.full_reward_spec[env.reward_key].shape) != (search.n_envs, 1):
        return (f"the reward is {env.reward_key!r} of shape {tuple(env.full_reward_spec[env.reward_key].shape)}, "
                f"not 'reward' of shape ({search.n_envs}, 1)")
    if env.full_action_spec[env.action_key].shape[-1:] != torch.Size(vec.single_action_space.shape[-1:]):
        return "the action spec's shape is not the gymnasium action space's"
    horizons = [h for h in [*(t.max_steps for t in counters), search.max_episode_steps] if h is not None]
    obs_spec = env.observation_spec[search.observation_key]
    linear = search._policy.linear  # one nn.Linear writing the action (the constructor checked the key)
    head = _PolicyHead(search._policy, search.observation_key, obs_spec.shape[1:], obs_spec.dtype, env.action_key,
                       spec, linear)
    return _FastPath(vec, _numpy_dtype(obs_spec.dtype), _numpy_dtype(env.full_reward_spec[env.reward_key].dtype),
                     _numpy_dtype(base.full_action_spec[base.action_key].dtype), head,
                     min(horizons) if horizons else None)


def _sync_vector_env(search: _PopulationSearch):
    """The gymnasium ``SyncVectorEnv`` (Box observation and action) the env's plain ``GymWrapper`` steps, or why not."""
    import gymnasium as gym

    env = search.env
    base = _base_env(env)
    if type(base) is not GymWrapper:
        return f"the base env is a {type(base).__name__}, not a GymWrapper around a gymnasium SyncVectorEnv"
    if env.batch_dims != 1:
        return f"the env's batch size is {tuple(env.batch_size)}: it does not wrap a gymnasium SyncVectorEnv"
    vec = getattr(base, "_env", None)
    if type(vec) is not gym.vector.SyncVectorEnv or len(vec.envs) != search.n_envs:
        return f"the GymWrapper wraps a {type(vec).__name__}, not a gymnasium SyncVectorEnv of {search.n_envs} envs"
    if (getattr(base, "wrapper_frame_skip", 1) != 1 or getattr(base, "from_pixels", False) or base.info_dict_reader
            or not getattr(base, "_convert_actions_to_numpy", True)):
        return "the GymWrapper skips frames, renders pixels, reads infos or takes actions as tensors"
    if not isinstance(vec.single_observation_space, gym.spaces.Box) or search.observation_key != "observation":
        return (f"the observation is a {type(vec.single_observation_space).__name__} read as "
                f"{search.observation_key!r}, not a Box read as 'observation'")
    if not isinstance(vec.single_action_space, gym.spaces.Box):
        return f"the action space is a {type(vec.single_action_space).__name__}, not a Box"
    return vec


def _numpy_dtype(dtype: torch.dtype) -> np.dtype:
    return torch.empty((), dtype=dtype).numpy().dtype


def _gym_pool(search: _PopulationSearch) -> tuple[list[_CastSubEnv], _PolicyHead, int | None] | None:
    """The sub-envs, policy head and horizon of the fast path, or None where it does not apply (see :func:`_fast_path`)."""
    fast = _fast_path(search)
    if isinstance(fast, str):
        return None
    return [fast.subenv(e) for e in fast.vec.envs], fast.head, fast.horizon


# --------------------------------------------------------------------------------- the Ray backend


@dataclasses.dataclass(frozen=True)
class _CastEnvFactory:
    """What a Ray actor builds (``backend="ray"``): ``worker_env``'s gymnasium env, cast as the fast path casts
    the TorchRL env's sub-envs (:class:`_CastSubEnv`, with that env's dtypes)."""

    factory: Any  # picklable: a task or gymnasium id's builder, or the user's factory
    obs_dtype: np.dtype
    reward_dtype: np.dtype
    action_dtype: np.dtype

    def __call__(self) -> _CastSubEnv:
        env = self.factory()
        return _CastSubEnv(env, env.observation_space, self.obs_dtype, self.reward_dtype, self.action_dtype)


class _ActorHead:
    """The fast path's :class:`_PolicyHead` as a Ray actor runs it: every step under ``torch.no_grad`` and the
    deterministic exploration mode, as the local fast path runs :func:`~pg_ext.core.population.evaluate_jobs`."""

    def __init__(self, head: _PolicyHead):
        self.head = head

    def pool(self, n: int) -> _ActorPool:
        return _ActorPool(self.head.pool(n))


class _ActorPool:
    def __init__(self, pool: _PolicyPool):
        self.pool = pool
        self.load = pool.load

    def actions(self, rows, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.pool.actions(rows, obs)


# --------------------------------------------------------------------------------- the shared driver


class SearchOptions(TypedDict, total=False):
    """LSRS's and CEM's keywords after the method's hyperparameters (``**options``): the TorchRL face's own
    options and where the population is evaluated (not hyperparameters of the method; see the classes'
    docs); their defaults are :data:`SEARCH_OPTION_DEFAULTS`."""

    seed: int
    observation_key: NestedKey
    max_episode_steps: int | None
    logger: Any
    log_interval: int
    progress_bar: bool
    task: str | None
    backend: str
    n_workers: int
    envs_per_worker: int
    worker_env: Any
    worker_timeout: float | None
    ray_address: str | None


#: the defaults of :class:`SearchOptions`, set once for LSRS and CEM
SEARCH_OPTION_DEFAULTS: dict[str, Any] = {
    "seed": 0, "observation_key": "observation", "max_episode_steps": None, "logger": None, "log_interval": 1,
    "progress_bar": True, "task": None, "backend": "local", "n_workers": 1, "envs_per_worker": ENVS_PER_WORKER,
    "worker_env": None, "worker_timeout": None, "ray_address": None,
}


class _PopulationSearch:
    """What :class:`CEM` and :class:`LSRS` share: the constructor's body (:meth:`_init_search`), the
    searcher and its solution, rollouts on the env, the train loop, logging, checkpoints."""

    _algo_name = "population search"
    _fast_path: ClassVar[bool] = True  # tests set False on an instance to force the generic rollout
    #: the core config of the method's hyperparameters (``LSRSConfig``, ``CEMConfig``) and its ask/tell searcher
    _config_class: ClassVar[type]
    _searcher_class: ClassVar[type]

    def __init__(self, policy: TensorDictModuleBase, env: EnvBase, *, seed: int, observation_key: NestedKey,
                 max_episode_steps: int | None, zero_policy: bool, logger, log_interval: int, progress_bar: bool,
                 task: str | None, backend: str, n_workers: int, envs_per_worker: int, worker_env,
                 worker_timeout: float | None, ray_address: str | None):
        name = type(self).__name__
        if not isinstance(policy, TensorDictModuleBase):
            raise ValueError(f"{name} needs a TensorDictModule policy (reading the observation, writing the action); "
                             f"got {type(policy).__name__}")
        if not isinstance(env, EnvBase):
            raise ValueError(f"{name} needs a TorchRL EnvBase; got {type(env).__name__}")
        if env.batch_dims > 1:
            raise ValueError(f"{name} needs an unbatched env or one batch dimension; got batch_size {tuple(env.batch_size)}")
        if observation_key not in env.observation_spec.keys(True):
            raise ValueError(f"{name}: the env has no observation {observation_key!r}; it has "
                             f"{list(env.observation_spec.keys(True, True))}")
        if env.action_key not in policy.out_keys:
            raise ValueError(f"{name}: the policy writes {policy.out_keys}, not the env's action key {env.action_key!r}")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1; got {max_episode_steps}")
        self.policy = policy
        self.env = env
        self.seed = int(seed)
        self.observation_key = observation_key
        self.max_episode_steps = max_episode_steps
        self.logger = logger
        self.log_interval = int(log_interval)
        self.progress_bar = progress_bar
        self.task = task or _env_name(env)
        self.n_envs = int(env.batch_size.numel())
        self._batched = env.batch_dims > 0
        obs_shape = env.observation_spec[observation_key].shape[env.batch_dims:]
        self.obs_dim = int(torch.Size(obs_shape).numel())
        self._action_spec = env.full_action_spec[env.action_key]
        self._to_action = _ActionWriter(self._action_spec, name, env.action_key)
        self._done_key = "done" if "done" in env.done_keys else env.done_keys[0]
        self._policy = _BatchedPolicy(policy)
        theta = np.zeros(self._policy.layout.size) if zero_policy else self._policy.flat()
        self.searcher = self._make_searcher(theta, self.obs_dim, self.seed)
        self._reset = _SeededReset(env, self.n_envs)
        self.collected_frames = 0
        self.last_result: PopulationResult | None = None
        self._warned_crn = False
        self._policy.write(self.solution)
        self._ray: RayEvaluator | None = None  # backend="ray": the actors, started by the first population
        self._ray_setup = self._check_backend(backend, n_workers, envs_per_worker, worker_env, worker_timeout,
                                              ray_address)

    def _check_backend(self, backend: str, n_workers: int, envs_per_worker: int, worker_env,
                       worker_timeout: float | None, ray_address: str | None) -> tuple | None:
        """Check the evaluation options; for ``backend="ray"`` what the actors are built from (else None)."""
        name = type(self).__name__
        if backend not in BACKENDS:
            raise ValueError(f"{name}: backend must be one of {BACKENDS}; got {backend!r}")
        for option, value in (("n_workers", n_workers), ("envs_per_worker", envs_per_worker)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: {option} must be an integer >= 1; got {value!r}")
        self.backend, self.n_workers, self.envs_per_worker = backend, int(n_workers), int(envs_per_worker)
        self.worker_env, self.worker_timeout, self.ray_address = worker_env, worker_timeout, ray_address
        if backend == "local":
            given = [f"{option}={value!r}" for option, value, unset in (
                ("n_workers", n_workers, 1), ("worker_env", worker_env, None),
                ("worker_timeout", worker_timeout, None), ("ray_address", ray_address, None)) if value != unset]
            if given:
                raise ValueError(f"{name}: {', '.join(given)} is for backend='ray'; with backend='local' the "
                                 "population runs on the env passed in, env.batch_size.numel() candidates at a time "
                                 "(make_batched_env(task_id, num_envs) batches more)")
            return None
        require_ray()
        check_address(ray_address)
        WorkerTimeLimit(worker_timeout)  # checks it
        fast = _fast_path(self)
        if isinstance(fast, str):
            raise ValueError(
                f"{name}(backend='ray'): the Ray actors step gymnasium envs built from worker_env, with the casts "
                f"this TorchRL env applies, which is all the env does only where it is a GymWrapper around a "
                f"gymnasium SyncVectorEnv with DoubleToFloat and a StepCounter, as make_batched_env builds it, and "
                f"the policy reads the observation only and acts on a continuous spec; here {fast}. Build the env "
                "with pg_ext.torchrl.make_batched_env(task_id, num_envs) (put what the other transforms do in the "
                "gymnasium env that worker_env builds), or use backend='local'")
        if worker_env is None:
            raise ValueError(
                f"{name}(backend='ray') needs worker_env, what each Ray actor builds its envs from: a pg_ext task id "
                "(e.g. 'mujoco/HalfCheetah-v5'), a gymnasium id or a picklable factory of a gymnasium env, the env "
                f"this TorchRL env ({self.task}) steps, e.g. the task id given to make_batched_env")
        factory = _CastEnvFactory(env_factory(worker_env), fast.obs_dtype, fast.reward_dtype, fast.action_dtype)
        spaces = (fast.vec.single_observation_space, fast.vec.single_action_space)
        return factory, _ActorHead(fast.head), spaces, fast.horizon

    def _evaluator(self) -> RayEvaluator:
        """The Ray actors (``backend="ray"``), started at the first population after construction or :meth:`close`."""
        if self._ray is None:
            factory, head, spaces, _ = self._ray_setup
            self._ray = RayEvaluator(factory, head, self.n_workers, self.envs_per_worker, task=self.task,
                                     address=self.ray_address, timeout=self.worker_timeout, spaces=spaces)
        return self._ray

    def close(self) -> None:
        """Stop the Ray actors (``backend="ray"``; :meth:`train` stops them when it returns or raises). The next
        population starts fresh ones. Safe to call twice; nothing to do with ``backend="local"``."""
        ray, self._ray = self._ray, None
        if ray is not None:
            ray.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _init_search(self, arguments: dict[str, Any], options: dict[str, Any]) -> None:
        """The constructor of :class:`LSRS` and :class:`CEM`, from the arguments of their ``__init__``
        (its ``locals()``) and the keywords it took in ``**options`` (:class:`SearchOptions`, defaults
        :data:`SEARCH_OPTION_DEFAULTS`): the method's hyperparameters make :attr:`config` (core's
        :attr:`_config_class`, which checks them), the TorchRL side's go to :meth:`__init__`."""
        arguments = {**arguments, **keyword_arguments(type(self), options, SEARCH_OPTION_DEFAULTS)}
        fields = {f.name for f in dataclasses.fields(self._config_class)}
        self.config = self._config_class(**{name: value for name, value in arguments.items() if name in fields})
        _PopulationSearch.__init__(
            self, arguments["policy"], arguments["env"], zero_policy=self.config.zero_policy,
            **{name: arguments[name] for name in SEARCH_OPTION_DEFAULTS})

    def _make_searcher(self, theta: np.ndarray, obs_dim: int, seed: int):
        """The core searcher (:attr:`_searcher_class`: ``LSRSSearcher`` or ``CEMSearcher``) starting at ``theta``."""
        return self._searcher_class(theta, obs_dim, self.config, seed=seed)

    @property
    def solution(self) -> np.ndarray:
        """The current solution as a flat vector (core's :func:`~pg_ext.core.population.solution_of`):
        LSRS's theta, CEM's mean."""
        return solution_of(self.searcher)

    # -- rollouts

    def _rollout(self, rows: np.ndarray, seeds: list[int], normalizer: Normalizer | None, jobs,
                 reward_offset: float = 0.0) -> list[JobResult]:
        """One chunk: sub-env i runs one episode (job ``jobs[i]``) with parameters ``rows[i]``; its job results.

        A row whose observation or reward turns non-finite ends its episode there as diverged
        (its states stay out of the statistics); a non-finite first observation is the env's
        own fault and raises. The books are core's :class:`~pg_ext.core.population.EpisodeAccumulator`,
        fed whole batches under the alive mask (numpy views of the CPU tensors).
        """
        env, B, key = self.env, self.n_envs, self.observation_key
        params = self._policy.stacked(rows)
        td = self._reset(seeds)
        alive = torch.zeros(B, dtype=torch.bool)
        alive[: len(jobs)] = True
        acc = EpisodeAccumulator(B, self.obs_dim, self.task, reward_offset)
        step = 0
        in_keys = list(self.policy.in_keys)

        while True:
            obs = td.get(key)
            x = obs.reshape(B, -1).double()
            finite = torch.from_numpy(representable(x.numpy()).all(-1))  # NaN, inf, beyond float32
            if step == 0:
                acc.start_rows(jobs, x.numpy())
            elif bool((alive & ~finite).any()):  # the last step blew these candidates up
                bad = alive & ~finite
                acc.diverge_rows(bad.numpy(), lambda i: "non-finite observation")
                alive.masked_fill_(bad, False)
                if not bool(alive.any()):
                    break
            acc.add_states(slice(None), x.numpy(), alive.numpy())
            policy_td = td.select(*in_keys, strict=False)
            if not bool(finite.all()):  # finished rows: any finite input will do, their steps are not used
                x = torch.where(finite[:, None], x, torch.zeros_like(x))
                policy_td.set(key, x.to(obs.dtype).reshape(obs.shape))
            if normalizer is not None:  # core's rule (per iteration or per episode), on numpy views of x
                normalized = torch.from_numpy(normalizer.normalize(x.numpy(), acc))
                policy_td.set(key, normalized.to(obs.dtype).reshape(obs.shape))
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                out = self._policy(params, policy_td, self._batched)
            action = out.get(self.env.action_key)
            td.set(self.env.action_key, self._to_action(action))
            td, td_next = env.step_and_maybe_reset(td)
            nxt = td.get("next")
            r = nxt.get(self.env.reward_key).reshape(B, -1).sum(-1).double()
            r_np = r.numpy()
            bad = alive & ~torch.from_numpy(representable(r_np))
            if bool(bad.any()):  # the step was taken: it counts
                acc.diverge_rows(bad.numpy(), lambda i, r_np=r_np: describe_reward(float(r_np[i])), took_step=True)
                alive.masked_fill_(bad, False)
            acc.add_rewards(r_np, alive.numpy())
            done = nxt.get(self._done_key).reshape(B, -1).any(-1)
            alive &= ~done
            step += 1
            if self.max_episode_steps is not None and step >= self.max_episode_steps:
                alive[:] = False
            if not bool(alive.any()):
                break
            td = td_next
        return acc.finish_rows(len(jobs))

    def evaluate(self, population: Population, seeds: np.ndarray, normalizer: Normalizer | None = None,
                 reward_offset: float = 0.0) -> PopulationResult:
        """Roll out every (candidate, episode) job of ``population`` on the env, ``n_envs`` at a time."""
        seeds = np.asarray(seeds)
        n_cand, episodes = len(population.candidates), seeds.shape[1]
        if self._ray_setup is not None:  # backend="ray": the actors' envs are the fast path's sub-envs (see __init__)
            return self._evaluator().evaluate(population, episodes, seeds, normalizer, reward_offset,
                                              max_episode_steps=self._ray_setup[3])
        jobs = make_jobs(n_cand, episodes, seeds)
        params = population.parameters()
        if not self._reset.per_job and not self._warned_crn and getattr(self.searcher.config, "common_random_numbers",
                                                                          False):
            warnings.warn(f"{type(self).__name__}: this batched env is seeded per chunk (set_seed), not per episode; "
                          "common random numbers are not imposed")
            self._warned_crn = True
        fast = _gym_pool(self) if self._fast_path else None
        if fast is not None:  # the sub-envs of a gymnasium SyncVectorEnv, stepped by the core pool (see _gym_pool)
            subenvs, head, horizon = fast
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                results = evaluate_jobs(subenvs, head, params, jobs, normalizer, reward_offset, self.task, horizon)
            return assemble(results, n_cand, episodes, self.obs_dim, population)
        results: list[JobResult] = []
        for start in range(0, len(jobs), self.n_envs):
            chunk = jobs[start:start + self.n_envs]
            rows = params[[j.candidate for j in chunk]]
            chunk_seeds = [j.seed for j in chunk]
            if len(chunk) < self.n_envs:  # idle sub-envs: the first job's parameters and seed, not counted
                pad = self.n_envs - len(chunk)
                rows = np.concatenate([rows, np.repeat(rows[:1], pad, axis=0)])
                chunk_seeds += [chunk_seeds[0]] * pad
            results.extend(self._rollout(rows, chunk_seeds, normalizer, chunk, reward_offset))
        return assemble(results, n_cand, episodes, self.obs_dim, population)

    # -- training

    def iteration(self) -> dict[str, float]:
        """One population: ask, roll out, tell; the policy module then holds the new solution.

        :return: the searcher's statistics of the population (``return_mean`` ...); with
            ``backend="ray"`` also ``bytes_sent`` and ``bytes_received``, what went to the
            actors (the population, named by seeds, and each actor's jobs) and came back (per
            episode a return, a length, the state moments)
        """
        offset = self.searcher.config.reward_offset
        try:
            outcome = run_iteration(self.searcher, lambda population, seeds, normalizer: self.evaluate(
                population, seeds, normalizer, offset))
        except BaseException:
            self.close()  # no actor is left behind by a failed (or interrupted) population
            raise
        result, info = outcome.result, outcome.info
        if self._ray is not None:
            info = {**info, "bytes_sent": float(self._ray.last_bytes_sent),
                    "bytes_received": float(self._ray.last_bytes_received)}
        self.collected_frames += result.timesteps
        self._policy.write(self.solution)
        info = {**info, "return_std": float(result.finite_returns.std()),
                "episode_return_mean": float(result.episode_returns.mean()),
                "episode_length_mean": float(result.lengths.mean()), "iteration": self.searcher.iteration}
        self.last_result = result
        return info

    def train(self, total_frames: int) -> TensorDictModuleBase:
        """Search until ``collected_frames`` reaches ``total_frames`` (finishing the population in progress).

        Frames are counted as TorchRL's trainers count them, across calls and
        checkpoints: a run restored with :meth:`load_state_dict` continues to the same
        ``total_frames``. Logs ``train/*`` scalars to the logger every ``log_interval``
        iterations and advances a tqdm bar when ``progress_bar``. With ``backend="ray"`` the
        actors start at the first population and stop when this returns or raises.

        :return: the policy module passed in, holding the trained parameters
        """
        pbar = None
        if self.progress_bar:
            from tqdm.auto import tqdm

            pbar = tqdm(total=total_frames, initial=min(self.collected_frames, total_frames), desc=type(self).__name__)
        t0, f0 = time.perf_counter(), self.collected_frames
        try:
            while self.collected_frames < total_frames:
                before = self.collected_frames
                info = self.iteration()
                if self.logger is not None and self.searcher.iteration % self.log_interval == 0:
                    fps = (self.collected_frames - f0) / max(time.perf_counter() - t0, 1e-9)
                    for k, v in {**info, "fps": fps}.items():
                        self.logger.log_scalar(f"train/{k}", float(v), step=self.collected_frames)
                if pbar is not None:
                    pbar.update(min(self.collected_frames, total_frames) - min(before, total_frames))
                    pbar.set_description(f"{type(self).__name__} return {info['return_mean']:.4g}")
        finally:
            if pbar is not None:
                pbar.close()
            self.close()
        return self.policy

    # -- observation normalisation

    def observation_norm(self):
        """The normalisation the policy was searched with, as a TorchRL ``ObservationNorm`` (None when off).

        With ``normalize_observations=True`` the searched policy reads (x - mu) / sigma
        (ARS V2); put this transform in front of it to act, e.g.
        ``TransformedEnv(env, search.observation_norm())``.
        """
        normalizer = self.searcher.normalizer()
        if normalizer is None:
            return None
        from torchrl.envs import ObservationNorm

        dtype = self.env.observation_spec[self.observation_key].dtype
        shape = self.env.observation_spec[self.observation_key].shape[self.env.batch_dims:]
        return ObservationNorm(loc=torch.as_tensor(normalizer.mean, dtype=dtype).reshape(shape),
                               scale=torch.as_tensor(normalizer.std, dtype=dtype).reshape(shape),
                               in_keys=[self.observation_key], standard_normal=True)

    # -- checkpoints

    def state_dict(self) -> dict[str, Any]:
        """The search state as tensors and Python scalars (``torch.save`` / ``torch.load(weights_only=True)`` safe)."""
        return {"searcher": _to_torch(self.searcher.state_dict()), "collected_frames": int(self.collected_frames),
                "algorithm": type(self).__name__}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; the policy module gets the restored solution."""
        if state.get("algorithm", type(self).__name__) != type(self).__name__:
            raise ValueError(f"this is a {state['algorithm']} state, not a {type(self).__name__} one")
        self.searcher.load_state_dict(_to_numpy(state["searcher"]))
        self.collected_frames = int(state["collected_frames"])
        self._policy.write(self.solution)


def _to_torch(x):
    if isinstance(x, dict):
        return {k: _to_torch(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x.copy())
    if isinstance(x, np.generic):
        return x.item()
    return x


def _to_numpy(x):
    if isinstance(x, dict):
        return {k: _to_numpy(v) for k, v in x.items()}
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return x


_COMMON_DOC = """
    :param policy: a ``TensorDictModule`` reading the observation and writing the env's
        action key (a deterministic module, or a ``ProbabilisticActor``, which acts with its
        deterministic mode during the search). For a discrete action spec (``OneHot``, e.g.
        CartPole, or ``Categorical``) it writes one score per action and the env gets their
        argmax in the spec's encoding, as the SB3 classes act on a ``Discrete`` space (a
        one-hot or index output is taken as it is); its trainable parameters, in
        ``named_parameters`` order, are the searched vector, and it holds the current
        solution after every iteration (so after :meth:`train` it is the trained policy)
    :param env: a TorchRL ``EnvBase``, unbatched or with one batch dimension; the population
        runs ``env.batch_size.numel()`` candidates at a time (see :mod:`pg_ext.torchrl.search`)
    :param seed: seed of the search (directions, samples, env seeds)
    :param observation_key: the observation the statistics (and normalisation) are about
    :param max_episode_steps: cut episodes here (None: when the env says done, e.g. its StepCounter)
    :param zero_policy: start from theta = 0 (as ARS does; the default), written into the
        policy module at construction, instead of the policy's initial parameters
    :param logger: a TorchRL ``Logger`` (e.g. ``CSVLogger``); ``train/*`` scalars at step ``collected_frames``
    :param log_interval: iterations between two logger writes
    :param progress_bar: show a tqdm progress bar in :meth:`train`
    :param task: a name for error messages (default: the env's)

    Evaluation options (the TorchRL face's, not hyperparameters of the method):

    :param backend: ``"local"``: the population runs on ``env``; ``"ray"``: on
        ``n_workers`` Ray actors (:class:`pg_ext.core.ray_backend.RayEvaluator`,
        ``pip install 'pg-ext[ray]'``), on this machine or the cluster at ``ray_address``.
        Each actor steps ``envs_per_worker`` gymnasium envs built from ``worker_env``, cast
        as ``env`` casts its sub-envs, with the policy sent once: only seeds, returns and
        state statistics travel per population (``bytes_sent``, ``bytes_received`` in the
        info of :meth:`iteration`, logged as ``train/bytes_*``), and the same seed gives the
        same parameters as ``"local"``. It needs ``env`` to be one that stepping gymnasium
        envs reproduces -- as :func:`make_batched_env` builds it (a ``GymWrapper`` around a
        ``SyncVectorEnv``, ``DoubleToFloat``, one ``StepCounter``), a policy reading the
        observation only, a continuous action spec -- and refuses others, saying why;
        ``env`` then gives the specs only
    :param n_workers: Ray actors (``backend="ray"``)
    :param envs_per_worker: envs each actor steps together
    :param worker_env: what each actor builds its envs from: a pg_ext task id (e.g.
        ``"mujoco/HalfCheetah-v5"``), a gymnasium id, or a picklable factory of a gymnasium
        env -- the env ``env`` wraps (required with ``backend="ray"``; an env of other
        spaces is refused when the actors start)
    :param worker_timeout: seconds an actor may take for its share of one population before
        it is killed and its jobs rerun once on a fresh actor; None: adaptive
        (:class:`pg_ext.core.population.WorkerTimeLimit`)
    :param ray_address: None starts (or joins) a Ray on this machine; ``"auto"``,
        ``"host:port"`` or ``"ray://host:port"`` connect to a cluster
"""


class LSRS(_PopulationSearch):
    __doc__ = """Least-squares random search on a TorchRL env: section 8.2's gradient of (8.6), with ARS's refinements.

    Each iteration rolls out theta perturbed along Gaussian directions (antithetic pairs
    theta +/- sigma delta) and steps along the gradient estimated from the returns, by
    :class:`pg_ext.core.searchers.LSRSSearcher` (ARS's update, the least-squares solution
    of (8.6), or central differences along each coordinate). Mania, Guy & Recht 2018,
    https://arxiv.org/abs/1803.07055.

    :param n_directions: perturbation directions per iteration (population 2 x that, antithetic)
    :param noise_std: perturbation scale sigma
    :param step_size: step size alpha
    :param n_top: directions kept for the update (ARS's b); None keeps all
    :param antithetic: evaluate theta +/- sigma delta (False: one-sided (8.6), with theta rolled out too)
    :param directions: ``"gaussian"`` or ``"coordinate"`` (central differences, 2 p candidates)
    :param update: ``"ars"`` or ``"least_squares"``
    :param scale_by_return_std: divide the step by the std of the returns used (ARS)
    :param normalize_observations: the policy reads (x - mu) / sigma with the statistics of
        all states seen before the iteration (ARS V2); see :meth:`observation_norm`
    :param observation_statistics: ``"iteration"`` (those statistics, fixed during the
        iteration) or ``"episode"`` (merged with the episode's own states so far: ARS's
        online filter, per episode), as :class:`pg_ext.sb3.LSRS`'s
    :param common_random_numbers: roll theta + xi and theta - xi out under the same env seed
    :param episodes_per_candidate: episodes averaged per candidate
    :param reward_offset: added to every reward in the search objective (ARS's alive-bonus offset)

    These hyperparameters (and ``zero_policy``) and their defaults are
    :class:`pg_ext.core.searchers.LSRSConfig`'s, checked there, the same as
    :class:`pg_ext.sb3.LSRS`'s: with the same seed both give the same parameters after
    every iteration. (Until issue #19, this class defaulted to
    ``normalize_observations=False`` and ``zero_policy=False``.)
    """ + _COMMON_DOC

    _config_class = LSRSConfig
    _searcher_class = LSRSSearcher

    def __init__(self, policy: TensorDictModuleBase, env: EnvBase, *,
                 # the method's hyperparameters: their defaults are core's LSRSConfig's (shared with pg_ext.sb3.LSRS)
                 n_directions: int = LSRSConfig.n_directions, noise_std: float = LSRSConfig.noise_std,
                 step_size: float = LSRSConfig.step_size, n_top: int | None = LSRSConfig.n_top,
                 antithetic: bool = LSRSConfig.antithetic, directions: str = LSRSConfig.directions,
                 update: str = LSRSConfig.update, scale_by_return_std: bool = LSRSConfig.scale_by_return_std,
                 normalize_observations: bool = LSRSConfig.normalize_observations,
                 observation_statistics: str = LSRSConfig.observation_statistics,
                 common_random_numbers: bool = LSRSConfig.common_random_numbers,
                 episodes_per_candidate: int = LSRSConfig.episodes_per_candidate,
                 reward_offset: float = LSRSConfig.reward_offset, zero_policy: bool = LSRSConfig.zero_policy,
                 # TorchRL's side and where the population is evaluated (defaults: SEARCH_OPTION_DEFAULTS)
                 **options: Unpack[SearchOptions]):
        self._init_search(locals(), options)


class CEM(_PopulationSearch):
    __doc__ = """The cross-entropy method on a TorchRL env, (8.7), in its two forms.

    Samples theta^i = mean + std * delta_i. With ``elite="improvement"`` the new mean is
    the mean of the samples whose return beats the current mean's (the chapter's rule,
    (8.7)); with a fraction, the mean and diagonal std of the elite fraction, plus the
    noisy-CEM extra variance. The math is :class:`pg_ext.core.searchers.CEMSearcher`'s.

    :param population_size: samples per iteration
    :param init_std: initial (and, for ``"improvement"``, constant) std of the samples
    :param elite: ``"improvement"`` or the elite fraction in (0, 1]
    :param extra_noise: noisy-CEM's extra variance Z_0
    :param extra_noise_decay: its decay per iteration
    :param extra_noise_schedule: ``"linear"`` or another schedule of :func:`pg_ext.core.search.extra_noise_schedule`
    :param learning_rate: the smoothing a in (0, 1]: mean <- (1 - a) mean + a new_mean, and the
        same for the elite rule's std (Rubinstein & Kroese); 1 is the unsmoothed update
    :param normalize_observations: as :class:`LSRS`'s
    :param observation_statistics: as :class:`LSRS`'s
    :param common_random_numbers: roll every sample of a population out under the same env
        seeds, so the ranking compares policies rather than noise draws
    :param episodes_per_candidate: episodes averaged per sample
    :param reward_offset: added to every reward in the search objective

    These hyperparameters (and ``zero_policy``) and their defaults are
    :class:`pg_ext.core.searchers.CEMConfig`'s, checked there, the same as
    :class:`pg_ext.sb3.CEM`'s: with the same seed both give the same mean after every
    iteration. (Until issue #19, this class defaulted to ``normalize_observations=False``
    and ``zero_policy=False``.)
    """ + _COMMON_DOC

    _config_class = CEMConfig
    _searcher_class = CEMSearcher

    def __init__(self, policy: TensorDictModuleBase, env: EnvBase, *,
                 # the method's hyperparameters: their defaults are core's CEMConfig's (shared with pg_ext.sb3.CEM)
                 population_size: int = CEMConfig.population_size, init_std: float = CEMConfig.init_std,
                 elite: str | float = CEMConfig.elite, extra_noise: float = CEMConfig.extra_noise,
                 extra_noise_decay: float = CEMConfig.extra_noise_decay,
                 extra_noise_schedule: str = CEMConfig.extra_noise_schedule,
                 learning_rate: float = CEMConfig.learning_rate,
                 normalize_observations: bool = CEMConfig.normalize_observations,
                 observation_statistics: str = CEMConfig.observation_statistics,
                 common_random_numbers: bool = CEMConfig.common_random_numbers,
                 episodes_per_candidate: int = CEMConfig.episodes_per_candidate,
                 reward_offset: float = CEMConfig.reward_offset, zero_policy: bool = CEMConfig.zero_policy,
                 # TorchRL's side and where the population is evaluated (defaults: SEARCH_OPTION_DEFAULTS)
                 **options: Unpack[SearchOptions]):
        self._init_search(locals(), options)
