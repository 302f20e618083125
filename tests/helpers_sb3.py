"""Shared pieces of the SB3 tests: counting callbacks and wrappers, odd envs, state comparison."""

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnvWrapper

PENDULUM, CARTPOLE = "classic/Pendulum-v1", "classic/CartPole-v1"


class CountingCallback(BaseCallback):
    """Counts on_step calls and rollout starts and ends."""

    def __init__(self):
        super().__init__()
        self.steps = self.rollouts = self.rollout_ends = 0

    def _on_rollout_start(self) -> None:
        self.rollouts += 1

    def _on_rollout_end(self) -> None:
        self.rollout_ends += 1

    def _on_step(self) -> bool:
        self.steps += 1
        return True


class VecStepCounter(VecEnvWrapper):
    """Counts vec_env.step calls (and, being a VecEnvWrapper, forces a search's VecEnv path)."""

    def __init__(self, venv):
        super().__init__(venv)
        self.calls = 0

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        self.calls += 1
        return self.venv.step_wait()


class NanRewardAt(gym.Wrapper):
    """The 7th step of every episode returns a NaN reward."""

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        return obs, (float("nan") if self.t == 7 else reward), terminated, truncated, info


class ActionSpaceEnv(gym.Env):
    """A 2-d observation and any action space, for the space checks."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, action_space):
        self.action_space = action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, True, {}


def state_equal(a, b) -> bool:
    """Nested state dicts (tensors, arrays, lists, dicts, numbers) are exactly equal."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.shape == b.shape and torch.equal(a.cpu(), b.cpu())
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(state_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(state_equal(x, y) for x, y in zip(a, b))
    return a == b
