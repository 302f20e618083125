# SB3 PPO, the framework's own, at its reference's settings: every task rl-baselines3-zoo has an
# entry for takes it from the installed rl_zoo3's hyperparams/ppo.yml (benchmarks/zoo_settings.py:
# mujoco/<Name>-v5 reads <Name>-v4, classic/<id> reads <id>); each run record names its source.
# Missing keys are SB3's defaults, as in the zoo.
algorithm: sb3/PPO
zoo: ppo
default:
  policy: MlpPolicy
  n_envs: 1
  normalize: false
# Tasks the zoo has no entry for. dm-control: the zoo's MuJoCo pattern (VecNormalize of
# observations and rewards), the rest SB3's defaults. The LQR: SB3's defaults.
tasks:
  dmc/cartpole-swingup: {normalize: true}
  dmc/cheetah-run: {normalize: true}
  dmc/walker-walk: {normalize: true}
  dmc/reacher-easy: {normalize: true}
  dmc/pendulum-swingup: {normalize: true}
