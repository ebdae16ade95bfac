"""Loop timing statistics: period, lateness and compute time per tick, since start and recently.

`LoopTiming.record()` is called by the loop thread once per tick and costs a few µs (no
allocation). Since-start percentiles come from a log-spaced histogram (about 1 % resolution);
the recent window (default the last 10 s of wall time, or fewer ticks if the ring is shorter)
is exact, computed from a ring of the newest ticks. `summary()` may be called from any thread:
it copies the ring, so a concurrent `record()` can at worst skew one sample. Pure: no threads.
All times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_HIST_MIN_S = 1e-7
_HIST_BINS_PER_DECADE = 200
_HIST_DECADES = 8  # 100 ns … 10 s
_HIST_N = _HIST_BINS_PER_DECADE * _HIST_DECADES + 1


@dataclass(frozen=True)
class Distribution:
    """Summary of one quantity, s. None when no tick was recorded."""

    mean: float | None
    p50: float | None
    p99: float | None
    max: float | None
    p999: float | None = None

    def as_dict(self) -> dict[str, float | None]:
        return {"mean": self.mean, "p50": self.p50, "p99": self.p99, "p999": self.p999, "max": self.max}


class _Histogram:
    """Log-spaced histogram with exact count, sum and max."""

    def __init__(self) -> None:
        self.counts = np.zeros(_HIST_N, dtype=np.int64)
        self.n = 0
        self.total = 0.0
        self.max = 0.0

    def add(self, value_s: float) -> None:
        v = value_s if value_s > _HIST_MIN_S else _HIST_MIN_S
        i = int(math.log10(v / _HIST_MIN_S) * _HIST_BINS_PER_DECADE)
        self.counts[i if i < _HIST_N else _HIST_N - 1] += 1
        self.n += 1
        self.total += value_s
        if value_s > self.max:
            self.max = value_s

    def _quantile(self, counts: np.ndarray, q: float) -> float:
        cum = np.cumsum(counts)
        i = int(np.searchsorted(cum, q * cum[-1]))
        # centre of the bin
        return float(_HIST_MIN_S * 10 ** ((i + 0.5) / _HIST_BINS_PER_DECADE))

    def summary(self) -> Distribution:
        counts = self.counts.copy()
        if counts.sum() == 0:
            return Distribution(None, None, None, None)
        return Distribution(
            mean=self.total / self.n if self.n else None,
            p50=self._quantile(counts, 0.5),
            p99=self._quantile(counts, 0.99),
            max=self.max,
            p999=self._quantile(counts, 0.999),
        )


def _dist(values: np.ndarray) -> Distribution:
    if values.size == 0:
        return Distribution(None, None, None, None)
    p50, p99, p999 = np.percentile(values, [50.0, 99.0, 99.9])
    return Distribution(float(values.mean()), float(p50), float(p99), float(values.max()), float(p999))


class LoopTiming:
    """Per-tick timing of a fixed-rate loop.

    Args:
        period_s: nominal period, s (None for a free-running loop).
        window_s: length of the "recent" window, s of wall time.
        ring_ticks: ticks kept for the recent window (≥ window_s × rate for a full window).
    """

    def __init__(self, period_s: float | None, window_s: float = 10.0, ring_ticks: int = 16384) -> None:
        self.period_s = period_s
        self.window_s = window_s
        self._cap = ring_ticks
        self._t = np.zeros(ring_ticks)
        self._period = np.zeros(ring_ticks)
        self._late = np.zeros(ring_ticks)
        self._compute = np.zeros(ring_ticks)
        self._missed = np.zeros(ring_ticks, dtype=np.int64)
        self.reset()

    def reset(self) -> None:
        """Forget everything recorded (call from the thread that records, e.g. at a tick boundary)."""
        self._n = 0
        self._h_period = _Histogram()
        self._h_late = _Histogram()
        self._h_compute = _Histogram()
        self.ticks = 0
        self.overruns = 0
        """Deadlines missed (cycles skipped), since start."""
        self.overrun_ticks = 0
        """Ticks after which at least one cycle was skipped, since start."""
        self.late_ticks = 0
        """Ticks that started more than one nominal period after their deadline, since start."""
        self.first_tick_s: float | None = None
        self.last_tick_s: float | None = None

    def record(self, t_s: float, period_s: float | None, lateness_s: float, compute_s: float, missed: int) -> None:
        """One tick: start time (monotonic, s), measured period since the previous tick start
        (None for the first tick), lateness after the deadline, compute time (read → write), and
        how many cycles were skipped after this tick."""
        i = self._n % self._cap
        self._t[i] = t_s
        self._period[i] = period_s if period_s is not None else math.nan
        self._late[i] = lateness_s
        self._compute[i] = compute_s
        self._missed[i] = missed
        self._n += 1
        self.ticks += 1
        if self.first_tick_s is None:
            self.first_tick_s = t_s
        self.last_tick_s = t_s
        if self.period_s is not None and lateness_s > self.period_s:
            self.late_ticks += 1
        if period_s is not None:
            self._h_period.add(period_s)
        self._h_late.add(lateness_s)
        self._h_compute.add(compute_s)
        if missed:
            self.overruns += missed
            self.overrun_ticks += 1

    def summary(self, now_s: float) -> dict[str, object]:
        """Everything as plain data (s): since start and over the recent window ending at `now_s`."""
        n = min(self._n, self._cap)
        t = self._t[:n].copy()
        period = self._period[:n].copy()
        late = self._late[:n].copy()
        compute = self._compute[:n].copy()
        missed = self._missed[:n].copy()
        sel = t >= now_s - self.window_s
        covered = float(now_s - t[sel].min()) if sel.any() else 0.0
        rp = period[sel]
        rp = rp[np.isfinite(rp)]
        recent_ticks = int(sel.sum())
        recent_missed = int(missed[sel].sum())
        return {
            "nominal_period_s": self.period_s,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "overrun_ticks": self.overrun_ticks,
            "overrun_fraction": self.overruns / (self.ticks + self.overruns) if self.ticks else 0.0,
            "late_ticks": self.late_ticks,
            "first_tick_s": self.first_tick_s,
            "last_tick_s": self.last_tick_s,
            "since_start": {
                "period_s": self._h_period.summary().as_dict(),
                "lateness_s": self._h_late.summary().as_dict(),
                "compute_s": self._h_compute.summary().as_dict(),
            },
            "recent": {
                "window_s": min(covered, self.window_s),
                "ticks": recent_ticks,
                "overruns": recent_missed,
                "overrun_fraction": recent_missed / (recent_ticks + recent_missed) if recent_ticks else 0.0,
                "rate_hz": (recent_ticks / covered) if covered > 0 else None,
                "period_s": _dist(rp).as_dict(),
                "lateness_s": _dist(late[sel]).as_dict(),
                "compute_s": _dist(compute[sel]).as_dict(),
            },
        }
