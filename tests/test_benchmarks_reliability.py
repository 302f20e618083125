"""The benchmark harness under faults (issue #18): torn writes, two runners on one folder,
a folder reused with another budget, a runner killed with its workers running."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers_benchmarks import assert_main_refuses

from benchmarks import runner
from benchmarks.algorithms import EvalSchedule
from benchmarks.runner import RunSpec, append_record, load_records, run_suite

ROOT = Path(__file__).resolve().parents[1]


def _specs(seeds=(0, 1), budget=400):
    schedule = EvalSchedule(every=200, episodes=1, final_episodes=1)
    return [RunSpec("random", "lqr/dean", seed, budget, schedule) for seed in seeds]


def _keys(path):
    return [json.loads(line)["key"] for line in path.read_text().splitlines()]  # every line must parse


def _counting_execute(monkeypatch):
    """Replace the runner's execute by one that records which keys it ran."""
    ran, execute = [], runner.execute

    def counted(spec, parallel_runs=None):
        ran.append(spec.key)
        return execute(spec, parallel_runs)

    monkeypatch.setattr(runner, "execute", counted)
    return ran


# --- 1. torn writes -----------------------------------------------------------------------


def test_a_torn_last_record_is_set_aside_and_its_run_done_again_once(tmp_path, monkeypatch, capsys):
    good, torn = _specs()
    run_suite([good, torn], tmp_path, workers=1, progress=False)
    path = tmp_path / "runs.jsonl"
    first, second = path.read_text().splitlines()
    fragment = second[: len(second) // 2]
    path.write_text(first + "\n" + fragment)  # a kill mid-write of the second record
    capsys.readouterr()

    ran = _counting_execute(monkeypatch)
    records = run_suite([good, torn], tmp_path, workers=1, progress=False)
    assert ran == [torn.key]  # the torn run again, the good one not
    side = tmp_path / "runs.jsonl.torn"
    assert side.read_text() == fragment + "\n"
    assert f"moved to {side}" in capsys.readouterr().err
    assert _keys(path) == [good.key, torn.key] and path.read_text().endswith("\n")
    assert [r["key"] for r in records] == [good.key, torn.key]
    run_suite([good, torn], tmp_path, workers=1, progress=False)  # a third start: nothing to do
    assert ran == [torn.key] and _keys(path) == [good.key, torn.key]


def test_a_record_appended_after_a_fragment_starts_a_new_line(tmp_path, capsys):
    path = tmp_path / "runs.jsonl"
    path.write_text(json.dumps({"key": "a", "status": "ok"}) + "\n" + '{"key": "b", "sta')
    append_record(path, {"key": "c", "status": "ok"})
    assert path.read_text().splitlines()[1:] == ['{"key": "b", "sta', '{"key": "c", "status": "ok"}']
    assert [r["key"] for r in load_records(path)] == ["a", "c"]  # every reader: the one loader
    assert f"{path} line 2 is not a complete record" in capsys.readouterr().err


def test_a_writer_killed_before_its_rename_leaves_the_file_as_it_was(tmp_path, monkeypatch):
    path = tmp_path / "runs.jsonl"
    append_record(path, {"key": "a", "status": "ok"})
    before = path.read_bytes()

    def killed(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        append_record(path, {"key": "b", "status": "ok"})
    monkeypatch.undo()
    assert path.read_bytes() == before  # the record whole or absent: here absent
    assert runner.set_aside_torn(path) is None  # nothing torn; and the next writer clears the temporary file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs.jsonl"]


def test_merge_sets_aside_the_targets_torn_line(tmp_path, capsys):
    from benchmarks.merge import merge

    into, source = tmp_path / "into", tmp_path / "a"
    into.mkdir()
    (into / "runs.jsonl").write_text('{"key": "random|lqr/dean|0|400", "sta')
    append_record(source / "runs.jsonl", {"key": "random|lqr/dean|1|400", "status": "ok"})
    assert merge(into, [source]) == (1, 0)
    assert _keys(into / "runs.jsonl") == ["random|lqr/dean|1|400"]
    assert (into / "runs.jsonl.torn").read_text() == '{"key": "random|lqr/dean|0|400", "sta\n'
    assert "runs.jsonl.torn" in capsys.readouterr().err


# --- 2. one runner per folder -------------------------------------------------------------

HOLD_LOCK = """
import fcntl, os, sys
with open(os.path.join(sys.argv[1], ".runs.lock"), "w") as fh:  # as a runner holds it
    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    fh.write(f"{os.getpid()}\\n")
    fh.flush()
    print("locked", flush=True)
    sys.stdin.read()
"""


def _hold_lock(folder):
    """A process that holds ``folder``'s lock (an flock on ``.runs.lock``, its pid inside) until its stdin closes."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(folder)], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == "locked\n"
    return proc


def test_a_second_runner_on_a_folder_is_refused_naming_the_first(tmp_path, capsys):
    from benchmarks.__main__ import main
    from benchmarks.merge import merge

    argv = ["--tasks", "lqr/dean", "--algos", "random", "--seeds", "1", "--budget", "400", "--workers", "1",
            "--no-plots", "--out", str(tmp_path)]
    holder = _hold_lock(tmp_path)
    try:
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert f"--out: {tmp_path} is in use by another process (pid {holder.pid}," in err
        assert not (tmp_path / "runs.jsonl").exists()  # nothing ran
        from benchmarks.runner import ResultsInUse, lock_results

        append_record(tmp_path / "other" / "runs.jsonl", {"key": "random|lqr/dean|5|400", "status": "ok"})
        with pytest.raises(ResultsInUse, match=f"pid {holder.pid}"):  # merge writes there too
            merge(tmp_path, [tmp_path / "other"])
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    main(argv)  # released: this one runs
    assert len(load_records(tmp_path / "runs.jsonl")) == 1
    with lock_results(tmp_path):  # and its lock is released when it ends
        pass


def test_a_killed_runners_lock_is_free(tmp_path):
    from benchmarks.runner import ResultsInUse, lock_results

    holder = _hold_lock(tmp_path)
    with pytest.raises(ResultsInUse):
        with lock_results(tmp_path):
            pass
    holder.kill()
    holder.wait(timeout=30)
    with lock_results(tmp_path):  # the kernel dropped it with its process: no stale lock
        pass


# --- 3. several budgets in one folder -----------------------------------------------------


def _record(algo, seed, budget, final, timesteps=None):
    timesteps = timesteps or budget
    return {"key": f"{algo}|lqr/dean|{seed}|{budget}", "algorithm": algo, "task": "lqr/dean", "seed": seed,
            "budget": budget, "status": "ok", "final_return": final, "curve": [[0, -500.0], [timesteps, final]],
            "timesteps": timesteps, "wall_seconds": 1.0, "steps_per_second": 1000.0}


def test_the_report_keeps_budgets_apart_and_says_so(tmp_path, capsys):
    from benchmarks.report import build_report

    path = tmp_path / "runs.jsonl"
    for seed in (0, 1):
        append_record(path, _record("random", seed, 2000, -400.0))
        append_record(path, _record("sb3/LSRS", seed, 2000, -100.0 - seed, timesteps=3200))
        append_record(path, _record("sb3/LSRS", seed, 20_000, -20.0 - seed))
        append_record(path, _record("sb3/PPO", seed, 2000, -300.0 - seed))
    text = build_report(tmp_path, plots=False)
    task_section = text.split("### Across")[0]
    rows = {line.split(" | ")[0][2:]: line for line in task_section.splitlines() if line.startswith("| ")}
    assert "| 2 | -100.5 [" in rows["sb3/LSRS (budget 2,000)"] and "| 3,200 |" in rows["sb3/LSRS (budget 2,000)"]
    assert "| 2 | -20.5 [" in rows["sb3/LSRS (budget 20,000)"] and "| 20,000 |" in rows["sb3/LSRS (budget 20,000)"]
    assert "sb3/LSRS" not in rows and "| 2 |" in rows["sb3/PPO"] and "| 2 |" in rows["random"]  # one budget: as before
    assert "11,600" not in text  # no row averages the two budgets' env steps
    note = "Note: this folder holds sb3/LSRS at budgets 2,000 and 20,000: one row per budget"
    assert note in text and note in (tmp_path / "report.md").read_text()
    assert f"warning: {tmp_path} holds sb3/LSRS on lqr/dean at budgets 2,000 and 20,000" in capsys.readouterr().err


# --- 4. workers end with their runner -----------------------------------------------------

ORPHAN = """
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
import multiprocessing as mp
from benchmarks.runner import worker_pool
from pg_ext.core.population import exit_with_parent

if sys.argv[1] == "runner":
    pool = worker_pool(1)
else:  # the watchdog thread alone, as where prctl is not there
    pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=exit_with_parent,
                               initargs=(os.getpid(), False, 0.2))
print(pool.submit(os.getpid).result(), flush=True)
pool.submit(time.sleep, 120)  # a long run
time.sleep(120)
"""


def _alive(pid):
    """Whether ``pid`` runs (a zombie, ended but not yet reaped by its new parent, does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("pool", ["runner", "watchdog"])
def test_pool_workers_end_when_their_runner_is_killed(pool):
    parent = subprocess.Popen([sys.executable, "-c", ORPHAN, pool], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    try:
        time.sleep(0.3)  # the long task under way
        assert _alive(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 5
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(worker), "the pool worker outlived its killed parent"
    finally:
        if _alive(worker):
            os.kill(worker, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
            parent.wait()


# --- 4. the suite on Ray -------------------------------------------------------------------


def _ray_suite_argv(out: Path, *extra: str) -> list[str]:
    return ["--algos", "random", "sb3/LSRS", "--tasks", "classic/Pendulum-v1", "--seeds", "1", "--budget", "400",
            "--no-plots", "--out", str(out), *extra]


SAME = ("key", "algorithm", "task", "seed", "budget", "schedule", "status", "config", "curve", "final_return",
        "final_return_std", "timesteps")


def test_the_suite_on_ray_writes_the_local_runners_records_and_resumes(tmp_path, capsys):
    """``--backend ray``: each run a Ray task (a local Ray of its own here: --address local), its record
    written by this process as the local runner writes it; started again, it skips them."""
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'pg-ext[ray]')")
    from benchmarks.__main__ import main

    main(_ray_suite_argv(tmp_path / "local", "--workers", "1"))
    main(_ray_suite_argv(tmp_path / "ray", "--backend", "ray", "--address", "local"))
    assert "on Ray (local)" in capsys.readouterr().out
    local = {r["key"]: r for r in load_records(tmp_path / "local" / "runs.jsonl")}
    on_ray = {r["key"]: r for r in load_records(tmp_path / "ray" / "runs.jsonl")}
    assert len(on_ray) == 2 and set(on_ray) == set(local)
    for key, record in on_ray.items():
        assert record["status"] == "ok", record.get("error")
        assert {k: record.get(k) for k in SAME} == {k: local[key].get(k) for k in SAME}
        assert set(record) == set(local[key])  # the same fields: one record format
    path = tmp_path / "ray" / "runs.jsonl"
    before = path.read_bytes()
    main(_ray_suite_argv(tmp_path / "ray", "--address", "local"))  # --address alone means Ray
    assert "resuming: 2 runs already in" in capsys.readouterr().out and path.read_bytes() == before
    import ray

    assert not ray.is_initialized()  # the runner's own Ray is shut down


@pytest.mark.parametrize(("argv", "message"), [
    (["--backend", "local", "--address", "auto"], "--address: the address of a Ray cluster is for --backend ray"),
    (["--address", "nowhere"], "--address: address must be None"),
])
def test_ray_arguments_are_checked_before_anything_runs(argv, message, tmp_path, capsys):
    assert_main_refuses(argv, message, tmp_path, capsys)
    with pytest.raises(ValueError, match=r"an address .* is for backend='ray'"):
        run_suite(_specs(), tmp_path, workers=1, address="auto")
