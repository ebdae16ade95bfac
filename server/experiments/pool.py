"""The worker processes that run simulated conditions, sweep points and their plots, beside the live loop.

A `SimPool` is a `ProcessPoolExecutor` of spawned processes (a fork of the server would copy its
threads' locks in whatever state they are), one per core by default, at a lower CPU priority than
the server so the dashboard and the REST API stay responsive while a sweep fills every core; the
loop process runs at SCHED_FIFO and is never preempted by them. Each worker limits BLAS to one
thread (the matrices are small) and imports the batch engine once, so its compiled kernels are
loaded before the first job.

A worker that dies (killed, out of memory) breaks the executor; `submit` then replaces it, and the
jobs that were in it fail with `WorkerLost` — the run that owned them ends "failed" with that cause.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import weakref
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable

from server.worker_exit import become_background_worker


class WorkerLost(RuntimeError):
    """A worker process died while it held the job."""


def _init_worker() -> None:
    become_background_worker()
    import hwio.batch  # noqa: F401 - loads (or compiles) the kernels before the first job


def _pid() -> int:
    return os.getpid()


class SimPool:
    """Worker processes for simulated runs (module docstring). Thread-safe.

    Args:
        workers: processes (default: the CPUs this process may use).
    """

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or len(os.sched_getaffinity(0))
        if self.workers < 1:
            raise ValueError("need at least one worker")
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._owner: weakref.WeakKeyDictionary[Future[Any], ProcessPoolExecutor] = weakref.WeakKeyDictionary()
        self._closed = False

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._closed:
                raise RuntimeError("the simulation pool is shut down")
            if self._pool is None:
                self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_init_worker)
            return self._pool

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        """Run `fn(*args)` in a worker; read the outcome with `result` (it names a dead worker)."""
        pool = self._executor()
        try:
            future = pool.submit(fn, *args)
        except BrokenProcessPool:  # found broken at submission: a fresh pool takes the job
            self._replace(pool)
            pool = self._executor()
            future = pool.submit(fn, *args)
        with self._lock:
            self._owner[future] = pool
        return future

    def result(self, future: Future[Any], timeout: float | None = None) -> Any:
        """The job's result; WorkerLost if its worker died (the pool is replaced for later jobs)."""
        try:
            return future.result(timeout)
        except BrokenProcessPool:
            with self._lock:
                pool = self._owner.get(future)
            if pool is not None:
                self._replace(pool)
            raise WorkerLost("a simulation worker process died during the job") from None

    def worker_pids(self) -> list[int]:
        """PIDs of the workers, asked of the workers (at least one job each may run meanwhile)."""
        futures = [self._executor().submit(_pid) for _ in range(self.workers)]
        return sorted({f.result(timeout=60.0) for f in futures})

    def _replace(self, broken: ProcessPoolExecutor) -> None:
        with self._lock:
            if self._pool is not broken:
                return
            self._pool = None
        broken.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        """Cancel queued jobs and end the workers (idempotent)."""
        with self._lock:
            self._closed = True
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
