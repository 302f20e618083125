"""Merge the run records of several results folders into one.

    python -m benchmarks.merge --into benchmarks/results/full /tmp/full-a /tmp/full-b

A long suite can be split over processes, sessions or machines (``--tasks``/``--algos``
picking disjoint parts, each with its own ``--out``); this appends to ``<into>/runs.jsonl``
the finished (``status: ok``) records of the sources whose run key has no ok record there
yet (a failed record does not block its rerun), in the sources' order, and prints how many it
took and skipped. Failed records are never merged: a failed run is simply run again by the next
suite. Like a runner, it holds the folder's lock while it writes, and is refused while a runner
works on ``--into``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .runner import ResultsInUse, append_records, load_records, lock_results, set_aside_torn


def merge(into: Path, sources: list[Path]) -> tuple[int, int]:
    """Append the sources' new ok records to ``into/runs.jsonl``; return (merged, skipped).

    Holds ``into``'s lock (a runner writing there: :class:`ResultsInUse`), sets aside its torn
    lines as a runner does, and adds the records in one atomic rewrite: all or none."""
    target = into / "runs.jsonl"
    for source in sources:  # before anything is locked or written
        if not (source / "runs.jsonl").exists():
            raise FileNotFoundError(f"no run records in {source} (looked for {source / 'runs.jsonl'})")
    with lock_results(into):
        set_aside_torn(target)
        have = {r["key"] for r in load_records(target) if r.get("status") == "ok"}  # a failed run may be replaced
        new, skipped = [], 0
        for source in sources:
            for record in load_records(source / "runs.jsonl"):
                if record.get("status") != "ok" or record["key"] in have:
                    skipped += 1
                    continue
                new.append(record)
                have.add(record["key"])
        if new:
            append_records(target, new)
    return len(new), skipped


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--into", type=Path, required=True, help="the results folder to add to")
    parser.add_argument("sources", type=Path, nargs="+", help="results folders to take records from")
    args = parser.parse_args(argv)
    try:
        merged, skipped = merge(args.into, args.sources)
    except (FileNotFoundError, ResultsInUse) as err:
        parser.error(str(err))
    print(f"merged {merged} records into {args.into / 'runs.jsonl'} ({skipped} skipped: already there or not ok)")


if __name__ == "__main__":
    main()
