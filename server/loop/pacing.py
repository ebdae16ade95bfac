"""When the next tick starts: absolute clock deadlines, free-running, or the bike's sensor frame.

ros2_control's read → update → write against absolute deadlines. A tick that ends after the
next deadline has missed it (counted). For real hardware the missed cycles are *skipped*: the
next tick starts on the grid, not in a burst of commands on the same sensor data. A simulated
bike's time is the loop's, so its pacer *catches up* instead: the ticks it owes run back to back
(each one period of the bike, the controller stepping every period as it was designed to), at
most `catch_up` periods behind the wall clock; only a longer stall is skipped (its periods are
lost to the bike's time, counted). Each pacer reports, per tick, its lateness (how long after
the moment it should have started), the deadlines it missed and the cycles it skipped;
`controller.timing.LoopTiming` records them.

    ClockPacer   deadlines every period: sleep (or idle: the loop applies commands in the
                 wait, see server.loop.process) until `spin_s` before, then spin
    FreeRun      as fast as possible (simulated bike only: its time is simulated)
    FramePacer   the backend's read() waits for the sensor cycle (CAN): the frame wakes the
                 loop, lateness is the frame's age when the tick starts, a missed cycle is a
                 frame the loop took in late together with the next
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple
from collections.abc import Callable


class Accounted(NamedTuple):
    """What a pacer reports of one tick."""

    lateness_s: float
    """How long after its deadline (or its frame's arrival) the tick started, s."""
    missed: int
    """Deadlines (cycles) that passed while the loop was behind, first counted at this tick."""
    skipped: int
    """Missed deadlines no tick will run for: those beyond `catch_up` periods behind (every one, for real hardware)."""


class ClockPacer:
    """Absolute deadlines every `period_s`, starting now; sleep, then spin the last `spin_s`.

    `catch_up`: how many periods the loop may run behind the grid (ticks started late, back to
    back) before the rest are skipped; 0 (real hardware) skips every missed cycle at once.
    """

    def __init__(self, period_s: float, spin_s: float, catch_up: int = 0) -> None:
        self.period_s = period_s
        self.spin_s = spin_s
        self.catch_up = max(int(catch_up), 0)
        self.next_deadline = time.perf_counter()
        self._counted_until = -math.inf  # the previous tick's end: deadlines up to it are counted as missed

    def wait(self, idle: Callable[[float], None] | None = None) -> None:
        """Until the deadline (at once when it has passed: catching up). The time before the
        last `spin_s` goes to `idle(s)` (default `time.sleep`) in as many calls as it takes: an
        idle that returns early (it had a command to apply) is called again with what is left.
        Then spin."""
        # Sleep most of the wait (yielding the core), then spin: waking from a sleep is late by
        # the kernel's timer slack and scheduling; the spin absorbs it.
        deadline = self.next_deadline
        while (remaining := deadline - time.perf_counter()) > self.spin_s:
            if idle is None:
                time.sleep(remaining - self.spin_s)
                break
            idle(remaining - self.spin_s)
        while time.perf_counter() < deadline:
            pass

    def account(self, start: float, end: float, sample_age_s: float, cycles: int) -> Accounted:
        """The accounting of a tick [start, end] (s): its lateness, the deadlines after its own
        that had passed by `end` and were not counted before, and those skipped (beyond
        `catch_up` periods behind). The next deadline is the first one not skipped."""
        lateness = start - self.next_deadline
        self.next_deadline += self.period_s
        behind = self._passed(end)
        missed = behind - self._passed(self._counted_until)
        self._counted_until = end  # ticks run one after the other: ends only grow
        skipped = max(behind - self.catch_up, 0)
        self.next_deadline += skipped * self.period_s
        return Accounted(lateness, missed, skipped)

    def _passed(self, t: float) -> int:
        """How many deadlines from the next one on are ≤ t (s)."""
        if t < self.next_deadline:
            return 0
        return int((t - self.next_deadline) // self.period_s) + 1


def catch_up_periods(hold_s: float, period_s: float) -> int:
    """How many periods the loop of a simulated bike may run behind, catching up: as long as a
    real bike's controller holds its command over a sensor gap (`SensorGapPolicy.hold_s`), at
    least one."""
    return max(1, round(hold_s / period_s))


class FreeRun:
    """No waiting: the simulated bike advances one period per tick as fast as the CPU allows."""

    def __init__(self, yield_every: int = 64) -> None:
        self._yield_every = yield_every
        self._n = 0

    def wait(self, idle: Callable[[float], None] | None = None) -> None:
        """No wait to idle in (`idle` unused): commands are taken at each tick's start."""
        self._n += 1
        if self._n % self._yield_every == 0:
            time.sleep(0)  # let the server's processes have the core now and then

    def account(self, start: float, end: float, sample_age_s: float, cycles: int) -> Accounted:
        return Accounted(0.0, 0, 0)


class FramePacer:
    """The backend's read() blocks until the next sensor cycle (or its watchdog): nothing to wait for here."""

    def wait(self, idle: Callable[[float], None] | None = None) -> None:
        """Nothing: the wait is in the backend's read() (`idle` unused)."""
        return None

    def account(self, start: float, end: float, sample_age_s: float, cycles: int) -> Accounted:
        # start = when read() returned with the frame; the frame arrived sample_age_s before;
        # the cycles it took in late are gone (the bike's time runs by itself)
        late_cycles = max(cycles - 1, 0)
        return Accounted(sample_age_s, late_cycles, late_cycles)
