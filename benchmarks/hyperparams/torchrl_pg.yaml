# pg_ext PGTrainer.from_env (optimal baseline, whole-trajectory returns), MLP TanhNormal actor.
# 8 sub-envs in one TorchRL env (make_batched_env): 3.1x the frames/s of one env on Hopper
# (16k frames: 21.5 s of training against 67.2 s), the same 4000-frame batches.
algorithm: torchrl/PG
default:
  n_envs: 8
  hidden: [64, 64]
  frames_per_batch: 4000
  learning_rate: 0.001
  baseline: optimal
tasks:
  classic/Pendulum-v1: {frames_per_batch: 1600}
