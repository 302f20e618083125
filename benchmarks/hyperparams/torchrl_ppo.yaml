# TorchRL PPO, the framework's own PPOTrainer.from_env, configured as TorchRL's MuJoCo example does
# (pytorch/rl sota-implementations/ppo: config_mujoco.yaml, utils_mujoco.py, ppo_mujoco.py):
# observations through VecNorm (decay 0.99999, eps 1e-2) and clipped to [-10, 10]; tanh MLP actor
# (loc only, orthogonal init, a state-independent scale with lower bound 1e-8, TanhNormal without
# tanh on the loc) and critic (orthogonal init 0.01) of two 64-unit layers; 2048 frames a batch,
# 10 epochs of 64-frame minibatches, Adam 3e-4 (eps 1e-5) annealed linearly to 0 per update, GAE
# gamma 0.99 lambda 0.95, clip 0.2, critic coefficient 0.25, no entropy bonus, l2 critic loss,
# normalised advantages, no gradient clipping. Differences left: the example recomputes GAE at
# every epoch (the trainer once per batch) and uses two Adams of the same settings (one here:
# the same per-parameter update). The evaluation env reads the training statistics, frozen.
algorithm: torchrl/PPO
source: TorchRL's sota-implementations/ppo MuJoCo configuration
default:
  frames_per_batch: 2048
  minibatch_size: 64
  num_epochs: 10
  learning_rate: 3.0e-4
  adam_eps: 1.0e-5
  anneal_lr: true
  gamma: 0.99
  lmbda: 0.95
  clip_epsilon: 0.2
  critic_coeff: 0.25
  entropy_coeff: 0.0
  loss_critic_type: l2
  normalize_advantage: true
  clip_grad_norm: false
  hidden: [64, 64]
  scale_lb: 1.0e-8
  observation_norm: {decay: 0.99999, eps: 1.0e-2, clip: 10.0}
tasks: {}
