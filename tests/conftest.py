import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from helpers_sb3 import CARTPOLE


@pytest.fixture
def vec_env():
    """A factory of the task suite's VecEnvs: ``vec_env(task=CARTPOLE, n_envs=2, seed=0, **kwargs)``."""
    from pg_ext.envs import make_vec_env

    def make(task: str = CARTPOLE, n_envs: int = 2, seed: int = 0, **kwargs):
        return make_vec_env(task, n_envs=n_envs, seed=seed, **kwargs)

    return make
