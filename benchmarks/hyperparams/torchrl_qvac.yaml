# pg_ext QVACTrainer.from_env, MLP TanhNormal actor and MLP q and v critics.
# 8 sub-envs in one TorchRL env (make_batched_env): 2.7x the frames/s of one env on Hopper
# (8k frames: 12.0 s of training against 32.6 s), the same 1000-frame batches.
algorithm: torchrl/QVAC
default:
  n_envs: 8
  hidden: [64, 64]
  frames_per_batch: 1000
  actor_learning_rate: 0.0003
  critic_learning_rate: 0.001
  critic_steps: 5
tasks: {}
