"""The shared memory between the loop process (the single writer) and the server (readers).

One shared-memory segment (a file in /dev/shm, mapped by both processes), created by the
server before it starts the loop process and kept across loop restarts (a restarted loop
continues every count, so readers never start over). It holds:

    live words    per-tick scalars: last tick time, ticks, the loop's pid and instance, flags
    telemetry     `controller.telemetry.TelemetryRing`: one row per tick
    timing        `controller.timing.LoopTiming`: period/lateness/compute/latency statistics
    events        `EventRing`: the loop's events as JSON in fixed slots
    snapshot      `SnapshotBlock`: the loop's status (safety, counters, …) as JSON, seqlocked
    can frames    `FrameRing`: raw CAN frames in and out (CAN backend), for can.asc

Every structure follows the same rule: the writer completes a record, then publishes its
count or version; it never waits for a reader; a reader checks stamps/versions and drops
(never returns) a record that was being overwritten while it copied. See
controller/telemetry.py for why that is enough on a machine with total store order (x86-64).
"""

from __future__ import annotations

import json
import math
import mmap
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controller.loop import Event
from controller.telemetry import TelemetryRing
from controller.timing import LoopTiming

# --- live words ---------------------------------------------------------------------------

LIVE_WORDS = 16
(W_LAST_TICK_MONO, W_TICKS, W_PID, W_INSTANCE, W_SAFE, W_FREE_RUN, W_STOPPING, W_STARTED_MONO,
 W_LAST_SAMPLE_T, W_HEARTBEAT_MONO) = range(10)
"""Word indices (float64): monotonic time of the last finished tick (s), ticks of this process,
its pid, the loop instance (restarts + 1), safe state 0/1, free-running 0/1, stopping 0/1,
monotonic start time (s), backend time of the last sample (s), monotonic time of the last
supervisor message the loop received (s)."""


class EventRing:
    """Events (JSON) in `slots` fixed slots of `slot_bytes`: [stamp i8][length i8][payload][stamp i8]."""

    HEADER = 64

    def __init__(self, buffer: Any, slots: int, slot_bytes: int = 1024, attach: bool = False) -> None:
        self.slots, self.slot_bytes = slots, slot_bytes
        self._count = np.ndarray((1,), np.int64, buffer, 0)
        self._raw = np.ndarray((slots, slot_bytes), np.uint8, buffer, self.HEADER)
        if not attach:
            self._count[0] = 0

    def release(self) -> None:
        del self._count, self._raw

    @staticmethod
    def nbytes(slots: int, slot_bytes: int = 1024) -> int:
        return EventRing.HEADER + slots * slot_bytes

    @property
    def count(self) -> int:
        return int(self._count[0])

    def append(self, event: Event) -> None:
        """Write one event (writer only); a detail too long for a slot is cut, and says so."""
        room = self.slot_bytes - 24
        payload = json.dumps(event.as_dict(), allow_nan=False, default=str).encode()
        if len(payload) > room:
            cut = dict(event.as_dict())
            cut["detail"] = str(cut["detail"])[: max(0, room - 200)] + " … (cut)"
            payload = json.dumps(cut, allow_nan=False, default=str).encode()[:room]
        n = int(self._count[0])
        slot = self._raw[n % self.slots]
        stamp = slot[:8].view(np.int64)
        head = np.array([n, len(payload)], dtype=np.int64).view(np.uint8)
        stamp[0] = -1  # being rewritten (a store of its own; see the telemetry ring's protocol)
        slot[8:16] = head[8:]
        slot[16:16 + len(payload)] = np.frombuffer(payload, np.uint8)
        slot[self.slot_bytes - 8:] = head[:8]
        stamp[0] = n  # complete
        self._count[0] = n + 1

    def since(self, index: int) -> tuple[list[dict[str, Any]], int, int]:
        """(events from `index` on, the next index to ask for, how many were lost to lapping)."""
        end = int(self._count[0])
        start = max(index, end - self.slots + 1, 0)
        lost = start - index if index < start else 0
        out: list[dict[str, Any]] = []
        for n in range(start, end):
            live = self._raw[n % self.slots]
            before = int(live[:8].view(np.int64)[0])  # the slot's stamp, loaded before the copy …
            slot = live.copy()
            after = int(live[:8].view(np.int64)[0])  # … and after it
            head = slot[:16].view(np.int64)
            tail = int(slot[self.slot_bytes - 8:].view(np.int64)[0])
            if before != n or after != n or tail != n or not 0 < int(head[1]) <= self.slot_bytes - 24:
                lost += 1  # overwritten while we copied
                continue
            out.append(json.loads(bytes(slot[16:16 + int(head[1])])))
        return out, end, lost


