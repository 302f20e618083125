# pg_ext PGTrainer.from_env (optimal baseline, reward-to-go returns, learning rate 3e-3: PGConfig's
# defaults, as SB3 PG's), MLP TanhNormal actor whose scale starts at PGConfig's exp(log_std_init).
# (Until 2026-12-22 this file set learning_rate 0.001 and the actor's scale started at 1.)
# 8 sub-envs in one TorchRL env (make_batched_env): 3.1x the frames/s of one env on Hopper
# (16k frames: 21.5 s of training against 67.2 s, measured with 4000-frame batches).
# Every batch is whole episodes (issue #20): frames_per_batch = 8 envs x the task's horizon,
# 1000 steps for the MuJoCo and dm-control tasks (8000), 200 for Pendulum (1600); with
# reset_at_each_iter each env's row starts an episode, and PGTrainer.from_env refuses a
# frames_per_batch that is not a multiple of n_envs x the horizon. (4000 frames trained on
# the first 500 steps of each 1000-step episode only.) Where episodes end early (Hopper), the
# episode each env still has running when the batch ends is dropped from the update (PGTrainer).
algorithm: torchrl/PG
default:
  n_envs: 8
  hidden: [64, 64]
  frames_per_batch: 8000
  baseline: optimal
tasks:
  classic/Pendulum-v1: {frames_per_batch: 1600}
