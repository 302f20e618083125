"""What sb3-contrib's ARS counts as env steps with a multi-env VecEnv.

    python -m benchmarks.ars_steps

One ARS iteration with ``n_delta=2`` evaluates 4 candidates for one 1000-step episode
each on HalfCheetah: 4,000 env steps of useful rollouts. sb3-contrib evaluates each
candidate with ``evaluate_policy`` on the whole VecEnv, which steps every sub-env until
the one episode it counts has ended, so with ``n_envs`` sub-envs it takes (and counts)
``n_envs`` times as many steps for the same 4 episodes. pg_ext's LSRS gives each sub-env
its own candidate instead, so its count is the useful one whatever ``n_envs`` is.
"""

from __future__ import annotations


def main() -> None:
    from sb3_contrib import ARS

    from pg_ext.envs import make_vec_env
    from pg_ext.sb3 import LSRS

    print("| algorithm | n_envs | env steps counted for one iteration of 4 one-episode candidates |")
    print("|---|---:|---:|")
    for n_envs in (1, 8):
        env = make_vec_env("mujoco/HalfCheetah-v5", n_envs=n_envs, seed=0)
        model = ARS("LinearPolicy", env, n_delta=2, n_top=2, seed=0, verbose=0)
        model.learn(total_timesteps=1)
        print(f"| sb3-contrib ARS | {n_envs} | {model.num_timesteps:,} |")
        env.close()
    for n_envs in (1, 8):
        env = make_vec_env("mujoco/HalfCheetah-v5", n_envs=n_envs, seed=0)
        model = LSRS("LinearPolicy", env, n_directions=2, seed=0)
        model.learn(total_timesteps=1)
        print(f"| pg_ext LSRS | {n_envs} | {model.num_timesteps:,} |")
        env.close()


if __name__ == "__main__":
    main()
