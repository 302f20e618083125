"""Env steps per second of population evaluation against the simulator's own limit.

    python -m benchmarks.throughput --task mujoco/HalfCheetah-v5

Prints, from one run (the machine is noisy, so only ratios within a run count):

- the limit: gymnasium ``env.step`` with pre-drawn random actions, one thread
  (``gym.make`` of the task, and our ``make_gym_env`` with its float32 cast);
- LSRS's population evaluation with a linear policy on one worker (one process, a pool of
  envs, one matmul per step) and on all cores (worker processes), and on a local Ray
  cluster when Ray is installed;
- the same for an MLP policy (2 x 64, tanh; one vmapped torch forward per step);
- sb3-contrib ARS ``learn`` with its LinearPolicy on the same task and number of envs.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def limit_steps_per_second(make_env, steps: int, seed: int = 0) -> float:
    """env.step with actions drawn before the clock starts (sampling costs a third of a step)."""
    env = make_env()
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def population(head, n_directions: int, seed: int = 0):
    from pg_ext.core.population import Candidate, Population

    candidates = [Candidate(i, s) for i in range(n_directions) for s in (1.0, -1.0)]
    base = head.flat_parameters() if hasattr(head, "flat_parameters") else np.zeros(head.n_params)
    return Population(base, 0.03, seed, candidates)


def evaluator_steps_per_second(evaluator, pop, repeats: int) -> float:
    """Median over repeats of steps/s of one population evaluation (first call warms up)."""
    seeds = np.arange(len(pop.candidates)).reshape(-1, 1)
    evaluator.evaluate(pop, 1, seeds)
    rates = []
    for r in range(repeats):
        start = time.perf_counter()
        result = evaluator.evaluate(pop, 1, seeds + 1000 * (r + 1))
        rates.append(result.timesteps / (time.perf_counter() - start))
    return float(np.median(rates))


def mlp_head(env):
    import torch

    from pg_ext.core.population import TorchPolicyHead

    torch.manual_seed(0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    module = torch.nn.Sequential(
        torch.nn.Linear(obs_dim, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh(),
        torch.nn.Linear(64, act_dim), torch.nn.Tanh(),
    )
    return TorchPolicyHead(module)


def sb3_contrib_ars_steps_per_second(task_id: str, n_envs: int, total_timesteps: int) -> float | None:
    try:
        from sb3_contrib import ARS
    except ImportError:
        return None
    from pg_ext.envs import make_vec_env

    env = make_vec_env(task_id, n_envs=n_envs, seed=0)
    model = ARS("LinearPolicy", env, n_delta=8, n_top=4, learning_rate=0.02, delta_std=0.03, seed=0, verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=total_timesteps)
    rate = model.num_timesteps / (time.perf_counter() - start)
    env.close()
    return rate


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="mujoco/HalfCheetah-v5")
    parser.add_argument("--n-envs", type=int, default=8, help="envs per worker (and sb3-contrib ARS's n_envs)")
    parser.add_argument("--directions", type=int, default=8, help="antithetic pairs per population")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--limit-steps", type=int, default=20000)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--no-ray", action="store_true")
    parser.add_argument("--no-mlp", action="store_true")
    args = parser.parse_args(argv)

    import gymnasium as gym
    import torch

    from pg_ext.core.population import InProcessEvaluator, ProcessPoolEvaluator, make_linear_head
    from pg_ext.envs import get_task, make_gym_env

    torch.set_num_threads(1)
    spec = get_task(args.task)
    rows: list[tuple[str, float | None]] = []
    limit = limit_steps_per_second(lambda: gym.make(spec.gym_id) if spec.source != "dmc" else make_gym_env(args.task),
                                   args.limit_steps)
    rows.append(("limit: gymnasium env.step, pre-drawn actions, 1 thread", limit))
    if spec.source != "dmc":
        rows.append(("  the same through make_gym_env (float32 cast)",
                     limit_steps_per_second(lambda: make_gym_env(args.task), args.limit_steps)))

    probe = make_gym_env(args.task)
    heads = {"linear": make_linear_head(probe.observation_space, probe.action_space)}
    if not args.no_mlp:
        heads["MLP 2x64"] = mlp_head(probe)
    one_worker: dict[str, float] = {}
    for name, head in heads.items():
        pop = population(head, args.directions)
        envs = [make_gym_env(args.task) for _ in range(args.n_envs)]
        rate = evaluator_steps_per_second(InProcessEvaluator(envs, head, args.task), pop, args.repeats)
        one_worker[name] = rate
        rows.append((f"LSRS evaluation, {name}, 1 worker x {args.n_envs} envs", rate))
        if args.workers > 1:
            with ProcessPoolEvaluator(args.task, head, n_workers=args.workers, envs_per_worker=args.n_envs) as pool:
                rows.append((f"LSRS evaluation, {name}, {args.workers} worker processes x {args.n_envs} envs",
                             evaluator_steps_per_second(pool, pop, args.repeats)))
        if not args.no_ray and name == "linear":
            try:
                from pg_ext.core.ray_backend import RayEvaluator

                with RayEvaluator(args.task, head, n_workers=args.workers, envs_per_worker=args.n_envs,
                                  ray_init_kwargs={"num_cpus": args.workers}) as ray_pool:
                    rows.append((f"LSRS evaluation, {name}, Ray, {args.workers} actors x {args.n_envs} envs",
                                 evaluator_steps_per_second(ray_pool, pop, args.repeats)))
            except ImportError:
                rows.append(("LSRS evaluation on Ray (not installed: pip install 'pg-ext[ray]')", None))

    budget = 2 * args.directions * spec.horizon * 3
    rows.append((f"sb3-contrib ARS learn, LinearPolicy, {args.n_envs} envs",
                 sb3_contrib_ars_steps_per_second(args.task, args.n_envs, budget)))
    rows.append(("sb3-contrib ARS learn, LinearPolicy, 1 env", sb3_contrib_ars_steps_per_second(args.task, 1, budget)))

    print(f"\nThroughput on {args.task} ({os.cpu_count()} cores; env steps per second, one run)\n")
    print("| what | steps/s | / limit |\n|---|---:|---:|")
    for name, rate in rows:
        shown = "n/a" if rate is None else f"{rate:,.0f}"
        ratio = "" if rate is None else f"{rate / limit:.2f}"
        print(f"| {name} | {shown} | {ratio} |")
    ars = dict(rows).get(f"sb3-contrib ARS learn, LinearPolicy, {args.n_envs} envs")
    if ars:
        print(f"\nLSRS linear, 1 worker / sb3-contrib ARS ({args.n_envs} envs): {one_worker['linear'] / ars:.2f}")
    multi = dict(rows).get(f"LSRS evaluation, linear, {args.workers} worker processes x {args.n_envs} envs")
    if multi:
        print(f"LSRS linear, {args.workers} workers / 1 worker: {multi / one_worker['linear']:.2f}")


if __name__ == "__main__":
    main()
