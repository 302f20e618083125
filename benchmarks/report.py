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
overlap, and rliable's probability of improvement; the same at equal learning seconds (each
run's steps mapped to seconds at its mean rate). Whether a task's ranking separates at all: the
leader's interval against random actions' and the last algorithm's. The chapter's methods
against their rivals (:data:`HEAD_TO_HEAD`: the optimal and fitted-value baselines against the mean
baseline, each QVAC against its framework's A2C): final returns side by side, the probability of
improvement, and on how many tasks the row's mean is ahead. One PNG per task, two panels (return against
env steps and against learning seconds, log axes), every algorithm's mean curve in its own
colour (its method) and line style (its framework) with a shaded 95% bootstrap CI of the mean
across seeds.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import zlib
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from pg_ext.envs import get_task

from .config import setting_text, split_variant
from .runner import load_records
from .suites import BUILTINS, OURS_SB3, OURS_TORCHRL

BOOTSTRAP_REPS = 2000


@contextlib.contextmanager
def _fixed_bootstrap_seed():
    """A fixed bootstrap seed, so the same records give the same table and the README does not
    churn. rliable's random_state does not reach arch 7's resampling, which draws from numpy's
    global generator: seed that, and restore it after."""
    saved = np.random.get_state()
    np.random.seed(0)
    try:
        yield
    finally:
        np.random.set_state(saved)


def _iqm_with_ci(scores: np.ndarray) -> tuple[float, float, float]:
    """IQM of a (runs, tasks) score matrix and its 95% stratified-bootstrap CI (rliable)."""
    from rliable import library as rly
    from rliable import metrics

    with _fixed_bootstrap_seed():
        point, interval = rly.get_interval_estimates(
            {"x": scores}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=BOOTSTRAP_REPS
        )
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def probability_of_improvement(ours: list[float], theirs: list[float]) -> tuple[float, float, float]:
    """P(X > Y) for a run X of ours and a run Y of theirs (rliable's, the Mann-Whitney U statistic
    over all pairs of seeds; ties count a half) and its 95% stratified-bootstrap CI."""
    from rliable import library as rly
    from rliable import metrics

    x, y = np.array([[v] for v in ours]), np.array([[v] for v in theirs])
    with _fixed_bootstrap_seed():
        point, interval = rly.get_interval_estimates(
            {"x": (x, y)}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=BOOTSTRAP_REPS
        )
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


def _is_ablation(recs: list[dict[str, Any]]) -> bool:
    """An ablation's row (``sb3/QVAC[critic_target=lambda]``): set beside its base in the ablation table, left
    out of the rankings across algorithms (it would set a task's best or last)."""
    return bool(split_variant(_algorithm(recs))[1])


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


def _table_head(title: str, *columns: str) -> list[str]:
    """A markdown table's first lines: ``### title``, a blank line, the header and its alignment row
    (a column written ``">name"`` is right-aligned, for numbers)."""
    names = [column.removeprefix(">") for column in columns]
    rule = ["---:" if column.startswith(">") else "---" for column in columns]
    return [f"### {title}", "", "| " + " | ".join(names) + " |", "|" + "|".join(rule) + "|"]


def task_table(task: str, by_algo: dict[str, list[dict[str, Any]]]) -> str:
    spec = get_task(task)
    thr = spec.reward_threshold
    common = equal_steps(by_algo)
    lines = _table_head(task + (f" (threshold {thr:g})" if thr is not None else ""),
                        "algorithm", ">seeds", "final return, IQM [95% CI]", f">at {common:,} steps, IQM",
                        ">steps to threshold", ">env steps", ">wall s", ">env steps/s")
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
                   if _algorithm(recs) != "random" and not _is_ablation(recs)}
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
    lines = _table_head(
        "Across tasks (final return at each algorithm's own budget, normalised: 0 = random actions, "
        "1 = the best mean on the task; the first n seeds, n the fewest any task has)",
        "algorithm", ">tasks", "IQM [95% CI]")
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


def _p_text(ours: list[float], theirs: list[float]) -> str:
    if min(len(ours), len(theirs)) < 2:
        return "n/a"
    p, lo, hi = probability_of_improvement(ours, theirs)
    return f"{p:.2f} [{lo:.2f}, {hi:.2f}]"


