# pg_ext CEM through its TorchRL class; the same settings as sb3_cem.yaml.
algorithm: torchrl/CEM
default:
  n_envs: 8
  population_size: 16
  elite: 0.25
  init_std: 0.1
  extra_noise: 0.001
  extra_noise_decay: 0.00001
  normalize_observations: true
tasks: {}
