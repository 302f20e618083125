"""Attaching an env to a pg_ext SB3 algorithm: the part all four classes share.

SB3's ``BaseAlgorithm.__init__`` asserts finite Box bounds, and ``lqr/dean``'s controls
are unbounded, so the classes attach their env here instead: the same wrapping
(``maybe_make_env``, ``_wrap_env`` with a Monitor) and the same space checks, and a
string may also be a pg_ext task id (``"lqr/dean"``).
"""

from __future__ import annotations

import gymnasium as gym
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize


def env_from_id(env_id: str) -> gym.Env:
    """A gymnasium env for a pg_ext task id (``"lqr/dean"``) or a gymnasium id (``"Pendulum-v1"``)."""
    from pg_ext.envs import TASKS, make_gym_env

    if env_id in TASKS:
        return make_gym_env(env_id)
    return gym.make(env_id)


def check_spaces(owner: str, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise ``ValueError`` naming the space and ``owner`` unless the observations are a flat
    ``Box`` and the actions a flat ``Box`` or a ``Discrete``."""
    if not (isinstance(observation_space, spaces.Box) and len(observation_space.shape) == 1):
        raise ValueError(f"{owner} needs a flat (1-d) Box observation space; got {observation_space!r}")
    if isinstance(action_space, spaces.Discrete):
        return
    if isinstance(action_space, spaces.Box) and len(action_space.shape) == 1:
        return
    raise ValueError(f"{owner} supports flat (1-d) Box and Discrete action spaces; got {action_space!r}")


def attach_env(algorithm, env) -> VecEnv:
    """Wrap ``env`` as SB3 does, check its spaces, and set it on ``algorithm`` (spaces, n_envs, VecNormalize)."""
    if isinstance(env, str):
        env = env_from_id(env)
    env = algorithm._wrap_env(env, algorithm.verbose, monitor_wrapper=True)
    check_spaces(type(algorithm).__name__, env.observation_space, env.action_space)
    algorithm.observation_space = env.observation_space
    algorithm.action_space = env.action_space
    algorithm.n_envs = env.num_envs
    algorithm.env = env
    algorithm._vec_normalize_env = unwrap_vec_normalize(env)
    return env
