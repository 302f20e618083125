"""Does PG learn without saturating? Final return and the share of saturated mean actions (issue #20).

    python -m benchmarks.pg_saturation                     # SB3 PG-mean and PG-optimal, Swimmer and HalfCheetah
    python -m benchmarks.pg_saturation --algos "sb3/PG-mean[learning_rate=0.01]" sb3/PG-mean --seeds 0 1 2
    python -m benchmarks.pg_saturation --readme README.md  # <out-dir>/pg_saturation.md into the README (no run)

Each run trains one of the suite's SB3 PG rows (``benchmarks/hyperparams/sb3_pg.yaml``, ablation
ids allowed) for ``--steps`` env steps, then plays ``--episodes`` deterministic episodes and
records every mean action u = mu_theta(x) the policy outputs. A component of mu beyond the
action bounds is *saturated*: the env clips it, so the sampled actions around it mostly land on
the same clipped value and their log-likelihood ratios carry almost no information about the
return -- the gradient (8.8) stops pointing anywhere. With a learning rate too large for
Adam's step on an unbounded Gaussian mean, every baseline is driven there within a few dozen
updates (after 100k steps on Swimmer at lr 1e-2, 99.9% of the mean actions lay outside +-1).

Prints, per row and task, the learning rate and initial log std that ran, the mean final return
over seeds (with its standard error) and the mean saturated share, and writes
``<out-dir>/pg_saturation.json`` and the table as ``pg_saturation.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from multiprocessing import get_context
from pathlib import Path

import numpy as np

DEFAULT_ALGOS = ("sb3/PG-mean", "sb3/PG-optimal")
DEFAULT_TASKS = ("mujoco/Swimmer-v5", "mujoco/HalfCheetah-v5")
README_START = "<!-- pg-saturation:start (written by python -m benchmarks.pg_saturation --readme) -->"
README_END = "<!-- pg-saturation:end -->"


def saturated_share(means: np.ndarray, low: np.ndarray, high: np.ndarray) -> float:
    """The share of mean-action components outside [low, high] (where the env's clip makes them flat)."""
    return float(((means < low) | (means > high)).mean())


def train_and_probe(algorithm: str, task_id: str, seed: int, steps: int, episodes: int) -> dict:
    """Train ``algorithm`` on ``task_id`` for ``steps`` env steps; its deterministic return and saturated share."""
    import torch
    from stable_baselines3.common.vec_env import VecNormalize, sync_envs_normalization

    from benchmarks.algorithms import _sb3_class, sb3_setup
    from benchmarks.config import hyperparameters

    torch.set_num_threads(1)
    cls, fixed = _sb3_class(algorithm)
    hp = {**hyperparameters(algorithm, task_id), **fixed}
    env, eval_env, policy, kwargs = sb3_setup(task_id, hp, seed, seed + 10_000)
    if not hasattr(env.action_space, "low"):
        raise ValueError(f"{task_id}: pg_saturation probes Box actions (a Gaussian's mean); got {env.action_space}")
    model = cls(policy, env, seed=seed, verbose=0, device="cpu", **kwargs)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    train_seconds = time.perf_counter() - start
    if isinstance(env, VecNormalize):
        sync_envs_normalization(env, eval_env)
    low, high = eval_env.action_space.low, eval_env.action_space.high
    returns, means = [], []
    obs = eval_env.reset()
    total = 0.0
    while len(returns) < episodes:
        with torch.no_grad():
            mu = model.policy.mode(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        means.append(mu)
        obs, reward, done, _ = eval_env.step(np.clip(mu, low, high))
        total += float(reward[0])  # the evaluation env's rewards are not normalised
        if done[0]:
            returns.append(total)
            total = 0.0
    env.close()
    eval_env.close()
    return {"algorithm": algorithm, "task": task_id, "seed": seed, "steps": int(model.num_timesteps),
            "final_return": float(np.mean(returns)), "saturated": saturated_share(np.concatenate(means), low, high),
            "train_seconds": train_seconds, "config": hp,
            # what ran, whatever the class's defaults were that day
            "learning_rate": float(model.lr_schedule(1.0)), "log_std_init": float(model.policy.log_std_init)}


def summary_table(records: list[dict]) -> str:
    """One markdown row per (row, task): mean final return +- its standard error over seeds, mean saturated share."""
    lines = ["| row | task | learning rate | initial log std | seeds | final return | saturated mean actions |",
             "|---|---|---|---|---|---|---|"]
    cells: dict[tuple[str, str], list[dict]] = {}
    for record in records:
        cells.setdefault((record["algorithm"], record["task"]), []).append(record)
    for (algorithm, task), group in cells.items():
        finals = np.array([r["final_return"] for r in group])
        error = finals.std(ddof=1) / np.sqrt(len(finals)) if len(finals) > 1 else float("nan")
        share = np.mean([r["saturated"] for r in group])
        lines.append(f"| {algorithm} | {task} | {group[0]['learning_rate']:g} | {group[0]['log_std_init']:g} | "
                     f"{len(group)} | {finals.mean():.1f} +- {error:.1f} | {share:.1%} |")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.pg_saturation", description=__doc__.split("\n")[0])
    parser.add_argument("--algos", nargs="+", default=list(DEFAULT_ALGOS), help="SB3 PG rows (ablation ids allowed)")
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--steps", type=int, default=200_000, help="env steps of training (the full suite's budget)")
    parser.add_argument("--episodes", type=int, default=3, help="deterministic episodes probed after training")
    parser.add_argument("--workers", type=int, default=2, help="runs at once (one per core)")
    parser.add_argument("--out-dir", type=Path, default=Path("benchmarks/results/pg_saturation"))
    parser.add_argument("--readme", type=Path, metavar="README",
                        help="write <out-dir>/pg_saturation.md into this README's pg-saturation section (no run)")
    args = parser.parse_args(argv)
    if args.readme:
        from .report import write_into_readme

        table = (args.out_dir / "pg_saturation.md").read_text().rstrip("\n")
        write_into_readme(args.readme, table, f"python -m benchmarks.pg_saturation --out-dir {args.out_dir} "
                          f"--readme {args.readme}", start=README_START, end=README_END)
        print(f"wrote {args.out_dir / 'pg_saturation.md'} into {args.readme}")
        return []
    for algorithm in args.algos:
        if not algorithm.startswith("sb3/PG"):
            parser.error(f"--algos: {algorithm!r} is not an SB3 PG row (sb3/PG-none, -mean, -optimal, -value)")
    jobs = [(a, t, s, args.steps, args.episodes) for a in args.algos for t in args.tasks for s in args.seeds]
    if args.workers > 1:
        with get_context("spawn").Pool(args.workers) as pool:
            records = pool.starmap(train_and_probe, jobs, chunksize=1)
    else:
        records = [train_and_probe(*job) for job in jobs]
    args.out_dir.mkdir(parents=True, exist_ok=True)
    path = args.out_dir / "pg_saturation.json"
    command = sys.argv[1:] if argv is None else list(argv)
    path.write_text(json.dumps({"argv": command, "records": records}, indent=1))
    table = summary_table(records)
    (args.out_dir / "pg_saturation.md").write_text(table + "\n")
    print(table)
    print(f"wrote {path} and pg_saturation.md")
    return records


if __name__ == "__main__":
    main()
