# pg_ext.sb3.LSRS (least-squares random search with ARS's refinements) in rl-baselines3-zoo's
# format: one entry per gymnasium id, `default` for the others (python -m pg_ext.zoo train
# --algo lsrs --env ID). Keywords are LSRS's primary names (learning_rate is the step,
# benchmarks/hyperparams' step_size; LSRS also takes ARS's n_delta, delta_std,
# alive_bonus_offset, n_eval_episodes); `n_envs` is the VecEnv pool the population is
# evaluated on (one process), `n_timesteps` the zoo's budget.
#
# Settings: benchmarks/hyperparams/sb3_lsrs.yaml (which follows rl-zoo's ars.yml and the
# random-search paper's V2-t HalfCheetah settings). Budgets: the benchmark's full suite
# (benchmarks/suites.py: 200k env steps x 10 for the SB3 random-search classes, 3M for LSRS
# on HalfCheetah); tasks outside that suite say where theirs comes from. Observation
# normalisation is LSRS's own (normalize_observations, ARS V2's frozen statistics, saved
# with the policy), so no VecNormalize (`normalize`) is set.

default: &default
  n_envs: 8
  policy: LinearPolicy
  n_timesteps: 2000000
  n_directions: 8
  n_top: 4
  learning_rate: 0.02
  noise_std: 0.03
  normalize_observations: true

# the benchmark's Pendulum settings; Pendulum is only in the quick suite, so the
# budget is the full suite's rule for the search classes (rl-zoo's ARS entry also runs 2e6)
Pendulum-v1:
  <<: *default
  noise_std: 0.05

# the benchmark's defaults (no CartPole entry there); budget: rl-zoo's ars.yml CartPole-v1 (5e4)
CartPole-v1:
  <<: *default
  n_timesteps: 50000

HalfCheetah-v5:
  <<: *default
  n_timesteps: 3000000
  n_directions: 32
  n_top: 4
  learning_rate: 0.02
  noise_std: 0.03

Hopper-v5:
  <<: *default
  n_directions: 8
  n_top: 4
  learning_rate: 0.01
  noise_std: 0.025
  reward_offset: -1.0

# the benchmark's Walker2d settings (rl-zoo's ars.yml Walker2d-v4); Walker2d is not in the
# full suite: the budget is its rule for the search classes (rl-zoo's ARS entry runs 7.5e7)
Walker2d-v5:
  <<: *default
  n_directions: 40
  n_top: 30
  learning_rate: 0.03
  noise_std: 0.025
  reward_offset: -1.0

# ARS's published Humanoid settings (benchmarks/hyperparams/sb3_lsrs.yaml); not in the full suite:
# the budget is the default's
Humanoid-v5:
  <<: *default
  n_directions: 230
  n_top: 230
  learning_rate: 0.02
  noise_std: 0.0075
  reward_offset: -5.0

Swimmer-v5:
  <<: *default
  n_directions: 1
  n_top: 1
  learning_rate: 0.02
  noise_std: 0.01
  normalize_observations: false

# dm-control through Shimmy (registered by pg_ext.zoo when the id is named): observations are
# a dict of named parts, flattened in key order and cast to float32 as pg_ext.envs does for
# its dmc/ tasks. The benchmark runs dmc/cartpole-swingup and dmc/cheetah-run with the
# defaults in its full suite; the other three are the task registry's, with the same settings.
dm_control/cartpole-swingup-v0: &dm_control
  <<: *default
  env_wrapper:
    - gymnasium.wrappers.FlattenObservation
    - gymnasium.wrappers.DtypeObservation: {dtype: float32}
dm_control/cheetah-run-v0: *dm_control
dm_control/walker-walk-v0: *dm_control
dm_control/reacher-easy-v0: *dm_control
dm_control/pendulum-swingup-v0: *dm_control
