"""Worker processes of the server (the simulation pool, the stability guard, the capture writer: all
`server.supervised_pool`): below the server's priority, one BLAS thread each, and they end with the server.

Priority: a worker busy with sweeps or guard verdicts must not take the core from the server's
request path (an e-stop over REST waited 30–400 ms behind an un-niced guard worker judging a
slider's PATCHes, benchmarks/loop_under_load.py 2026-12-21); the loop runs at SCHED_FIFO and is
never preempted by either.

A `ProcessPoolExecutor` worker waits on its pipe forever when the server is killed (SIGKILL, OOM):
it would keep its ≈ 250 MB and its niced core share until someone notices. `PR_SET_PDEATHSIG` is
no answer: it fires when the *thread* that started the worker ends, and the pool starts workers
from whichever request thread submits first. So a daemon thread in the worker watches its parent.
"""

from __future__ import annotations

import os
import signal
import threading
import time

POLL_S = 1.0
"""How often a worker checks that the server is still its parent, s."""
WORKER_NICE = 10
"""Added to a worker's nice value: CFS then gives a busy server thread ≈ 9× the worker's share."""


def become_background_worker() -> None:
    """A pool initializer's common part: exit with the parent, nice `WORKER_NICE`, one BLAS thread
    (the matrices are small: more threads only add overhead and take cores)."""
    exit_with_parent()
    try:
        os.nice(WORKER_NICE)
    except OSError:  # not permitted here: the worker runs at the server's priority
        pass
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")


def exit_with_parent() -> None:
    """Call in a worker's initializer: the worker exits (os._exit) once its parent process is gone."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(POLL_S)
        os._exit(0)  # reparented: the server is gone; nothing of a pure worker needs cleaning up

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def exit_how(code: int | None) -> str:
    """The cause of a child process's end from its return code (Popen, multiprocessing: a signal
    is negative): "killed by signal SIGKILL", "exit code 1", "exit code None" (still running)."""
    if code is not None and code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"
