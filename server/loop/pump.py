"""The telemetry pump: the server-side reader that hands new rows to recorders and the capture.

Nothing runs as a per-tick callback in the loop process: this thread, in the server, reads
the shared telemetry ring by index every `period_s` and gives each attached sink the block
of rows written since (a (n, len(FIELDS)) float64 array, FIELDS order, NaN where absent).
Rows the ring overwrote before the pump got to them (it holds 2^17 rows, over two minutes
at 1 kHz) are counted as `lost` and each sink is told (`Sink.lost`), so a recording says
where it has a hole instead of silently joining both sides of it.
"""

from __future__ import annotations

import logging
import threading
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from controller.telemetry import TelemetryRing

log = logging.getLogger("powersteer.pump")


class Sink(Protocol):
    """What the pump feeds: rows as they come, and the count of rows lost before them."""

    def offer_rows(self, rows: NDArray[np.float64], first_index: int) -> object: ...

    def lost(self, n_rows: int, at_index: int) -> object: ...


class TelemetryPump:
    """A thread reading `ring` by index for its sinks (see the module docstring).

    Args:
        ring: the loop's telemetry ring.
        period_s: wake-up period, s.
    """

    def __init__(self, ring: TelemetryRing, period_s: float = 0.01) -> None:
        self.ring = ring
        self.period_s = period_s
        self.next_index = ring.count
        self.lost_rows = 0
        self.sink_errors = 0
        self._sinks: tuple[Sink, ...] = ()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def attach(self, sink: Sink) -> int:
        """Feed `sink` from the rows not yet pumped on; returns the index of the first row it will get."""
        with self._lock:
            self._sinks = (*self._sinks, sink)
            return self.next_index

    def detach(self, sink: Sink) -> None:
        """Stop feeding `sink` (no effect if not attached). What was pumped before is delivered."""
        with self._lock:
            self._sinks = tuple(s for s in self._sinks if s is not sink)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="telemetry-pump", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Pump what is left once more, then stop."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self.pump()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.pump()

    def pump(self) -> int:
        """Move the rows written since the last pump to every sink; returns how many."""
        with self._lock:
            sinks = self._sinks
            window = self.ring.since(self.next_index)
            if window is None:
                return 0
            lost = window.first_index - self.next_index
            self.next_index = window.first_index + len(window)
        if lost > 0:
            self.lost_rows += lost
        rows = window.array()
        for sink in sinks:
            try:
                if lost > 0:
                    sink.lost(lost, window.first_index)
                sink.offer_rows(rows, window.first_index)
            except Exception:
                log.exception("telemetry sink failed; detached")
                self.sink_errors += 1
                self.detach(sink)
        return len(window)
