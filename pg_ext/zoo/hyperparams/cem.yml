# pg_ext.sb3.CEM (the cross-entropy method, (8.7): the elite-fraction rule with a diagonal
# Gaussian and noisy-CEM extra variance) in rl-baselines3-zoo's format: one entry per
# gymnasium id, `default` for the others (python -m pg_ext.zoo train --algo cem --env ID).
# Keywords are CEM's; `n_envs` is the VecEnv pool the population is evaluated on (one
# process), `n_timesteps` the zoo's budget.
#
# Settings: benchmarks/hyperparams/sb3_cem.yaml, which has one set for every task (no zoo
# entry exists for CEM). Budgets: the benchmark's full suite (benchmarks/suites.py: 200k env
# steps x 10 for the SB3 random-search classes); tasks outside that suite say where theirs
# comes from. Observation normalisation is CEM's own (normalize_observations, saved with the
# policy), so no VecNormalize (`normalize`) is set.

default: &default
  n_envs: 8
  policy: LinearPolicy
  n_timesteps: 2000000
  population_size: 16
  elite: 0.25
  init_std: 0.1
  extra_noise: 0.001
  extra_noise_decay: 0.00001
  normalize_observations: true

# Pendulum is only in the quick suite: the budget is the full suite's rule
Pendulum-v1: *default

# not in the benchmark: the budget is LSRS's (rl-zoo's ars.yml CartPole-v1, 5e4), not tuned for CEM
CartPole-v1:
  <<: *default
  n_timesteps: 50000

HalfCheetah-v5: *default
Hopper-v5: *default
Swimmer-v5: *default
# not in the full suite: the budget is its rule for the search classes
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