class SnapshotBlock:
    """One JSON document, replaced whole by the writer, read consistently (a seqlock on a version word)."""

    HEADER = 64

    def __init__(self, buffer: Any, capacity_bytes: int, attach: bool = False) -> None:
        self.capacity = capacity_bytes
        self._head = np.ndarray((2,), np.int64, buffer, 0)  # version (odd while writing), length
        self._data = np.ndarray((capacity_bytes,), np.uint8, buffer, self.HEADER)
        if not attach:
            self._head[:] = 0

    def release(self) -> None:
        del self._head, self._data

    @staticmethod
    def nbytes(capacity_bytes: int) -> int:
        return SnapshotBlock.HEADER + capacity_bytes

    def write(self, doc: dict[str, Any]) -> None:
        """Replace the document (writer only). A document too large is replaced by an error note."""
        payload = json.dumps(doc, allow_nan=False, default=str).encode()
        if len(payload) > self.capacity:
            payload = json.dumps({"error": f"snapshot of {len(payload)} bytes exceeds {self.capacity}"}).encode()
        version = int(self._head[0])
        self._head[0] = version + 1  # odd: being written
        self._data[: len(payload)] = np.frombuffer(payload, np.uint8)
        self._head[1] = len(payload)
        self._head[0] = version + 2

    def read(self, budget_s: float = 0.1) -> dict[str, Any] | None:
        """The last complete document (None before the first write).

        Retries while the writer is mid-write; the loop rewrites it every 50 ticks, so a few
        microseconds of retrying win. Only a writer rewriting it without pause for `budget_s`
        could starve a reader (then RuntimeError)."""
        deadline = time.monotonic() + budget_s
        pause = 0.0
        while True:
            v1 = int(self._head[0])
            if v1 == 0:
                return None
            if v1 % 2 == 0:
                length = int(self._head[1])
                data = bytes(self._data[: max(0, min(length, self.capacity))])
                if int(self._head[0]) == v1:
                    return json.loads(data)
            if time.monotonic() > deadline:
                break
            time.sleep(pause)
            pause = min(2 * pause + 1e-5, 1e-3)
        raise RuntimeError("loop status snapshot: the writer kept overwriting it")


FRAME_DTYPE = np.dtype([("stamp", "<i8"), ("t", "<f8"), ("arbitration_id", "<u4"), ("dlc", "u1"),
                        ("flags", "u1"), ("pad", "u1", 2), ("data", "u1", 8), ("stamp2", "<i8")])
FRAME_TX, FRAME_EXTENDED, FRAME_ERROR = 1, 2, 4


class FrameRing:
    """Raw CAN frames (in and out) of the CAN backend: the writer's tap, the server's can.asc."""

    HEADER = 64

    def __init__(self, buffer: Any, slots: int, attach: bool = False) -> None:
        self.slots = slots
        self._count = np.ndarray((1,), np.int64, buffer, 0)
        self._frames = np.ndarray((slots,), FRAME_DTYPE, buffer, self.HEADER)
        if not attach:  # fresh shared memory is zero-filled; slots are read only below the count
            self._count[0] = 0

    def release(self) -> None:
        del self._count, self._frames

    @staticmethod
    def nbytes(slots: int) -> int:
        return FrameRing.HEADER + slots * FRAME_DTYPE.itemsize

    @property
    def count(self) -> int:
        return int(self._count[0])

    def append(self, t_s: float, arbitration_id: int, data: bytes, flags: int) -> None:
        """One frame: wall time t_s (s since the epoch), id, payload (≤ 8 bytes), FRAME_* flags."""
        n = int(self._count[0])
        payload = bytes(data[:8]).ljust(8, b"\0")
        slot = n % self.slots
        stamps = self._frames["stamp"]
        stamps[slot] = -1  # being rewritten (a store of its own; see the telemetry ring's protocol)
        self._frames[slot] = (-1, t_s, arbitration_id, min(len(data), 8), flags, (0, 0), tuple(payload), n)
        stamps[slot] = n  # complete
        self._count[0] = n + 1

    def since(self, index: int) -> tuple[np.ndarray, int, int]:
        """(frames from `index` on as a structured array, next index, frames lost to lapping)."""
        end = int(self._count[0])
        start = max(index, end - self.slots + 1, 0)
        lost = start - index if index < start else 0
        idx = np.arange(start, end)
        slots = idx % self.slots
        before = self._frames["stamp"][slots]  # copies: the stamps before the records …
        block = self._frames[slots]
        after = self._frames["stamp"][slots]  # … and after them
        ok = (before == idx) & (after == idx) & (block["stamp2"] == idx)
        frames = block[ok]
        frames["stamp"] = idx[ok]  # the copy may hold the writer's −1 mark of a slot it finished since
        return frames, end, lost + int((~ok).sum())


