"""When the next tick starts: absolute clock deadlines, free-running, or the bike's sensor frame.

ros2_control's read → update → write against absolute deadlines: a tick that ends after
the next deadline *skips* the missed cycles (counted) instead of bursting to catch up (a
simulated bike lives through them with the command held, `LoopEngine.elapse`: its time is
the wall clock's, as a real bike's is). Each
pacer reports, per tick, its lateness (how long after the moment it should have started)
and the cycles it missed; `controller.timing.LoopTiming` records them.

    ClockPacer   deadlines every period: sleep (or idle: the loop applies commands in the
                 wait, see server.loop.process) until `spin_s` before, then spin
    FreeRun      as fast as possible (simulated bike only: its time is simulated)
    FramePacer   the backend's read() waits for the sensor cycle (CAN): the frame wakes the
                 loop, lateness is the frame's age when the tick starts, a missed cycle is a
                 frame the loop took in late together with the next
"""

from __future__ import annotations

import time
from typing import Callable


class ClockPacer:
    """Absolute deadlines every `period_s`, starting now; sleep, then spin the last `spin_s`."""

    def __init__(self, period_s: float, spin_s: float) -> None:
        self.period_s = period_s
        self.spin_s = spin_s
        self.next_deadline = time.perf_counter()

    def wait(self, idle: Callable[[float], None] | None = None) -> None:
        """Until the deadline. The time before the last `spin_s` goes to `idle(s)` (default
        `time.sleep`) in as many calls as it takes: an idle that returns early (it had a command
        to apply) is called again with what is left. Then spin."""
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

    def account(self, start: float, end: float, sample_age_s: float, cycles: int) -> tuple[float, int]:
        """(lateness of this tick's start, cycles skipped after it) for a tick [start, end], s."""
        lateness = start - self.next_deadline
        self.next_deadline += self.period_s
        missed = 0
        if end > self.next_deadline:
            missed = int((end - self.next_deadline) // self.period_s) + 1
            self.next_deadline += missed * self.period_s
        return lateness, missed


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

    def account(self, start: float, end: float, sample_age_s: float, cycles: int) -> tuple[float, int]:
        return 0.0, 0


class FramePacer:
    """The backend's read() blocks until the next sensor cycle (or its watchdog): nothing to wait for here."""

    def wait(self, idle: Callable[[float], None] | None = None) -> None:
        """Nothing: the wait is in the backend's read() (`idle` unused)."""
        return None

    def account(self, start: float, end: float, sample_age_s: float, cycles: int) -> tuple[float, int]:
        # start = when read() returned with the frame; the frame arrived sample_age_s before
        return sample_age_s, max(cycles - 1, 0)
