# SB3 PPO, the framework's own. Defaults are SB3's; per-task values come from
# rl-baselines3-zoo (hyperparams/ppo.yml, tuned on the v3 MuJoCo tasks and classic control).
# dm-control tasks have no zoo entry: they use the zoo's MuJoCo defaults (normalize: true).
algorithm: sb3/PPO
default:
  policy: MlpPolicy
  n_envs: 1
  normalize: false
tasks:
  classic/Pendulum-v1:
    n_envs: 4
    n_steps: 1024
    gae_lambda: 0.95
    gamma: 0.9
    n_epochs: 10
    learning_rate: 1.0e-3
    clip_range: 0.2
    use_sde: true
    sde_sample_freq: 4
  classic/CartPole-v1:
    n_envs: 8
    n_steps: 32
    batch_size: 256
    gae_lambda: 0.8
    gamma: 0.98
    n_epochs: 20
    learning_rate: 1.0e-3
    clip_range: 0.2
  mujoco/HalfCheetah-v5:
    normalize: true
    batch_size: 64
    n_steps: 512
    gamma: 0.98
    learning_rate: 2.0633e-05
    ent_coef: 0.000401762
    clip_range: 0.1
    n_epochs: 20
    gae_lambda: 0.92
    max_grad_norm: 0.8
    vf_coef: 0.58096
    policy_kwargs: {log_std_init: -2, ortho_init: false, activation_fn: relu, net_arch: {pi: [256, 256], vf: [256, 256]}}
  mujoco/Hopper-v5:
    normalize: true
    batch_size: 32
    n_steps: 512
    gamma: 0.999
    learning_rate: 9.80828e-05
    ent_coef: 0.00229519
    clip_range: 0.2
    n_epochs: 5
    gae_lambda: 0.99
    max_grad_norm: 0.7
    vf_coef: 0.835671
    policy_kwargs: {log_std_init: -2, ortho_init: false, activation_fn: relu, net_arch: {pi: [256, 256], vf: [256, 256]}}
  mujoco/Walker2d-v5:
    normalize: true
    batch_size: 32
    n_steps: 512
    gamma: 0.99
    learning_rate: 5.05041e-05
    ent_coef: 0.000585045
    clip_range: 0.1
    n_epochs: 20
    gae_lambda: 0.95
    max_grad_norm: 1
    vf_coef: 0.871923
  mujoco/Swimmer-v5:
    normalize: true
    gamma: 0.9999
  dmc/cartpole-swingup: {normalize: true}
  dmc/cheetah-run: {normalize: true}
  dmc/walker-walk: {normalize: true}
  dmc/reacher-easy: {normalize: true}
  dmc/pendulum-swingup: {normalize: true}