@dataclass(frozen=True)
class ShmLayout:
    """Sizes of the regions (rows, ticks, slots, bytes)."""

    telemetry_rows: int = 1 << 17
    timing_ticks: int = 16384
    event_slots: int = 2048
    snapshot_bytes: int = 1 << 16
    frame_slots: int = 1 << 15

    def offsets(self) -> tuple[list[tuple[str, int, int]], int]:
        """[(region, offset, size)], total bytes; each region 64-byte aligned."""
        sizes = [
            ("live", LIVE_WORDS * 8),
            ("telemetry", TelemetryRing.nbytes(self.telemetry_rows)),
            ("timing", LoopTiming.nbytes(self.timing_ticks)),
            ("events", EventRing.nbytes(self.event_slots)),
            ("snapshot", SnapshotBlock.nbytes(self.snapshot_bytes)),
            ("frames", FrameRing.nbytes(self.frame_slots)),
        ]
        out, offset = [], 0
        for name, size in sizes:
            out.append((name, offset, size))
            offset += -(-size // 64) * 64
        return out, offset


SHM_DIR = Path("/dev/shm")
"""Where the segments live (Linux's POSIX shared memory)."""
SHM_PREFIX = "powersteer-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale_segments() -> list[str]:
    """Unlink segments whose creating server (the pid in the name) no longer runs; their names.

    A server killed with SIGKILL cannot unlink its segment (its loop process does, when it sees
    the server gone; this catches the case where both were killed)."""
    removed = []
    for path in SHM_DIR.glob(f"{SHM_PREFIX}*"):
        pid_text = path.name[len(SHM_PREFIX):].split("-", 1)[0]
        if pid_text.isdigit() and not _pid_alive(int(pid_text)):
            try:
                path.unlink()
                removed.append(path.name)
            except OSError:
                pass
    return removed


class LoopShm:
    """The segment and its regions. `create` in the server; `attach` by name in the loop process.

    Plain mmap of a file in /dev/shm rather than multiprocessing.shared_memory: the latter's
    resource tracker (Python 3.11) would unlink the segment when the loop process that merely
    attached it exits, and a restarted loop could not find it again.

    Args:
        path: the segment's file.
        layout: the region sizes (the same on both sides).
        period_s: the loop's nominal period (for the timing region), s.
        created: this side created (and will unlink) the segment.
    """

    def __init__(self, path: Path, layout: ShmLayout, period_s: float, created: bool) -> None:
        self.path, self.layout, self.created = path, layout, created
        regions, total = layout.offsets()
        fd = os.open(path, os.O_RDWR)
        try:
            self._mmap = mmap.mmap(fd, total)
        finally:
            os.close(fd)
        buf = memoryview(self._mmap)
        views = {name: buf[offset:offset + size] for name, offset, size in regions}
        attach = not created
        self.live = np.ndarray((LIVE_WORDS,), np.float64, views["live"])
        if created:
            self.live[:] = math.nan
        self.telemetry = TelemetryRing(layout.telemetry_rows, views["telemetry"], attach=attach)
        self.timing = LoopTiming(period_s, window_s=10.0, ring_ticks=layout.timing_ticks, buffer=views["timing"], attach=attach)
        self.events = EventRing(views["events"], layout.event_slots, attach=attach)
        self.snapshot = SnapshotBlock(views["snapshot"], layout.snapshot_bytes, attach=attach)
        self.frames = FrameRing(views["frames"], layout.frame_slots, attach=attach)
        self._views = [*views.values(), buf]

    @classmethod
    def create(cls, layout: ShmLayout, period_s: float) -> LoopShm:
        """A new segment named after this process (so a later sweep knows whose it was)."""
        sweep_stale_segments()
        _, total = layout.offsets()
        path = SHM_DIR / f"{SHM_PREFIX}{os.getpid()}-{secrets.token_hex(4)}"
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, total)
        finally:
            os.close(fd)
        return cls(path, layout, period_s, created=True)

    @classmethod
    def attach(cls, name: str, layout: ShmLayout, period_s: float) -> LoopShm:
        return cls(SHM_DIR / name, layout, period_s, created=False)

    @property
    def name(self) -> str:
        return self.path.name

    def unlink(self) -> None:
        """Remove the segment's name (the mappings stay valid until closed)."""
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass

    def close(self) -> None:
        """Drop every view, close the mapping, and unlink the segment if this side created it."""
        for region in (self.telemetry, self.timing, self.events, self.snapshot, self.frames):
            region.release()  # the numpy views into the mapping must go before it closes
        del self.live
        for view in self._views:
            view.release()
        self._views = []
        self._mmap.close()
        if self.created:
            self.unlink()
