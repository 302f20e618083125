"""The shared task suite, imported as ``pg_ext.envs``.

>>> from pg_ext.envs import list_tasks, make_gym_env, make_vec_env, make_torchrl_env
>>> env = make_gym_env("lqr/dean", seed=0)
>>> env.unwrapped.exact_return(env.unwrapped.optimal_gain(), 0.0)  # doctest: +SKIP
"""

from .lqr import DEAN, LQREnv, LQRSystem
from .makers import make_gym_env, make_torchrl_env, make_vec_env, register_gym_envs
from .registry import TASKS, TaskSpec, get_task, list_tasks

register_gym_envs()

__all__ = [
    "DEAN",
    "TASKS",
    "LQREnv",
    "LQRSystem",
    "TaskSpec",
    "get_task",
    "list_tasks",
    "make_gym_env",
    "make_torchrl_env",
    "make_vec_env",
    "register_gym_envs",
]
