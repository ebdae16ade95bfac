"""Min/max decimation of 1 kHz telemetry into strip-chart points, kept incrementally.

A strip chart a few hundred pixels wide cannot show 10 000 samples; plotting every n-th
sample would hide a spike (a torque pulse of 2 ms vanishes). Instead the window is cut into
`n_buckets` buckets of equal sample count and each bucket contributes two points, its
minimum and its maximum, in the order they occurred, so the drawn envelope is exactly the
envelope of the raw signal at display resolution (the technique of oscilloscopes and of
uPlot's own demos).

`MinMaxStrip` keeps completed buckets in a small ring and folds each frame's new rows into
them, so a frame costs O(new rows), not O(window): the view never copies the whole window
from the `TelemetryRing` at display rate (that would contend with the 1 kHz loop thread for
the GIL).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

DEFAULT_BUCKETS = 200
"""Buckets per chart (400 points): about one per two pixels of a phone-width panel."""


def minmax_decimate(
    t_s: NDArray[np.float64], values: NDArray[np.float64], bucket_size: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Decimate rows into (min, max) pairs per bucket of `bucket_size` rows.

    Args:
        t_s: sample times, s, shape (n,).
        values: samples, shape (n, m) — m series sharing the time axis.
        bucket_size: rows per bucket (≥ 1); a trailing partial bucket is kept.

    Returns:
        (t_out, v_out): times of shape (2·b,) — each bucket's first and last sample time —
        and values of shape (2·b, m): per series the bucket's min and max, ordered as they
        occurred (so a falling edge is drawn falling). NaN-only buckets stay NaN.
    """
    if bucket_size < 1:
        raise ValueError("bucket_size must be ≥ 1")
    n = len(t_s)
    if values.ndim == 1:
        values = values[:, None]
    m = values.shape[1]
    if n == 0:
        return np.zeros(0), np.zeros((0, m))
    b = math.ceil(n / bucket_size)
    pad = b * bucket_size - n
    if pad:
        # Pad the partial bucket with its own last row: changes neither min nor max.
        t_s = np.concatenate([t_s, np.repeat(t_s[-1:], pad)])
        values = np.concatenate([values, np.repeat(values[-1:], pad, axis=0)])
    tb = t_s.reshape(b, bucket_size)
    vb = values.reshape(b, bucket_size, m)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN buckets
        finite = np.isfinite(vb)
        lo_src = np.where(finite, vb, np.inf)
        hi_src = np.where(finite, vb, -np.inf)
        i_lo = lo_src.argmin(axis=1)  # (b, m)
        i_hi = hi_src.argmax(axis=1)
        lo = np.take_along_axis(vb, i_lo[:, None, :], axis=1)[:, 0, :]
        hi = np.take_along_axis(vb, i_hi[:, None, :], axis=1)[:, 0, :]
    first = np.where(i_lo <= i_hi, lo, hi)
    second = np.where(i_lo <= i_hi, hi, lo)
    t_out = np.empty(2 * b)
    t_out[0::2] = tb[:, 0]
    t_out[1::2] = tb[:, -1]
    v_out = np.empty((2 * b, m))
    v_out[0::2] = first
    v_out[1::2] = second
    return t_out, v_out


@dataclass
class _Partial:
    t: list[NDArray[np.float64]]
    v: list[NDArray[np.float64]]
    rows: int = 0


class MinMaxStrip:
    """A sliding window of min/max buckets over several series sharing one time axis.

    Args:
        n_series: series per chart.
        window_s: window length, s.
        sample_hz: rate of the incoming rows, Hz (sets the bucket size).
        n_buckets: buckets across the window.
    """

    def __init__(self, n_series: int, window_s: float, sample_hz: float, n_buckets: int = DEFAULT_BUCKETS) -> None:
        if not (window_s > 0 and sample_hz > 0 and n_buckets >= 1):
            raise ValueError("window_s, sample_hz and n_buckets must be positive")
        self.n_series = n_series
        self.window_s = float(window_s)
        self.sample_hz = float(sample_hz)
        self.n_buckets = n_buckets
        self.bucket_size = max(1, math.ceil(self.window_s * self.sample_hz / n_buckets))
        # Completed buckets: ring of n_buckets + 1 rows of 2 points each.
        cap = n_buckets + 1
        self._t = np.full((cap, 2), math.nan)
        self._v = np.full((cap, 2, n_series), math.nan)
        self._done = 0  # completed buckets ever
        self._partial = _Partial([], [])

    @property
    def window_rows(self) -> int:
        """Rows of raw telemetry the window spans."""
        return self.bucket_size * self.n_buckets

    def push(self, t_s: NDArray[np.float64], values: NDArray[np.float64]) -> None:
        """Fold new rows in: `t_s` shape (n,), s; `values` shape (n, n_series)."""
        if len(t_s) == 0:
            return
        if values.ndim == 1:
            values = values[:, None]
        p = self._partial
        if p.rows:
            need = self.bucket_size - p.rows
            p.t.append(t_s[:need])
            p.v.append(values[:need])
            p.rows += len(t_s[:need])
            t_s, values = t_s[need:], values[need:]
            if p.rows < self.bucket_size:
                return
            self._store(np.concatenate(p.t), np.concatenate(p.v))
            self._partial = p = _Partial([], [])
        full = (len(t_s) // self.bucket_size) * self.bucket_size
        if full:
            # Only the newest n_buckets whole buckets can survive.
            keep = min(full, self.window_rows)
            start = full - keep
            self._store(t_s[start:full], values[start:full])
        if full < len(t_s):
            p.t.append(t_s[full:])
            p.v.append(values[full:])
            p.rows = len(t_s) - full

    def _store(self, t_s: NDArray[np.float64], values: NDArray[np.float64]) -> None:
        t_out, v_out = minmax_decimate(t_s, values, self.bucket_size)
        nb = len(t_out) // 2
        cap = self._t.shape[0]
        slots = (self._done + np.arange(nb)) % cap
        self._t[slots] = t_out.reshape(nb, 2)
        self._v[slots] = v_out.reshape(nb, 2, self.n_series)
        self._done += nb

    def points(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(t, values) of the window, oldest first: shapes (2·b,), (2·b, n_series)."""
        cap = self._t.shape[0]
        n_done = min(self._done, self.n_buckets)
        slots = (np.arange(self._done - n_done, self._done)) % cap
        t = self._t[slots].reshape(-1)
        v = self._v[slots].reshape(-1, self.n_series)
        p = self._partial
        if p.rows:
            tp, vp = minmax_decimate(np.concatenate(p.t), np.concatenate(p.v), self.bucket_size)
            t = np.concatenate([t, tp])
            v = np.concatenate([v, vp])
        return t, v


def for_display(values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Replace non-finite samples (absent sensor) by 0 so uPlot's auto-range stays finite."""
    return np.where(np.isfinite(values), values, 0.0)
