"""Merge the run records of several results folders into one.

    python -m benchmarks.merge --into benchmarks/results/full /tmp/full-a /tmp/full-b
    python -m benchmarks.merge --replace --into benchmarks/results/full /tmp/rerun   # a rerun supersedes

A long suite can be split over processes, sessions or machines (``--tasks``/``--algos``
picking disjoint parts, each with its own ``--out``); this appends to ``<into>/runs.jsonl``
the finished (``status: ok``) records of the sources whose run key has no ok record there
yet (a failed record does not block its rerun), in the sources' order, and prints how many it
took and skipped. Failed records are never merged: a failed run is simply run again by the next
suite. Like a runner, it holds the folder's lock while it writes, and is refused while a runner
works on ``--into``.

``--replace``: a rerun of rows whose defaults changed. The sources' ok records take the place
of ``into``'s records with the same run key; those move, whole and with the rerun's
``superseded_at`` time, to ``<into>/runs.superseded.jsonl`` (nothing is deleted), so the
report reads only the rerun and the old figures stay on file.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .runner import (
    ResultsInUse,
    append_records,
    load_records,
    lock_results,
    rewrite_records,
    set_aside_torn,
)

SUPERSEDED = "runs.superseded.jsonl"


def merge(into: Path, sources: list[Path], replace: bool = False) -> tuple[int, int]:
    """Append the sources' new ok records to ``into/runs.jsonl``; return (merged, skipped).

    Holds ``into``'s lock (a runner writing there: :class:`ResultsInUse`), sets aside its torn
    lines as a runner does, and adds the records in one atomic rewrite: all or none. With
    ``replace``, the sources' keys first move ``into``'s records of those keys to
    :data:`SUPERSEDED` (see the module docstring)."""
    target = into / "runs.jsonl"
    for source in sources:  # before anything is locked or written
        if not (source / "runs.jsonl").exists():
            raise FileNotFoundError(f"no run records in {source} (looked for {source / 'runs.jsonl'})")
    with lock_results(into):
        set_aside_torn(target)
        if replace:
            _supersede(into, {r["key"] for source in sources for r in load_records(source / "runs.jsonl")
                              if r.get("status") == "ok"})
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


def _supersede(into: Path, keys: set[str]) -> None:
    """Move ``into``'s records whose key is in ``keys`` to :data:`SUPERSEDED` (kept first, then removed)."""
    target = into / "runs.jsonl"
    records = load_records(target) if target.exists() else []
    old = [r for r in records if r["key"] in keys]
    if not old:
        return
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    append_records(into / SUPERSEDED, [{**r, "superseded_at": stamp} for r in old])
    rewrite_records(target, [r for r in records if r["key"] not in keys])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--into", type=Path, required=True, help="the results folder to add to")
    parser.add_argument("sources", type=Path, nargs="+", help="results folders to take records from")
    parser.add_argument("--replace", action="store_true",
                        help=f"the sources' records supersede the folder's with the same run key (those move to {SUPERSEDED})")
    args = parser.parse_args(argv)
    try:
        merged, skipped = merge(args.into, args.sources, replace=args.replace)
    except (FileNotFoundError, ResultsInUse) as err:
        parser.error(str(err))
    print(f"merged {merged} records into {args.into / 'runs.jsonl'} ({skipped} skipped: already there or not ok)")


if __name__ == "__main__":
    main()
