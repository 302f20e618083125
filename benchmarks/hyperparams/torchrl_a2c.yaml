# TorchRL A2C, the framework's own A2CTrainer, configured as TorchRL's MuJoCo example does
# (pytorch/rl sota-implementations/a2c: config_mujoco.yaml, utils_mujoco.py, a2c_mujoco.py):
# observations through VecNorm (its default decay 0.9999, eps 1e-4) and clipped to [-10, 10]; the
# same tanh MLP actor and critic as the PPO example's (two 64-unit layers, state-independent scale
# with its default floor 1e-4, where the PPO example sets 1e-8); 64 frames a batch, one update each,
# Adam 3e-4 (not annealed), GAE gamma 0.99 lambda 0.95 without averaging the advantages, critic
# coefficient 0.25, no entropy bonus, l2 critic loss, no gradient clipping. The evaluation env
# reads the training statistics, frozen.
algorithm: torchrl/A2C
source: TorchRL's sota-implementations/a2c MuJoCo configuration
default:
  frames_per_batch: 64
  learning_rate: 3.0e-4
  gamma: 0.99
  lmbda: 0.95
  critic_coeff: 0.25
  entropy_coeff: 0.0
  loss_critic_type: l2
  clip_grad_norm: false
  hidden: [64, 64]
  observation_norm: {decay: 0.9999, eps: 1.0e-4, clip: 10.0}
tasks: {}
