# TorchRL A2C, the framework's own A2CTrainer.from_env with its defaults; MLP actor
# (TanhNormal) and critic of two 64-unit layers.
algorithm: torchrl/A2C
default:
  frames_per_batch: 64
  learning_rate: 7.0e-4
  hidden: [64, 64]
tasks: {}
