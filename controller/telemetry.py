"""A fixed-size ring of per-tick samples: one writer (the loop thread), any number of readers.

The loop appends one row per tick without allocating or locking; readers (the live view,
REST) copy a recent window and check that the writer did not lap them while they copied
(a sequence-count check in the manner of a seqlock). Nothing here starts a thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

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
    "safe_state",
)
"""Columns, SI units as named; absent values (no IMU, no torque sensor) are NaN; safe_state is 0/1."""


@dataclass(frozen=True)
class Window:
    """A copied window: `data[name]` is a 1-D array per field, oldest first."""

    data: dict[str, NDArray[np.float64]]
    first_index: int
    """Tick index (since start) of the first row."""

    def __len__(self) -> int:
        return len(self.data["t_s"])


class TelemetryRing:
    """Ring of `capacity` rows of `FIELDS` (float64)."""

    def __init__(self, capacity: int) -> None:
        if capacity < 2:
            raise ValueError("capacity must be at least 2")
        self.capacity = capacity
        self._rows = np.full((capacity, len(FIELDS)), math.nan)
        self._count = 0  # rows ever written; the writer bumps it after the row is complete

    @property
    def count(self) -> int:
        """Rows written since start (monotonic)."""
        return self._count

    def append(self, row: tuple[float, ...]) -> None:
        """Write one tick (values in `FIELDS` order; None → NaN). Loop thread only."""
        slot = self._count % self.capacity
        self._rows[slot] = row  # numpy stores None in a float64 array as NaN (the same NaN as math.nan)
        self._count += 1

    def latest(self) -> dict[str, float] | None:
        """The newest row as a dict, or None before the first tick."""
        window = self.last(1)
        if window is None:
            return None
        return {name: float(values[0]) for name, values in window.data.items()}

    def last(self, n: int) -> Window | None:
        """Copy of the newest `n` rows (fewer if fewer exist), or None if empty."""
        for _ in range(8):
            end = self._count
            if end == 0:
                return None
            n_eff = min(n, end, self.capacity - 1)
            start = end - n_eff
            idx = np.arange(start, end) % self.capacity
            block = self._rows[idx].copy()
            # The writer may have overwritten our oldest rows while we copied: retry.
            if self._count - start < self.capacity:
                return Window({name: block[:, i] for i, name in enumerate(FIELDS)}, first_index=start)
        raise RuntimeError("telemetry reader lapped repeatedly by the writer")

    def since(self, index: int, max_rows: int | None = None) -> Window | None:
        """Rows from tick `index` on (clamped to what the ring still holds)."""
        end = self._count
        n = end - max(index, end - (self.capacity - 1))
        if max_rows is not None:
            n = min(n, max_rows)
        if n <= 0:
            return None
        return self.last(n)
