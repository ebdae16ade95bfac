"""A process pool that replaces itself when a worker dies, and says how the worker died.

The server's worker processes (the simulation workers, the stability guard's worker, the capture
writer) are spawn-context `ProcessPoolExecutor`s: a fork of the server would copy its threads'
locks in whatever state they are. A worker that dies (killed, out of memory, crashed) breaks its
executor for good: the jobs in it fail with `BrokenProcessPool` and every later `submit` is
refused. `SupervisedPool` watches each worker process (a thread waits on its sentinel, as the loop
client watches the e-stop port's process) and at a death swaps in a fresh executor at once, idle or
not, so the next job runs on a new worker (started with that job, as the first ones were); the jobs
the dead one's executor held fail with `WorkerLost`, and `on_death` gets a `WorkerDeath` (the PID,
how it ended: signal, exit code, the OOM killer when the memory cgroup counted a kill) that the
pool's owner turns into an event of the server's log. A job that hangs is ended with `kill`: a
death like the others, reported with the owner's reason.

How a worker ended is read from its exit code, which the executor's own thread races us for: it
reaps its workers and empties its table of them on shutdown. So the pool keeps its own table of
the processes seen after each submit, and when the executor's `waitpid` won, reads the code again
until that thread has stored it.
"""

from __future__ import annotations

import logging
import multiprocessing
import signal
import threading
import time
import weakref
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing.connection import wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any
from collections.abc import Callable

from server.worker_exit import exit_how

log = logging.getLogger("powersteer")

EXIT_CODE_WAIT_S = 2.0
"""Longest wait for an ended worker's exit code while the executor's thread reaps it, s (≈ ms)."""


class WorkerLost(RuntimeError):
    """A worker process died while it held the job."""


@dataclass(frozen=True)
class WorkerDeath:
    """One worker's death, as `SupervisedPool` reports it."""

    pid: int
    how: str
    """How it ended: "killed by signal SIGKILL", "exit code 1" (`exit_how`), with "(out of memory …)"
    when the memory cgroup's OOM kill count rose meanwhile; "how: not known" if no exit code was read."""
    killed_for: str | None
    """Why the pool's owner killed it (`SupervisedPool.kill`), None when it died by itself."""
    others: tuple[str, ...]
    """The executor's other workers, which it ends once one died: "PID how" each."""
    replacement: int
    """Executors replaced so far in this pool, this one included."""

    def describe(self) -> str:
        """E.g. "1234 killed by signal SIGKILL; the pool ended its others (1240 killed by signal SIGTERM)",
        "1234 killed by signal SIGKILL by the server: no answer within 30 s"."""
        text = f"{self.pid} {self.how}" + (f" by the server: {self.killed_for}" if self.killed_for else "")
        return text + (f"; the pool ended its others ({', '.join(self.others)})" if self.others else "")


def oom_kills() -> int | None:
    """Processes the kernel's OOM killer ended in this process's memory cgroup (cgroup v2
    memory.events, v1 memory.oom_control), None where it is not readable. In a container the
    cgroup's path is the host's and its mount shows a subtree: the path's tails are tried too."""
    for line in Path("/proc/self/cgroup").read_text().splitlines():
        _, controllers, path = line.split(":", 2)
        if controllers == "":
            mount, name = Path("/sys/fs/cgroup"), "memory.events"
        elif "memory" in controllers.split(","):
            mount, name = Path("/sys/fs/cgroup/memory"), "memory.oom_control"
        else:
            continue
        parts = Path(path).parts[1:]
        for tail in range(len(parts) + 1):
            try:
                text = mount.joinpath(*parts[tail:], name).read_text()
            except OSError:
                continue
            for entry in text.splitlines():
                key, _, value = entry.partition(" ")
                if key == "oom_kill":
                    return int(value)
    return None


def _exit_code(process: BaseProcess) -> int | None:
    """`process`'s exit code once it ended, waiting up to EXIT_CODE_WAIT_S (module docstring: when
    the executor's thread reaped it first, the code appears once that thread has stored it)."""
    deadline = time.monotonic() + EXIT_CODE_WAIT_S
    wait([process.sentinel], EXIT_CODE_WAIT_S)
    while (code := process.exitcode) is None and time.monotonic() < deadline:
        time.sleep(0.01)
    return code


class _Generation:
    """One executor and the worker processes seen in it (its own table is emptied on shutdown)."""

    def __init__(self, executor: ProcessPoolExecutor) -> None:
        self.executor = executor
        self.processes: dict[int, BaseProcess] = {}
        self.oom_kills = oom_kills()
        self.killed_for: str | None = None
        self.closed = False
        """Ended by `SupervisedPool.close`: its workers' ends are no deaths."""
        self.reported = False
        self.death: WorkerDeath | None = None
        self.ended = threading.Event()
        """Set once its death is reported."""


