"""Tables and learning-curve plots from a suite's run records.

    python -m benchmarks.report                       # results/quick
    python -m benchmarks.report --results benchmarks/results/full --readme README.md

Per task: final return (IQM over seeds with a 95% stratified-bootstrap CI, from rliable),
the return at equal env steps (the last evaluation at or before the smallest budget on the
task), env steps to the task's reward threshold, wall time and env steps per second; a row
is one algorithm at one budget (a folder that holds an algorithm at several budgets on a task,
reused with another ``--budget``, gets a row for each and a note saying so). Across
tasks: the IQM of normalised final returns (each at its algorithm's own budget),
(score - random) / (best - random), where random is the random-action floor and best the
best mean final return on that task. Ours against the built-ins:
per task, the best of pg_ext's algorithms and the best of the frameworks' PPO/A2C at equal
env steps, and ours at their own budgets, with a verdict only where the 95% CIs do not
overlap. One PNG per task with every algorithm's mean curve and a shaded 95% bootstrap CI
of the mean across seeds.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from pg_ext.envs import get_task

from .runner import load_records
from .suites import BUILTINS, OURS_SB3, OURS_TORCHRL

BOOTSTRAP_REPS = 2000


def _iqm_with_ci(scores: np.ndarray) -> tuple[float, float, float]:
    """IQM of a (runs, tasks) score matrix and its 95% stratified-bootstrap CI (rliable)."""
    from rliable import library as rly
    from rliable import metrics

    # A fixed bootstrap seed, so the same records give the same table and the README does
    # not churn. rliable's random_state does not reach arch 7's resampling, which draws from
    # numpy's global generator: seed that, and restore it after.
    saved = np.random.get_state()
    np.random.seed(0)
    try:
        point, interval = rly.get_interval_estimates(
            {"x": scores}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=BOOTSTRAP_REPS
        )
    finally:
        np.random.set_state(saved)
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def steps_to_threshold(curve: list[list[float]], threshold: float | None) -> int | None:
    """The first evaluated step count whose return reaches the threshold, or None."""
    if threshold is None:
        return None
    for steps, ret in curve:
        if ret >= threshold:
            return int(steps)
    return None


def return_at(curve: list[list[float]], steps: int, slack: float = 0.05) -> float:
    """The return of the last evaluation at or before ``steps`` (with ``slack``: a run's last
    rollout may overshoot its budget a little), so algorithms compare at equal env steps."""
    limit = steps * (1 + slack)
    before = [ret for s, ret in curve if s <= limit]
    return float(before[-1]) if before else float(curve[0][1])


def group(records: list[dict[str, Any]]) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """task -> row label -> successful records (latest per seed); a row is one (algorithm, budget).

    A folder reused with another ``--budget`` holds one algorithm at two budgets on a task: one
    row would average a 3,200-step seed with a 20,000-step one. The label is the algorithm's
    name, with its budget added where the task has that algorithm at several (:func:`mixed_budgets`)."""
    out: dict[str, dict[tuple[str, Any], dict[int, dict]]] = defaultdict(lambda: defaultdict(dict))
    for rec in records:
        if rec.get("status") == "ok":
            out[rec["task"]][(rec["algorithm"], rec.get("budget"))][rec["seed"]] = rec
    grouped = {}
    for task, rows in out.items():
        several = {algo for algo, _ in rows if sum(a == algo for a, _ in rows) > 1}
        grouped[task] = {row_label(algo, budget, algo in several): [by_seed[s] for s in sorted(by_seed)]
                         for (algo, budget), by_seed in rows.items()}
    return grouped


def row_label(algorithm: str, budget: int | None, with_budget: bool) -> str:
    return f"{algorithm} (budget {budget:,})" if with_budget else algorithm


def mixed_budgets(records: list[dict[str, Any]]) -> dict[tuple[str, str], list[int]]:
    """(algorithm, task) -> its budgets, for those with successful runs at several budgets."""
    budgets: dict[tuple[str, str], set] = defaultdict(set)
    for rec in records:
        if rec.get("status") == "ok":
            budgets[(rec["algorithm"], rec["task"])].add(rec.get("budget"))
    return {pair: sorted(b) for pair, b in budgets.items() if len(b) > 1}


def _algorithm(recs: list[dict[str, Any]]) -> str:
    """The algorithm of a row's records (a row's label may carry its budget too)."""
    return recs[0]["algorithm"]


def failures(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    ok = {r["key"] for r in records if r.get("status") == "ok"}
    return [r for r in records if r.get("status") != "ok" and r["key"] not in ok]


def equal_steps(by_algo: dict[str, list[dict[str, Any]]]) -> int:
    """The env steps at which a task's algorithms are compared: the smallest budget any learning run had."""
    budgets = [r["budget"] for recs in by_algo.values() for r in recs if r["algorithm"] != "random"]
    return min(budgets) if budgets else 0


