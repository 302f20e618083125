# pg_ext QVACTrainer.from_env, MLP TanhNormal actor and MLP q and v critics, with sb3_qvac.yaml's
# settings (issue #4), critic_target included: both critics regress on TD(lambda) targets
# (lmbda, the core's gae_lambda 0.95) rather than the one-step targets of (8.14)/(8.16), and
# PPO's update sizes -- per batch, 10 passes of 64-transition steps on the critics, then 10 on
# the clipped surrogate of (8.17) (clip 0.2) -- with 2048 frames per batch on MuJoCo (SB3: 4 envs
# x 512) and 4096 on Pendulum (test_qvac_trainer_with_clipped_minibatch_passes_learns_pendulum:
# -186 after 32,768 frames). 8 sub-envs in one TorchRL env (make_batched_env): 2.7x the
# frames/s of one env on Hopper. Records made before session 5 used one whole-batch (8.17)
# step per 1000-frame batch and 5 whole-batch critic steps; they were removed from
# benchmarks/results/full when these settings replaced them.
# critic_target lambda came in with issue #20's ablation (benchmarks/results/ablations/): on
# cartpole-swingup and Swimmer `torchrl/QVAC[loss_kwargs={critic_target: lambda}]` rose well
# above the one-step critics' records, as it did for sb3/QVAC; the full suite's torchrl/QVAC
# rows were rerun with it (the one-step records are in benchmarks/results/full/runs.superseded.jsonl).
algorithm: torchrl/QVAC
default:
  n_envs: 8
  hidden: [64, 64]
  frames_per_batch: 2048
  actor_learning_rate: 3.0e-4
  critic_learning_rate: 1.0e-3
  critic_steps: 10
  actor_steps: 10
  minibatch_size: 64
  clip_norm: 0.5
  loss_kwargs: {normalize_advantage: true, clip_epsilon: 0.2, consistency_coeff: 0.0, critic_target: lambda}
tasks:
  classic/Pendulum-v1: {n_envs: 4, frames_per_batch: 4096, actor_learning_rate: 1.0e-3, gamma: 0.9}
