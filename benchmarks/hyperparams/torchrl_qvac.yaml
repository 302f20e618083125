# pg_ext QVACTrainer.from_env, MLP TanhNormal actor and MLP q and v critics.
algorithm: torchrl/QVAC
default:
  n_envs: 1
  hidden: [64, 64]
  frames_per_batch: 1000
  actor_learning_rate: 0.0003
  critic_learning_rate: 0.001
  critic_steps: 5
tasks: {}
