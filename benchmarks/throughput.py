"""Env steps per second of population evaluation against the simulator's own limit.

    python -m benchmarks.throughput --task mujoco/HalfCheetah-v5

Prints, from one run (the machine is noisy, so only ratios within a run count; every rate is
measured ``--repeats`` times, the rows taken in turn, and its best round shown):

- the limit: gymnasium ``env.step`` with pre-drawn random actions, one thread
  (``gym.make`` of the task, and our ``make_gym_env`` with its float32 cast);
- LSRS's population evaluation with a linear policy on one worker (one process, a pool of
  envs, one matmul per step; in this process, stepping the envs as they are, and as one
  worker process, which steps them under gymnasium's bookkeeping wrappers), on all cores
  (worker processes), and on a local Ray cluster when Ray is installed; the workers'
  rate over as many times the limit (issue #24's figure);
- the same for an MLP policy (2 x 64, tanh; one vmapped torch forward per step);
- sb3-contrib ARS ``learn`` with its LinearPolicy on the same task and number of envs;
- where the worker processes' time goes: their CPU seconds over the populations' wall time
  (the rest is waiting for the slowest worker, or lost to the host), Linux only.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from collections.abc import Callable

import numpy as np

from .__main__ import _positive_int


def seconds_per_step(env, actions, seed: int = 0) -> float:
    """Wall seconds per ``env.step`` over ``actions`` (given, so nothing but stepping is timed), resetting at episode ends."""
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return (time.perf_counter() - start) / len(actions)


def limit_steps_per_second(make_env, steps: int, seed: int = 0) -> float:
    """env.step with actions drawn before the clock starts (sampling costs a third of a step)."""
    env = make_env()
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    rate = 1.0 / seconds_per_step(env, actions, seed)
    env.close()
    return rate


def _limit_in_a_process(task_id: str, steps: int, start, rates) -> None:
    import gymnasium as gym

    from pg_ext.envs import get_task, make_gym_env

    spec = get_task(task_id)
    env = gym.make(spec.gym_id) if spec.source != "dmc" else make_gym_env(task_id)
    start.wait()  # every process built its env: they step at the same time
    rates.put(limit_steps_per_second(lambda: env, steps))


def parallel_limit(task_id: str, steps: int, n_processes: int) -> float:
    """The limit on ``n_processes`` cores at once: that many processes stepping alone, their rates summed
    (what the cores deliver together, shared caches and clocks included); they start together."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    start, rates = ctx.Barrier(n_processes), ctx.Queue()
    procs = [ctx.Process(target=_limit_in_a_process, args=(task_id, steps, start, rates)) for _ in range(n_processes)]
    for proc in procs:
        proc.start()
    total = sum(rates.get(timeout=600) for _ in procs)
    for proc in procs:
        proc.join()
    return float(total)


def population(head, n_directions: int, seed: int = 0):
    from pg_ext.core.population import Candidate, Population

    candidates = [Candidate(i, s) for i in range(n_directions) for s in (1.0, -1.0)]
    base = head.flat_parameters() if hasattr(head, "flat_parameters") else np.zeros(head.n_params)
    return Population(base, 0.03, seed, candidates)


def evaluator_steps_per_second(evaluator, pop, repeats: int, warm_up: bool = True) -> float:
    """Median over repeats of steps/s of one population evaluation (with ``warm_up``, an untimed one first)."""
    seeds = np.arange(len(pop.candidates)).reshape(-1, 1)
    if warm_up:
        evaluator.evaluate(pop, 1, seeds)
    rates = []
    for r in range(repeats):
        start = time.perf_counter()
        result = evaluator.evaluate(pop, 1, seeds + 1000 * (r + 1))
        rates.append(result.timesteps / (time.perf_counter() - start))
    return float(np.median(rates))


def step_time_breakdown(task_id: str, head, pop, n_envs: int, replay_steps: int = 8000) -> dict[str, float]:
    """Microseconds per env step of one worker's loop (``evaluate_jobs`` on its own envs, wrappers
    peeled as a worker does), split into the simulator's ``step`` inside the loop and the loop's
    own work (batched policy, state sums, bookkeeping); and the same actions replayed on one env
    in a bare loop, and random actions there (the limit's controls): the policy's actions and
    stepping many envs in turn change what a MuJoCo step costs, apart from any overhead of ours.
    The timing wrapper's own cost (a call, two clock reads, a copy of the action) lands in "the
    loop's own work", so that part is an upper bound."""
    from pg_ext.core.evaluators import evaluate_jobs, stepping_view
    from pg_ext.core.jobs import make_jobs
    from pg_ext.envs import make_gym_env

    envs = [make_gym_env(task_id) for _ in range(n_envs)]
    inside, taken = [0.0], []
    for env in envs:
        inner = stepping_view(env).env
        step = inner.step

        def timed(action, step=step):
            start = time.perf_counter()
            out = step(action)
            inside[0] += time.perf_counter() - start
            taken.append(np.array(action))
            return out

        inner.step = timed
    n = len(pop.candidates)
    jobs = make_jobs(n, 1, np.arange(n).reshape(n, 1))
    start = time.perf_counter()
    results = evaluate_jobs(envs, head, pop.parameters(), jobs, None, 0.0, task_id, peel_wrappers=True)
    total = time.perf_counter() - start
    steps = sum(r.length for r in results)
    bare = stepping_view(make_gym_env(task_id)).env
    rng = np.random.default_rng(0)
    random_actions = rng.uniform(bare.action_space.low, bare.action_space.high,
                                 (replay_steps, *bare.action_space.shape))
    return {"loop": total / steps * 1e6, "env.step in the loop": inside[0] / steps * 1e6,
            "loop's own work": (total - inside[0]) / steps * 1e6,
            "the loop's actions replayed on one env": seconds_per_step(bare, taken[:replay_steps]) * 1e6,
            "random actions on one env": seconds_per_step(bare, random_actions) * 1e6}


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


