"""The stability guard as a service: cached verdicts, computed in a worker process of its own.

Every configuration change is judged by `server.loop.verdict.judge` (the free handlebar and a
search over the bike's envelope: ≈ 380 small eigenvalue problems, 0.1 s on a quiet core and
0.5 s on a busy one). Run in the server, that is Python holding the server's GIL for most of
the time, so a tuning session (a slider sending a PATCH per step) slowed the e-stop, the view
and every other request. `StabilityGuard` moves the analysis into one worker process
(`workers=1`, the default of the server), keeps the verdicts of recent configurations (the
guard is a pure function of the configuration: an experiment restoring the configuration of
before, a slider dragged back, a preview followed by Apply cost nothing the second time), and
bounds the work queued: with `max_pending` analyses waiting, a further one is refused with
`Busy` (503, nothing changed) instead of queueing behind seconds of others.

A worker that dies (killed, out of memory) is replaced at once, idle or not
(`server.supervised_pool`; the new one starts with the next analysis); an analysis that was in
flight is answered `Busy`. The death is an event ("guard_worker_died", with how it ended) through
`on_event`, the server's event log. `workers=0` computes in the calling thread (with the cache and
the bound): for tools and tests that do not start a server.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any
from collections.abc import Callable, Hashable

from controller.assist import AssistConfig
from controller.robustness import DEFAULT_ENVELOPE, FULL_SEARCH, GUARD_SEARCH, Envelope, RobustReport, SearchSettings, robust_stability
from server.errors import Busy
from server.loop.verdict import GuardVerdict, judge, refusal
from server.supervised_pool import SupervisedPool, WorkerDeath, WorkerLost
from server.worker_exit import become_background_worker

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
        self._cache_size = cache_size
        self._cache: OrderedDict[Hashable, Any] = OrderedDict()
        self._inflight: dict[Hashable, Future[Any]] = {}
        self._lock = threading.Lock()
        self._slots = threading.BoundedSemaphore(max_pending)
        self._pool = SupervisedPool(workers, _init_worker, "stability guard worker", on_death=self._died) if workers else None
        self._closed = False
        self.computed = 0
        """Analyses actually run (cache misses)."""
        self.hits = 0
        """Verdicts answered from the cache."""

    @property
    def replaced(self) -> int:
        """Worker pools replaced after a worker died."""
        return self._pool.replaced if self._pool is not None else 0

    # --- what callers use -----------------------------------------------------------------------

    def verdict(self, cfg: AssistConfig, envelope: Envelope = DEFAULT_ENVELOPE) -> GuardVerdict:
        """The guard's verdict on `cfg` (cached); `Busy` if too much analysis is queued or the worker failed."""
        return self._get(("guard", cfg, envelope), judge, cfg, envelope)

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
        self._closed = True
        if self._pool is not None:
            self._pool.close()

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
            if self._pool is None:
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
        assert self._pool is not None
        if self._closed:
            raise Busy("the stability guard is shut down")
        return self._pool.submit(fn, *args)

    def _wait(self, key: Hashable, future: Future[Any]) -> Any:
        assert self._pool is not None
        try:
            result = self._pool.result(future, timeout=self.timeout_s)
        except FutureTimeout:
            raise Busy(f"the stability guard did not answer within {self.timeout_s:g} s; nothing was changed") from None
        except WorkerLost:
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

    def _died(self, death: WorkerDeath) -> None:
        if self.on_event is not None:
            self.on_event("guard_worker_died", "guard_worker",
                          f"stability guard worker process ended ({death.describe()}); a new one starts with the next "
                          f"analysis (replacement {death.replacement}); a change it was judging then was answered 503, nothing changed")

    def worker_pid(self) -> int | None:
        """The PID of a worker process, asked of the worker itself (None when computing in-process)."""
        if self._pool is None:
            return None
        return int(self._pool.result(self._submit(os.getpid), timeout=self.timeout_s))
