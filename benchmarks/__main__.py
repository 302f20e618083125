"""``python -m benchmarks``: our algorithms beside SB3's and TorchRL's PPO and A2C.

    python -m benchmarks                              # the quick suite, then its table
    python -m benchmarks --suite full --out benchmarks/results/full
    python -m benchmarks --tasks mujoco/HalfCheetah-v5 --algos sb3/LSRS --seeds 3 --budget 3000000
    python -m benchmarks --list
    python -m benchmarks --suite full --backend ray --address auto   # one Ray task per run, over a cluster

Runs go to ``--out`` (default ``results/<suite>``) as they finish; started again, a
suite skips the runs already recorded there (a torn last line, from a kill mid-write, is
moved to ``runs.jsonl.torn`` and its run done again). One runner at a time per folder: a
second is refused, naming the first's pid. The report is printed at the end and can be
rebuilt at any time with ``python -m benchmarks.report --results <out>``.

``--backend ray`` (or ``--address``) spreads the runs over a Ray cluster, one task of one
CPU per run; each record comes back to this process, which writes it as the local runner
does (the same lock, resume and records). The nodes need pg-ext installed (``pip install
'pg-ext[ray,bench]'``); this ``benchmarks`` folder is shipped to them by Ray.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path


def _positive_int(text: str) -> int:
    """An argparse type: an integer >= 1 (0 seeds, workers or steps would silently run nothing)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1; got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1; got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    from .suites import SUITES

    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", choices=sorted(SUITES), default="quick")
    parser.add_argument("--tasks", nargs="+", help="task ids (default: the suite's)")
    parser.add_argument("--algos", nargs="+", help="algorithms (default: the suite's); see --list")
    parser.add_argument("--seeds", type=_positive_int, help="number of seeds (default: the suite's)")
    parser.add_argument("--budget", type=_positive_int, help="env steps per run, for every task and algorithm "
                        "(default: the suite's)")
    parser.add_argument("--workers", type=_positive_int, default=os.cpu_count() or 1,
                        help="parallel runs of the local backend (default: cores)")
    parser.add_argument("--backend", choices=("local", "ray"),
                        help="local: worker processes here (the default); ray: one Ray task per run, as many at "
                             "once as the cluster has CPUs (the default with --address)")
    parser.add_argument("--address", help="the Ray to run on: auto, host:port or ray://host:port (default: start "
                        "a local Ray, or attach to the one this machine runs)")
    parser.add_argument("--out", type=Path, help="results folder (default: results/<suite>)")
    parser.add_argument("--retry-errors", action="store_true", help="run again the runs recorded as failed")
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--list", action="store_true", help="list algorithms, tasks and suites, then exit")
    parser.add_argument("--dry-run", action="store_true",
                        help="print the runs not yet in the results folder (per task and algorithm), then exit")
    return parser


def parse_args(argv=None):
    from pg_ext.envs import get_task

    from .algorithms import get_runner
    from .config import canonical_variant

    from pg_ext.core.ray_backend import check_address

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.address is not None:
        if args.backend == "local":
            parser.error("--address: the address of a Ray cluster is for --backend ray")
        try:
            check_address(args.address)
        except ValueError as err:
            parser.error(f"--address: {err}")
        args.backend = "ray"
    args.backend = args.backend or "local"
    # unknown ids end here, as a usage error listing the known ones, before any run starts
    for flag, ids, lookup in (("--tasks", args.tasks, get_task), ("--algos", args.algos, get_runner)):
        if flag == "--algos" and ids:
            try:  # one spelling per ablation, so resuming finds its records
                args.algos = ids = [canonical_variant(name) for name in ids]
            except ValueError as err:
                parser.error(f"{flag}: {err}")
        for name in ids or []:
            try:
                lookup(name)
            except ValueError as err:
                parser.error(f"{flag}: {err}")
    return args