def interleaved_rates(measures: dict[str, Callable[[], float | None]], rounds: int) -> dict[str, list[float]]:
    """Each measurement ``rounds`` times, in turn (round 1: all of them; round 2: all again; ...).

    This machine's speed drifts by tens of percent over minutes (a shared host), so a limit
    measured once at the start and a worker rate measured a minute later can differ by the
    drift alone; taken in turn, every row sees the same phases, and a ratio of two rows can use
    their best rounds (``max``: the rate with the least interference) or the rounds' own pairs."""
    rates: dict[str, list[float]] = {name: [] for name in measures}
    for _ in range(rounds):
        for name, measure in measures.items():
            rate = measure()
            if rate is not None:
                rates[name].append(rate)
    return rates


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (Linux's /proc/<pid>/stat; None elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            fields = stat.read().rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def worker_busy_shares(evaluator, pop, rounds: int) -> list[tuple[float, float]] | None:
    """Per population evaluated on ``evaluator``'s worker processes: (their CPU seconds over
    n_workers x the wall seconds, the least busy worker's CPU seconds over the busiest's).

    Each worker gets its fixed share of the jobs (``split_jobs``), so a population ends with its
    slowest worker: a busy share under 1 is the time the others waited (or lost to the host), and
    the second figure says how unequal the workers' work took. None where /proc is not readable."""
    seeds = np.arange(len(pop.candidates)).reshape(-1, 1)
    out = []
    for r in range(rounds):
        before = [process_cpu_seconds(pid) for pid in evaluator.worker_pids]
        start = time.perf_counter()
        evaluator.evaluate(pop, 1, seeds + 1000 * (r + 1))
        wall = time.perf_counter() - start
        after = [process_cpu_seconds(pid) for pid in evaluator.worker_pids]
        if None in before or None in after:
            return None
        busy = [b - a for a, b in zip(before, after)]
        out.append((sum(busy) / (len(busy) * wall), min(busy) / max(busy) if max(busy) > 0 else 1.0))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="mujoco/HalfCheetah-v5")
    parser.add_argument("--n-envs", type=int, default=8, help="envs per worker (and sb3-contrib ARS's n_envs)")
    parser.add_argument("--directions", type=int, default=8, help="antithetic pairs per population")
    parser.add_argument("--repeats", type=_positive_int, default=3, help="rounds: every rate is measured this many times, "
                        "the rows in turn, and its best round shown")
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
    make_plain = (lambda: gym.make(spec.gym_id)) if spec.source != "dmc" else (lambda: make_gym_env(args.task))
    limit_name = "limit: gymnasium env.step, pre-drawn actions, 1 thread"
    together_name = f"  {args.workers} processes at once, summed"
    measures: dict[str, Callable[[], float | None]] = {
        limit_name: lambda: limit_steps_per_second(make_plain, args.limit_steps)}
    if spec.source != "dmc":
        measures["  the same through make_gym_env (float32 cast)"] = (
            lambda: limit_steps_per_second(lambda: make_gym_env(args.task), args.limit_steps))
    if args.workers > 1:
        measures[together_name] = lambda: parallel_limit(args.task, args.limit_steps, args.workers)

    probe = make_gym_env(args.task)
    heads = {"linear": make_linear_head(probe.observation_space, probe.action_space)}
    if not args.no_mlp:
        heads["MLP 2x64"] = mlp_head(probe)
    multi_linear = None  # the linear policy's worker-process pool, whose workers' busy time is measured last
    with contextlib.ExitStack() as pools:
        for name, head in heads.items():
            pop = population(head, args.directions)
            envs = [make_gym_env(args.task) for _ in range(args.n_envs)]
            evaluators = {f"LSRS evaluation, {name}, 1 worker x {args.n_envs} envs": InProcessEvaluator(envs, head, args.task),
                          # a worker process steps its own envs under gymnasium's bookkeeping wrappers (stepping_view)
                          f"LSRS evaluation, {name}, 1 worker process x {args.n_envs} envs": pools.enter_context(
                              ProcessPoolEvaluator(args.task, head, n_workers=1, envs_per_worker=args.n_envs))}
            if args.workers > 1:
                evaluators[f"LSRS evaluation, {name}, {args.workers} worker processes x {args.n_envs} envs"] = (
                    pools.enter_context(ProcessPoolEvaluator(args.task, head, n_workers=args.workers,
                                                             envs_per_worker=args.n_envs)))
            if not args.no_ray and name == "linear":
                try:
                    from pg_ext.core.ray_backend import RayEvaluator

                    evaluators[f"LSRS evaluation, {name}, Ray, {args.workers} actors x {args.n_envs} envs"] = (
                        pools.enter_context(RayEvaluator(args.task, head, n_workers=args.workers,
                                                         envs_per_worker=args.n_envs,
                                                         ray_init_kwargs={"num_cpus": args.workers})))
                except ImportError:
                    measures["LSRS evaluation on Ray (not installed: pip install 'pg-ext[ray]')"] = lambda: None
            multi_linear = evaluators.get(f"LSRS evaluation, linear, {args.workers} worker processes x {args.n_envs} envs",
                                          multi_linear)
            for row, evaluator in evaluators.items():
                evaluator_steps_per_second(evaluator, pop, 1)  # its first, untimed, round: workers warm up
                measures[row] = lambda evaluator=evaluator, pop=pop: evaluator_steps_per_second(evaluator, pop, 1,
                                                                                               warm_up=False)
        rates = interleaved_rates(measures, args.repeats)
        shares = (None if multi_linear is None else
                  worker_busy_shares(multi_linear, population(heads["linear"], args.directions), args.repeats))

    breakdown = step_time_breakdown(args.task, heads["linear"], population(heads["linear"], args.directions),
                                    args.n_envs)
    budget = 2 * args.directions * spec.horizon * 3
    ars_name = f"sb3-contrib ARS learn, LinearPolicy, {args.n_envs} envs"
    for n_envs, row in ((args.n_envs, ars_name), (1, "sb3-contrib ARS learn, LinearPolicy, 1 env")):
        rate = sb3_contrib_ars_steps_per_second(args.task, n_envs, budget)
        rates[row] = [] if rate is None else [rate]

    best = {name: max(values) if values else None for name, values in rates.items()}
    limit = best[limit_name]
    print(f"\nThroughput on {args.task} ({os.cpu_count()} cores; env steps per second, the best of "
          f"{args.repeats} rounds taken in turn; sb3-contrib ARS once)\n")
    print("| what | steps/s | / limit | spread of the rounds |\n|---|---:|---:|---:|")
    for name, rate in best.items():
        shown = "n/a" if rate is None else f"{rate:,.0f}"
        ratio = "" if rate is None else f"{rate / limit:.2f}"
        values = rates[name]
        spread = f"{min(values) / max(values):.2f}-1.00" if len(values) > 1 else ""
        print(f"| {name} | {shown} | {ratio} | {spread} |")
    print(f"\nWhere one worker's time goes (linear, {args.n_envs} envs; microseconds per env step):\n")
    print("| part | us/step |\n|---|---:|")
    for name, us in breakdown.items():
        print(f"| {name} | {us:.1f} |")
    one_worker = best[f"LSRS evaluation, linear, 1 worker x {args.n_envs} envs"]
    if best.get(ars_name):
        print(f"\nLSRS linear, 1 worker / sb3-contrib ARS ({args.n_envs} envs): {one_worker / best[ars_name]:.2f}")
    multi_name = f"LSRS evaluation, linear, {args.workers} worker processes x {args.n_envs} envs"
    if best.get(multi_name):
        multi = best[multi_name]
        print(f"LSRS linear, {args.workers} workers / 1 worker: {multi / one_worker:.2f}")
        # issue #24's figure: the workers against as many cores each stepping the simulator alone,
        # best round against best round, and the median of the rounds' own ratios (taken minutes apart)
        per_round = [m / (args.workers * lim) for m, lim in zip(rates[multi_name], rates[limit_name])]
        print(f"LSRS linear, {args.workers} workers / ({args.workers} x limit): {multi / (args.workers * limit):.2f} "
              f"(best rounds; per round, median {np.median(per_round):.2f}); "
              f"/ ({args.workers} processes stepping at once): {multi / best[together_name]:.2f}")
    if shares:
        busy, balance = (np.array(v) for v in zip(*shares))
        print(f"{args.workers} worker processes, {len(shares)} populations: their CPU seconds / ({args.workers} x wall) "
              f"median {np.median(busy):.2f} ({busy.min():.2f}-{busy.max():.2f}); the least busy worker's CPU seconds "
              f"/ the busiest's median {np.median(balance):.2f} ({balance.min():.2f}-{balance.max():.2f}): with a "
              "fixed share of the jobs each, a population waits for its slowest worker")


if __name__ == "__main__":
    main()
