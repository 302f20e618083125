"""A Stable-Baselines3 script written for PPO, run unchanged with CEM and LSRS swapped in.

The body of ``main`` is an ordinary SB3 script: make a VecEnv, build ``Algo("MlpPolicy", env)``,
learn, evaluate, save, load, predict. Only the class changes.

    python examples/sb3_swap.py             # PPO (the script as written), CEM and LSRS in turn: ~30 s
    python examples/sb3_swap.py LSRS        # any of them
"""

import os
import sys
import tempfile
import time

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from pg_ext.sb3 import CEM, LSRS

ALGOS = {"PPO": PPO, "CEM": CEM, "LSRS": LSRS}

# Networks this small run fastest on one thread (and a shared machine stays responsive).
torch.set_num_threads(1)


def main(Algo, total_timesteps: int = 10_000, workdir: str = tempfile.gettempdir()) -> float:
    env = make_vec_env("CartPole-v1", n_envs=4, seed=0)
    model = Algo("MlpPolicy", env, verbose=0, seed=0)
    model.learn(total_timesteps=total_timesteps)

    mean_reward, _std_reward = evaluate_policy(model, model.get_env(), n_eval_episodes=10)

    path = os.path.join(workdir, f"cartpole_{Algo.__name__.lower()}")
    model.save(path)
    del model
    model = Algo.load(path, env=env)

    obs = env.reset()
    for _ in range(100):
        action, _states = model.predict(obs, deterministic=True)
        obs, _rewards, _dones, _infos = env.step(action)
    return mean_reward


if __name__ == "__main__":
    names = sys.argv[1:] or list(ALGOS)
    for name in names:
        start = time.time()
        score = main(ALGOS[name])
        print(f"{name:5s} CartPole-v1, 10k steps: mean return {score:6.1f}  ({time.time() - start:.1f} s)")
