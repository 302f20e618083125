# pg_ext PG (REINFORCE, (8.8)-(8.11)) through its SB3 class; the suite runs it once per
# baseline (none, mean, optimal, value). No zoo entry exists; ours.
algorithm: sb3/PG
default:
  policy: MlpPolicy
  n_envs: 1
  normalize: true
tasks: {}
