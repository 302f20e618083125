"""REINFORCE with the optimal per-parameter baseline on CartPole: the docs' minimal example (docs/algorithms/pg.rst)."""

from stable_baselines3.common.callbacks import EvalCallback

from pg_ext.envs import make_vec_env
from pg_ext.sb3 import PG

train_env = make_vec_env("classic/CartPole-v1", n_envs=4, seed=0)
eval_env = make_vec_env("classic/CartPole-v1", n_envs=1, seed=100)

# reward-to-go weights (8.11), (8.12) and the optimal baseline of 8.3.1, example 2: per parameter the constant
# b_i of least variance, fitted on top of the per-step mean of example 1 (b_k + b_i); CartPole's two
# actions take a larger step than PG's default 3e-3, which is set for the suite's continuous tasks
model = PG("MlpPolicy", train_env, baseline="optimal", returns="reward_to_go", n_steps=250, learning_rate=1e-2,
           seed=0)

# SB3's callbacks take PG as they take A2C: evaluate every 2,500 VecEnv steps, keep the best model
evaluation = EvalCallback(eval_env, eval_freq=2_500, n_eval_episodes=10, best_model_save_path="pg_best",
                          verbose=0)
model.learn(total_timesteps=30_000, callback=evaluation)

best = PG.load("pg_best/best_model", env=train_env)
print(f"PG on CartPole-v1: mean return {evaluation.best_mean_reward:.1f} at its best evaluation;"
      f" the best model loads as {type(best).__name__}")
