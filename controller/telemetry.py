"""The telemetry row (one per tick) and a ring of them: one writer, any number of readers.

The row layout is defined here once (`FIELDS`); the loop builds rows with `telemetry_row`,
every reader (REST state, recording, capture, live view) reads the ring by tick index.

`TelemetryRing` lives on a caller-provided buffer, so the same code serves a ring in this
process's memory and one in shared memory between the loop process and the server. Every
slot is ``[stamp, FIELDS…, stamp]`` with stamp = the row's tick index, and a header holds
the count of rows written. The first stamp is a per-slot sequence word: the writer marks the
slot as being rewritten (stamp −1) in a store of its own, then writes the fields and the last
stamp, then the first stamp in a store of its own, then publishes the count; it never waits
for a reader. A reader loads the first stamps, copies the rows, loads the first stamps again,
and keeps only rows whose stamps equal the index it expected all three times: a row the writer
touched between the two loads fails that check, so a reader never returns a torn row, only
fewer rows. The order of the stores *within* one copy is not relied on (memcpy may write a
row's end before its start); only the order of separate stores and of separate loads is, as
x86-64's total store order gives it. Nothing here starts a thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.sample import SensorSample

FIELDS: tuple[str, ...] = (
    "t_s",
    "theta_h_rad",
    "theta_m_rad",
    "rider_torque_nm",
    "rider_torque_est_nm",
    "assist_cmd_nm",
    "assist_torque_nm",
    "roll_rad",
    "roll_rate_rad_s",
    "speed_m_s",
    "safe_state",
)
"""Columns, SI units as named; absent values (no IMU, no torque sensor, no wheel-speed sensor) are NaN;
safe_state is 0/1. Readers address columns by name (`COLUMN`), never by position."""

N_FIELDS = len(FIELDS)
COLUMN: dict[str, int] = {name: i for i, name in enumerate(FIELDS)}
"""Column index of each field."""

Row = tuple[float | None, ...]
"""One row in `FIELDS` order (None where absent; stored as NaN)."""


def telemetry_row(
    sample: SensorSample | None, estimate_nm: float, command_nm: float, applied_nm: float, safe: bool
) -> Row:
    """The row of one tick: the sample (None when read() failed), T̂_H, the law's T_M and the applied T_M (N·m)."""
    flag = 1.0 if safe else 0.0
    if sample is None:
        return (None, None, None, None, None, None, applied_nm, None, None, None, flag)
    return (
        sample.t_s,
        sample.theta_h_rad,
        sample.theta_m_rad,
        sample.rider_torque_nm,
        estimate_nm,
        command_nm,
        applied_nm,
        sample.roll_rad,
        sample.roll_rate_rad_s,
        sample.speed_m_s,
        flag,
    )


def state_body(row: dict[str, float] | None, tick: int) -> dict[str, Any]:
    """GET /api/state body from the newest row (None before the first tick): NaN → None, safe_state → bool."""
    if row is None:
        body: dict[str, Any] = dict.fromkeys(FIELDS)
        body["safe_state"] = None
    else:
        body = {name: (value if math.isfinite(value) else None) for name, value in row.items()}
        body["safe_state"] = bool(row["safe_state"] >= 0.5)
    body["tick"] = tick
    return body


@dataclass(frozen=True)
class Window:
    """A copied window: `data[name]` is a 1-D array per field, oldest first."""

    data: dict[str, NDArray[np.float64]]
    first_index: int
    """Tick index (since start) of the first row."""

    def __len__(self) -> int:
        return len(self.data["t_s"])

    def array(self) -> NDArray[np.float64]:
        """The rows as one (n, N_FIELDS) array in `FIELDS` order."""
        return np.column_stack([self.data[name] for name in FIELDS]) if len(self) else np.empty((0, N_FIELDS))


_HEADER_WORDS = 8  # int64 words before the rows: [count, capacity, n_fields, 0…]
_WIDTH = N_FIELDS + 2  # stamp, FIELDS, stamp


