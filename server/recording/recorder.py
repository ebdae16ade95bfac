"""Recording one run: rows are handed over without blocking; a writer thread files them.

The telemetry pump (server/loop/pump.py) reads the loop's shared ring and calls
`Recorder.offer_rows` with each new block; `offer` appends a row to a bounded deque (no
lock, no I/O) or, when the deque is full, drops the row and counts it in `overflow_count`.
Ticks the ring overwrote before the pump read them arrive as `lost`, are counted in
`rows_lost` and become a ``telemetry_lost`` event in the file. The writer thread wakes every
`poll_s`, writes what is queued to the MCAP file and the CSV, and every `flush_interval_s`
closes the MCAP chunk and flushes both files, so a killed process loses at most that much.
Drops are never silent: each flush that sees new drops writes a ``recorder_overflow`` event,
and `close` writes a ``recorder_closed`` event with the totals.

Why a deque and not `queue.Queue`: `deque.append` / `popleft` are atomic under the GIL, and
with one producer the length check cannot be overtaken (the consumer only shrinks the deque),
so the producer never waits on the writer's lock.

The writer works in batches of at most `max_batch` rows and yields the GIL between them, so
the server's other threads (requests, the view) are never held up for long (≈ 18 µs per row
on the dev VM). The loop itself runs in its own process and never waits for any of this.
See benchmarks/recording_cost.py.

Run directory (see docs/recording.md)::

    run_dir/run.mcap        primary record (ticks, events, configs, metadata)
    run_dir/ticks.csv       the ticks again, header = FIELDS
    run_dir/can.asc         raw CAN traffic, if the backend attaches `open_can_logger`
    run_dir/captures/*.mcap triggered windows, if a `CaptureBuffer` saves there
"""

from __future__ import annotations

import copy
import json
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Sequence

from controller.telemetry import FIELDS
from server.plain import plain
from server.recording.csv_file import CsvSink
from server.recording.mcap import SUMMARY_METADATA_NAME, McapSink

_N_FIELDS = len(FIELDS)
MCAP_NAME = "run.mcap"
CSV_NAME = "ticks.csv"


class RecorderError(RuntimeError):
    """The writer thread failed (disk full, permission...); raised by `Recorder.close`."""


@dataclass(frozen=True)
class RecorderStats:
    """A snapshot of a recorder's counters."""

    rows_offered: int
    """`offer` calls while open."""
    rows_written: int
    """Rows handed to the file writers."""
    rows_flushed: int
    """Rows that had reached the OS at the last flush (what a process kill cannot lose)."""
    overflow_count: int
    """Rows dropped because the queue was full (= offered − written once closed)."""
    rows_lost: int
    """Ticks the loop's telemetry ring overwrote before the pump read them (never offered: a hole in
    the file, marked by ``telemetry_lost`` events)."""
    events_written: int
    events_dropped: int
    """Events refused because the event queue was full."""
    bad_rows: int
    """Rows of the wrong length, padded with NaN or cut to `FIELDS`."""
    bytes: int
    """MCAP + CSV bytes on disk at the last flush."""
    mcap_path: Path
    csv_path: Path | None
    error: str | None
    """The writer thread's failure, if any."""