def comparison_table(grouped) -> str:
    """Per task: the best of ours and the best built-in at equal env steps (CI verdict and rliable's
    probability of improvement), and ours at its own budget."""
    lines = _table_head(
        "Ours against the built-ins at equal env steps (best of each side per task, of those with 2+ seeds "
        "where any have them; IQM [95% CI] (seeds); P(ours > built-in): the probability that a run of ours "
        "beats a run of theirs, [95% CI])",
        "task", ">steps", "best built-in", "best of ours", "verdict", "P(ours > built-in)",
        "best of ours at its budget")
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
        p = _p_text([at_common(r) for r in by_algo[ours[0]]], [at_common(r) for r in by_algo[theirs[0]]])
        lines.append(f"| {task} | {common:,} | {fmt(theirs[0], *theirs[2], theirs[1])} | "
                     f"{fmt(ours[0], *ours[2], ours[1])} | {_verdict(ours[2], theirs[2], (ours[1], theirs[1]))} | "
                     f"{p} | {fmt(final[0], *final[2], final[1])} at {budget:,} |")
    return "\n".join(lines) if len(lines) > 4 else ""


def ablation_table(grouped) -> str:
    """Per task, each ablation row (``sb3/QVAC[critic_target=lambda]``, :func:`benchmarks.config.split_variant`)
    against its base algorithm's row at the same budget: final return and at the task's equal steps, each
    IQM [95% CI] (seeds), and P(ablation > base) on the final return."""
    lines = _table_head(
        "Ablations against their base algorithm (same task and budget; IQM [95% CI] (seeds); "
        "P(ablation > base): the probability that a run of the ablation beats a run of the base, on the "
        "final return, [95% CI])",
        "task", "base", "changed", "base final", "ablation final", "P(ablation > base)", ">equal steps",
        "base there", "ablation there")
    fmt = "{:.1f} [{:.1f}, {:.1f}] ({})".format
    for task in sorted(grouped):
        by_algo = grouped[task]
        common = equal_steps(by_algo)
        for _, recs in sorted(by_algo.items()):
            base, changed = split_variant(_algorithm(recs))
            budget = recs[0]["budget"]
            bases = [r for rs in by_algo.values() for r in rs if r["algorithm"] == base and r["budget"] == budget]
            if not changed or not bases:
                continue
            settings = ", ".join(f"{name}={setting_text(value)}" for name, value in changed.items())
            finals = [[r["final_return"] for r in rows] for rows in (bases, recs)]
            at_common = [[return_at(r["curve"], common) for r in rows] for rows in (bases, recs)]
            cells = [fmt(*_iqm_or_single(values), len(values)) for values in (*finals, *at_common)]
            lines.append(f"| {task} | {base} | {settings} | {cells[0]} | {cells[1]} | "
                         f"{_p_text(finals[1], finals[0])} | {common:,} | {cells[2]} | {cells[3]} |")
    return "\n".join(lines) if len(lines) > 4 else ""


# The chapter's claims the suite puts to the test (issue #20), each a (row, against) pair: the
# optimal constant b_i (8.3.1, example 2) and the fitted state value against the batch mean
# baseline; the actor-critic with fitted Q and V critics (8.13-8.18) against each framework's A2C.
HEAD_TO_HEAD = [("sb3/PG-optimal", "sb3/PG-mean"), ("sb3/PG-value", "sb3/PG-mean"),
                ("sb3/QVAC", "sb3/A2C"), ("torchrl/QVAC", "torchrl/A2C")]


