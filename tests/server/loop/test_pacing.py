"""The loop's pacers: absolute deadlines, the wait's idle time handed to the loop, missed cycles
skipped (real hardware) or caught up to a bound (a simulated bike).

No timing bound is asserted (this machine's timer tail varies; benchmarks/pacing_probe.py measures
it): only what holds on any machine — a tick never starts before its deadline, idle gets only the
time before the spin, and is asked again when it returns early.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from server.loop.pacing import ClockPacer, FramePacer, FreeRun

PERIOD_S = 0.005
SPIN_S = 0.0003


def test_wait_hands_the_time_before_the_spin_to_idle_and_never_starts_early() -> None:
    pacer = ClockPacer(PERIOD_S, SPIN_S)
    for _k in range(20):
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
        lateness, missed, skipped = pacer.account(start, time.perf_counter(), 0.0, 1)
        assert lateness >= 0.0 and missed == skipped >= 0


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
    lateness, missed, skipped = pacer.account(deadline + 1e-5, end, 0.0, 1)
    assert lateness == pytest.approx(1e-5)
    expected = int(overrun_periods + 1) if overrun_periods else 0
    assert missed == skipped == expected
    assert pacer.next_deadline == pytest.approx(deadline + PERIOD_S * (1 + missed))  # on the grid, no catch-up burst
    assert pacer.next_deadline > end


def test_catching_up_runs_the_owed_ticks_back_to_back_then_returns_to_the_grid() -> None:
    pacer = ClockPacer(PERIOD_S, SPIN_S, catch_up=4)
    d0 = pacer.next_deadline
    # a tick 2.5 periods long: the deadlines d1 and d2 passed during it, none skipped
    assert pacer.account(d0, d0 + 2.5 * PERIOD_S, 0.0, 1) == (0.0, 2, 0)
    assert pacer.next_deadline == d0 + PERIOD_S  # in the past: the next tick starts at once
    t = d0 + 2.5 * PERIOD_S
    late, missed, skipped = pacer.account(t, t + 0.1 * PERIOD_S, 0.0, 1)  # d1's tick, 1.5 periods late
    assert (missed, skipped) == (0, 0) and late == pytest.approx(1.5 * PERIOD_S)
    t += 0.1 * PERIOD_S
    late, missed, skipped = pacer.account(t, t + 0.1 * PERIOD_S, 0.0, 1)  # d2's tick
    assert (missed, skipped) == (0, 0) and late == pytest.approx(0.6 * PERIOD_S)
    assert pacer.next_deadline == pytest.approx(d0 + 3 * PERIOD_S) and pacer.next_deadline > t + 0.1 * PERIOD_S


def test_catching_up_is_bounded_and_a_longer_stall_is_skipped() -> None:
    pacer = ClockPacer(PERIOD_S, SPIN_S, catch_up=4)
    d0 = pacer.next_deadline
    end = d0 + 10.5 * PERIOD_S  # a stall: deadlines d1 … d10 passed
    assert pacer.account(d0, end, 0.0, 1) == (0.0, 10, 6)
    assert pacer.next_deadline == pytest.approx(d0 + 7 * PERIOD_S)  # d7 … d10 are caught up: 4 behind
    assert end - pacer.next_deadline < 4 * PERIOD_S


@pytest.mark.parametrize("catch_up", [0, 1, 4])
def test_every_deadline_gets_one_tick_or_is_skipped_once(catch_up: int) -> None:
    """Ticks of random length on a simulated clock, each started at its deadline or, behind, at
    once: no tick starts before its deadline, the loop is never more than `catch_up` periods
    behind, every deadline is either a tick or skipped, and each missed deadline is counted once
    (those not skipped are exactly the ticks that started late)."""
    rng = np.random.default_rng(catch_up)
    pacer = ClockPacer(PERIOD_S, SPIN_S, catch_up=catch_up)
    d0 = pacer.next_deadline
    end = d0
    ticks = late_ticks = missed_total = skipped_total = 0
    for _ in range(3000):
        deadline = pacer.next_deadline
        behind = end > deadline  # the previous tick ended after this one's deadline
        start = max(deadline, end) + rng.uniform(0.0, 0.05) * PERIOD_S
        end = start + PERIOD_S * rng.choice([0.3, 0.8, 1.4, 2.7, 6.3], p=[0.5, 0.3, 0.1, 0.07, 0.03])
        late, missed, skipped = pacer.account(start, end, 0.0, 1)
        assert late >= 0.0 and 0 <= skipped <= missed + catch_up
        ticks += 1
        late_ticks += behind
        missed_total, skipped_total = missed_total + missed, skipped_total + skipped
        assert pacer.next_deadline > end - catch_up * PERIOD_S - 1e-12  # at most catch_up periods behind
    assert ticks + skipped_total == round((pacer.next_deadline - d0) / PERIOD_S)
    if catch_up == 0:
        assert late_ticks == 0
    assert missed_total - skipped_total == late_ticks


def test_free_run_and_frame_pacers_do_not_idle() -> None:
    calls: list[float] = []
    FreeRun().wait(calls.append)
    FramePacer().wait(calls.append)
    assert calls == []
    assert FramePacer().account(1.0, 1.001, 0.0003, 3) == (0.0003, 2, 2)
