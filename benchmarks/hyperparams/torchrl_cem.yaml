# pg_ext CEM through its TorchRL class; the same settings as sb3_cem.yaml. One sub-env per
# candidate (n_envs changes the speed, not the results: Swimmer ran 2293 steps/s with 16
# sub-envs, 1680 with 8, the same solution bit for bit).
algorithm: torchrl/CEM
default:
  n_envs: 16
  population_size: 16
  elite: 0.25
  init_std: 0.1
  extra_noise: 0.001
  extra_noise_decay: 0.00001
  normalize_observations: true
tasks: {}