def head_to_head_table(grouped, pairs: list[tuple[str, str]] = HEAD_TO_HEAD) -> str:
    """Per pair of :data:`HEAD_TO_HEAD` and task holding both at one budget: each side's mean and IQM
    [95% CI] final return (seeds), P(row > against) on the final return, and per pair a count of the
    tasks where the row's mean final return is at least the other's (the figure issue #20 asks for)."""
    lines = _table_head(
        "The chapter's methods against their rivals (final return at the same budget; mean, IQM [95% CI] "
        "(seeds); P(row > against): the probability that a run of the row beats a run of the other, [95% CI])",
        "row", "against", "task", "row final", "against final", "P(row > against)")
    fmt = "{:.1f}, {:.1f} [{:.1f}, {:.1f}] ({})".format
    counts = []
    for row, against in pairs:
        wins = tasks = 0
        for task in sorted(grouped):
            mine, theirs = grouped[task].get(row), grouped[task].get(against)
            if not mine or not theirs or {r["budget"] for r in mine} != {r["budget"] for r in theirs}:
                continue
            finals = [[r["final_return"] for r in rows] for rows in (mine, theirs)]
            means = [float(np.mean(values)) for values in finals]
            cells = [fmt(mean, *_iqm_or_single(values), len(values)) for mean, values in zip(means, finals, strict=True)]
            lines.append(f"| {row} | {against} | {task} | {cells[0]} | {cells[1]} | {_p_text(*finals)} |")
            tasks += 1
            wins += int(means[0] >= means[1])
        if tasks:
            counts.append(f"{row} >= {against} (mean final return) on {wins} of {tasks} tasks")
    if len(lines) == 4:
        return ""
    return "\n".join([*lines, "", "; ".join(counts) + "."])


def separation(by_algo: dict[str, list[dict[str, Any]]]) -> dict[str, Any] | None:
    """Whether a task's table ranks anything: the leader's 95% CI (final return, IQM) against random
    actions' (every random row pooled) and the last learning row's, of those with 2+ seeds; and,
    for the reader, against the runner-up's.

    Returns ``{"leader", "runner-up", "last", "random"}`` as (name, (IQM, lo, hi)), ``"separated"``
    (the leader's lower bound above random's and the last's upper bounds) and ``"clear of the
    runner-up"``; None without random rows or two learning rows."""
    final = lambda r: r["final_return"]  # noqa: E731
    learning = [a for a, recs in by_algo.items()
                if _algorithm(recs) != "random" and not _is_ablation(recs) and len(recs) > 1]
    floor = [final(r) for recs in by_algo.values() if _algorithm(recs) == "random" for r in recs]
    if not floor or len(learning) < 2:
        return None
    ranked = sorted(learning, key=lambda a: _iqm([final(r) for r in by_algo[a]]))
    found = {role: (name, _iqm_or_single([final(r) for r in by_algo[name]]))
             for role, name in (("leader", ranked[-1]), ("runner-up", ranked[-2]), ("last", ranked[0]))}
    found["random"] = ("random", _iqm_or_single(floor))
    lo = found["leader"][1][1]
    found["separated"] = bool(lo > found["random"][1][2] and lo > found["last"][1][2])
    found["clear of the runner-up"] = bool(lo > found["runner-up"][1][2])
    return found


def separation_table(grouped) -> str:
    """Per task: does the leader's interval clear random's and the last's (:func:`separation`)?"""
    lines = _table_head(
        "Does the ranking separate? (final return at each algorithm's own budget, IQM [95% CI]; "
        "separated: the leader's interval is clear of random actions' and of the last learning "
        "algorithm's; the runner-up's beside it, for how far the top of the ranking is settled)",
        "task", "leader", "random actions", "last", "separated", "runner-up", "leader clear of it")
    fmt = "{} {:.1f} [{:.1f}, {:.1f}]".format
    yes = {True: "yes", False: "no"}.get
    for task in sorted(grouped):
        found = separation(grouped[task])
        if found is None:
            continue
        cells = [fmt(found[k][0], *found[k][1]) for k in ("leader", "random", "last")]
        lines.append(f"| {task} | {' | '.join(cells)} | {yes(found['separated'])} | "
                     f"{fmt(found['runner-up'][0], *found['runner-up'][1])} | {yes(found['clear of the runner-up'])} |")
    return "\n".join(lines) if len(lines) > 4 else ""


def train_seconds_per_step(record: dict[str, Any]) -> float | None:
    """A run's mean learning time per env step (its ``train_seconds`` over its ``timesteps``), or None."""
    seconds, steps = record.get("train_seconds"), record.get("timesteps")
    return seconds / steps if seconds and steps else None


