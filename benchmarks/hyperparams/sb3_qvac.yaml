# pg_ext QVAC (separate fitted Q and V critics, advantage q - v, (8.13)-(8.18)) through its
# SB3 class. No zoo entry exists; ours. Issue #4 (session 4) found settings that learn Pendulum
# with the chapter's one-step critics, q by (8.14) and v by (8.16) (test_qvac_learns_pendulum):
# an actor that takes 10 passes of 64-sample steps on PPO's clipped surrogate of (8.17) per
# rollout, at PPO's update sizes (zoo: Pendulum 4 x 1024 steps per update, MuJoCo 512 per env).
# The file keeps them and now fits the critics to TD(lambda) targets on every task (below).
# With one (8.17) step per rollout (the class defaults) QVAC did not learn Pendulum in
# 100k-1M steps: `python -m benchmarks.qvac_advantage
# --consistency 0 1 --epochs 30 100` measures why, for a fixed policy: q - v of two
# one-step-fitted MLP critics correlates 0.03-0.17 with the true advantage without the
# consistency penalty, 0.36-0.68 with consistency_coef 1 (ceiling 0.92).
# Both critics regress on TD(lambda) targets (critic_target: lambda, the class's gae_lambda 0.95)
# rather than the one-step targets of (8.14)/(8.16): issue #20's ablation (README "What made QVAC
# learn"; records in benchmarks/results/ablations/) found the one-step critics' q - v the weak part:
# with TD(lambda) targets the mean final return rose on each of the five full-suite tasks (on
# Swimmer within the seeds' spread), while on cartpole-swingup a consistency penalty (8.15)
# moved it far less, wider critics not at all, and the penalty beside TD(lambda) undid most of its gain.
algorithm: sb3/QVAC
default:
  policy: MlpPolicy
  n_envs: 4
  normalize: true
  rollout: steps
  n_steps: 512
  learning_rate: 3.0e-4
  critic_learning_rate: 1.0e-3
  n_critic_epochs: 10
  critic_batch_size: 64
  n_actor_epochs: 10
  actor_batch_size: 64
  clip_range: 0.2
  max_grad_norm: 0.5
  normalize_advantage: true
  critic_target: lambda
tasks:
  classic/Pendulum-v1: {gamma: 0.9, n_steps: 1024, learning_rate: 1.0e-3, normalize: false}
