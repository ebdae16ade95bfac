"""Triggered capture: the seconds around an event, at full rate, saved from the telemetry ring.

The loop's telemetry ring (controller.telemetry, in shared memory) already holds the last
couple of minutes of ticks, so a capture keeps no copy of its own: `trigger` (any thread,
non-blocking) notes the ring's count, and a worker thread waits until the post-trigger
window has been written, copies the window out of the ring by index (the ring's stamps
guarantee whole rows) and writes it as an MCAP file through the same `McapSink` as the run
recording.

Where: with `writer_process` (the server's capture service), in a worker process of its own
at background priority. Encoding a capture is ≈ 0.3 s of Python per 11 000-row window (JSON per
tick, an MCAP message each); in the server's thread it held the interpreter lock against the
API, and every e-stop (a safe-state entry, so a capture) delayed the next e-stop over REST by
up to 0.4 s (benchmarks/loop_under_load.py, 2026-12-21). The writer is a `SupervisedPool` of one:
one that dies is replaced at once (the new one starts with the next capture), one that hangs is
killed; either is an event ("capture_writer_died", with how it ended) through `on_event`, and the
capture it held is not lost: the capture thread writes it itself. A file is written under a `.part` name
and renamed when complete, so a capture file is whole or absent.

Window of a trigger taken when `count` rows had been written: rows ``[count − pre, count + post)``
with ``pre = round(seconds · sample_hz)`` and ``post = round(post_s · sample_hz)``; so a trigger
raised right after tick k was written includes tick k as the last pre-trigger row. Rows the
ring no longer holds are left out (the file says the window is incomplete).
"""

from __future__ import annotations

import math
import os
import re
import threading
import time
from collections import deque
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Callable

import numpy as np

from controller.telemetry import TelemetryRing
from server.recording.mcap import McapSink
from server.supervised_pool import SupervisedPool, WorkerDeath, WorkerLost
from server.worker_exit import become_background_worker

WRITER_TIMEOUT_S = 30.0
"""Longest wait for the writer process's file, s (≈ 0.3 s of work; beyond: hung, written here)."""


@dataclass(frozen=True)
class _Trigger:
    index: int
    """Rows pushed when the trigger came (first post-trigger row index)."""
    t_s: float
    cause: str
    post_rows: int
    wall_time_s: float


def write_capture(path: Path, start_epoch_ns: int, metadata: dict[str, Any], trigger: _Trigger, rows: np.ndarray) -> Path:
    """The capture file at `path`: its trigger event, then every row (written as `path`.part, renamed)."""
    part = path.with_name(path.name + ".part")
    sink = McapSink(part, start_epoch_ns, metadata)
    try:
        sink.event(trigger.t_s, "capture_trigger", trigger.cause, "", trigger.wall_time_s)
        sink.ticks(rows)
    finally:
        sink.finish()
    os.replace(part, path)
    return path