def return_at_seconds(record: dict[str, Any], seconds: float) -> float:
    """The return of the last evaluation within ``seconds`` of learning, the run's steps mapped to
    seconds at its mean rate (the records keep one learning time per run, not one per evaluation)."""
    return return_at(record["curve"], int(seconds / train_seconds_per_step(record)))


def equal_seconds(by_algo: dict[str, list[dict[str, Any]]], reference: list[str] = BUILTINS) -> float | None:
    """The learning seconds at which a task's algorithms are compared: the shortest learning run of the
    ``reference`` algorithms (the frameworks' own), so the question is "in the time the quickest
    built-in run took, what does each reach?" (a min over every run would let the cheapest method's
    seconds-long runs set the time, before anything has learned); None without such a run. A
    folder holding a built-in at a second, smaller budget lets that row set the time."""
    times = [r["train_seconds"] for recs in by_algo.values() if _algorithm(recs) in reference for r in recs
             if train_seconds_per_step(r)]
    return min(times) if times else None


def wall_clock_table(grouped) -> str:
    """Per task: the best of ours and the best built-in at equal learning seconds (:func:`equal_seconds`)."""
    lines = _table_head(
        "Ours against the built-ins at equal learning time (each task at its shortest built-in run's "
        "learning seconds; each run's returns at its mean rate of learning seconds per env step, as "
        "recorded; evaluation excluded; runs that ended sooner are read at their end and marked \"(k of n) "
        "ended by N s\": they learned for less time; IQM [95% CI] (seeds))",
        "task", ">learning s", "best built-in", "best of ours", "verdict", "P(ours > built-in)")

    def cell(by_algo, best, seconds) -> str:
        name, seeds, (iqm, lo, hi) = best
        sooner = [r["train_seconds"] for r in by_algo[name] if r["train_seconds"] < seconds]
        ended = ""
        if sooner:
            which = "" if len(sooner) == len(by_algo[name]) else f"{len(sooner)} of {len(by_algo[name])} "
            ended = f"; {which}ended by {max(sooner):,.1f} s"
        return f"{name} {iqm:.1f} [{lo:.1f}, {hi:.1f}] ({seeds}{ended})"

    for task in sorted(grouped):
        by_algo = {algo: recs for algo, recs in grouped[task].items() if all(map(train_seconds_per_step, recs))}
        seconds = equal_seconds(by_algo)
        if seconds is None:
            continue
        at_seconds = lambda r, seconds=seconds: return_at_seconds(r, seconds)  # noqa: E731
        theirs = _best(by_algo, BUILTINS, at_seconds)
        ours = _best(by_algo, OURS, at_seconds)
        if theirs is None or ours is None:
            continue
        p = _p_text([at_seconds(r) for r in by_algo[ours[0]]], [at_seconds(r) for r in by_algo[theirs[0]]])
        lines.append(f"| {task} | {seconds:,.1f} | {cell(by_algo, theirs, seconds)} | {cell(by_algo, ours, seconds)} | "
                     f"{_verdict(ours[2], theirs[2], (ours[1], theirs[1]))} | {p} |")
    return "\n".join(lines) if len(lines) > 4 else ""


# one colour per method, one line style per framework, so no two algorithms share a look
METHOD_COLOURS = {"LSRS": "tab:blue", "CEM": "tab:orange", "PG-none": "tab:olive", "PG-mean": "tab:green",
                  "PG-optimal": "tab:red", "PG-value": "tab:purple", "PG": "tab:pink", "QVAC": "tab:brown",
                  "PPO": "tab:cyan", "A2C": "black"}
FRAMEWORK_STYLES = {"sb3": "-", "torchrl": "--"}


def curve_style(algorithm: str) -> dict[str, str]:
    """Matplotlib colour and line style of an algorithm's curve: colour by method, style by framework."""
    if algorithm == "random":
        return {"color": "grey", "linestyle": ":"}
    framework, _, method = algorithm.partition("/")
    colour = METHOD_COLOURS.get(method)
    if colour is None:  # a method the table does not know: a stable colour of its own from tab20
        import matplotlib

        colour = matplotlib.colormaps["tab20"](zlib.crc32(method.encode()) % 20)
    return {"color": colour, "linestyle": FRAMEWORK_STYLES.get(framework, "-.")}


