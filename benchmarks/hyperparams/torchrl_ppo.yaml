# TorchRL PPO, the framework's own PPOTrainer.from_env with its defaults; an MLP actor
# (TanhNormal) and critic of two 64-unit layers, as TorchRL's PPO examples use.
algorithm: torchrl/PPO
default:
  frames_per_batch: 2048
  minibatch_size: 64
  learning_rate: 3.0e-4
  num_epochs: 10
  hidden: [64, 64]
tasks:
  classic/Pendulum-v1: {frames_per_batch: 1024, learning_rate: 1.0e-3}
