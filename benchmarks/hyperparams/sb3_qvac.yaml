# pg_ext QVAC (separate fitted Q and V critics, advantage q - v, (8.13)-(8.18)) through its
# SB3 class. No zoo entry exists; ours. Large rollouts and long critic fits, because the
# advantage q - v is only as good as the critics. Neither these nor the class defaults
# (n_steps 200, 10 critic epochs) make QVAC learn Pendulum well in 100k-200k steps: with the
# defaults it stayed at a random policy's return; with these its deterministic return rose
# only a little above the untrained policy's (see the session notes of issue #4).
# `python -m benchmarks.qvac_advantage` shows the weak point: the advantage q - v of two
# separately fitted MLP critics correlates 0.06-0.16 with Pendulum's true advantage.
algorithm: sb3/QVAC
default:
  policy: MlpPolicy
  n_envs: 4
  n_steps: 1000
  n_critic_epochs: 20
  normalize_advantage: true
  consistency_coef: 1.0
  learning_rate: 3.0e-3
  normalize: true
tasks:
  classic/Pendulum-v1: {gamma: 0.9, policy_kwargs: {log_std_init: -1.0}}
