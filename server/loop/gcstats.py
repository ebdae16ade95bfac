"""Pauses of Python's cyclic garbage collector, per generation, for GET /api/status.

A collection stops every thread of the process, the loop thread included, so its length is
one of the things that can make a tick late. `GcPauses.install()` adds a `gc.callbacks`
hook that times each collection (two `perf_counter` calls and a few additions: well under a
µs of overhead per collection, and collections happen a few times a second).
"""

from __future__ import annotations

import gc
import threading
import time
from typing import Any

SLOW_PAUSE_S = 100e-6
"""Collections longer than this are counted separately (a tenth of the 1 kHz period), s."""


class GcPauses:
    """Count, total, max and slow count of collector pauses per generation (0, 1, 2)."""

    def __init__(self) -> None:
        self._start: float | None = None
        self.count = [0, 0, 0]
        self.total_s = [0.0, 0.0, 0.0]
        self.max_s = [0.0, 0.0, 0.0]
        self.slow = [0, 0, 0]
        self.last_slow_t: float | None = None
        self.frozen_objects = 0
        """Objects moved out of the collector by gc.freeze() (set by whoever froze: counting walks them all)."""
        self._installed = False
        self._lock = threading.Lock()

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        # Called with the GIL held by the collecting thread; no allocation beyond floats.
        if phase == "start":
            self._start = time.perf_counter()
            return
        if self._start is None:
            return
        pause = time.perf_counter() - self._start
        self._start = None
        gen = int(info.get("generation", 2))
        gen = gen if 0 <= gen <= 2 else 2
        self.count[gen] += 1
        self.total_s[gen] += pause
        if pause > self.max_s[gen]:
            self.max_s[gen] = pause
        if pause > SLOW_PAUSE_S:
            self.slow[gen] += 1
            self.last_slow_t = time.time()

    def install(self) -> GcPauses:
        with self._lock:
            if not self._installed:
                gc.callbacks.append(self._callback)
                self._installed = True
        return self

    def uninstall(self) -> None:
        with self._lock:
            if self._installed:
                gc.callbacks.remove(self._callback)
                self._installed = False

    def freeze(self, collect_first: bool) -> None:
        """gc.freeze() (after a full collection if `collect_first`) and note how many objects it froze."""
        if collect_first:
            gc.collect()
        gc.freeze()
        self.frozen_objects = gc.get_freeze_count()  # O(frozen objects): once, never per snapshot

    def reset(self) -> None:
        self.count, self.total_s, self.max_s, self.slow = [0, 0, 0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0, 0, 0]

    def snapshot(self) -> dict[str, Any]:
        """Plain data: per generation count, total_s, max_s, slow (> SLOW_PAUSE_S); frozen objects."""
        return {
            "generations": [
                {"count": self.count[g], "total_s": self.total_s[g], "max_s": self.max_s[g], "slow": self.slow[g]}
                for g in range(3)
            ],
            "slow_pause_s": SLOW_PAUSE_S,
            "frozen_objects": self.frozen_objects,
            "enabled": gc.isenabled(),
        }
