"""Small envs for fault tests (module-level so worker processes can unpickle them)."""

import os

import gymnasium as gym
import numpy as np


class CountdownEnv(gym.Env):
    """Observation = steps left; reward 1 per step; episode of ``length`` steps."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, length: int = 5, nan_at: int | None = None, raise_at: int | None = None):
        self.length, self.nan_at, self.raise_at = length, nan_at, raise_at
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([self.length, self.np_random.standard_normal()], dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        if self.raise_at is not None and self.t == self.raise_at:
            raise RuntimeError("simulator exploded")
        reward = float("nan") if self.t == self.nan_at else 1.0 + float(np.asarray(action).ravel()[0])
        obs = np.array([self.length - self.t, self.np_random.standard_normal()], dtype=np.float32)
        return obs, reward, False, self.t >= self.length, {}


class DieOnceFactory:
    """Builds envs whose process exits on the first step, unless ``marker`` exists (then creates it)."""

    def __init__(self, marker: str):
        self.marker = marker

    def __call__(self):
        return _DieOnceEnv(self.marker)


class DieAlwaysFactory:
    def __call__(self):
        return _DieOnceEnv(None)


class _DieOnceEnv(CountdownEnv):
    def __init__(self, marker):
        super().__init__()
        self.marker = marker

    def step(self, action):
        if self.marker is None or not os.path.exists(self.marker):
            if self.marker is not None:
                open(self.marker, "w").close()
            os._exit(3)
        return super().step(action)


def check_a_dead_worker_is_named_and_a_retry_recovers(make_evaluator, n_candidates, marker, dead_message):
    """The evaluator ``make_evaluator(factory, **kwargs)`` builds names a worker that always
    dies (``dead_message``, a regex), and with ``retry=True`` recovers from one that dies once."""
    import pytest

    from pg_ext.core.population import Candidate, EvaluationError, Population

    pop = Population(np.zeros(2), 0.1, 0, [Candidate()] * n_candidates)
    seeds = np.arange(n_candidates).reshape(n_candidates, 1)
    with make_evaluator(DieAlwaysFactory(), task="dying") as evaluator:
        with pytest.raises(EvaluationError, match=dead_message):
            evaluator.evaluate(pop, 1, seeds)
    with make_evaluator(DieOnceFactory(str(marker)), task="flaky", retry=True) as evaluator:
        result = evaluator.evaluate(pop, 1, seeds)
    assert marker.exists() and (result.lengths == 5).all()


class StuckFactory:
    """Builds CountdownEnvs whose ``step`` blocks (sleeps for an hour) at step ``stuck_at``."""

    def __init__(self, stuck_at: int = 2):
        self.stuck_at = stuck_at

    def __call__(self):
        return _StuckEnv(self.stuck_at)


class _StuckEnv(CountdownEnv):
    def __init__(self, stuck_at: int):
        super().__init__()
        self.stuck_at = stuck_at

    def step(self, action):
        if self.t + 1 == self.stuck_at:
            import time

            time.sleep(3600)
        return super().step(action)


class RaisingFactory:
    """An env factory that fails inside the worker."""

    def __call__(self):
        raise FileNotFoundError("no such model file: /nowhere/robot.xml")


class OffsetEnv(gym.Env):
    """States offset + N(0, std^2) i.i.d. (a far-from-origin state with a tiny spread); 50 steps."""

    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def __init__(self, offset: float, std: float = 1e-3, length: int = 50):
        self.offset, self.std, self.length = offset, std, length
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.visited: list[np.ndarray] = []
        self.t = 0

    def _obs(self):
        obs = self.offset + self.std * self.np_random.standard_normal(2)
        self.visited.append(obs)
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        obs = self._obs()
        if self.t >= self.length:
            self.visited.pop()  # the last observation is never fed to a policy
        return obs, 0.0, False, self.t >= self.length, {}
