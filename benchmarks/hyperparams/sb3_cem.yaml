# pg_ext CEM (cross-entropy method, (8.7)) through its SB3 class: the elite-fraction rule
# with a diagonal Gaussian and noisy-CEM extra variance. No zoo entry exists; ours.
algorithm: sb3/CEM
default:
  policy: LinearPolicy
  n_envs: 8  # the pool the population is evaluated on (one process)
  population_size: 16
  elite: 0.25
  init_std: 0.1
  extra_noise: 0.001
  extra_noise_decay: 0.00001
  normalize_observations: true
tasks: {}
