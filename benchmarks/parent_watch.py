"""Benchmark pool workers that end with their parent.

A ProcessPoolExecutor worker whose parent is killed (``kill -9`` of ``python -m benchmarks``)
finishes the run it has, then blocks for ever on its call queue: the worker holds that pipe's
write end itself, so it never reads an end of file. Each such orphan keeps a core and the
run's memory until someone finds it. :func:`exit_with_parent`, a pool's initializer, ends
the worker instead. Kept free of heavy imports: every spawned worker imports this module.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def exit_with_parent(parent_pid: int, poll_seconds: float = 1.0, use_prctl: bool = True) -> None:
    """End this process when ``parent_pid``, the process that started it, dies.

    Two ways, for a worker the first misses: on Linux the kernel sends this process SIGTERM at
    its parent's death (prctl PR_SET_PDEATHSIG; it fires when the parent *thread* that started
    the worker ends, so the pool must be fed from a thread that lives as long as the pool, as
    the runner's main thread does); everywhere, a daemon thread polls the parent pid and calls
    ``os._exit`` once it changes (an orphan is re-parented), which also ends a worker that
    ignores or handles SIGTERM. ``parent_pid`` comes from the parent, not ``os.getppid()``
    here: a parent that died before this ran would otherwise go unnoticed.
    """
    if use_prctl and sys.platform.startswith("linux"):
        _set_parent_death_signal(signal.SIGTERM)
    if os.getppid() != parent_pid:  # the parent died before the signal was asked for
        os._exit(1)
    threading.Thread(target=_watch, args=(parent_pid, poll_seconds), name="exit-with-parent", daemon=True).start()


def _set_parent_death_signal(signum: int) -> bool:
    """Ask the kernel for ``signum`` at the parent's death; False where libc or prctl is not there."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent_pid: int, poll_seconds: float) -> None:
    while os.getppid() == parent_pid:
        time.sleep(poll_seconds)
    os._exit(1)
