"""The loop's pacers: absolute deadlines, the wait's idle time handed to the loop, missed cycles skipped.

No timing bound is asserted (this machine's timer tail varies; benchmarks/pacing_probe.py measures
it): only what holds on any machine — a tick never starts before its deadline, idle gets only the
time before the spin, and is asked again when it returns early.
"""

from __future__ import annotations

import time

import pytest

from server.loop.pacing import ClockPacer, FramePacer, FreeRun

PERIOD_S = 0.005
SPIN_S = 0.0003


def test_wait_hands_the_time_before_the_spin_to_idle_and_never_starts_early() -> None:
    pacer = ClockPacer(PERIOD_S, SPIN_S)
    for k in range(20):
        deadline = pacer.next_deadline
        offered: list[tuple[float, float, float]] = []  # (timeout, since, called): since = wait's start or idle's last return
        since = [time.perf_counter()]

        def idle(timeout_s: float) -> None:
            offered.append((timeout_s, since[0], time.perf_counter()))
            time.sleep(timeout_s / 3 if len(offered) < 3 else timeout_s)  # returns early twice, then sleeps it out
            since[0] = time.perf_counter()

        entry = deadline - since[0]
        pacer.wait(idle)
        start = time.perf_counter()
        assert start >= deadline
        if entry > SPIN_S + 0.002:  # (not the first deadline, which is at construction)
            assert offered, "idle was not asked"
        for timeout_s, since_s, called_s in offered:
            # the time up to the spin, computed between `since` and the call: never past the spin point
            assert deadline - SPIN_S - called_s - 1e-9 <= timeout_s <= deadline - SPIN_S - since_s + 1e-9
        if offered and offered[0][0] > 3 * SPIN_S:  # time for the early returns: asked again with what was left
            assert len(offered) >= 2 and offered[1][0] < offered[0][0]
        lateness, missed = pacer.account(start, time.perf_counter(), 0.0, 1)
        assert lateness >= 0.0 and missed >= 0


def test_wait_without_idle_sleeps_then_spins_to_the_deadline() -> None:
    pacer = ClockPacer(PERIOD_S, SPIN_S)
    for _ in range(10):
        pacer.wait()
        start = time.perf_counter()
        assert start >= pacer.next_deadline
        pacer.account(start, time.perf_counter(), 0.0, 1)


@pytest.mark.parametrize("overrun_periods", [0.0, 1.5, 3.2])
def test_account_skips_the_cycles_a_long_tick_missed(overrun_periods: float) -> None:
    pacer = ClockPacer(PERIOD_S, SPIN_S)
    deadline = pacer.next_deadline
    end = deadline + PERIOD_S * (1.0 + overrun_periods) - 1e-6 if overrun_periods else deadline + 0.1 * PERIOD_S
    lateness, missed = pacer.account(deadline + 1e-5, end, 0.0, 1)
    assert lateness == pytest.approx(1e-5)
    expected = int(overrun_periods + 1) if overrun_periods else 0
    assert missed == expected
    assert pacer.next_deadline == pytest.approx(deadline + PERIOD_S * (1 + missed))  # on the grid, no catch-up burst
    assert pacer.next_deadline > end


def test_free_run_and_frame_pacers_do_not_idle() -> None:
    calls: list[float] = []
    FreeRun().wait(calls.append)
    FramePacer().wait(calls.append)
    assert calls == []
    assert FramePacer().account(1.0, 1.001, 0.0003, 3) == (0.0003, 2)