class SupervisedPool:
    """Spawned worker processes that are replaced when one dies (module docstring). Thread-safe.

    Args:
        workers: processes.
        initializer: run in each worker before its first job (a module-level function).
        what: the workers' name in messages ("simulation worker").
        on_death: called with each death, in a watcher thread (None: not reported).
    """

    def __init__(self, workers: int, initializer: Callable[[], None], what: str,
                 on_death: Callable[[WorkerDeath], None] | None = None) -> None:
        if workers < 1:
            raise ValueError("need at least one worker")
        self.workers = workers
        self.what = what
        self.on_death = on_death
        self.replaced = 0
        """Executors replaced after a worker died."""
        self._initializer = initializer
        self._lock = threading.Lock()
        self._current: _Generation | None = None
        """Made at the first submit after the start or a death."""
        self._owner: weakref.WeakKeyDictionary[Future[Any], _Generation] = weakref.WeakKeyDictionary()
        self._closed = False

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        """Run `fn(*args)` in a worker; read the outcome with `result` (it names a dead worker)."""
        with self._lock:
            if self._closed:
                raise RuntimeError(f"the {self.what} pool is shut down")
            gen = self._generation()
            try:
                future = gen.executor.submit(fn, *args)
            except BrokenProcessPool:  # a worker just died, its watcher not through yet: a fresh executor takes the job
                self._current = None
                gen = self._generation()
                future = gen.executor.submit(fn, *args)
            self._owner[future] = gen
            for pid, process in list(gen.executor._processes.items()):  # the workers it started for this job
                if pid not in gen.processes:
                    gen.processes[pid] = process
                    threading.Thread(target=self._watch, args=(gen, pid, process), name=f"{self.what} {pid}", daemon=True).start()
        return future

    def result(self, future: Future[Any], timeout: float | None = None) -> Any:
        """The job's result (`timeout` s at most: TimeoutError); WorkerLost, with how, if its worker died."""
        try:
            return future.result(timeout)
        except BrokenProcessPool:
            with self._lock:
                gen = self._owner[future]
            death = gen.death if gen.ended.wait(EXIT_CODE_WAIT_S * (self.workers + 1)) else None  # its watcher reads each exit code
            raise WorkerLost(f"a {self.what} process died during the job"
                             + (f" ({death.pid} {death.how})" if death is not None else "")) from None

    def pids(self) -> list[int]:
        """PIDs of the current executor's workers seen so far (none before its first job)."""
        with self._lock:
            return sorted(self._current.processes) if self._current is not None else []

    def kill(self, future: Future[Any], reason: str) -> None:
        """SIGKILL the workers of the executor that holds `future` (the job hangs): reported as a
        death with `reason`; the next job gets a new worker."""
        with self._lock:
            gen = self._owner[future]
            if gen.reported:
                return  # it died meanwhile
            gen.killed_for = reason
            if self._current is gen:
                self._current = None
            processes = list(gen.processes.values())
        for process in processes:
            process.kill()  # nothing if it was reaped already

    def close(self) -> None:
        """Cancel queued jobs and end the workers (idempotent)."""
        with self._lock:
            self._closed = True
            gen, self._current = self._current, None
            if gen is not None:
                gen.closed = True
        if gen is not None:
            gen.executor.shutdown(wait=True, cancel_futures=True)

    def _generation(self) -> _Generation:
        if self._current is None:
            self._current = _Generation(ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                                            initializer=self._initializer))
        return self._current

    def _watch(self, gen: _Generation, pid: int, process: BaseProcess) -> None:
        """Wait for `process` to end; the first of its executor's workers to end, unless the pool
        closed it, is a death: the executor is replaced and the death reported."""
        wait([process.sentinel])
        with self._lock:
            if gen.reported or gen.closed:
                return  # ended with its executor (after a death, or by close)
            gen.reported = True
            if self._current is gen:
                self._current = None
            self.replaced += 1
            replacement = self.replaced
        codes = {pid: _exit_code(process)}
        codes.update((other_pid, _exit_code(other)) for other_pid, other in list(gen.processes.items()) if other_pid != pid)
        # the executor ends the others with SIGTERM once one died, and their watchers may wake first
        dead = next((worker for worker, code in codes.items() if code != -signal.SIGTERM), pid)
        how = {worker: exit_how(code) if code is not None else "how: not known" for worker, code in codes.items()}
        if codes[dead] == -signal.SIGKILL and gen.killed_for is None and gen.oom_kills is not None and (oom_kills() or 0) > gen.oom_kills:
            how[dead] += " (out of memory: the memory cgroup's OOM kill count rose)"
        gen.executor.shutdown(wait=False, cancel_futures=True)
        gen.death = WorkerDeath(dead, how[dead], gen.killed_for, tuple(f"{worker} {h}" for worker, h in how.items() if worker != dead), replacement)
        gen.ended.set()
        if self.on_death is not None:
            try:
                self.on_death(gen.death)
            except Exception:
                log.exception("reporting the death of %s %s failed", self.what, dead)
