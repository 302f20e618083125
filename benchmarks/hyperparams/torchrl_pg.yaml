# pg_ext PGTrainer.from_env (optimal baseline, whole-trajectory returns), MLP TanhNormal actor.
algorithm: torchrl/PG
default:
  n_envs: 1
  hidden: [64, 64]
  frames_per_batch: 4000
  learning_rate: 0.001
  baseline: optimal
tasks:
  classic/Pendulum-v1: {frames_per_batch: 1600}
