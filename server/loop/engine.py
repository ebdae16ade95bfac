"""One tick of the loop process, and the commands applied between ticks.

`LoopEngine` joins one `BikeIO` backend, one `controller.loop.LoopCore` and the writer's side
of the shared memory. A tick is `read()` → `update_and_write()`: the sample, the estimator,
the law and the limiter (LoopCore), the command to the drive, one telemetry row and the live
words — nothing else (no recording, no callbacks, no scipy). Commands (`apply`) arrive as
picklable bodies (server/loop/messages.py) and are applied here at a tick boundary; they move
only prepared objects and floats. Nothing here raises out of a tick: a backend exception or
a failure of the tick itself is a safe-state cause.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any

from controller.injection import Injection
from controller.loop import Event, LoopCore, SafeCause, TickInputs, TickResult
from controller.sample import SensorSample
from controller.telemetry import telemetry_row
from hwio.base import BikeIO
from server.loop import messages as m
from server.loop import shm as shm_words
from server.loop.gcstats import GcPauses
from server.loop.shm import LoopShm
from server.loop.pacing import catch_up_periods
from server.loop.changes import config_dict
from server.loop.status import LoopStatus, MissedPeriods
from server.plain import plain

PUBLISH_EVERY_TICKS = 50
"""The status snapshot is rewritten this often (and at once after an event)."""


class LoopEngine:
    """See the module docstring.

    Args:
        backend: the open backend (closed by `close`).
        core: the tick logic (its events go to `shm.events` through its on_event).
        shm: the writer's side of the shared memory.
        sample_hz: the loop rate, Hz.
        free_run: start free-running (honoured only for a backend paced by simulation).
        scheduling: what the process got from the OS (for the status).
        gc_pauses: the loop process's collector pauses (for the status).
    """

    def __init__(self, backend: BikeIO, core: LoopCore, shm: LoopShm, sample_hz: float, *, free_run: bool = False,
                 scheduling: dict[str, Any] | None = None, gc_pauses: GcPauses | None = None) -> None:
        self.backend = backend
        self.core = core
        self.shm = shm
        self.period_s = 1.0 / sample_hz
        self.paced_by_simulation = not backend.capabilities.real_hardware
        """A simulated bike (BackendCapabilities.real_hardware False): simulated time."""
        self.free_run = bool(free_run and self.paced_by_simulation)
        self.free_until_t_s: float | None = None
        self.free_run_stopped_at_t_s: float | None = None
        """Backend time of the sample at which a free-run window ended (the loop paced itself again), s."""
        self.scheduling = dict(scheduling or {})
        self.gc_pauses = gc_pauses
        self.loop_error: str | None = None
        self.last_unusable_detail = ""
        self._injection: Injection | None = None
        self._dirty = True  # the status snapshot needs rewriting
        self._events_seen = core.events.total
        self._ticks = 0
        self._last_t_s = math.nan
        self.catch_up_periods = catch_up_periods(core.gap_policy.hold_s, self.period_s) if self.paced_by_simulation else 0
        """How many periods a simulated bike's loop may run behind the wall clock, catching up
        tick by tick, so the controller steps once per period of the bike (server/loop/pacing.py
        `catch_up_periods`: as long as a real bike's controller holds its command over a sensor
        gap, SensorGapPolicy.hold_s). A longer stall is not caught up: the bike's time falls
        behind by it. 0 for real hardware, whose missed cycles are skipped."""
        self.caught_up_periods = 0
        """Missed periods a simulated bike's loop caught up (ticks run late, back to back)."""
        self.dropped_periods = 0
        """Missed periods beyond catch_up_periods: skipped, lost to a simulated bike's time."""
        live = shm.live
        live[shm_words.W_PID] = os.getpid()
        live[shm_words.W_TICKS] = 0.0
        live[shm_words.W_STOPPING] = 0.0
        live[shm_words.W_STARTED_MONO] = time.monotonic()
        live[shm_words.W_FREE_RUN] = float(self.free_run)
        self.publish_status()

    @property
    def ticks(self) -> int:
        return self._ticks

    # --- the tick --------------------------------------------------------------------------

    def read(self) -> tuple[SensorSample | None, str | None]:
        """The backend's sample (a simulated bike advances one period), or None and the error text."""
        try:
            return self.backend.read(), None
        except Exception as exc:  # noqa: BLE001 - a backend bug must not stop the loop
            return None, f"read() raised {exc!r}"

    def count_late_periods(self, missed: int, skipped: int) -> None:
        """Count what the pacer reported of a tick (server/loop/pacing.Accounted) for the status
        of a simulated bike: deadlines missed, of those the cycles skipped."""
        if self.paced_by_simulation:  # (the status shows them at its next periodic publish)
            self.caught_up_periods += missed - skipped
            self.dropped_periods += skipped

    def update_and_write(self, sample: SensorSample | None, error: str | None, *, dt_s: float, gap_s: float | None,
                         supervisor_age_s: float | None, heartbeat_age_s: float | None) -> TickResult:
        """LoopCore.tick on the sample, the command to the drive, the telemetry row and the live words."""
        core = self.core
        extra = 0.0
        if self._injection is not None and sample is not None:
            extra = self._inject(self._injection, sample)
        inputs = TickInputs(wall_t=time.time(), dt_s=dt_s, gap_s=gap_s, heartbeat_age_s=heartbeat_age_s,
                            supervisor_age_s=supervisor_age_s, error=error, extra_torque_nm=extra)
        try:
            result = core.tick(sample, inputs)
        except Exception as exc:  # noqa: BLE001 - never leave the drive with a stale command
            core.enter_safe_state(SafeCause.BACKEND_ERROR, f"tick raised {exc!r}", inputs.wall_t, None)
            applied = core.fail_safe(dt_s)
            self.loop_error = repr(exc)
            result = TickResult(applied, telemetry_row(None, math.nan, math.nan, applied, True), True)
        self._write(result.applied_nm, inputs.wall_t)
        shm = self.shm
        shm.telemetry.append(result.row)
        self._ticks += 1
        live = shm.live
        live[shm_words.W_LAST_TICK_MONO] = time.monotonic()
        live[shm_words.W_TICKS] = self._ticks
        live[shm_words.W_SAFE] = 1.0 if result.safe else 0.0
        if sample is not None:
            self._last_t_s = sample.t_s
            live[shm_words.W_LAST_SAMPLE_T] = sample.t_s
            if not sample.usable:
                self.last_unusable_detail = sample.detail
            until = self.free_until_t_s
            if until is not None and sample.t_s >= until:
                self.set_free_run(False)
                self.free_run_stopped_at_t_s = sample.t_s
        if core.events.total != self._events_seen:
            self._events_seen = core.events.total
            self._dirty = True
        return result

    def write_zero(self) -> None:
        """0 N·m to the drive between ticks (an e-stop: the next tick, in the safe state, writes 0 too)."""
        self._write(0.0, time.time())

    def _write(self, torque_nm: float, wall_t: float) -> None:
        """The command to the drive; a backend that raises is a safe-state cause, not a crash."""
        try:
            self.backend.write(torque_nm)
        except Exception as exc:  # noqa: BLE001
            self.core.enter_safe_state(SafeCause.BACKEND_ERROR, f"write() raised {exc!r}", wall_t, None)

    def publish_status_if_due(self) -> None:
        """`publish_status` when something changed or every PUBLISH_EVERY_TICKS ticks. The loop
        calls it after the tick's write (≈ 80 µs of dict and JSON work: not in the tick)."""
        if self._dirty or self._ticks % PUBLISH_EVERY_TICKS == 0:
            self.publish_status()

    # --- commands --------------------------------------------------------------------------

    def apply(self, body: m.Body) -> Any:
        """Apply one command body at a tick boundary; its result. ValueError/TypeError: refused, nothing changed."""
        core = self.core
        if isinstance(body, m.ApplyConfig):
            core.apply(body.config, body.limits)
            result: Any = None
        elif isinstance(body, m.SimChange):
            if not self.backend.capabilities.sim_knobs:
                raise ValueError(f"backend {self.backend.name!r} has no simulation knobs")
            self.backend.configure(**dict(body.changes))
            result = self.sim_config()
        elif isinstance(body, m.SimRest):
            result = self.rest_sim(body.detail)
        elif isinstance(body, m.Estop):
            core.estop(body.cause)
            result = core.safety.as_dict()
        elif isinstance(body, m.Reset):
            core.request_reset(body.who)
            result = None
        elif isinstance(body, m.TimingReset):
            self.shm.timing.reset()
            if self.gc_pauses is not None:
                self.gc_pauses.reset()
            result = None
        elif isinstance(body, m.SetFreeRun):
            result = self.set_free_run(body.free, body.until_t_s)
        elif isinstance(body, m.SetExcitation):
            self._injection = None if body.source is None else Injection(body.source, body.t0_s, body.limits)
            result = None
        else:
            raise TypeError(f"unknown command {body!r}")
        self._dirty = True
        return result

    def rest_sim(self, detail: str) -> Any:
        """The simulated bike at rest, latched in the safe state (messages.SimRest); the safety state.

        In this order, between two ticks: the safe state latched with its torque cut, as an
        e-stop's (cause sim_rest, `detail`), and 0 N·m written to the drive now; an injected test
        torque ended; the bike at rest (`SimBike.rest`); the controller's filters settled at that
        state (θ_H = 0 rad, T_M = 0 N·m), the limiter at 0 N·m, the oscillation monitor reset.
        ValueError (nothing changed) for a backend that is no simulated bike (`capabilities.sim_knobs`)
        or does not implement `rest()` (SimBike does)."""
        backend = self.backend
        if not backend.capabilities.sim_knobs or type(backend).rest is BikeIO.rest:
            raise ValueError(f"backend {backend.name!r} has no simulated bike to put at rest")
        core = self.core
        core.cut(SafeCause.SIM_REST, detail)
        self.write_zero()
        self._injection = None
        backend.rest()
        core.controller.settle(0.0, 0.0)
        core.limiter.reset()
        if core.monitor is not None:
            core.monitor.reset()
        return core.safety.as_dict()

    def _inject(self, inj: Injection, sample: SensorSample) -> float:
        """This tick's injected torque, N·m; past its limits the safe state (the injection ends)."""
        torque = inj.torque_nm(sample)
        if inj.violation is not None:
            self._injection = None
            self.core.enter_safe_state(SafeCause.INJECTION_LIMIT, inj.violation, time.time(), sample.t_s)
        return torque

    def set_free_run(self, free: bool, until_t_s: float | None = None) -> bool:
        """Free-run (sim only) or pace; with `until_t_s`, back to pacing at that backend time. The state in force."""
        self.free_run = bool(free and self.paced_by_simulation)
        self.free_until_t_s = until_t_s if self.free_run else None
        self.shm.live[shm_words.W_FREE_RUN] = float(self.free_run)
        self._dirty = True
        return self.free_run

    def sim_config(self) -> Any:
        """The backend's simulation config object (None without sim knobs)."""
        return self.backend.sim_config if self.backend.capabilities.sim_knobs else None

    def record(self, kind: str, cause: str, detail: str) -> None:
        """An event from the process (scheduling refused, a command that failed, …)."""
        self.core.record_event(Event(time.time(), kind, cause, detail, self._last_t_s if math.isfinite(self._last_t_s) else None))

    # --- status ----------------------------------------------------------------------------

    def publish_status(self) -> None:
        """Rewrite the status snapshot in shared memory (what GET /api/status shows of the loop)."""
        core = self.core
        try:
            counters = plain(self.backend.counters)
        except Exception as exc:  # noqa: BLE001 - a backend property must not stop the status
            counters = {"error": repr(exc)}
        cfg, lim = core.config, core.limits
        status: LoopStatus = {
            "pid": os.getpid(),
            # what this process runs, in GET /api/config's terms (the guard's verdict is the server's)
            "running_config": {k: v for k, v in config_dict(cfg, lim, stable=None, forced=False).items()
                               if k not in ("stable", "forced_unstable")},
            "backend": self.backend.name,
            "safety": core.safety.as_dict(),
            "sensor_gaps": core.gap_stats.as_dict(),
            "supervisor_gaps": core.supervisor_gaps,
            "gap_policy": dataclasses.asdict(core.gap_policy),
            "nonfinite_resets": core.nonfinite_resets,
            "saturated_ticks": core.saturated_ticks,
            "sim_missed_periods": MissedPeriods(caught_up=self.caught_up_periods, dropped=self.dropped_periods),
            "bicycle_law": core.controller.bicycle_state if core.controller.bicycle_arrays is not None else None,
            "backend_counters": counters,
            "last_unusable_detail": self.last_unusable_detail,
            "loop_error": self.loop_error,
            "free_run": self.free_run,
            "free_run_stopped_at_t_s": self.free_run_stopped_at_t_s,
            "excitation_active": self._injection is not None,
            "scheduling": self.scheduling,
            "gc": self.gc_pauses.snapshot() if self.gc_pauses is not None else None,
            "ticks": self._ticks,
        }
        self.shm.snapshot.write(dict(status))
        self._dirty = False

    def close(self) -> None:
        """Command 0 N·m and close the backend (the drive is disabled where the backend can)."""
        try:
            self.backend.write(0.0)
        except Exception:  # noqa: BLE001 - closing anyway
            pass
        try:
            self.backend.close()
        except Exception as exc:  # noqa: BLE001
            self.loop_error = f"close() raised {exc!r}"
