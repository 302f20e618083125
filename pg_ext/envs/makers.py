"""Build one task for three consumers: gymnasium, an SB3 VecEnv, a TorchRL EnvBase.

The same id gives the same observation and action shapes, the same reward and the same
horizon in all three; for the same seed and the same actions, the same observations.
Observations are float32 everywhere: gymnasium's ``DtypeObservation`` on the gymnasium
side, TorchRL's ``DoubleToFloat`` on the TorchRL side.

Seeds. ``seed=s`` means the same thing to the three makers: the first ``reset()``
(without a seed) returns the observation of gymnasium's ``reset(seed=s)``, and later
resets continue that episode stream. That is SB3's rule, which the VecEnv of
:func:`make_vec_env` follows for copy i with ``s + i``; :func:`make_gym_env` and
:func:`make_torchrl_env` are built to match it (worker i of a ``ParallelEnv`` gets
``s + i`` too), so env 0 of every maker starts at the same state.
"""

from __future__ import annotations

import functools
import os
import warnings
from typing import Any
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from .registry import get_task

_LQR_ENTRY_POINT = "pg_ext.envs.lqr:LQREnv"


def register_gym_envs(dm_control: bool = False) -> None:
    """Register the LQR with gymnasium and, on request, dm-control through Shimmy; idempotent.

    dm-control is registered only when a dm-control task is built: importing it is slow
    and, without a display, it needs an offscreen GL backend (``MUJOCO_GL=egl`` is set
    when no display is present and the variable is unset).
    """
    if "pg_ext/LQR-dean-v0" not in gym.registry:
        gym.register("pg_ext/LQR-dean-v0", entry_point=_LQR_ENTRY_POINT)
    if dm_control and "dm_control/cartpole-swingup-v0" not in gym.registry:
        _headless_gl_default()
        import shimmy

        gym.register_envs(shimmy)


def _headless_gl_default() -> None:
    if "DISPLAY" not in os.environ:
        os.environ.setdefault("MUJOCO_GL", "egl")


def _float32_observations(env: gym.Env) -> gym.Env:
    """Cast a Box observation to float32 (SB3 and TorchRL both expect it)."""
    if env.observation_space.dtype != np.float32:
        with warnings.catch_warnings():
            # the cast of infinite float64 bounds to float32 is exact; gymnasium warns anyway
            warnings.filterwarnings("ignore", message=".*precision lowered by casting to float32.*")
            env = gym.wrappers.DtypeObservation(env, np.float32)
    return env


def _build_gym_env(task_id: str, **kwargs: Any) -> gym.Env:
    """Construct the gymnasium env of a task, unseeded (picklable for SubprocVecEnv)."""
    spec = get_task(task_id)
    register_gym_envs(dm_control=spec.source == "dmc")
    env = gym.make(spec.gym_id, **kwargs)
    if spec.source == "dmc":
        # dm-control observes a dict of named parts; gymnasium's Dict space sorts its keys,
        # so the flat vector is the parts in key order (the same order CatTensors uses).
        env = gym.wrappers.FlattenObservation(env)
    return _float32_observations(env)