def estimated_seconds(spec, records: list[dict]) -> float | None:
    """A guess at a run's wall time from finished records: the mean of the same (algorithm,
    task, budget), else the algorithm's mean seconds per budgeted env step times the budget,
    else None. A record's ``wall_seconds`` is the whole run, training and evaluations (its
    ``train_seconds`` and ``eval_seconds`` are the parts). Records made under load make it an
    over-estimate for an idle machine."""
    ok = [r for r in records if r.get("status") == "ok" and r.get("wall_seconds") and r.get("budget")]

    def seconds(r: dict) -> float:
        return r["wall_seconds"]

    same = [seconds(r) for r in ok
            if (r["algorithm"], r["task"], r["budget"]) == (spec.algorithm, spec.task, spec.budget)]
    if same:
        return sum(same) / len(same)
    from .config import split_variant

    for algorithm in (spec.algorithm, split_variant(spec.algorithm)[0]):  # an ablation: else its base's rate
        per_step = [seconds(r) / r["budget"] for r in ok if r["algorithm"] == algorithm]
        if per_step:
            return sum(per_step) / len(per_step) * spec.budget
    return None


def pending_table(specs, out: Path) -> str:
    """The specs without a successful record in ``out/runs.jsonl``, counted per task and algorithm,
    with the hours they may take (:func:`estimated_seconds`, one worker)."""
    from collections import Counter

    from .runner import load_records

    records = load_records(out / "runs.jsonl")
    done = {r["key"] for r in records if r.get("status") == "ok"}
    todo = Counter()
    first = {}
    for s in specs:
        if s.key not in done:
            group = (s.task, s.algorithm, s.budget)
            todo[group] += 1
            first.setdefault(group, s)
    per_run = {group: estimated_seconds(spec, records) for group, spec in first.items()}  # alike within a group
    hours = {g: n * per_run[g] / 3600 for g, n in todo.items() if per_run[g] is not None}
    unknown = {g: n for g, n in todo.items() if per_run[g] is None}
    total = sum(hours.values())
    lines = [f"{sum(todo.values())} of {len(specs)} runs to go in {out}; estimated {total:.1f} hours of one worker "
             f"for the {sum(todo.values()) - sum(unknown.values())} with a record to go by", "",
             "| task | algorithm | budget | runs to go | estimated hours |", "|---|---|---:|---:|---:|"]
    lines += [f"| {t} | {a} | {b:,} | {n} | {'?' if (t, a, b) in unknown else f'{hours[(t, a, b)]:.2f}'} |"
              for (t, a, b), n in sorted(todo.items())]
    return "\n".join(lines)


def main(argv=None) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pg_ext.envs import list_tasks

    from .algorithms import known_algorithms
    from .report import build_report
    from .runner import ResultsInUse, run_suite
    from .suites import SUITES

    args = parse_args(argv)
    if args.list:
        print("algorithms:", ", ".join(known_algorithms()))
        print("tasks:", ", ".join(list_tasks()))
        for name, suite in SUITES.items():
            print(f"suite {name}: {len(suite.specs())} runs over {', '.join(suite.tasks)}")
        return
    suite = SUITES[args.suite]
    changes = {}
    if args.tasks:
        changes["tasks"] = list(args.tasks)
    if args.algos:
        changes["algorithms"] = list(args.algos)
    if args.seeds:
        changes["seeds"] = args.seeds
    if args.budget:  # exactly this many env steps for every run
        changes["budgets"] = {"*": args.budget}
        changes["algorithm_budgets"] = {}
        changes["run_budgets"] = {}
    suite = dataclasses.replace(suite, **changes)
    out = args.out or Path("results") / suite.name
    specs = suite.specs()
    where = (f"{args.workers} workers" if args.backend == "local"
             else f"on Ray ({args.address or 'a local Ray, or the one this machine runs'})")
    print(f"suite {suite.name}: {len(specs)} runs ({len(suite.algorithms)} algorithms x {len(suite.tasks)} tasks x "
          f"{suite.seeds} seeds), {where}, results in {out}")
    if args.dry_run:
        print(pending_table(specs, out))
        return
    start = time.perf_counter()
    try:
        run_suite(specs, out, args.workers, retry_errors=args.retry_errors, backend=args.backend,
                  address=args.address)
    except ResultsInUse as err:  # another runner there would run every run a second time
        build_parser().error(f"--out: {err}")
    except ImportError as err:  # --backend ray without Ray installed
        if args.backend != "ray":
            raise
        build_parser().error(f"--backend ray: {err}")
    print(f"\nsuite finished in {time.perf_counter() - start:.0f} s\n")
    print(build_report(out, plots=not args.no_plots))


if __name__ == "__main__":
    main()
