"""A Stable-Baselines3 training script written for PPO, run unchanged with pg_ext's PG and QVAC.

Everything below the ``ALGOS`` table is an ordinary SB3 script: a VecNormalize'd VecEnv,
an EvalCallback and a CheckpointCallback, ``learn``, ``save`` / ``load`` (model and
VecNormalize statistics), ``evaluate_policy`` and a ``predict`` loop. Only the class
changes. The hyperparameters it passes are the ones PPO, PG and QVAC share
(``learning_rate``, ``n_steps``, ``gamma``, ``ent_coef``, ``policy_kwargs``, ``seed``, ...);
PPO-only ones such as ``clip_range`` or ``n_epochs`` are not accepted by PG and QVAC.

    python examples/sb3_pg_qvac.py                  # PPO, PG and QVAC on Pendulum and CartPole
    python examples/sb3_pg_qvac.py --algo qvac --env Pendulum-v1 --timesteps 20000
"""

from __future__ import annotations

import argparse
import os
import tempfile

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecNormalize

from pg_ext.sb3.pg import PG
from pg_ext.sb3.qvac import QVAC

ALGOS = {"ppo": PPO, "pg": PG, "qvac": QVAC}


def train_and_evaluate(Algo, env_id: str, timesteps: int, workdir: str) -> float:
    """The PPO user's script; ``Algo`` is the only thing that varies."""
    env = VecNormalize(make_vec_env(env_id, n_envs=2, seed=0), gamma=0.99)
    eval_env = VecNormalize(make_vec_env(env_id, n_envs=1, seed=100), training=False, norm_reward=False)

    model = Algo(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        n_steps=256,
        gamma=0.99,
        ent_coef=0.0,
        max_grad_norm=0.5,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
        seed=0,
        verbose=0,
    )
    callbacks = [
        EvalCallback(eval_env, eval_freq=500, n_eval_episodes=2, best_model_save_path=os.path.join(workdir, "best"),
                     verbose=0),
        CheckpointCallback(save_freq=1000, save_path=os.path.join(workdir, "checkpoints"), verbose=0),
    ]
    model.learn(total_timesteps=timesteps, callback=callbacks, progress_bar=False)

    model.save(os.path.join(workdir, "model"))
    env.save(os.path.join(workdir, "vecnormalize.pkl"))
    del model

    eval_env = VecNormalize.load(os.path.join(workdir, "vecnormalize.pkl"), make_vec_env(env_id, n_envs=1, seed=200))
    eval_env.training, eval_env.norm_reward = False, False
    model = Algo.load(os.path.join(workdir, "model"), env=eval_env)
    mean_reward, _std_reward = evaluate_policy(model, eval_env, n_eval_episodes=3, deterministic=True)

    obs = eval_env.reset()
    for _ in range(10):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, _, _ = eval_env.step(action)
    return mean_reward


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--algo", choices=sorted(ALGOS), nargs="*", default=["ppo", "pg", "qvac"])
    parser.add_argument("--env", nargs="*", default=["Pendulum-v1", "CartPole-v1"])
    parser.add_argument("--timesteps", type=int, default=3000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for env_id in args.env:
        for name in args.algo:
            with tempfile.TemporaryDirectory() as workdir:
                mean = train_and_evaluate(ALGOS[name], env_id, args.timesteps, workdir)
            print(f"{name:5s} {env_id:12s} {args.timesteps} steps: mean return {mean:.1f}")


if __name__ == "__main__":
    main()
