"""The stability guard as a service: cached verdicts, computed in a worker process of its own.

Every configuration change is judged by `server.loop.verdict.guard` (the free handlebar and a
search over the bike's envelope: ≈ 380 small eigenvalue problems, 0.1 s on a quiet core and
0.5 s on a busy one). Run in the server, that is Python holding the server's GIL for most of
the time, so a tuning session (a slider sending a PATCH per step) slowed the e-stop, the view
and every other request. `StabilityGuard` moves the analysis into one worker process
(`workers=1`, the default of the server), keeps the verdicts of recent configurations (the
guard is a pure function of the configuration: an experiment restoring the configuration of
before, a slider dragged back, a preview followed by Apply cost nothing the second time), and
bounds the work queued: with `max_pending` analyses waiting, a further one is refused with
`Busy` (503, nothing changed) instead of queueing behind seconds of others.

A worker that dies (killed, out of memory) is replaced on the next request; the request that
was in flight is answered `Busy`. The death is an event ("guard_worker_died", with how each
worker ended) through `on_event` — the server's event log — when it is found, that is at that
request, not at the moment of the death (nothing waits on an idle worker). `workers=0` computes in the calling thread (with the cache
and the bound): for tools and tests that do not start a server.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Hashable

from controller.assist import AssistConfig
from controller.robustness import DEFAULT_ENVELOPE, FULL_SEARCH, GUARD_SEARCH, Envelope, RobustReport, SearchSettings, robust_stability
from server.errors import Busy
from server.loop.verdict import GuardVerdict, guard, refusal
from server.worker_exit import become_background_worker, exit_how

DEFAULT_CACHE_SIZE = 256
"""Verdicts kept (a verdict is ≈ 45 kB pickled: ≈ 12 MB at most)."""
DEFAULT_MAX_PENDING = 3
"""Analyses waiting or running before a further one is refused (≈ 0.3–1.5 s of work)."""
DEFAULT_TIMEOUT_S = 20.0
"""Longest wait for one verdict, s (the full search of the analysis endpoint takes ≈ 2–5 s)."""


def _init_worker() -> None:
    become_background_worker()


def _robust(cfg: AssistConfig, envelope: Envelope, settings: SearchSettings) -> RobustReport:
    return robust_stability(cfg, envelope, settings)


class StabilityGuard:
    """Cached, bounded guard verdicts (module docstring). Thread-safe.

    Args:
        workers: worker processes (0: compute in the calling thread).
        cache_size: verdicts kept, least recently used dropped first.
        max_pending: analyses in flight before `Busy`.
        timeout_s: longest wait for one analysis, s (then `Busy`; the work is not withdrawn).
        on_event: (kind, cause, detail) for the guard's own events (a worker's death); the server
            sets it to its event log's `add` once the log exists (None: not recorded).
    """

    def __init__(self, workers: int = 1, cache_size: int = DEFAULT_CACHE_SIZE,
                 max_pending: int = DEFAULT_MAX_PENDING, timeout_s: float = DEFAULT_TIMEOUT_S,
                 on_event: Callable[[str, str, str], None] | None = None) -> None:
        if workers < 0 or cache_size < 0 or max_pending < 1 or timeout_s <= 0.0:
            raise ValueError("need workers ≥ 0, cache_size ≥ 0, max_pending ≥ 1, timeout_s > 0")
        self.workers = workers
        self.timeout_s = timeout_s
        self.on_event = on_event
        self.replaced = 0
        """Worker pools replaced after a worker died."""
        self._cache_size = cache_size
        self._cache: OrderedDict[Hashable, Any] = OrderedDict()
        self._inflight: dict[Hashable, Future[Any]] = {}
        self._lock = threading.Lock()
        self._slots = threading.BoundedSemaphore(max_pending)
        self._pool: ProcessPoolExecutor | None = None
        self._worker_processes: dict[int, Any] = {}
        """The current pool's worker processes, by PID, as seen after each submit: the pool's own table
        may already be emptied by its management thread when a death is noticed, and their exit codes
        are what the death event reports."""
        self._closed = False
        self.computed = 0
        """Analyses actually run (cache misses)."""
        self.hits = 0
        """Verdicts answered from the cache."""
        if workers:
            self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        # spawn: a fork of the server would copy its threads' locks in whatever state they are
        return ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker)

    # --- what callers use -----------------------------------------------------------------------

    def verdict(self, cfg: AssistConfig, envelope: Envelope = DEFAULT_ENVELOPE) -> GuardVerdict:
        """The guard's verdict on `cfg` (cached); `Busy` if too much analysis is queued or the worker failed."""
        return self._get(("guard", cfg, envelope), guard, cfg, envelope)

    def check(self, cfg: AssistConfig, force: bool, what: str = "the discrete closed loop", **context: Any) -> GuardVerdict:
        """The verdict, or `Unstable` (the 409 detail of `changes.refusal`) unless `force`."""
        verdict = self.verdict(cfg)
        if not verdict.stable and not force:
            raise refusal(verdict, cfg.sample_hz, what, **context)
        return verdict

    def robust(self, cfg: AssistConfig, envelope: Envelope = DEFAULT_ENVELOPE, full: bool = True) -> RobustReport:
        """The envelope analysis with the full search (the analysis endpoint) or the guard's."""
        settings = FULL_SEARCH if full else GUARD_SEARCH
        return self._get(("robust", cfg, envelope, settings), _robust, cfg, envelope, settings)

    def known(self, cfg: AssistConfig, envelope: Envelope = DEFAULT_ENVELOPE) -> GuardVerdict | None:
        """The cached verdict on `cfg`, or None (nothing is computed)."""
        with self._lock:
            return self._cache.get(("guard", cfg, envelope))

    def remember(self, cfg: AssistConfig, verdict: GuardVerdict, envelope: Envelope = DEFAULT_ENVELOPE) -> None:
        """Keep a verdict computed elsewhere by `changes.guard` (a sweep's workers judge their points in parallel)."""
        self._store(("guard", cfg, envelope), verdict)

    def cached_call(self, fn: Callable[..., Any], *args: Hashable) -> Any:
        """`fn(*args)` in the worker, cached and bounded like a verdict: for other pure analyses the
        server should not run on its own GIL (e.g. the bicycle's eigenvalues against speed).

        `fn` must be a module-level function (the worker imports it by name) and pure; `args`
        hashable and picklable, the result picklable and compact (it is kept in the cache). An
        exception of `fn` reaches the caller and is not cached.
        """
        return self._get(("call", fn.__module__, fn.__qualname__, args), fn, *args)

    def close(self) -> None:
        """Stop the worker (pending analyses are cancelled); idempotent."""
        with self._lock:
            self._closed = True
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    # --- the cache, the bound and the worker ---------------------------------------------------------

    def _get(self, key: Hashable, fn: Callable[..., Any], *args: Any) -> Any:
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                self.hits += 1
                return self._cache[key]
            shared = self._inflight.get(key)
        if shared is not None:  # the same configuration is being judged already: wait for that
            return self._wait(key, shared)
        if not self._slots.acquire(blocking=False):
            raise Busy("the stability guard is busy with other changes; nothing was changed, retry shortly")
        try:
            if self._pool is None and self.workers == 0:
                result = fn(*args)
                self._store(key, result)
                return result
            future = self._submit(fn, *args)
            with self._lock:
                self._inflight[key] = future
            try:
                return self._wait(key, future)
            finally:
                with self._lock:
                    self._inflight.pop(key, None)
        finally:
            self._slots.release()

    def _submit(self, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        with self._lock:
            if self._closed:
                raise Busy("the stability guard is shut down")
            if self._pool is None:
                self._pool = self._new_pool()
            pool = self._pool
        try:
            future = pool.submit(fn, *args)
        except BrokenProcessPool:
            self._replace(pool)
            raise Busy("the stability guard's worker had died and was restarted; nothing was changed, retry") from None
        with self._lock:
            if self._pool is pool:
                self._worker_processes.update(getattr(pool, "_processes", None) or {})
        return future

    def _wait(self, key: Hashable, future: Future[Any]) -> Any:
        try:
            result = future.result(timeout=self.timeout_s)
        except FutureTimeout:
            raise Busy(f"the stability guard did not answer within {self.timeout_s:g} s; nothing was changed") from None
        except BrokenProcessPool:
            with self._lock:
                pool = self._pool
            if pool is not None:
                self._replace(pool)
            raise Busy("the stability guard's worker died; it is restarted; nothing was changed, retry") from None
        self._store(key, result)
        return result

    def _store(self, key: Hashable, result: Any) -> None:
        with self._lock:
            if key not in self._cache:
                self.computed += 1
            self._cache[key] = result
            self._cache.move_to_end(key)
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)

    def _replace(self, broken: ProcessPoolExecutor) -> None:
        with self._lock:
            if self._pool is not broken or self._closed:
                return
            self._pool = self._new_pool()
            self.replaced += 1
            workers, self._worker_processes = self._worker_processes, {}
        # how its workers ended (the pool terminates the others once one died: SIGTERM); the pool's
        # own thread may be reaping them right now (its waitpid wins, ours then reads no code until
        # that thread has stored it), so give each a moment to report its code
        ended = []
        for pid, process in workers.items():
            process.join(0.5)
            deadline = time.monotonic() + 0.5
            while process.exitcode is None and time.monotonic() < deadline:
                time.sleep(0.01)
            if process.exitcode is not None:
                ended.append(f"{pid} {exit_how(process.exitcode)}")
        broken.shutdown(wait=False, cancel_futures=True)
        if self.on_event is not None:
            try:
                self.on_event("guard_worker_died", "guard_worker",
                              f"stability guard worker process ended ({', '.join(ended) or 'how: not known'}); a new one is "
                              f"started (replacement {self.replaced}); the change it was judging was answered 503, nothing changed")
            except Exception:  # noqa: BLE001 - the event is a report; the guard must go on
                pass

    def worker_pid(self) -> int | None:
        """The PID of a worker process, asked of the worker itself (None when computing in-process)."""
        if self.workers == 0:
            return None
        return int(self._submit(os.getpid).result(timeout=self.timeout_s))
