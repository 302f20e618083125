# pg_ext QVAC (separate fitted Q and V critics, advantage q - v, (8.13)-(8.18)) through its
# SB3 class. No zoo entry exists; ours.
algorithm: sb3/QVAC
default:
  policy: MlpPolicy
  # 4 envs: on 1000-step tasks n_steps = 1000 gives 4 episodes per update; with one,
  # a batch-estimated mean or optimal baseline equals the episode's return and the
  # gradient is zero (PG warns when that happens)
  n_envs: 4
  normalize: true
tasks: {}
