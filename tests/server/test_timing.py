"""Loop timing statistics (pure; no real timing asserted)."""

from __future__ import annotations

import pytest

from controller.timing import LoopTiming


def test_summary_since_start_and_recent() -> None:
    timing = LoopTiming(period_s=1e-3, window_s=10.0, ring_ticks=1000)
    t = 0.0
    for i in range(3000):
        period = 1e-3 if i % 100 else 3e-3
        t += period
        timing.record(t, period if i else None, lateness_s=1e-5, compute_s=5e-5, missed=2 if i % 100 == 0 and i else 0)
    s = timing.summary(now_s=t)
    assert s["ticks"] == 3000
    assert s["overruns"] == 2 * 29
    since = s["since_start"]
    assert since["period_s"]["p50"] == pytest.approx(1e-3, rel=0.02)
    assert since["period_s"]["max"] == pytest.approx(3e-3)
    assert since["compute_s"]["p99"] == pytest.approx(5e-5, rel=0.02)
    recent = s["recent"]
    assert recent["ticks"] == 1000  # the ring holds 1000 ticks (≈1 s) of the 10 s window
    assert recent["period_s"]["p50"] == pytest.approx(1e-3)
    assert 0 < recent["overrun_fraction"] < 0.05


def test_empty_summary() -> None:
    s = LoopTiming(None).summary(0.0)
    assert s["ticks"] == 0
    assert s["recent"]["period_s"]["p50"] is None
    assert s["since_start"]["period_s"]["p50"] is None
