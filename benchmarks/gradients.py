"""Gradient quality of the chapter's estimators: cosine to the true gradient and between estimates.

    python -m benchmarks.gradients                  # lqr/dean (~1 min) and Swimmer (~2-3 min on a free core)
    python -m benchmarks.gradients --skip-mujoco    # lqr/dean only
    python -m benchmarks.gradients --docs           # also refresh docs/gradients_lqr.png (the README's)
    python -m benchmarks.gradients --suite          # only part 3, the suite's batch size (~12 min)
    python -m benchmarks.gradients --suite --docs   # ... and refresh docs/gradients_suite.png
    python -m benchmarks.gradients --suite --suite-learning-rate 0.01 --suite-log-std-init 0
                                                    # PG's defaults before 2026-12-22 (the record kept as
                                                    # benchmarks/results/gradients/gradients_suite_lr0.01_logstd0.*)
    python -m benchmarks.gradients --out-dir benchmarks/results/gradients --suite-readme README.md
                                                    # its table into the README (from the .json, no run)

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

Part 3, ``--suite`` (issue #20): the baselines' signal fraction |E g|^2 / E|g|^2 at the
full suite's PG settings -- SB3 :class:`pg_ext.sb3.PG`, ``MlpPolicy``, 4 envs, VecNormalize,
1000-step episodes, so 4 trajectories per estimate -- on ``--suite-tasks`` at initialisation
and after ``--suite-train-steps`` steps of PG's own training (its defaults, or
``--suite-learning-rate`` and ``--suite-log-std-init``), parameters and
normalisation frozen; every baseline estimate on the same ``--suite-batches`` batches
(:mod:`pg_ext.diagnostics.signal`), with 95% jackknife intervals and the paired ratio to the
batch-mean baseline. Writes ``gradients_suite.png`` / ``.json``.

Each part prints its table and writes ``<out-dir>/gradients_<part>.png`` (cosine vs env
steps, one line per method) and ``.json`` as it ends.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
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
DOCS_SUITE_FIGURE = DOCS_FIGURE.with_name("gradients_suite.png")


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


# --------------------------------------------------------------------------- part 3: the suite's batch size


def frozen_batches(model, n_batches: int, learn_normalization: bool = False):
    """``n_batches`` rollouts of an SB3 PG model at its current parameters, as TrajectoryBatches.

    The VecEnv's normalisation statistics are frozen (``training=False``) so that every batch
    is drawn from the same policy; the model's optimizer is never stepped.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class _Nothing(BaseCallback):
        def _on_step(self) -> bool:
            return True

    env = model.get_env()
    env.training = learn_normalization
    callback = _Nothing()
    callback.init_callback(model)
    for _ in range(n_batches):
        model.collect_rollouts(env, callback, model.rollout_buffer, model.n_steps)
        yield model.rollout_batch()


