"""The worker processes that run simulated conditions, sweep points and their plots, beside the live loop.

A `SimPool` is a `ProcessPoolExecutor` of spawned processes (a fork of the server would copy its
threads' locks in whatever state they are), one per core by default, at a lower CPU priority than
the server so the dashboard and the REST API stay responsive while a sweep fills every core; the
loop process runs at SCHED_FIFO and is never preempted by them. Each worker limits BLAS to one
thread (the matrices are small) and imports the batch engine once, so its compiled kernels are
loaded before the first job.

A worker that dies (killed, out of memory) is replaced at once (`server.supervised_pool`; the new
one starts with the next job); the jobs that were in its executor fail with `WorkerLost` — the run
that owned them ends "failed" with that cause — and the death is an event ("sim_worker_died", with
how it ended) through `on_event`, the server's event log.
"""

from __future__ import annotations

import os
from concurrent.futures import Future
from typing import Any
from collections.abc import Callable

from server.supervised_pool import SupervisedPool, WorkerDeath, WorkerLost  # noqa: F401 - WorkerLost: the runners catch it from here
from server.worker_exit import become_background_worker


def _init_worker() -> None:
    become_background_worker()
    import hwio.batch  # noqa: F401 - loads (or compiles) the kernels before the first job


def _pid() -> int:
    return os.getpid()


class SimPool:
    """Worker processes for simulated runs (module docstring). Thread-safe.

    Args:
        workers: processes (default: the CPUs this process may use).
        on_event: (kind, cause, detail) for a worker's death; the server's event log's `add` (None: not recorded).
    """

    def __init__(self, workers: int | None = None, on_event: Callable[[str, str, str], None] | None = None) -> None:
        self.workers = workers or len(os.sched_getaffinity(0))
        self.on_event = on_event
        self._pool = SupervisedPool(self.workers, _init_worker, "simulation worker", on_death=self._died)

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        """Run `fn(*args)` in a worker; read the outcome with `result` (it names a dead worker)."""
        return self._pool.submit(fn, *args)

    def result(self, future: Future[Any], timeout: float | None = None) -> Any:
        """The job's result; WorkerLost if its worker died (a new one takes later jobs)."""
        return self._pool.result(future, timeout)

    def worker_pids(self) -> list[int]:
        """PIDs of the workers, asked of the workers (at least one job each may run meanwhile)."""
        futures = [self._pool.submit(_pid) for _ in range(self.workers)]
        return sorted({self._pool.result(f, timeout=60.0) for f in futures})

    def close(self) -> None:
        """Cancel queued jobs and end the workers (idempotent)."""
        self._pool.close()

    def _died(self, death: WorkerDeath) -> None:
        if self.on_event is not None:
            self.on_event("sim_worker_died", "sim_worker",
                          f"simulation worker process ended ({death.describe()}); the jobs it held failed (WorkerLost); "
                          f"a new one starts with the next job (replacement {death.replacement})")
