"""The quick demo that ``python -m benchmarks`` runs until the full suite lands.

It trains our two search methods with a linear policy on ``lqr/dean``, where the exact
return of the learned gain is known, and prints their cost against the Riccati optimum:

    python -m benchmarks            # about half a minute on one core
    python -m benchmarks.demo --iterations 40
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pg_ext.core.population import InProcessEvaluator, make_linear_head
from pg_ext.core.searchers import CEMConfig, CEMSearcher, LSRSConfig, LSRSSearcher
from pg_ext.envs import DEAN, make_gym_env

TASK = "lqr/dean"


def searchers(seed: int) -> dict[str, object]:
    """The methods of the demo, with settings tuned by hand on lqr/dean (p = 9)."""
    return {
        "LSRS (ARS step, 16 dirs, top 8, CRN)": LSRSSearcher(
            np.zeros(9), 3,
            LSRSConfig(n_directions=16, n_top=8, noise_std=0.01, step_size=0.005,
                       normalize_observations=False, common_random_numbers=True),
            seed=seed,
        ),
        "CEM (elite 25%, pop 32, noisy)": CEMSearcher(
            np.zeros(9), 3,
            CEMConfig(population_size=32, init_std=0.03, elite=0.25, extra_noise=1e-5, extra_noise_decay=1e-7,
                      normalize_observations=False),
            seed=seed,
        ),
    }


def run(iterations: int, seed: int, n_envs: int = 8) -> list[dict[str, float | str]]:
    envs = [make_gym_env(TASK) for _ in range(n_envs)]
    head = make_linear_head(envs[0].observation_space, envs[0].action_space)
    evaluator = InProcessEvaluator(envs, head, TASK)
    optimal_cost = -DEAN.exact_return(DEAN.optimal_gain(), 0.0)
    rows = []
    for name, searcher in searchers(seed).items():
        start, steps = time.perf_counter(), 0
        for _ in range(iterations):
            population, seeds = searcher.ask()
            result = evaluator.evaluate(population, searcher.config.episodes_per_candidate, seeds,
                                        searcher.normalizer())
            searcher.tell(result)
            steps += result.timesteps
        theta = searcher.theta if isinstance(searcher, LSRSSearcher) else searcher.mean
        cost = -DEAN.exact_return(theta.reshape(3, 3), 0.0)
        rows.append({"method": name, "env steps": steps, "wall s": time.perf_counter() - start,
                     "exact cost": cost, "cost / optimal": cost / optimal_cost})
    rows.insert(0, {"method": "zero gain (start)", "env steps": 0, "wall s": 0.0,
                    "exact cost": -DEAN.exact_return(np.zeros((3, 3)), 0.0),
                    "cost / optimal": -DEAN.exact_return(np.zeros((3, 3)), 0.0) / optimal_cost})
    rows.append({"method": "Riccati gain (optimum)", "env steps": 0, "wall s": 0.0, "exact cost": optimal_cost,
                 "cost / optimal": 1.0})
    return rows


def format_table(rows: list[dict[str, float | str]]) -> str:
    header = "| method | env steps | wall s | exact cost | cost / optimal |\n|---|---:|---:|---:|---:|"
    lines = [
        f"| {r['method']} | {r['env steps']:,} | {r['wall s']:.1f} | {r['exact cost']:.3f} | {r['cost / optimal']:.3f} |"
        for r in rows
    ]
    return "\n".join([header, *lines])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=80)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(f"pg_ext demo: linear policies on {TASK}, {args.iterations} iterations, seed {args.seed}")
    print("(100-step episodes; cost is the exact expected cost of the final gain, deterministic policy)\n")
    print(format_table(run(args.iterations, args.seed)))


if __name__ == "__main__":
    main()