class Recorder:
    """Records one run into `run_dir` (created if missing).

    Args:
        run_dir: directory of this run.
        metadata: run conditions, parameters, software version, … (JSON-able; written first,
            so even a crashed file has it). ``start_epoch_ns`` and the field list are added.
        queue_rows: capacity of the hand-over queue, rows (20000 = 20 s at 1 kHz).
        start_epoch_ns: wall clock of sample time t_s = 0, ns since the Unix epoch (default: now).
        flush_interval_s: at most this much is lost on a kill, s.
        poll_s: writer wake-up period, s.
        max_batch: rows written per GIL hold of the writer thread.
        write_csv: also write ticks.csv.
        event_queue: capacity of the event/config queue.
    """

    def __init__(
        self,
        run_dir: Path,
        metadata: dict[str, Any],
        queue_rows: int = 20000,
        *,
        start_epoch_ns: int | None = None,
        flush_interval_s: float = 0.5,
        poll_s: float = 0.01,
        max_batch: int = 20,
        write_csv: bool = True,
        event_queue: int = 10000,
    ) -> None:
        if queue_rows < 1:
            raise ValueError("queue_rows must be at least 1")
        self.run_dir = Path(run_dir)
        self.metadata = copy.deepcopy(metadata)
        self.queue_rows = queue_rows
        self.start_epoch_ns = time.time_ns() if start_epoch_ns is None else int(start_epoch_ns)
        self.flush_interval_s = flush_interval_s
        self.poll_s = poll_s
        self.max_batch = max(1, max_batch)
        self.write_csv = write_csv
        self.event_queue = event_queue
        self.mcap_path = self.run_dir / MCAP_NAME
        self.csv_path: Path | None = self.run_dir / CSV_NAME if write_csv else None

        # Loop-thread side: only these are touched by offer().
        self._rows: deque[Sequence[float | None]] = deque()
        self.overflow_count = 0
        self.rows_offered = 0
        self.rows_lost = 0
        self._last_t_s: float | None = float("nan")
        self._closed = False
        # Other threads (events, configs) share a second deque: ("event"|"config", payload).
        self._side: deque[tuple[str, Any]] = deque()
        self.events_dropped = 0

        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._mcap: McapSink | None = None
        self._csv: CsvSink | None = None
        self._rows_written = 0
        self._rows_flushed = 0
        self._events_written = 0
        self._overflow_reported = 0
        self._bytes = 0
        self._error: BaseException | None = None
        self._last_config: Any = None
        self.bad_rows = 0
        """Rows of the wrong length (padded with NaN / cut to `FIELDS`)."""

    # --- the telemetry pump's side ---------------------------------------------------------

    def offer_rows(self, rows: Any, first_index: int) -> int:
        """Queue a block of ticks ((n, len(FIELDS)) array, the pump's call); returns how many were taken."""
        taken = 0
        for row in rows.tolist():  # Python floats: exact repr in the files
            taken += self.offer(row)
        return taken

    def lost(self, n_rows: int, at_index: int) -> None:
        """The loop's ring overwrote `n_rows` ticks before they reached this recorder: count them, say so in the file."""
        if self._closed:
            return
        self.rows_lost += n_rows
        self.event(None, "telemetry_lost", "ring",
                   f"{n_rows} ticks (from tick {at_index - n_rows}) were overwritten in the loop's ring before they were recorded")

    def offer(self, row: Sequence[float | None]) -> bool:
        """Queue one tick (values in `FIELDS` order) for writing. Never blocks, never does I/O.

        Returns False if the row was dropped (queue full → counted in `overflow_count`; or the
        recorder is closed → not counted). Keep `row` unchanged afterwards (it is not copied).
        """
        if self._closed:
            return False
        self.rows_offered += 1
        if len(self._rows) >= self.queue_rows:
            self.overflow_count += 1
            return False
        self._rows.append(row)
        self._last_t_s = row[0]
        return True

    def event(self, t_s: float | None, kind: str, cause: str, detail: str | dict[str, Any] = "", *, wall_time_s: float | None = None) -> bool:
        """Record an event (safe-state entry, fault, config change…). Non-blocking, any thread.

        Args:
            t_s: sample time, s since run start; None = the newest offered row's time.
            detail: text, or a dict stored as its JSON text.
            wall_time_s: wall clock, s since the epoch (default now).
        Returns False if the event queue was full (counted in `events_dropped`).
        """
        payload = (t_s, kind, cause, dict(detail) if isinstance(detail, dict) else str(detail), time.time() if wall_time_s is None else wall_time_s)
        return self._put_side("event", payload)

    def config(self, t_s: float | None, config_dict: dict[str, Any]) -> bool:
        """Record the configuration in force from `t_s` on (None = newest row's time).

        Identical consecutive configurations are written once. The dict is deep-copied here,
        so call it from the thread that owns the change (not the 1 kHz path if avoidable).
        """
        return self._put_side("config", (t_s, copy.deepcopy(config_dict)))

    def _put_side(self, kind: str, payload: Any) -> bool:
        if self._closed:
            return False
        if len(self._side) >= self.event_queue:
            self.events_dropped += 1
            return False
        # Resolve "now" at call time: by write time newer rows may have arrived.
        if payload[0] is None:
            payload = (self._last_t_s, *payload[1:])
        self._side.append((kind, payload))
        return True

    # --- lifecycle -----------------------------------------------------------------------

    def start(self) -> None:
        """Create the files (errors surface here, in the caller's thread) and start the writer."""
        if self._thread is not None:
            raise RuntimeError("recorder already started")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        meta = dict(self.metadata)
        meta.setdefault("fields", list(FIELDS))
        meta["start_epoch_ns"] = self.start_epoch_ns
        self._mcap = McapSink(self.mcap_path, self.start_epoch_ns, meta)
        if self.csv_path is not None:
            self._csv = CsvSink(self.csv_path)
        self._bytes = self._mcap.bytes_flushed + (self._csv.bytes_flushed if self._csv else 0)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 10.0) -> RecorderStats:
        """Stop accepting, drain the queue, write the closing event and summary, finalise files.

        Call after the loop has stopped offering. Raises `RecorderError` if the writer failed.
        """
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RecorderError(f"writer did not finish within {timeout_s} s")
        if self._error is not None:
            raise RecorderError(f"recording failed: {self._error!r}") from self._error
        return self.stats

    @property
    def stats(self) -> RecorderStats:
        """Counters now (safe from any thread; values may be a few ms stale)."""
        return RecorderStats(
            rows_offered=self.rows_offered,
            rows_written=self._rows_written,
            rows_flushed=self._rows_flushed,
            overflow_count=self.overflow_count,
            rows_lost=self.rows_lost,
            events_written=self._events_written,
            events_dropped=self.events_dropped,
            bad_rows=self.bad_rows,
            bytes=self._bytes,
            mcap_path=self.mcap_path,
            csv_path=self.csv_path,
            error=None if self._error is None else repr(self._error),
        )

    # --- writer thread -------------------------------------------------------------------

    def _run(self) -> None:
        try:
            next_flush = time.monotonic() + self.flush_interval_s
            while True:
                stopping = self._stop.is_set()  # read first: everything queued before it is drained below
                self._write_side()
                n = self._write_rows(self.max_batch)
                if time.monotonic() >= next_flush:
                    self._flush()
                    next_flush = time.monotonic() + self.flush_interval_s
                if stopping and not self._rows and not self._side:
                    break
                if n >= self.max_batch:
                    time.sleep(0)  # let the request threads and the view have the GIL between batches
                else:
                    self._stop.wait(self.poll_s)
            self._finish()
        except BaseException as exc:  # noqa: BLE001 - reported via stats/close; the producer must not care
            self._error = exc
            self._abandon()

    def _write_rows(self, limit: int) -> int:
        assert self._mcap is not None
        n = 0
        rows = self._rows
        while n < limit and rows:
            row = rows.popleft()
            if len(row) != _N_FIELDS:  # a caller bug: keep the file rectangular, count it
                row = (tuple(row) + (float("nan"),) * _N_FIELDS)[:_N_FIELDS]
                self.bad_rows += 1
            self._mcap.tick(row)
            if self._csv is not None:
                self._csv.tick(row)
            n += 1
        self._rows_written += n
        return n

    def _write_side(self) -> None:
        assert self._mcap is not None
        while self._side:
            kind, payload = self._side.popleft()
            try:
                self._write_one_side(kind, payload)
            except (TypeError, ValueError) as exc:  # an unencodable event must not stop the recording
                self._mcap.event(self._last_t_s, "recorder_bad_event", kind, repr(exc), time.time())
                self._events_written += 1

    def _write_one_side(self, kind: str, payload: Any) -> None:
        assert self._mcap is not None
        if kind == "event":
            t_s, ev_kind, cause, detail, wall = payload
            text = detail if isinstance(detail, str) else _json_text(detail)
            self._mcap.event(t_s, ev_kind, cause, text, wall)
            self._events_written += 1
        else:
            t_s, cfg = payload
            if cfg != self._last_config:
                self._mcap.config(t_s, cfg)
                self._last_config = cfg

    def _report_overflow(self) -> None:
        total = self.overflow_count
        if total != self._overflow_reported:
            assert self._mcap is not None
            dropped = total - self._overflow_reported
            self._overflow_reported = total
            detail = _json_text({"dropped": dropped, "total": total, "queue_rows": self.queue_rows})
            self._mcap.event(self._last_t_s, "recorder_overflow", "queue_full", detail, time.time())
            self._events_written += 1

    def _flush(self) -> None:
        assert self._mcap is not None
        self._report_overflow()
        written = self._rows_written
        self._mcap.flush()
        if self._csv is not None:
            self._csv.flush()
        self._rows_flushed = written
        self._bytes = self._mcap.bytes_flushed + (self._csv.bytes_flushed if self._csv else 0)

    def _finish(self) -> None:
        assert self._mcap is not None
        self._report_overflow()
        totals = {
            "rows_offered": self.rows_offered,
            "rows_written": self._rows_written,
            "overflow_count": self.overflow_count,
            "rows_lost": self.rows_lost,
            "events_dropped": self.events_dropped,
            "bad_rows": self.bad_rows,
        }
        self._mcap.event(self._last_t_s, "recorder_closed", "close", _json_text(totals), time.time())
        self._events_written += 1
        self._mcap.metadata(SUMMARY_METADATA_NAME, {**totals, "end_wall_time_s": time.time()})
        self._flush()
        self._mcap.finish()
        if self._csv is not None:
            self._csv.close()
        self._bytes = self.mcap_path.stat().st_size + (self.csv_path.stat().st_size if self.csv_path else 0)

    def _abandon(self) -> None:
        """After a writer failure: close what can be closed; the loop keeps offering into a queue
        nobody drains, which then fills and counts overflow — visible in stats."""
        for closer in (getattr(self._mcap, "finish", None), getattr(self._csv, "close", None)):
            try:
                if closer is not None:
                    closer()
            except Exception:  # noqa: BLE001 - closing the rest matters more than why one closer failed
                pass


def _json_text(value: dict[str, Any]) -> str:
    """Sorted, strict JSON text of a detail dict (NaN → null)."""
    return json.dumps(plain(value), sort_keys=True, allow_nan=False)
