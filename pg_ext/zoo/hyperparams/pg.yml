# pg_ext.sb3.PG (REINFORCE, (8.8)-(8.12), with a baseline) in rl-baselines3-zoo's format:
# one entry per gymnasium id, `default` for the others (python -m pg_ext.zoo train --algo pg
# --env ID). Keywords are PG's; every one not set here takes PG's default (core's PGConfig:
# baseline "optimal", returns "reward_to_go", n_steps 1000, learning_rate 3e-3, a Gaussian's log_std_init -1). The
# benchmark runs PG once per baseline; pick another with e.g. -params baseline:"'mean'".
#
# Settings: benchmarks/hyperparams/sb3_pg.yaml (MlpPolicy, 4 envs, VecNormalize on
# observations and rewards; no zoo entry exists for PG), with 4 envs because on 1000-step
# tasks n_steps = 1000 then gives 4 episodes per update (with one, a batch-estimated mean or
# optimal baseline equals the episode's return and the gradient is zero). Budgets: the
# benchmark's full suite (benchmarks/suites.py: 200k env steps for the gradient methods);
# tasks outside that suite say where theirs comes from.

default: &default
  n_envs: 4
  policy: MlpPolicy
  n_timesteps: 200000
  normalize: true

# Pendulum is only in the quick suite: the budget is the full suite's
Pendulum-v1: *default

# the settings and budget of tests/test_sb3_pg_qvac.py::test_pg_solves_cartpole (mean return
# >= 475 within 150k steps; that test also stops early at an evaluation mean of 490)
CartPole-v1:
  n_envs: 8
  policy: MlpPolicy
  n_timesteps: 150000
  baseline: optimal
  learning_rate: 0.01
  n_steps: 250

HalfCheetah-v5: *default
Hopper-v5: *default
Swimmer-v5: *default
# not in the full suite: its budget for the gradient methods
Walker2d-v5: *default
Humanoid-v5: *default

# dm-control through Shimmy (registered by pg_ext.zoo when the id is named): observations are
# a dict of named parts, flattened in key order and cast to float32 as pg_ext.envs does for
# its dmc/ tasks. The full suite runs cartpole-swingup and cheetah-run; the other three are
# the task registry's, with the same settings.
dm_control/cartpole-swingup-v0: &dm_control
  <<: *default
  env_wrapper:
    - gymnasium.wrappers.FlattenObservation
    - gymnasium.wrappers.DtypeObservation: {dtype: float32}
dm_control/cheetah-run-v0: *dm_control
dm_control/walker-walk-v0: *dm_control
dm_control/reacher-easy-v0: *dm_control
dm_control/pendulum-swingup-v0: *dm_control
