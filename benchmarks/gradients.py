"""Gradient quality of the chapter's estimators: cosine to the true gradient and between estimates.

    python -m benchmarks.gradients                  # lqr/dean (~1 min) and Swimmer (~2-3 min on a free core)
    python -m benchmarks.gradients --skip-mujoco    # lqr/dean only
    python -m benchmarks.gradients --docs           # also refresh docs/gradients_lqr.png (the README's)

The measurements of arXiv 1811.02553 ("Are Deep Policy Gradient Algorithms Truly Policy
Gradient Algorithms?"), for the methods of ``pg_ext.diagnostics.METHODS`` at equal cost
(env steps per estimate), with a linear-Gaussian policy u = K x + sigma eps:

Part 1, ``lqr/dean``: K = 0.5 K* (K* the Riccati gain), sigma = 0.3, 100-step episodes;
the truth is the oracle's exact DEAN.exact_gradient(K, sigma); ``pg-value-exact`` (the
oracle's value v_k(x) as the baseline) is added beside the fitted ``pg-value``.

Part 2, MuJoCo (default ``mujoco/Swimmer-v5``): K from ``--ars-iterations`` iterations of
ARS V1-t (rl-zoo's Swimmer settings, 1000-step episodes; about two thirds of the way to
ARS's final return), then gradients of the ``--mujoco-horizon``-step return of
u = K x + sigma eps; the truth is the mean of ``--truth-repeats`` pg-optimal estimates of
``--truth-samples`` steps each, with its standard error.

Each part prints its table and writes ``<out-dir>/gradients_<part>.png`` (cosine vs env
steps, one line per method) and ``.json`` as it ends.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from pg_ext.diagnostics import (
    METHODS,
    ars_checkpoint,
    format_quality_table,
    gradient_quality,
    plot_gradient_quality,
    true_gradient,
)
from pg_ext.envs import DEAN

DOCS_FIGURE = Path(__file__).resolve().parent.parent / "docs" / "gradients_lqr.png"


def counts(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def save(quality, out_dir: Path, name: str, title: str, extra: dict) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / f"gradients_{name}.png"
    plot_gradient_quality(quality, png, title=title)
    t = quality.truth
    record = {
        "setting": quality.setting.__dict__, "theta": quality.theta.tolist(),
        "truth": {"grad": t.grad.tolist(), "se": t.se.tolist(), "exact": t.exact, "method": t.method,
                  "n_samples": t.n_samples, "relative_error": t.relative_error},
        "rows": [r.as_dict() for r in quality.rows], "skipped": quality.skipped, **extra,
    }
    (out_dir / f"gradients_{name}.json").write_text(json.dumps(record, indent=1))
    return png


def print_part(header: str, quality) -> None:
    print(header)
    if quality.skipped:
        print("  skipped (below the method's minimum cost): "
              + ", ".join(f"{m} at {n}" for m, n in quality.skipped))
    print(format_quality_table(quality))
    print()


# --------------------------------------------------------------------------- part 1: lqr/dean


def lqr_part(args) -> tuple[object, Path]:
    t0 = time.perf_counter()
    K = 0.5 * DEAN.optimal_gain()
    methods = [*list(METHODS), "pg-value-exact"]
    q = gradient_quality("lqr/dean", K, methods, sample_counts=counts(args.lqr_counts), repeats=args.lqr_repeats,
                         seed=args.seed, sigma=0.3)
    wall = time.perf_counter() - t0
    print_part(f"lqr/dean: K = 0.5 K*, sigma = 0.3, 100-step episodes, p = 9, {args.lqr_repeats} independent "
               f"estimates per cell; truth = exact gradient (|grad J| = {q.truth.norm:.1f}); "
               f"95% CIs, bias ± its noise level; {wall:.0f} s", q)
    png = save(q, Path(args.out_dir), "lqr", "lqr/dean: K = 0.5 K*, sigma = 0.3, 100-step episodes (truth: exact)",
               {"wall_s": wall})
    return q, png


# --------------------------------------------------------------------------- part 2: MuJoCo


def mujoco_part(args) -> tuple[object, Path]:
    task, horizon = args.mujoco_task, args.mujoco_horizon
    t0 = time.perf_counter()
    theta, log = ars_checkpoint(task, args.ars_iterations, seed=args.seed)
    ars_s, ars_return = time.perf_counter() - t0, log[-1]["return_mean"]
    t1 = time.perf_counter()
    truth = true_gradient(task, theta, n_samples=args.truth_samples, repeats=args.truth_repeats, seed=args.seed,
                          horizon=horizon, sigma=args.mujoco_sigma)
    truth_s = time.perf_counter() - t1
    t2 = time.perf_counter()
    q = gradient_quality(task, theta, sample_counts=counts(args.mujoco_counts), repeats=args.mujoco_repeats,
                         seed=args.seed, truth=truth, horizon=horizon, sigma=args.mujoco_sigma)
    est_s = time.perf_counter() - t2
    print_part(
        f"{task}: K after {args.ars_iterations} ARS iterations (1000-step return {ars_return:.0f}; {ars_s:.0f} s), "
        f"sigma = {args.mujoco_sigma}, {horizon}-step episodes, p = {theta.size}, {args.mujoco_repeats} estimates "
        f"per cell; truth = mean of {truth.repeats} pg-optimal estimates x {args.truth_samples} steps "
        f"(|grad J| = {truth.norm:.1f}, relative error {truth.relative_error:.2f}, so cosines to it are capped near "
        f"{truth.cosine_ceiling:.2f}; {truth_s:.0f} s); search steps: std {q.setting.search_std}; "
        f"estimates {est_s:.0f} s", q)
    name = task.split("/")[-1].lower().replace("-v5", "")
    png = save(q, Path(args.out_dir), name,
               f"{task} at an ARS checkpoint, sigma = {args.mujoco_sigma}, {horizon}-step episodes "
               f"(truth: {truth.n_samples:,}-step pg-optimal, rel. error {truth.relative_error:.2f})",
               {"ars_iterations": args.ars_iterations, "ars_return": ars_return, "wall_s": time.perf_counter() - t0})
    return q, png


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lqr-repeats", type=int, default=30)
    parser.add_argument("--lqr-counts", default="1800,3600,7200,14400,28800,57600",
                        help="env steps per estimate (comma-separated)")
    parser.add_argument("--skip-mujoco", action="store_true")
    parser.add_argument("--mujoco-task", default="mujoco/Swimmer-v5")
    parser.add_argument("--mujoco-horizon", type=int, default=100)
    parser.add_argument("--mujoco-sigma", type=float, default=0.3)
    parser.add_argument("--mujoco-repeats", type=int, default=6)
    parser.add_argument("--mujoco-counts", default="3200,12800", help="env steps per estimate (comma-separated)")
    parser.add_argument("--ars-iterations", type=int, default=40)
    parser.add_argument("--truth-samples", type=int, default=12800, help="env steps per estimate of the truth")
    parser.add_argument("--truth-repeats", type=int, default=16)
    parser.add_argument("--out-dir", default="results/gradients")
    parser.add_argument("--docs", action="store_true", help=f"copy the lqr/dean plot to {DOCS_FIGURE}")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    np.set_printoptions(precision=3, suppress=True)

    result = {}
    q, png = lqr_part(args)
    result["lqr"] = q
    print(f"wrote {png}")
    if args.docs:
        DOCS_FIGURE.parent.mkdir(exist_ok=True)
        shutil.copyfile(png, DOCS_FIGURE)
        print(f"copied to {DOCS_FIGURE}")
    if not args.skip_mujoco:
        print()
        q, png = mujoco_part(args)
        result["mujoco"] = q
        print(f"wrote {png}")
    return result


if __name__ == "__main__":
    main()
