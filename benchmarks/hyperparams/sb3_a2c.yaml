# SB3 A2C, the framework's own. Defaults are SB3's; per-task values from rl-baselines3-zoo
# (hyperparams/a2c.yml) where it has them. The zoo has no MuJoCo or dm-control entry for
# A2C: those use its continuous-control pattern (normalize, 4 envs, gSDE off here).
algorithm: sb3/A2C
default:
  policy: MlpPolicy
  n_envs: 4
  normalize: true
tasks:
  classic/CartPole-v1:
    n_envs: 8
    normalize: false
    ent_coef: 0.0
  classic/Pendulum-v1:
    n_envs: 8
    ent_coef: 0.0
    max_grad_norm: 0.5
    n_steps: 8
    gae_lambda: 0.9
    vf_coef: 0.4
    gamma: 0.99
    use_rms_prop: true
    normalize_advantage: false
    learning_rate: 7.0e-4
    use_sde: true
    policy_kwargs: {log_std_init: -2, ortho_init: false}