class _SeedAtFirstReset(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Pass ``seed`` to the first ``reset()`` that is given no seed of its own.

    Why: SB3's VecEnv seeds copy i at its *first* reset (``reset(seed=seed + i)``), so its
    first observation is ``reset(seed=seed)``'s. :func:`make_gym_env` resets the env with
    the seed when it builds it (so that it can be stepped at once), which by itself would
    make the caller's first ``reset()`` the *second* episode of the stream; replaying the
    seed there gives the caller the VecEnv's first episode, and later resets continue the
    same stream. An explicit ``reset(seed=...)`` wins and cancels the replay.
    """

    def __init__(self, env: gym.Env, seed: int):
        gym.utils.RecordConstructorArgs.__init__(self, seed=seed)
        gym.Wrapper.__init__(self, env)
        self._pending_seed: int | None = int(seed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None
        return self.env.reset(seed=seed, options=options)


def make_gym_env(task_id: str, seed: int | None = None, **kwargs: Any) -> gym.Env:
    """A gymnasium env with a flat float32 Box observation for ``task_id``.

    dm-control tasks come through Shimmy with their observation dict flattened by
    gymnasium's ``FlattenObservation``. With a seed, the env is reset with it right away
    (so it can be stepped before any ``reset()``) and its action space is seeded; the
    first ``reset()`` without a seed then returns ``reset(seed=seed)``'s observation again
    -- the first observation of copy 0 of ``make_vec_env(task_id, seed=seed)`` and of
    ``make_torchrl_env(task_id, seed=seed)`` -- and later resets continue that stream.

    :param task_id: a registered id, see :func:`pg_ext.envs.list_tasks`
    :param seed: seed of the env's random number generator
    :param kwargs: passed to the env's constructor (``gymnasium.make``)
    """
    env = _build_gym_env(task_id, **kwargs)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        env = _SeedAtFirstReset(env, seed)
    return env


def make_vec_env(
    task_id: str,
    n_envs: int = 1,
    seed: int | None = None,
    vec_env_cls: type | None = None,
    *,
    monitor_dir: str | None = None,
    wrapper_class: Callable[[gym.Env], gym.Env] | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
    **kwargs: Any,
):
    """An SB3 VecEnv of ``n_envs`` copies of ``task_id``, built with SB3's ``make_vec_env``.

    Each copy is ``Monitor``-wrapped (episode returns reach ``ep_info_buffer``); copy i is
    seeded with ``seed + i``, as SB3 does: the VecEnv's first ``reset()`` resets copy i
    with ``reset(seed=seed + i)``, so copy 0 starts where ``make_gym_env(task_id, seed)``
    and ``make_torchrl_env(task_id, seed=seed)`` start.

    :param task_id: a registered id, see :func:`pg_ext.envs.list_tasks`
    :param n_envs: number of copies
    :param seed: seed of copy 0
    :param vec_env_cls: ``DummyVecEnv`` (default) or ``SubprocVecEnv``
    :param monitor_dir: where Monitor writes its csv files (None: nowhere)
    :param wrapper_class: a wrapper applied after Monitor, as in SB3's ``make_vec_env``
    :param vec_env_kwargs: passed to the VecEnv class
    :param kwargs: passed to each env's constructor
    """
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

    get_task(task_id)  # fail early, in this process, on an unknown id
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1; got {n_envs}")
    return sb3_make_vec_env(
        functools.partial(_build_gym_env, task_id),
        n_envs=n_envs,
        seed=seed,
        vec_env_cls=vec_env_cls,
        monitor_dir=monitor_dir,
        wrapper_class=wrapper_class,
        env_kwargs=kwargs,
        vec_env_kwargs=vec_env_kwargs,
    )


def _build_torchrl_env(task_id: str, seed: int | None = None, **kwargs: Any):
    """One TorchRL env of a task with its transforms: observation under ``"observation"``.

    Seeded at construction, without a reset, so that its first ``reset()`` is the first
    episode of the seed's stream (TorchRL's ``set_seed`` resets once, and its next reset
    would be the second): gymnasium tasks wrap :func:`make_gym_env`'s env, which replays
    its seed at the first reset; dm-control tasks pass the seed to ``suite.load`` as the
    task's ``random`` (dm-control's own seeding), which is what Shimmy's ``reset(seed=...)``
    installs before resetting.
    """
    from torchrl.envs import CatTensors, Compose, DMControlEnv, DoubleToFloat, GymWrapper, StepCounter, TransformedEnv

    spec = get_task(task_id)
    if spec.source == "dmc":
        _headless_gl_default()
        if seed is not None:
            if "random" in kwargs:
                raise ValueError(f"{task_id}: pass either seed or random, not both")
            kwargs["random"] = int(seed)
        base = DMControlEnv(*spec.dmc_domain_task, **kwargs)
        obs_keys = list(base.observation_spec.keys())
        # concatenate dm-control's named parts in sorted key order, as gymnasium flattens them
        transforms = [CatTensors(in_keys=obs_keys, out_key="observation", unsqueeze_if_oor=True)]
    else:
        base = GymWrapper(make_gym_env(task_id, seed=seed, **kwargs))
        transforms = []
    transforms += [DoubleToFloat(), StepCounter(max_steps=spec.horizon)]
    return TransformedEnv(base, Compose(*transforms))


def make_torchrl_env(task_id: str, num_workers: int = 1, seed: int | None = None, **kwargs: Any):
    """A TorchRL ``EnvBase`` for ``task_id``; a ``ParallelEnv`` when ``num_workers > 1``.

    dm-control tasks use TorchRL's ``DMControlEnv`` with the observation parts concatenated
    by ``CatTensors``; gymnasium tasks wrap :func:`make_gym_env`'s env in a ``GymWrapper``.
    Observations are float32 (``DoubleToFloat``) under ``"observation"``, and a
    ``StepCounter`` truncates at the task's horizon.

    With a seed, the first ``reset()`` returns gymnasium's ``reset(seed=seed)``
    observation, as copy 0 of ``make_vec_env(task_id, seed=seed)`` and
    ``make_gym_env(task_id, seed).reset()`` do, and later resets continue that stream;
    worker i of a ``ParallelEnv`` is seeded with ``seed + i``, as SB3 seeds copy i. (The
    env is seeded when it is built, not through ``set_seed``: TorchRL's ``set_seed`` resets
    once with the seed, so the ``reset()`` after it is the stream's *second* episode.)

    :param task_id: a registered id, see :func:`pg_ext.envs.list_tasks`
    :param num_workers: number of env copies, each in its own process when > 1
    :param seed: seed of worker 0 (worker i gets ``seed + i``)
    :param kwargs: passed to ``DMControlEnv`` (dm-control) or to ``gymnasium.make``
        (the others, as :func:`make_gym_env` passes them)
    """
    get_task(task_id)
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1; got {num_workers}")
    if num_workers == 1:
        return _build_torchrl_env(task_id, seed=seed, **kwargs)
    from torchrl.envs import ParallelEnv

    seeds = [None if seed is None else int(seed) + i for i in range(num_workers)]
    return ParallelEnv(num_workers, functools.partial(_build_torchrl_env, task_id, **kwargs),
                       create_env_kwargs=[{"seed": s} for s in seeds])