class TelemetryRing:
    """Ring of `capacity` rows of `FIELDS` (float64) on `buffer` (see the module docstring).

    Args:
        capacity: rows kept (≥ 2).
        buffer: writable buffer of at least `nbytes(capacity)` bytes (e.g. a SharedMemory's
            `buf`); None allocates one in this process. A ring attached to a buffer another
            ring wrote (`attach=True`) reads that ring's rows.
        attach: read an existing ring on `buffer` instead of initialising it.
    """

    def __init__(self, capacity: int, buffer: Any | None = None, attach: bool = False) -> None:
        if capacity < 2:
            raise ValueError("capacity must be at least 2")
        self.capacity = capacity
        if buffer is None:
            buffer = bytearray(self.nbytes(capacity))
        self._header = np.ndarray((_HEADER_WORDS,), dtype=np.int64, buffer=buffer, offset=0)
        self._rows = np.ndarray((capacity, _WIDTH), dtype=np.float64, buffer=buffer, offset=_HEADER_WORDS * 8)
        if attach:
            if int(self._header[1]) != capacity or int(self._header[2]) != N_FIELDS:
                raise ValueError(f"buffer holds a ring of {int(self._header[1])}×{int(self._header[2])}, not {capacity}×{N_FIELDS}")
        else:  # the rows need no initialisation: a reader only looks below the count, by stamp
            self._header[:] = 0
            self._header[1], self._header[2] = capacity, N_FIELDS
        self._slot_values: list[float | None] = [0.0] * (_WIDTH - 1)  # the writer's scratch row: FIELDS, then the last stamp

    def release(self) -> None:
        """Let go of the buffer (before a shared-memory segment is closed); the ring is unusable after."""
        del self._header, self._rows

    @staticmethod
    def nbytes(capacity: int) -> int:
        """Bytes a ring of `capacity` rows needs."""
        return _HEADER_WORDS * 8 + capacity * _WIDTH * 8

    @property
    def count(self) -> int:
        """Rows written since start (monotonic)."""
        return int(self._header[0])

    def append(self, row: Row) -> None:
        """Write one tick (values in `FIELDS` order; None → NaN). Writer only; never blocks."""
        count = int(self._header[0])
        values = self._slot_values
        stamp = float(count)
        values[:-1] = row
        values[-1] = stamp
        slot = self._rows[count % self.capacity]
        slot[0] = -1.0  # being rewritten: readers reject the slot from here on (a store of its own)
        slot[1:] = values  # numpy stores None as NaN in a float64 row
        slot[0] = stamp  # complete (a store of its own, after the fields)
        self._header[0] = count + 1

    def latest(self) -> dict[str, float] | None:
        """The newest row as a dict, or None before the first tick."""
        window = self.last(1)
        if window is None:
            return None
        return {name: float(values[0]) for name, values in window.data.items()}

    def last(self, n: int) -> Window | None:
        """Copy of the newest `n` rows (fewer if fewer exist or were being overwritten), or None if empty."""
        end = int(self._header[0])
        if end == 0 or n <= 0:
            return None
        return self._copy(max(end - n, 0), end)

    def since(self, index: int, max_rows: int | None = None) -> Window | None:
        """Rows from tick `index` on (clamped to what the ring still holds), at most `max_rows`."""
        end = int(self._header[0])
        start = max(index, end - self.capacity + 1, 0)
        if max_rows is not None:
            end = min(end, start + max_rows)
        if end <= start:
            return None
        return self._copy(start, end)

    def _copy(self, start: int, end: int) -> Window | None:
        """Rows [start, end) with valid stamps: the longest valid run ending at `end − 1`."""
        start = max(start, end - self.capacity + 1)
        idx = np.arange(start, end)
        slots = idx % self.capacity
        before = self._rows[slots, 0]  # fancy indexing copies: the sequence words, loaded first
        block = self._rows[slots]
        after = self._rows[slots, 0]  # and again, after the rows
        expected = idx.astype(np.float64)
        valid = (before == expected) & (after == expected) & (block[:, -1] == expected)
        if not valid.all():
            # Rows the writer lapped during the copy are the oldest ones; keep the valid suffix.
            bad = np.nonzero(~valid)[0]
            keep = int(bad[-1]) + 1
            block, start = block[keep:], start + keep
            if block.shape[0] == 0:
                return None
        return Window({name: block[:, i + 1] for i, name in enumerate(FIELDS)}, first_index=start)
