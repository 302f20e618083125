# pg_ext QVAC (separate fitted Q and V critics, advantage q - v, (8.13)-(8.18)) through its
# SB3 class. No zoo entry exists; ours.
algorithm: sb3/QVAC
default:
  policy: MlpPolicy
  n_envs: 1
  normalize: true
tasks: {}
