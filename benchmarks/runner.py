"""The suite runner: algorithms x tasks x seeds, in worker processes or on a Ray cluster, resumable.

Each finished run is appended at once to ``<out>/runs.jsonl`` (one JSON object a line:
config, versions, seed, curve, wall time, steps/s). A suite started again with the same
``--out`` skips the runs already there, so an interrupted suite resumes where it stopped.

A writer holds ``<out>/.runs.lock`` while it works (:func:`lock_results`), so two runners
never share a folder; it first sets aside lines that are not records, a torn write's
fragment, into ``runs.jsonl.torn`` (:func:`set_aside_torn`); every record is added by an
atomic rewrite (:func:`append_records`). Every reader goes through :func:`load_records`.

With ``backend="ray"`` each run is one Ray task (one CPU, on whichever node has one free);
its record travels back to this process, which stays the one writer of ``runs.jsonl``: the
same lock, torn-line handling, atomic writes and resume as with local worker processes.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import sys
import time
import traceback
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any
from collections.abc import Iterable, Iterator

from pg_ext.core.population import exit_with_parent
from pg_ext.core.ray_backend import BACKENDS

from .algorithms import EvalSchedule, get_runner
from .config import settings_source

LOCK_NAME = ".runs.lock"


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


def processor() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo; elsewhere what ``platform`` knows): records made on
    different CPUs differ in their seconds, and at times in their rounding (issue #24)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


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


def execute(spec: RunSpec, parallel_runs: int | None = None) -> dict[str, Any]:
    """Run one spec in this process and return its record (errors are recorded, not raised).

    The record says how it was made (``made_with``): ``parallel_runs``, the runs its runner ran at
    once (None: not known, e.g. a Ray task), the machine's 1-minute load average when it started
    and its CPU's ``processor`` -- its steps/s and seconds are only comparable with runs made alike."""
    import torch

    os.environ.setdefault("MUJOCO_GL", "egl")
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    record: dict[str, Any] = {
        "key": spec.key, "algorithm": spec.algorithm, "task": spec.task, "seed": spec.seed,
        "budget": spec.budget, "schedule": asdict(spec.schedule), "versions": versions(),
        "made_with": {"parallel_runs": parallel_runs, "load_average_at_start": round(os.getloadavg()[0], 2),
                      "processor": processor()},
    }
    start = time.perf_counter()
    try:
        record["settings_source"] = settings_source(spec.algorithm, spec.task)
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