def suite_cell(task: str, train_steps: int, n_batches: int, seed: int, decay: float, warmup: int,
               learning_rate: float | None = None, log_std_init: float | None = None) -> dict:
    """Signal rows of every baseline estimate for one task and checkpoint (see the module docstring).
    ``learning_rate`` and ``log_std_init`` (None: PG's defaults) set the policy's start and its training."""
    from stable_baselines3.common.vec_env import VecNormalize

    from pg_ext.core.configs import PG_DEFAULTS
    from pg_ext.core.score import make_log_prob_fn, policy_parameters
    from pg_ext.diagnostics.signal import estimator_rows, signal_rows
    from pg_ext.envs import make_vec_env
    from pg_ext.sb3 import PG

    from benchmarks.config import hyperparameters

    hp = hyperparameters("sb3/PG", task)
    env = make_vec_env(task, n_envs=int(hp.get("n_envs", 1)), seed=seed)
    if hp.get("normalize"):
        env = VecNormalize(env, norm_obs=True, norm_reward=hp["normalize"] != "obs")
    settings = {"learning_rate": PG_DEFAULTS.learning_rate if learning_rate is None else learning_rate,
                "log_std_init": PG_DEFAULTS.log_std_init if log_std_init is None else log_std_init}
    model = PG(hp.get("policy", "MlpPolicy"), env, seed=seed, device="cpu", learning_rate=settings["learning_rate"],
               policy_kwargs={"log_std_init": settings["log_std_init"]})
    t0 = time.perf_counter()
    if train_steps:
        model.learn(train_steps)
    model._setup_learn(10**9, None, reset_num_timesteps=False)
    # one rollout with the normalisation learning, so the untrained cell sees normalised observations too
    next(frozen_batches(model, 1, learn_normalization=True))
    estimates = estimator_rows(frozen_batches(model, n_batches), make_log_prob_fn(model.policy),
                               policy_parameters(model.policy), gamma=model.gamma,
                               state_discount=model.state_discount, history_decay=decay, warmup=warmup)
    # the jackknife leaves out blocks longer than the running histories' memory
    block = max(1, math.ceil(3 / (1 - decay))) if decay < 1 else (n_batches - warmup) // 3
    rows = signal_rows(estimates, block=block)
    env.close()
    return {"task": task, "train_steps": train_steps, "n_batches": n_batches - warmup,
            "trajectories_per_batch": env.num_envs, "baseline_decay": decay, "jackknife_block": block, "seed": seed,
            "default_baseline": PG_DEFAULTS.baseline, **settings, "wall_s": time.perf_counter() - t0,
            "rows": [dataclasses.asdict(r) for r in rows]}


def format_suite_cell(cell: dict) -> str:
    head = (f"{cell['task']} after {cell['train_steps']:,} training steps: {cell['n_batches']} batches of "
            f"{cell['trajectories_per_batch']} trajectories, decay {cell['baseline_decay']}, jackknife blocks of "
            f"{cell['jackknife_block']} "
            f"({cell['wall_s']:.0f} s)")
    lines = [head, f"  {'baseline (estimate)':26s} {'signal fraction':>22s} {'x mean (batch)':>16s}"]
    for r in cell["rows"]:
        ratio = "   n/a (no signal)" if r["ratio"] is None else f"{r['ratio']:6.2f} ± {r['ratio_ci']:.2f}"
        lines.append(f"  {r['estimator']:26s} {r['fraction']:10.4f} ± {r['fraction_ci']:.4f}      {ratio}")
    return "\n".join(lines)


SUITE_README_START = "<!-- gradients-suite:start (written by python -m benchmarks.gradients --suite-readme) -->"
SUITE_README_END = "<!-- gradients-suite:end -->"


def suite_table(cells: list[dict]) -> str:
    """The suite cells as one markdown table: a row per baseline estimate, a column per task and checkpoint,
    each cell the signal fraction ± its 95% half-width and, in brackets, the paired ratio to the batch mean's."""
    names = [r["estimator"] for r in cells[0]["rows"]]
    for cell in cells:
        if [r["estimator"] for r in cell["rows"]] != names:
            raise ValueError(f"the cells measured different estimators: {names} and "
                             f"{[r['estimator'] for r in cell['rows']]}")
    head = [f"{c['task'].split('/')[-1]}, {c['train_steps']:,} steps" for c in cells]
    lines = ["| baseline (estimate) | " + " | ".join(head) + " |", "|---|" + "---:|" * len(cells)]
    for i, row in enumerate(cells[0]["rows"]):
        values = []
        for cell in cells:
            r = cell["rows"][i]
            ratio = "n/a" if r["ratio"] is None else f"{r['ratio']:.2f} ± {r['ratio_ci']:.2f}"
            values.append(f"{r['fraction']:.4f} ± {r['fraction_ci']:.4f} ({ratio})")
        lines.append(f"| {row['estimator']} | " + " | ".join(values) + " |")
    return "\n".join(lines)


