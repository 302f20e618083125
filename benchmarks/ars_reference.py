"""A plain numpy ARS V2-t, written from the paper, to check pg_ext's LSRS against.

    python -m benchmarks.ars_reference --seeds 0 1 2 --budget 3000000
    python -m benchmarks.ars_reference --seeds 0 --stats frozen   # pg_ext's convention
    python -m benchmarks.ars_reference --seeds 0 --sb3-contrib 1   # sb3-contrib's ARS, 1 env
    python -m benchmarks.ars_reference --table   # the saved runs beside pg_ext's LSRS records

Mania, Guy & Recht (2018), Algorithm 2 (V2-t) on one env, no pg_ext code on the path:
linear policy a = M (x - mu) / sigma from M = 0; each iteration N antithetic pairs
M +/- nu delta_k (delta_k ~ N(0, I)), one episode each; the b directions with the largest
max(r+, r-) give M += alpha / (b sigma_R) sum (r+ - r-) delta. Every training step counts.

Observation statistics, two ways (the only design choice the paper leaves open):
- ``online`` (the authors' code with one worker): each state is added to the running
  mean/std before it is normalised, so the statistics change within an episode;
- ``frozen``: the statistics of all states seen before the iteration, fixed during it,
  updated after it (what pg_ext's LSRS does, so results do not depend on worker count).
The std follows the authors' RunningStat: sample variance (n - 1), sqrt(mean^2) when
n = 1, plus 1e-8; with no state seen yet (frozen statistics in the first iteration) the
normalisation is the identity, as in pg_ext.

Evaluation (not counted): the deterministic policy M with the current statistics,
``--eval-episodes`` episodes, every ``--eval-every`` steps.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


README_START = "<!-- ars:start (written by python -m benchmarks.ars_reference --readme) -->"
README_END = "<!-- ars:end -->"


class RunningStat:
    """Welford's mean and sample variance, as in the ARS authors' filter."""

    def __init__(self, dim: int):
        self.n, self.mean, self.m2 = 0, np.zeros(dim), np.zeros(dim)

    def push(self, x: np.ndarray) -> None:
        self.n += 1
        delta = x - self.mean
        self.mean = self.mean + delta / self.n
        self.m2 = self.m2 + delta * (x - self.mean)

    def merge(self, other: RunningStat) -> None:
        if other.n == 0:
            return
        n = self.n + other.n
        delta = other.mean - self.mean
        self.m2 = self.m2 + other.m2 + delta**2 * self.n * other.n / n
        self.mean = self.mean + delta * other.n / n
        self.n = n

    def std(self) -> np.ndarray:
        if self.n == 0:  # nothing seen yet (frozen statistics, first iteration): the identity
            return np.ones_like(self.mean)
        var = self.m2 / (self.n - 1) if self.n > 1 else np.square(self.mean)
        return np.sqrt(var) + 1e-8


def rollout(env, weights, stat: RunningStat, seed: int, online: bool, record: RunningStat | None):
    """One episode of a = W (x - mu) / sigma; returns (return, steps)."""
    obs, _ = env.reset(seed=seed)
    total, steps, done = 0.0, 0, False
    mean, std = stat.mean, stat.std()
    while not done:
        x = np.asarray(obs, dtype=np.float64)
        if record is not None:
            record.push(x)
        if online:
            mean, std = stat.mean, stat.std()
        obs, reward, terminated, truncated, _ = env.step(weights @ ((x - mean) / std))
        total += float(reward)
        steps += 1
        done = terminated or truncated
    return total, steps


def train(task: str, seed: int, budget: int, directions: int, top: int, step_size: float, noise: float,
          stats: str, eval_every: int, eval_episodes: int) -> dict:
    import gymnasium as gym

    env, eval_env = gym.make(task), gym.make(task)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    rng = np.random.default_rng(seed)
    weights = np.zeros((act_dim, obs_dim))
    stat = RunningStat(obs_dim)
    online = stats == "online"
    steps, next_eval, curve, start = 0, 0, [], time.perf_counter()
    while True:
        if steps >= next_eval:
            returns = [rollout(eval_env, weights, stat, 10**6 + seed * 1000 + e, False, None)[0]
                       for e in range(eval_episodes)]
            curve.append((steps, float(np.mean(returns))))
            print(f"seed {seed} {stats}: {steps:>9,} steps  eval {curve[-1][1]:8.1f}", flush=True)
            next_eval += eval_every
        if steps >= budget:
            break
        deltas = rng.standard_normal((directions, act_dim, obs_dim))
        plus, minus = np.empty(directions), np.empty(directions)
        fresh = RunningStat(obs_dim)
        # online: states enter `stat` as they are seen; frozen: they wait in `fresh`
        record = stat if online else fresh
        for k in range(directions):
            for sign, out in ((1.0, plus), (-1.0, minus)):
                episode_seed = int(rng.integers(2**31 - 1))
                out[k], n = rollout(env, weights + sign * noise * deltas[k], stat, episode_seed, online, record)
                steps += n
        if not online:
            stat.merge(fresh)
        best = np.argsort(-np.maximum(plus, minus))[:top]
        sigma_r = np.concatenate([plus[best], minus[best]]).std()
        step = np.tensordot(plus[best] - minus[best], deltas[best], axes=1) / (top * (sigma_r + 1e-12))
        weights = weights + step_size * step
    return {"task": task, "seed": seed, "stats": stats, "budget": budget, "curve": curve,
            "best": max(r for _, r in curve), "final": curve[-1][1], "seconds": time.perf_counter() - start}


def train_sb3_contrib(task: str, seed: int, budget: int, directions: int, top: int, step_size: float, noise: float,
                      n_envs: int, eval_every: int, eval_episodes: int) -> dict:
    """sb3-contrib's ARS with the same settings and VecNormalize, for comparison.

    Its ``num_timesteps`` counts every step of every sub-env (see ``benchmarks.ars_steps``);
    the curve records that count, and ``steps / n_envs`` is what one-env ARS would count.
    """
    from sb3_contrib import ARS
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env(task, n_envs=n_envs, seed=seed), norm_reward=False)
    model = ARS("LinearPolicy", env, n_delta=directions, n_top=top, learning_rate=step_size, delta_std=noise,
                seed=seed, verbose=0)
    eval_env = VecNormalize(make_vec_env(task, n_envs=1, seed=10**6 + seed), training=False, norm_reward=False)
    curve, start = [], time.perf_counter()
    while True:
        eval_env.obs_rms = env.obs_rms.copy()
        mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=eval_episodes, deterministic=True)
        curve.append((model.num_timesteps, float(mean)))
        print(f"seed {seed} sb3-contrib ({n_envs} envs): {model.num_timesteps:>9,} steps counted  "
              f"eval {mean:8.1f}", flush=True)
        if model.num_timesteps >= budget:
            break
        model.learn(eval_every, reset_num_timesteps=False)
    return {"task": task, "seed": seed, "stats": f"sb3-contrib VecNormalize, {n_envs} envs", "budget": budget,
            "curve": curve, "best": max(r for _, r in curve), "final": curve[-1][1],
            "seconds": time.perf_counter() - start}


def _first_at(curve, level: float):
    return next((int(s) for s, r in curve if r >= level), None)


def comparison_table(reference_dir: str, pg_ext_runs: str, level: float = 3000.0) -> str:
    """One row per (implementation, seed): the saved reference runs beside pg_ext's sb3/LSRS
    HalfCheetah records; best and final evaluation, first evaluation >= ``level``."""
    from pathlib import Path

    rows = []
    for path in sorted(Path(reference_dir).glob("*.jsonl")):
        for line in path.read_text().splitlines():
            r = json.loads(line)
            what = r["stats"] if r["stats"].startswith("sb3-contrib") else f"numpy ARS, {r['stats']} stats"
            rows.append((what, r["seed"], r["curve"], r["final"]))
    for line in Path(pg_ext_runs).read_text().splitlines():
        r = json.loads(line)
        if r.get("algorithm") == "sb3/LSRS" and r.get("task") == "mujoco/HalfCheetah-v5" and r.get("status") == "ok":
            rows.append((f"pg_ext sb3/LSRS ({r['config']['n_envs']} envs, frozen stats)", r["seed"], r["curve"],
                         r["final_return"]))
    marks = (500_000, 1_000_000, 2_000_000, 3_000_000)
    out = ["| implementation | seed | " + " | ".join(f"at {m / 1e6:g}M" for m in marks)
           + f" | best evaluation | final evaluation | first evaluation >= {level:.0f} |",
           "|---|---:|" + "---:|" * (len(marks) + 3)]
    for what, seed, curve, final in sorted(rows, key=lambda x: (x[0], x[1])):
        hit = _first_at(curve, level)
        at = [_last_at(curve, m) for m in marks]
        out.append(f"| {what} | {seed} | " + " | ".join("-" if a is None else f"{a:.0f}" for a in at)
                   + f" | {max(r for _, r in curve):.0f} | {final:.0f} | "
                   f"{'not within ' + format(int(curve[-1][0]), ',') if hit is None else format(hit, ',')} |")
    return "\n".join(out)


def _last_at(curve, steps: int):
    """The last evaluation at or before ``steps``; None if the run stopped well before it."""
    if curve[-1][0] < 0.95 * steps:
        return None
    return [r for s, r in curve if s <= steps * 1.01][-1]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="HalfCheetah-v5", help="a gymnasium id")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--budget", type=int, default=3_000_000)
    parser.add_argument("--directions", type=int, default=32)
    parser.add_argument("--top", type=int, default=4)
    parser.add_argument("--step-size", type=float, default=0.02)
    parser.add_argument("--noise", type=float, default=0.03)
    parser.add_argument("--stats", choices=["online", "frozen"], default="online")
    parser.add_argument("--sb3-contrib", type=int, metavar="N_ENVS", default=0,
                        help="run sb3-contrib's ARS on this many envs instead of the numpy one")
    parser.add_argument("--eval-every", type=int, default=150_000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--out", default=None, help="append one JSON line per seed here")
    parser.add_argument("--table", action="store_true",
                        help="print the saved comparison (benchmarks/results/ars_reference beside pg_ext's full-suite "
                             "LSRS records) and exit")
    parser.add_argument("--readme", help="also write the table into this README, between its ARS markers")
    args = parser.parse_args(argv)
    if args.table or args.readme:
        table = comparison_table("benchmarks/results/ars_reference", "benchmarks/results/full/runs.jsonl")
        print(table)
        if args.readme:
            from pathlib import Path

            from .report import write_into_readme

            write_into_readme(Path(args.readme), table, "python -m benchmarks.ars_reference --readme README.md",
                              start=README_START, end=README_END)
        return
    rows = []
    for seed in args.seeds:
        if args.sb3_contrib:
            row = train_sb3_contrib(args.task, seed, args.budget, args.directions, args.top, args.step_size,
                                    args.noise, args.sb3_contrib, args.eval_every, args.eval_episodes)
        else:
            row = train(args.task, seed, args.budget, args.directions, args.top, args.step_size, args.noise,
                        args.stats, args.eval_every, args.eval_episodes)
        rows.append(row)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
    what = f"sb3-contrib ARS ({args.sb3_contrib} envs, steps as it counts them)" if args.sb3_contrib else \
        f"plain numpy ARS V2-t, stats {args.stats}"
    print(f"\n{what} on {args.task}, budget {args.budget:,}")
    print("| seed | best eval | final eval | first step >= 3000 | seconds |")
    print("|---:|---:|---:|---:|---:|")
    for row in rows:
        hit = next((s for s, r in row["curve"] if r >= 3000), None)
        print(f"| {row['seed']} | {row['best']:.0f} | {row['final']:.0f} | "
              f"{'-' if hit is None else f'{hit:,}'} | {row['seconds']:.0f} |")


if __name__ == "__main__":
    main()