def _parse(path: Path) -> list[tuple[int, bytes, dict[str, Any] | None]]:
    """(line number, line, its record or None) for each non-blank line of a ``runs.jsonl``.

    Bytes, not text: a fragment is set aside exactly as it was, and a good line is kept byte for byte."""
    if not path.exists():
        return []
    rows = []
    for number, line in enumerate(path.read_bytes().split(b"\n"), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            record = None
        rows.append((number, line, record if isinstance(record, dict) else None))
    return rows


def load_records(path: Path) -> list[dict[str, Any]]:
    """Every record in a ``runs.jsonl``: the one loader of the runner's resume, the report and merge.

    A line that is not a record (a torn write: a kill mid-write leaves part of a line) is
    skipped with a warning naming the file and line; a writer sets such lines aside first
    (:func:`set_aside_torn`), so they do not stay in the way."""
    records = []
    for number, line, record in _parse(path):
        if record is None:
            _warn(f"{path} line {number} is not a complete record (a torn write?); skipped: {_clip(line)}")
        else:
            records.append(record)
    return records


def set_aside_torn(path: Path) -> Path | None:
    """Move the lines of ``path`` that are not records to ``<path>.torn`` and return that file (None: none).

    A record added after a torn last line used to be glued onto it: one unreadable line, the
    finished run lost and run again by the next start. The fragments are appended to the side
    file (nothing is deleted), then ``path`` is rewritten atomically with its records only,
    each on its own line and byte for byte. Also ends a last record that lacks its newline.
    Only for a writer holding the folder's lock (:func:`lock_results`): it rewrites the file."""
    for stale in path.parent.glob(f".{path.name}.*.tmp"):  # left by a writer killed before its rename
        stale.unlink()
    rows = _parse(path)
    torn = [(number, line) for number, line, record in rows if record is None]
    if not torn and (not rows or path.read_bytes().endswith(b"\n")):
        return None
    side = path.with_name(path.name + ".torn")
    if torn:
        with side.open("ab") as fh:
            fh.write(b"".join(line + b"\n" for _, line in torn))
            fh.flush()
            os.fsync(fh.fileno())
    _replace(path, b"".join(line + b"\n" for _, line, record in rows if record is not None))
    if not torn:
        return None
    lines = ", ".join(str(number) for number, _ in torn)
    _warn(f"{path}: {len(torn)} line(s) that are not complete records (line {lines}: a torn write from an "
          f"interrupted run?) moved to {side}; the runs they held count as not done")
    return side


def append_record(path: Path, record: dict[str, Any]) -> None:
    """Add one record to ``path`` (see :func:`append_records`)."""
    append_records(path, [record])


def append_records(path: Path, records: list[dict[str, Any]]) -> None:
    """Add records to ``path``, each a complete line, so that a kill cannot tear one.

    The file's bytes and the new lines go to a temporary file beside it, fsynced and renamed
    over it: a kill at any moment leaves the file as it was or with every new record whole
    (an append can be cut short mid-line; the file is ~1.5 kB a record, so the copy is
    cheap). A file not ending in a newline gets one first: every record starts a line."""
    old = path.read_bytes() if path.exists() else b""
    if old and not old.endswith(b"\n"):
        old += b"\n"
    new = b"".join(json.dumps(r, default=_json_default).encode() + b"\n" for r in records)
    _replace(path, old + new)


def rewrite_records(path: Path, records: list[dict[str, Any]]) -> None:
    """Replace ``path``'s records with ``records`` in one atomic write (``merge --replace``)."""
    _replace(path, b"".join(json.dumps(r, default=_json_default).encode() + b"\n" for r in records))


def _replace(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file in its folder, fsynced, renamed over it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:  # e.g. a full disk: leave the file as it was, and no temporary behind
        tmp.unlink(missing_ok=True)
        raise
    folder = os.open(path.parent, os.O_RDONLY)
    try:  # the rename itself survives a crash only once the folder is synced
        os.fsync(folder)
    finally:
        os.close(folder)


def _warn(message: str) -> None:
    """A warning on stderr (not ``warnings``: a run in this process turns those off)."""
    print(f"warning: {message}", file=sys.stderr, flush=True)


def _clip(line: bytes, width: int = 60) -> str:
    text = line.decode(errors="replace")
    return text if len(text) <= width else text[:width] + "..."


class ResultsInUse(RuntimeError):
    """Another process holds the lock of a results folder."""


@contextmanager
def lock_results(out_dir: Path) -> Iterator[None]:
    """Hold ``out_dir``'s lock while writing its records; another holder: :class:`ResultsInUse`.

    Two runners on one folder each run every run not yet recorded: twice the work, two records
    a key. The lock is an flock on ``out_dir/.runs.lock``, taken without waiting; the kernel
    drops it when its process dies, so a killed runner leaves no stale lock. The holder writes
    its pid into the file for the message of the one refused; the file stays (deleting it
    would let a third process lock a new file while a second holds the old one)."""
    import fcntl

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise ResultsInUse(f"{out_dir} is in use by another process (pid {holder}, holding {path}); "
                           "wait for it to end, or give this one another folder") from None
    except BaseException:  # any other failure to lock: do not keep the descriptor
        os.close(fd)
        raise
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        try:
            os.ftruncate(fd, 0)
        finally:
            os.close(fd)  # releases the flock


def _json_default(value):
    import numpy as np

    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def run_suite(specs: Iterable[RunSpec], out_dir: Path, workers: int, retry_errors: bool = False,
              progress: bool = True, backend: str = "local", address: str | None = None) -> list[dict[str, Any]]:
    """Run the specs not yet in ``out_dir/runs.jsonl``; return all records.

    ``backend="local"``: ``workers`` processes at a time on this machine. ``backend="ray"``:
    one Ray task per run on the Ray at ``address`` (see :func:`pg_ext.core.ray_backend.connect`:
    None starts a local Ray or attaches to this machine's), as many at once as it has CPUs;
    ``workers`` is not used. Holds the folder's lock throughout (another runner there:
    :class:`ResultsInUse`)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError(f"an address ({address!r}) is for backend='ray', not {backend!r}")
    path = out_dir / "runs.jsonl"
    with lock_results(out_dir):
        set_aside_torn(path)
        done = {r["key"]: r for r in load_records(path) if r.get("status") == "ok" or not retry_errors}
        todo = [s for s in specs if s.key not in done]
        if done:
            print(f"resuming: {len(done)} runs already in {path}, {len(todo)} to go")
        if backend == "ray":
            _run_on_ray(todo, path, address, progress)
        else:
            _run(todo, path, workers, progress)
        return load_records(path)


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """The runner's pool: spawned workers (no forked torch or MuJoCo state) that end with this process.

    A killed runner's workers used to finish their runs, then block for ever on the call
    queue's pipe (each holds that pipe's write end itself, so it never reads an end of file).
    Core's :func:`~pg_ext.core.population.exit_with_parent`, their initializer, ends them:
    PR_SET_PDEATHSIG on Linux (the pool is fed from the thread that runs the suite) and a
    thread polling the parent pid everywhere."""
    import multiprocessing as mp

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=exit_with_parent, initargs=(os.getpid(),))


def _run(todo: list[RunSpec], path: Path, workers: int, progress: bool) -> None:
    """Run ``todo``, appending each record to ``path`` as it finishes."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="runs", unit="run")
    if workers <= 1:
        for spec in todo:
            record = execute(spec, parallel_runs=1)
            append_record(path, record)
            _report_progress(bar, record)
    else:
        with worker_pool(workers) as pool:
            futures = {pool.submit(execute, spec, workers): spec for spec in todo}
            for future in as_completed(futures):
                spec = futures[future]
                try:
                    record = future.result()
                except Exception as err:  # noqa: BLE001 - a dead worker process
                    record = _died(spec, f"{type(err).__name__}: {err}")
                append_record(path, record)
                _report_progress(bar, record)
    if bar is not None:
        bar.close()


def _died(spec: RunSpec, why: str) -> dict[str, Any]:
    """The record of a run whose worker (process or Ray task) died before it could return one."""
    return {"key": spec.key, "algorithm": spec.algorithm, "task": spec.task, "seed": spec.seed, "budget": spec.budget,
            "status": "error", "error": f"worker died: {why}"}


def ray_runtime_env() -> dict[str, Any]:
    """What a Ray job needs to run :func:`execute`: this ``benchmarks`` package, shipped to the nodes
    (it runs from a clone, not from site-packages); pg_ext itself must be installed on each node."""
    return {"py_modules": [str(Path(__file__).resolve().parent)], "env_vars": {"MUJOCO_GL": "egl"}}


def _run_on_ray(todo: list[RunSpec], path: Path, address: str | None, progress: bool) -> None:
    """Run ``todo`` as Ray tasks, one CPU each; append each record to ``path`` (here, the one writer) as it comes."""
    from pg_ext.core.ray_backend import connect, require_ray

    ray = require_ray()
    # Ray ships a local folder only with the job's runtime_env; a process already connected to Ray
    # keeps its own job, whose tasks then find the clone by path (the nodes of this machine do)
    owns = connect(address, runtime_env=ray_runtime_env())
    task_env = {} if owns else {"env_vars": {"PYTHONPATH": os.pathsep.join(
        p for p in (str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH")) if p)}}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="runs on Ray", unit="run")
    # max_retries=0: a run whose node is lost is recorded as an error, as a dead local worker is
    # (--retry-errors runs it again), not started twice behind the writer's back
    remote = ray.remote(num_cpus=1, max_retries=0)(execute)
    if task_env:
        remote = remote.options(runtime_env=task_env)
    pending = {remote.remote(spec): spec for spec in todo}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                spec = pending.pop(ref)
                try:
                    record = ray.get(ref)
                except ray.exceptions.RayError as err:  # the task's worker or node died
                    lines = [line for line in str(err).splitlines() if line.strip()]
                    record = _died(spec, f"{type(err).__name__}: {lines[0] if lines else ''}")
                append_record(path, record)
                _report_progress(bar, record)
    finally:
        for ref in pending:  # interrupted: the runs not recorded stop too (the next start does them)
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        if bar is not None:
            bar.close()
        if owns:
            ray.shutdown()


def _report_progress(bar, record: dict[str, Any]) -> None:
    if bar is None:
        return
    if record.get("status") == "ok":
        bar.set_postfix_str(f"{record['algorithm']} {record['task']} s{record['seed']}: {record['final_return']:.1f}")
    else:
        bar.write(f"FAILED {record['key']}: {record.get('error')}")
    bar.update(1)