def _iqm(values: list[float]) -> float:
    """The IQM across seeds, without an interval (rliable's point estimate; no bootstrap)."""
    from rliable import metrics

    return float(metrics.aggregate_iqm(np.array([[v] for v in values])))


def _iqm_or_single(values: list[float]) -> tuple[float, float, float]:
    """IQM [95% CI] across seeds; one seed gives its value three times (no interval)."""
    scores = np.array([[v] for v in values])
    return _iqm_with_ci(scores) if len(values) > 1 else (float(scores[0, 0]),) * 3


def task_table(task: str, by_algo: dict[str, list[dict[str, Any]]]) -> str:
    spec = get_task(task)
    thr = spec.reward_threshold
    common = equal_steps(by_algo)
    lines = [
        f"### {task}" + (f" (threshold {thr:g})" if thr is not None else ""),
        "",
        f"| algorithm | seeds | final return, IQM [95% CI] | at {common:,} steps, IQM | steps to threshold | "
        "env steps | wall s | env steps/s |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    rows = []
    for algo, recs in by_algo.items():
        iqm, lo, hi = _iqm_or_single([r["final_return"] for r in recs])
        iqm_common = _iqm([return_at(r["curve"], common) for r in recs])
        reached = [steps_to_threshold(r["curve"], thr) for r in recs]
        if thr is None:
            thr_text = "n/a"
        elif all(s is None for s in reached):
            thr_text = "not reached"
        else:
            hits = [s for s in reached if s is not None]
            thr_text = f"{int(np.median(hits)):,} ({len(hits)}/{len(recs)})"
        rates = [r["steps_per_second"] for r in recs if r.get("steps_per_second")]
        rows.append((iqm, f"| {algo} | {len(recs)} | {iqm:.1f} [{lo:.1f}, {hi:.1f}] | {iqm_common:.1f} | {thr_text} | "
                          f"{int(np.mean([r['timesteps'] for r in recs])):,} | "
                          f"{np.mean([r['wall_seconds'] for r in recs]):.0f} | "
                          f"{(f'{np.mean(rates):,.0f}' if rates else 'n/a')} |"))
    lines += [row for _, row in sorted(rows, key=lambda x: -x[0])]
    return "\n".join(lines)


def normalised_scores(grouped) -> dict[str, np.ndarray]:
    """algorithm -> (seeds, tasks) normalised final returns, over the tasks every algorithm ran."""
    per_algo: dict[str, dict[str, list[float]]] = defaultdict(dict)
    for task, by_algo in grouped.items():
        # random actions do not learn: their rows at every budget make one floor
        floor_runs = [r["final_return"] for recs in by_algo.values() if _algorithm(recs) == "random" for r in recs]
        if not floor_runs:
            continue
        floor = float(np.mean(floor_runs))
        learned = {a: np.array([r["final_return"] for r in recs]) for a, recs in by_algo.items()
                   if _algorithm(recs) != "random"}
        if not learned:
            continue
        best = max(float(np.mean(v)) for v in learned.values())
        if best <= floor:  # nothing beat random actions here: no scale to normalise by
            continue
        scale = best - floor
        for algo, finals in learned.items():
            per_algo[algo][task] = list((finals - floor) / scale)
    out = {}
    for algo, by_task in per_algo.items():
        seeds = min(len(v) for v in by_task.values())
        out[algo] = np.array([by_task[t][:seeds] for t in sorted(by_task)]).T
    return out


def aggregate_table(grouped) -> str:
    scores = normalised_scores(grouped)
    if not scores:
        return ""
    lines = [
        ("### Across tasks (final return at each algorithm's own budget, normalised: 0 = random actions, "
         "1 = the best mean on the task; the first n seeds, n the fewest any task has)"),
        "",
        "| algorithm | tasks | IQM [95% CI] |",
        "|---|---:|---|",
    ]
    rows = []
    for algo, mat in scores.items():
        iqm, lo, hi = _iqm_with_ci(mat) if mat.shape[0] > 1 else (float(np.mean(mat)),) * 3
        rows.append((iqm, f"| {algo} | {mat.shape[1]} | {iqm:.2f} [{lo:.2f}, {hi:.2f}] |"))
    lines += [row for _, row in sorted(rows, key=lambda x: -x[0])]
    return "\n".join(lines)


OURS = OURS_SB3 + OURS_TORCHRL


def _best(by_algo, names, score) -> tuple[str, int, tuple[float, float, float]] | None:
    """The algorithm of ``names`` with the highest IQM of ``score(record)``: (name, seeds, (IQM, lo, hi)).

    Among those with 2+ seeds where any have them: a single seed has no interval to compare."""
    present = [label for algo in names for label, recs in by_algo.items() if recs and _algorithm(recs) == algo]
    several = [algo for algo in present if len(by_algo[algo]) > 1]
    if not present:
        return None
    # rank by the point estimate; bootstrap the interval of the winner only (each costs ~1 s)
    best = max(several or present, key=lambda algo: _iqm([score(r) for r in by_algo[algo]]))
    return best, len(by_algo[best]), _iqm_or_single([score(r) for r in by_algo[best]])


def _verdict(ours: tuple[float, float, float], theirs: tuple[float, float, float], seeds: tuple[int, int]) -> str:
    if min(seeds) < 2:
        return "one seed: no interval"
    if ours[1] > theirs[2]:
        return "ours ahead"
    if ours[2] < theirs[1]:
        return "built-in ahead"
    return "CIs overlap"


def comparison_table(grouped) -> str:
    """Per task: the best of ours and the best built-in at equal env steps, and ours at its own budget."""
    lines = ["### Ours against the built-ins (best of each side per task, of those with 2+ seeds where any have "
             "them; IQM [95% CI] (seeds))", "",
             "| task | steps | best built-in | best of ours | verdict at equal steps | best of ours at its budget |",
             "|---|---:|---|---|---|---|"]
    fmt = "{} {:.1f} [{:.1f}, {:.1f}] ({})".format
    for task in sorted(grouped):
        by_algo = grouped[task]
        common = equal_steps(by_algo)
        at_common = lambda r, common=common: return_at(r["curve"], common)  # noqa: E731
        theirs = _best(by_algo, BUILTINS, at_common)
        ours = _best(by_algo, OURS, at_common)
        if theirs is None or ours is None:
            continue
        final = _best(by_algo, OURS, lambda r: r["final_return"])
        budget = max(r["budget"] for r in by_algo[final[0]])
        lines.append(f"| {task} | {common:,} | {fmt(theirs[0], *theirs[2], theirs[1])} | "
                     f"{fmt(ours[0], *ours[2], ours[1])} | {_verdict(ours[2], theirs[2], (ours[1], theirs[1]))} | "
                     f"{fmt(final[0], *final[2], final[1])} at {budget:,} |")
    return "\n".join(lines) if len(lines) > 4 else ""


def plot_task(task: str, by_algo: dict[str, list[dict[str, Any]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    rng = np.random.default_rng(0)
    for algo, recs in sorted(by_algo.items()):
        end = max(r["curve"][-1][0] for r in recs) or 1
        grid = np.linspace(0, end, 50)
        curves = np.array([np.interp(grid, *np.array(r["curve"], dtype=float).T) for r in recs])
        mean = curves.mean(axis=0)
        style = {"linestyle": "--", "color": "grey"} if _algorithm(recs) == "random" else {}
        (line,) = ax.plot(grid, mean, label=algo, **style)
        if len(recs) > 1:
            boot = curves[rng.integers(0, len(recs), (500, len(recs)))].mean(axis=1)
            ax.fill_between(grid, *np.percentile(boot, [2.5, 97.5], axis=0), color=line.get_color(), alpha=0.15)
    threshold = get_task(task).reward_threshold
    if threshold is not None:
        ax.axhline(threshold, color="black", linewidth=0.8, linestyle=":", label="threshold")
    ax.set_xlabel("env steps")
    ax.set_ylabel("deterministic evaluation return")
    ax.set_title(task)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_name(task: str) -> str:
    return task.replace("/", "_") + ".png"


def build_report(results_dir: Path, plots: bool = True) -> str:
    """The report of ``results_dir/runs.jsonl`` (also written to ``report.md``); no records: FileNotFoundError."""
    records = load_records(results_dir / "runs.jsonl")
    if not records:
        raise FileNotFoundError(f"no run records in {results_dir / 'runs.jsonl'}")
    grouped = group(records)
    mixed = mixed_budgets(records)
    for (algo, task), budgets in sorted(mixed.items()):
        print(f"warning: {results_dir} holds {algo} on {task} at budgets {_budgets(budgets)}: one row per budget",
              file=sys.stderr)
    machine = next((r["versions"].get("machine") for r in records if r.get("versions")), "unknown")
    parts = [f"Results of {results_dir} ({len(records)} records; machine: {machine})", ""]
    for task in sorted(grouped):
        parts += [task_table(task, grouped[task]), ""]
        notes = [f"{algo} at budgets {_budgets(budgets)}" for (algo, t), budgets in sorted(mixed.items()) if t == task]
        if notes:
            parts += [f"Note: this folder holds {'; '.join(notes)}: one row per budget, none averaged across "
                      "budgets.", ""]
        if plots:
            plot_path = results_dir / "plots" / plot_name(task)
            plot_task(task, grouped[task], plot_path)
            parts += [f"![{task} learning curves]({plot_path.as_posix()})", ""]
    for table in (aggregate_table(grouped), comparison_table(grouped)):
        if table:
            parts += [table, ""]
    failed = failures(records)
    if failed:
        parts += ["### Runs that failed", ""]
        parts += [f"- {r['key']}: {r.get('error', 'unknown error')}" for r in failed]
        parts.append("")
    text = "\n".join(parts)
    (results_dir / "report.md").write_text(text + "\n")
    return text


def _budgets(budgets: list[int]) -> str:
    """2,000 and 20,000; 400, 2,000 and 20,000."""
    text = [f"{b:,}" for b in budgets]
    return ", ".join(text[:-1]) + " and " + text[-1]


README_START = "<!-- results:start (written by python -m benchmarks.report --readme) -->"
README_END = "<!-- results:end -->"


def write_into_readme(readme: Path, report: str, command: str, start: str = README_START,
                      end: str = README_END) -> None:
    """Replace the README's section between the markers ``start`` and ``end`` with ``report``."""
    text = readme.read_text()
    if start not in text or end not in text:
        raise ValueError(f"{readme} has no results markers ({start} ... {end})")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    # plot paths relative to the README, so they render on the repository page
    body = report.replace(str(Path(readme).parent.resolve()) + "/", "")
    readme.write_text(f"{head}{start}\n_Rebuilt by `{command}`._\n\n{body}\n{end}{tail}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.report", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=Path("results/quick"))
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--readme", type=Path, help="also write the report into this README's results section")
    args = parser.parse_args(argv)
    try:
        report = build_report(args.results, plots=not args.no_plots)
    except FileNotFoundError as err:  # before the README is touched: an empty report must not replace its tables
        parser.error(f"--results: {err}")
    print(report)
    if args.readme:
        write_into_readme(args.readme, report, f"python -m benchmarks.report --results {args.results}")


if __name__ == "__main__":
    main()
