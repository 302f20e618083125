"""The suite runner: algorithms x tasks x seeds, in worker processes, resumable.

Each finished run is appended at once to ``<out>/runs.jsonl`` (one JSON object a line:
config, versions, seed, curve, wall time, steps/s). A suite started again with the same
``--out`` skips the runs already there, so an interrupted suite resumes where it stopped.
"""

from __future__ import annotations

import json
import os
import platform
import time
import traceback
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable

from .algorithms import EvalSchedule, get_runner


@dataclass(frozen=True)
class RunSpec:
    """One training run of the suite."""

    algorithm: str
    task: str
    seed: int
    budget: int
    schedule: EvalSchedule

    @property
    def key(self) -> str:
        return f"{self.algorithm}|{self.task}|{self.seed}|{self.budget}"


def versions() -> dict[str, str]:
    """Versions of the packages a result depends on."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "machine": f"{platform.machine()}, {os.cpu_count()} cores"}
    for dist in ("pg-ext", "torch", "stable-baselines3", "sb3-contrib", "torchrl", "gymnasium", "mujoco",
                 "dm-control", "numpy"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            pass
    return out


def execute(spec: RunSpec) -> dict[str, Any]:
    """Run one spec in this process and return its record (errors are recorded, not raised)."""
    import torch

    os.environ.setdefault("MUJOCO_GL", "egl")
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    record: dict[str, Any] = {
        "key": spec.key, "algorithm": spec.algorithm, "task": spec.task, "seed": spec.seed,
        "budget": spec.budget, "schedule": asdict(spec.schedule), "versions": versions(),
    }
    start = time.perf_counter()
    try:
        outcome = get_runner(spec.algorithm)(spec.algorithm, spec.task, spec.seed, spec.budget, spec.schedule)
    except Exception as err:  # noqa: BLE001 - one failed run must not stop the suite
        record.update(status="error", error=f"{type(err).__name__}: {err}", traceback=traceback.format_exc(limit=8),
                      wall_seconds=time.perf_counter() - start)
        return record
    record.update(
        status="ok",
        config=outcome.config,
        curve=[[int(t), float(r)] for t, r in outcome.curve],
        final_return=outcome.final_return,
        final_return_std=outcome.final_return_std,
        timesteps=outcome.timesteps,
        train_seconds=outcome.train_seconds,
        eval_seconds=outcome.eval_seconds,
        wall_seconds=time.perf_counter() - start,
        steps_per_second=outcome.timesteps / outcome.train_seconds if outcome.train_seconds > 0 else None,
    )
    return record


def load_records(path: Path) -> list[dict[str, Any]]:
    """Every record in a ``runs.jsonl`` (a torn last line from an interrupted write is skipped)."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def append_record(path: Path, record: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as fh:
        fh.write(json.dumps(record, default=_json_default) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _json_default(value):
    import numpy as np

    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def run_suite(specs: Iterable[RunSpec], out_dir: Path, workers: int, retry_errors: bool = False,
              progress: bool = True) -> list[dict[str, Any]]:
    """Run the specs not yet in ``out_dir/runs.jsonl``, ``workers`` at a time; return all records."""
    path = out_dir / "runs.jsonl"
    done = {r["key"]: r for r in load_records(path) if r.get("status") == "ok" or not retry_errors}
    todo = [s for s in specs if s.key not in done]
    if done:
        print(f"resuming: {len(done)} runs already in {path}, {len(todo)} to go")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="runs", unit="run")
    if workers <= 1:
        for spec in todo:
            record = execute(spec)
            append_record(path, record)
            _report_progress(bar, record)
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(execute, spec): spec for spec in todo}
            for future in as_completed(futures):
                spec = futures[future]
                try:
                    record = future.result()
                except Exception as err:  # noqa: BLE001 - a dead worker process
                    record = {"key": spec.key, "algorithm": spec.algorithm, "task": spec.task, "seed": spec.seed,
                              "budget": spec.budget, "status": "error",
                              "error": f"worker died: {type(err).__name__}: {err}"}
                append_record(path, record)
                _report_progress(bar, record)
    if bar is not None:
        bar.close()
    return load_records(path)


def _report_progress(bar, record: dict[str, Any]) -> None:
    if bar is None:
        return
    if record.get("status") == "ok":
        bar.set_postfix_str(f"{record['algorithm']} {record['task']} s{record['seed']}: {record['final_return']:.1f}")
    else:
        bar.write(f"FAILED {record['key']}: {record.get('error')}")
    bar.update(1)
