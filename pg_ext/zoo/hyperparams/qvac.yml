# pg_ext.sb3.QVAC (separate fitted Q and V critics, advantage q - v, (8.13)-(8.18)) in
# rl-baselines3-zoo's format: one entry per gymnasium id, `default` for the others
# (python -m pg_ext.zoo train --algo qvac --env ID). Keywords are QVAC's; every one not set
# here takes QVAC's default (core's QVACConfig).
#
# Settings: benchmarks/hyperparams/sb3_qvac.yaml (no zoo entry exists for QVAC): both critics
# fitted to TD(lambda) targets (critic_target: lambda; issue #20's ablation found it lifts QVAC
# on every full-suite task over the one-step (8.14), (8.16)), and an actor that takes 10 passes
# of 64-sample steps on PPO's clipped surrogate of (8.17) per rollout, at PPO's update sizes. With one (8.17)
# step per rollout (the class defaults) QVAC did not learn Pendulum in 100k-1M steps (see
# that file and the README). Budgets: the benchmark's full suite (benchmarks/suites.py: 200k
# env steps for the gradient methods); tasks outside that suite say where theirs comes from.
# clip_range stays a number here (pg_ext.zoo does not turn it into a schedule).

default: &default
  n_envs: 4
  policy: MlpPolicy
  n_timesteps: 200000
  normalize: true
  rollout: steps
  n_steps: 512
  learning_rate: 0.0003
  critic_learning_rate: 0.001
  n_critic_epochs: 10
  critic_batch_size: 64
  n_actor_epochs: 10
  actor_batch_size: 64
  clip_range: 0.2
  max_grad_norm: 0.5
  normalize_advantage: true
  critic_target: lambda

# the benchmark's Pendulum entry; budget: 49,152 steps (12 updates of 4 x 1024), what the
# README's Pendulum command and tests/test_sb3_pg_qvac.py::test_qvac_learns_pendulum run
Pendulum-v1:
  <<: *default
  n_timesteps: 49152
  gamma: 0.9
  n_steps: 1024
  learning_rate: 0.001
  normalize: false

# not in the benchmark: its defaults and the full suite's budget, not tuned for CartPole
CartPole-v1: *default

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