class CaptureBuffer:
    """Saves the `seconds` before and up to `max_post_s` after each trigger from `source`, as MCAP.

    Args:
        source: the telemetry ring the windows are read from.
        seconds: pre-trigger history saved, s.
        sample_hz: tick rate, Hz (converts seconds to rows).
        out_dir: where capture files go (created on first save).
        metadata: copied into each capture file's metadata (with the trigger's details).
        max_post_s: longest post window a trigger may ask for, s (sizes the ring).
        start_epoch_ns: wall clock of t_s = 0, ns since the epoch (MCAP log times).
        poll_s: worker wake-up period, s.
        writer_process: encode and write the files in a worker process (module docstring).
        on_event: (kind, cause, detail) for the writer process's death; the server's event log's `add`
            (None: not recorded).
    """

    def __init__(
        self,
        source: TelemetryRing,
        seconds: float,
        sample_hz: float,
        out_dir: Path = Path("captures"),
        *,
        metadata: dict[str, Any] | None = None,
        max_post_s: float = 5.0,
        start_epoch_ns: int | None = None,
        poll_s: float = 0.05,
        max_pending: int = 32,
        writer_process: bool = False,
        on_event: Callable[[str, str, str], None] | None = None,
    ) -> None:
        if seconds <= 0 or sample_hz <= 0 or max_post_s < 0:
            raise ValueError("seconds and sample_hz must be positive, max_post_s non-negative")
        self.seconds = seconds
        self.sample_hz = sample_hz
        self.out_dir = Path(out_dir)
        self.metadata = dict(metadata or {})
        self.max_post_s = max_post_s
        self.start_epoch_ns = time.time_ns() if start_epoch_ns is None else int(start_epoch_ns)
        self.poll_s = poll_s
        self.max_pending = max_pending
        self.pre_rows = max(1, round(seconds * sample_hz))
        if self.pre_rows + math.ceil(max_post_s * sample_hz) >= source.capacity:
            raise ValueError(f"a window of {seconds} + {max_post_s} s does not fit the ring of {source.capacity} rows")
        self.source = source
        self._pending: deque[_Trigger] = deque()
        self.triggers_dropped = 0
        """Triggers refused because `max_pending` were waiting."""
        self.lost_count = 0
        """Captures that could not be saved (window overwritten, or a write error)."""
        self.saved: list[Path] = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0
        self.writer_process = writer_process
        self.on_event = on_event
        self._writer = SupervisedPool(1, become_background_worker, "capture writer", on_death=self._writer_died) if writer_process else None
        self.written_here = 0
        """Captures the writer process failed to write (died, hung) that this thread wrote instead."""

    def trigger(self, t_s: float, cause: str, post_s: float = 1.0) -> bool:
        """Ask for the window around now (sample time `t_s`, s) to be saved once `post_s` s more
        have been written. Non-blocking, any thread; returns False if refused (too many pending)."""
        if not 0 <= post_s <= self.max_post_s:
            raise ValueError(f"post_s must be within [0, {self.max_post_s}] s")
        if len(self._pending) >= self.max_pending:
            self.triggers_dropped += 1
            return False
        self._pending.append(_Trigger(self.source.count, float(t_s), str(cause), round(post_s * self.sample_hz), time.time()))
        return True

    # --- lifecycle -----------------------------------------------------------------------

    def start(self) -> None:
        """Start the saving worker."""
        if self._thread is not None:
            raise RuntimeError("capture buffer already started")
        self._thread = threading.Thread(target=self._run, name="capture", daemon=True)
        self._thread.start()

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Wait until no trigger is pending (True) or `timeout_s` passed (False). Not for the loop."""
        deadline = time.monotonic() + timeout_s
        while self._pending and time.monotonic() < deadline:
            time.sleep(0.005)
        return not self._pending

    def close(self, timeout_s: float = 10.0) -> list[Path]:
        """Stop; pending triggers are saved with whatever post window exists. Returns saved paths."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        else:
            self._save_ready(final=True)
        if self._writer is not None:
            self._writer.close()
        return list(self.saved)

    # --- worker --------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            self._save_ready(final=False)
            self._stop.wait(self.poll_s)
        self._save_ready(final=True)

    def _save_ready(self, final: bool) -> None:
        while self._pending:
            trig = self._pending[0]
            if not final and self.source.count < trig.index + trig.post_rows:
                return  # FIFO: later triggers wait for the earlier one (the ring is minutes long)
            try:
                window = self._copy(trig.index - self.pre_rows, trig.index + trig.post_rows)
                if window is None:
                    self.lost_count += 1
                    self.errors.append(f"capture at t={trig.t_s} s ({trig.cause}): window overwritten before it was copied")
                else:
                    self._write(trig, *window)
            except Exception as exc:  # noqa: BLE001 - a failed save must not kill the worker
                self.lost_count += 1
                self.errors.append(f"capture at t={trig.t_s} s ({trig.cause}): {exc!r}")
            self._pending.popleft()

    def _copy(self, start: int, end: int) -> tuple[np.ndarray, int] | None:
        """Rows [start, end) clipped to what the ring holds, and the first index; None if none is left."""
        window = self.source.since(max(start, 0), max_rows=end - max(start, 0))
        if window is None:
            return None
        return window.array(), window.first_index

    def _write(self, trig: _Trigger, rows: np.ndarray, first: int) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._seq += 1
        slug = re.sub(r"[^A-Za-z0-9_-]+", "_", trig.cause)[:40] or "trigger"
        path = self.out_dir / f"capture-{self._seq:03d}-{slug}.mcap"
        complete = first == trig.index - self.pre_rows and first + len(rows) == trig.index + trig.post_rows
        info = {
            "cause": trig.cause,
            "trigger_t_s": trig.t_s,
            "trigger_index": trig.index,
            "first_index": first,
            "rows": int(len(rows)),
            "pre_s": self.seconds,
            "post_s": trig.post_rows / self.sample_hz,
            "sample_hz": self.sample_hz,
            "complete_window": complete,
        }
        metadata = {**self.metadata, "capture": info}
        self.saved.append(self._write_file(path, metadata, trig, rows))

    def _write_file(self, path: Path, metadata: dict[str, Any], trig: _Trigger, rows: np.ndarray) -> Path:
        if self._writer is not None:
            future = self._writer.submit(write_capture, path, self.start_epoch_ns, metadata, trig, rows)
            try:
                return self._writer.result(future, WRITER_TIMEOUT_S)
            except (WorkerLost, FutureTimeout) as exc:
                if isinstance(exc, FutureTimeout):  # hung: killed (a new one for the next capture), this one written here
                    self._writer.kill(future, f"no answer within {WRITER_TIMEOUT_S:g} s")
                self.written_here += 1
                self.errors.append(f"capture writer process failed ({type(exc).__name__}); {path.name} written by the server")
        return write_capture(path, self.start_epoch_ns, metadata, trig, rows)

    @property
    def writer_pid(self) -> int | None:
        """The writer process's PID (None before the first capture, after its death until the next,
        or without `writer_process`)."""
        pids = self._writer.pids() if self._writer is not None else []
        return pids[0] if pids else None

    def _writer_died(self, death: WorkerDeath) -> None:
        if self.on_event is not None:
            self.on_event("capture_writer_died", "capture_writer",
                          f"capture writer process ended ({death.describe()}); a capture it held is written by the server; "
                          f"a new one starts with the next capture (replacement {death.replacement})")
