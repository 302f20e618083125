# pg_ext QVAC (separate fitted Q and V critics, advantage q - v, (8.13)-(8.18)) through its
# SB3 class. No zoo entry exists; ours. Large rollouts and long critic fits: the advantage
# q - v is only as good as the critics, and with n_steps 200 and 10 critic epochs (the class
# defaults) QVAC stayed at a random policy's return on Pendulum in 100k steps, while these
# settings reached about -700 by 80k (tests/test_sb3_pg_qvac.py::test_qvac_pendulum).
algorithm: sb3/QVAC
default:
  policy: MlpPolicy
  n_envs: 4
  n_steps: 1000
  n_critic_epochs: 50
  normalize_advantage: true
  consistency_coef: 1.0
  learning_rate: 3.0e-3
  normalize: true
tasks:
  classic/Pendulum-v1: {gamma: 0.9, policy_kwargs: {log_std_init: -1.0}}
