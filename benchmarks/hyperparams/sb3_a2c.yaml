# SB3 A2C, the framework's own, at its reference's settings: every task rl-baselines3-zoo has an
# entry for takes it from the installed rl_zoo3's hyperparams/a2c.yml (benchmarks/zoo_settings.py;
# the zoo's MuJoCo entries are normalize: true with SB3's defaults otherwise, one env); each run
# record names its source. Missing keys are SB3's defaults, as in the zoo.
algorithm: sb3/A2C
zoo: a2c
default:
  policy: MlpPolicy
  n_envs: 1
  normalize: false
# Tasks the zoo has no entry for. dm-control: the zoo's MuJoCo pattern (VecNormalize, one env,
# SB3's defaults). The LQR: SB3's defaults.
tasks:
  dmc/cartpole-swingup: {normalize: true}
  dmc/cheetah-run: {normalize: true}
  dmc/walker-walk: {normalize: true}
  dmc/reacher-easy: {normalize: true}
  dmc/pendulum-swingup: {normalize: true}