def plot_suite(cells: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(cells), figsize=(3.2 * len(cells), 3.6), sharey=True, squeeze=False)
    # one x axis per panel: the tasks' signal fractions differ by orders of magnitude
    for ax, cell in zip(axes[0], cells):
        names = [r["estimator"] for r in cell["rows"]]
        # the signal fraction itself (the ratios are undefined where the reference has none)
        value = [r["fraction"] for r in cell["rows"]]
        ci = [r["fraction_ci"] for r in cell["rows"]]
        ax.barh(range(len(names)), value, xerr=ci, color=[f"C{i}" for i in range(len(names))], capsize=3)
        ax.axvline(cell["rows"][0]["fraction"], color="k", lw=0.8, ls="--")
        ax.set_yticks(range(len(names)), names, fontsize=8)
        ax.set_title(f"{cell['task'].split('/')[-1]}\n{cell['train_steps']:,} steps", fontsize=9)
        ax.set_xlabel("signal fraction |E g|² / E|g|²", fontsize=8)
    axes[0][0].invert_yaxis()  # the first estimator on top (the y axis is shared: invert it once)
    fig.suptitle(f"PG baselines at the suite's batch size ({cells[0]['trajectories_per_batch']} trajectories), "
                 "95% block-jackknife intervals; dashed: mean (batch)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def suite_part(args) -> tuple[list[dict], Path]:
    cells = []
    for task in [t for t in args.suite_tasks.split(",") if t]:
        for steps in (0, args.suite_train_steps):
            cell = suite_cell(task, steps, args.suite_batches + args.suite_warmup, args.seed, args.suite_decay,
                              args.suite_warmup, args.suite_learning_rate, args.suite_log_std_init)
            print(format_suite_cell(cell), flush=True)
            cells.append(cell)
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "gradients_suite.json").write_text(json.dumps(cells, indent=1))
    png = out_dir / "gradients_suite.png"
    plot_suite(cells, png)
    return cells, png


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
    parser.add_argument("--suite", action="store_true", help="run part 3 only: the suite's batch size")
    parser.add_argument("--suite-tasks", default="mujoco/HalfCheetah-v5,mujoco/Swimmer-v5")
    parser.add_argument("--suite-train-steps", type=int, default=100_000, help="the mid-training checkpoint")
    parser.add_argument("--suite-batches", type=int, default=240, help="batches per cell (after the warm-up)")
    parser.add_argument("--suite-warmup", type=int, default=10, help="batches dropped first (running histories)")
    parser.add_argument("--suite-decay", type=float, default=None, help="the running baseline's decay "
                        "(default: PG's baseline_decay)")
    parser.add_argument("--suite-learning-rate", type=float, default=None,
                        help="PG's learning rate for the checkpoint's training (default: PG's)")
    parser.add_argument("--suite-log-std-init", type=float, default=None,
                        help="the Gaussian's initial log std (default: PG's); PG's defaults before 2026-12-22, "
                             "the record kept as gradients_suite_lr0.01_logstd0.*: "
                             "--suite-learning-rate 0.01 --suite-log-std-init 0")
    parser.add_argument("--suite-readme", metavar="README",
                        help="write the table of <out-dir>/gradients_suite.json into this README's "
                             "gradients-suite section (no run), then exit")
    parser.add_argument("--out-dir", default="results/gradients")
    parser.add_argument("--docs", action="store_true",
                        help=f"copy the lqr/dean plot to {DOCS_FIGURE} (with --suite: the suite's to {DOCS_SUITE_FIGURE})")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    np.set_printoptions(precision=3, suppress=True)

    result = {}
    if args.suite_readme:
        from .report import write_into_readme

        json_path = Path(args.out_dir) / "gradients_suite.json"
        write_into_readme(Path(args.suite_readme), suite_table(json.loads(json_path.read_text())),
                          f"python -m benchmarks.gradients --out-dir {args.out_dir} --suite-readme {args.suite_readme}",
                          start=SUITE_README_START, end=SUITE_README_END)
        print(f"wrote the table of {json_path} into {args.suite_readme}")
        return result
    if args.suite:
        if args.suite_decay is None:
            from pg_ext.core.configs import PG_DEFAULTS

            args.suite_decay = PG_DEFAULTS.baseline_decay
        result["suite"], png = suite_part(args)
        print(f"wrote {png}")
        if args.docs:
            shutil.copyfile(png, DOCS_SUITE_FIGURE)
            print(f"copied to {DOCS_SUITE_FIGURE}")
        return result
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