def _curve_panel(ax, by_algo: dict[str, list[dict[str, Any]]], x_of, xlabel: str, rng) -> None:
    """Mean curve of each row against ``x_of(record, steps)`` on a log axis, with a 95% bootstrap band."""
    for algo, recs in sorted(by_algo.items()):
        xs = [x_of(r, np.array(r["curve"], dtype=float)[:, 0]) for r in recs]
        if any(x is None for x in xs):
            continue
        positive = [x[x > 0] for x in xs]
        if not all(len(x) for x in positive):
            continue
        grid = np.geomspace(min(x[0] for x in positive), max(x[-1] for x in positive), 60)
        curves = np.array([np.interp(grid, x, np.array(r["curve"], dtype=float)[:, 1]) for x, r in zip(xs, recs)])
        (line,) = ax.plot(grid, curves.mean(axis=0), label=algo, linewidth=1.4, **curve_style(_algorithm(recs)))
        if len(recs) > 1:
            boot = curves[rng.integers(0, len(recs), (500, len(recs)))].mean(axis=1)
            ax.fill_between(grid, *np.percentile(boot, [2.5, 97.5], axis=0), color=line.get_color(), alpha=0.12)
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)


def plot_task(task: str, by_algo: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """Two panels: the mean evaluation return against env steps and against learning seconds (log axes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_steps, by_seconds) = plt.subplots(1, 2, figsize=(11, 4.8), sharey=True)
    _curve_panel(by_steps, by_algo, lambda r, steps: steps, "env steps (log)", np.random.default_rng(0))

    def seconds(record, steps):
        rate = train_seconds_per_step(record)
        return None if rate is None else steps * rate

    _curve_panel(by_seconds, by_algo, seconds, "learning seconds (log; each run at its mean rate)",
                 np.random.default_rng(0))
    threshold = get_task(task).reward_threshold
    for ax in (by_steps, by_seconds):
        if threshold is not None:
            ax.axhline(threshold, color="black", linewidth=0.8, linestyle=":", label="threshold")
        ax.grid(alpha=0.3, which="both", linewidth=0.5)
    by_steps.set_ylabel("deterministic evaluation return")
    fig.suptitle(task)
    handles, labels = by_steps.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.05 + 0.035 * ((len(labels) - 1) // 6), 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_name(task: str) -> str:
    return task.replace("/", "_") + ".png"


def build_report(results_dir: Path, plots: bool = True, ablations_only: bool = False) -> str:
    """The report of ``results_dir/runs.jsonl`` (also written to ``report.md``); no records: FileNotFoundError.

    ``ablations_only``: a folder of ablations beside their base rows -- the per-task tables and the
    ablation table, not the rankings and comparisons across algorithms."""
    records = load_records(results_dir / "runs.jsonl")
    if not records:
        raise FileNotFoundError(f"no run records in {results_dir / 'runs.jsonl'}")
    grouped = group(records)
    mixed = mixed_budgets(records)
    for (algo, task), budgets in sorted(mixed.items()):
        print(f"warning: {results_dir} holds {algo} on {task} at budgets {_budgets(budgets)}: one row per budget",
              file=sys.stderr)
    machine = next((r["versions"].get("machine") for r in records if r.get("versions")), "unknown")
    parts = [f"Results of {results_dir} ({len(records)} records; machine: {machine})", "", how_made(records), ""]
    for task in sorted(grouped):
        parts += [task_table(task, grouped[task]), ""]
        notes = [f"{algo} at budgets {_budgets(budgets)}" for (algo, t), budgets in sorted(mixed.items()) if t == task]
        if notes:
            parts += [f"Note: this folder holds {'; '.join(notes)}: one row per budget, none averaged across "
                      "budgets.", ""]
        unsourced = unsourced_builtins(grouped[task])
        if unsourced:
            parts += [unsourced, ""]
        if plots:
            plot_path = results_dir / "plots" / plot_name(task)
            plot_task(task, grouped[task], plot_path)
            parts += [f"![{task} learning curves]({plot_path.as_posix()})", ""]
    tables = (ablation_table,) if ablations_only else (separation_table, aggregate_table, comparison_table,
                                                       wall_clock_table, head_to_head_table, ablation_table)
    for table in (make(grouped) for make in tables):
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


def unsourced_builtins(by_algo: dict[str, list[dict[str, Any]]]) -> str | None:
    """A note naming the built-in rows whose records name no ``settings_source``: they were made before
    the built-ins read their references' settings, so they ran the hand settings in their ``config``,
    and a reader should not take them for the reference's configuration."""
    counts = [(algo, sum(not r.get("settings_source") for r in recs), len(recs))
              for algo, recs in sorted(by_algo.items()) if split_variant(_algorithm(recs))[0] in BUILTINS]
    stale = [f"{algo} ({n} of {total})" for algo, n, total in counts if n]
    if not stale:
        return None
    return ("Settings: the records of " + ", ".join(stale) + " name no settings source: they were made before "
            "the built-ins read their references' settings and ran the settings in their `config`.")


def how_made(records: list[dict[str, Any]]) -> str:
    """One line on how the records were made: runs at once and the machine's load when each started
    (their steps/s and seconds depend on both); records from before that was recorded are counted apart."""
    made = [r["made_with"] for r in records if r.get("status") == "ok" and r.get("made_with")]
    unknown = sum(r.get("status") == "ok" for r in records) - len(made)
    parts = []
    at_once = defaultdict(list)
    for m in made:
        at_once[m.get("parallel_runs")].append(m.get("load_average_at_start"))
    for n, loads in sorted(at_once.items(), key=lambda kv: (kv[0] is None, kv[0] or 0)):
        loads = [v for v in loads if v is not None]
        load = f", 1-min load at start median {np.median(loads):.1f}" if loads else ""
        parts.append(f"{len(at_once[n])} with {'an unknown number of' if n is None else n} run(s) at once{load}")
    if unknown:
        parts.append(f"{unknown} made before the runner recorded it")
    return "How the records were made: " + "; ".join(parts) + "." + _processors(made)


def _processors(made: list[dict[str, Any]]) -> str:
    """The CPUs the records were made on, e.g. `` CPU: AMD EPYC (5 records); not recorded in 393.``
    (seconds compare only on the same CPU); "" where no record names one."""
    counts = Counter(m.get("processor") for m in made)
    named = [f"{name} ({n} record{'s' if n > 1 else ''})" for name, n in sorted(counts.items(), key=lambda kv: -kv[1])
             if name is not None]
    if not named:
        return ""
    missing = counts.get(None, 0)
    return " CPU: " + ", ".join(named) + (f"; not recorded in {missing}" if missing else "") + "."


def _budgets(budgets: list[int]) -> str:
    """2,000 and 20,000; 400, 2,000 and 20,000."""
    text = [f"{b:,}" for b in budgets]
    return ", ".join(text[:-1]) + " and " + text[-1]


README_START = "<!-- results:start (written by python -m benchmarks.report --readme) -->"
README_END = "<!-- results:end -->"
# the README's sections a report can be written into: the full suite's (the default) and the main job's
README_SECTIONS = {
    "results": (README_START, README_END),
    "quick": ("<!-- quick:start (written by python -m benchmarks.report --section quick --readme) -->",
              "<!-- quick:end -->"),
    "ablations": ("<!-- ablations:start (written by python -m benchmarks.report --section ablations --readme) -->",
                  "<!-- ablations:end -->"),
}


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
    parser.add_argument("--section", choices=sorted(README_SECTIONS), default="results",
                        help="which of the README's sections --readme writes: the full suite's (results, the "
                             "default), the main job's (quick) or the ablations' (ablations: their per-task and "
                             "ablation tables only)")
    args = parser.parse_args(argv)
    try:
        report = build_report(args.results, plots=not args.no_plots, ablations_only=args.section == "ablations")
    except FileNotFoundError as err:  # before the README is touched: an empty report must not replace its tables
        parser.error(f"--results: {err}")
    print(report)
    if args.readme:
        start, end = README_SECTIONS[args.section]
        section = "" if args.section == "results" else f" --section {args.section}"
        write_into_readme(args.readme, report, f"python -m benchmarks.report --results {args.results}{section}",
                          start, end)


if __name__ == "__main__":
    main()
