"""The loop thread: read → estimate → assist law → safety limiter → write, once per period.

`LoopRunner` owns one `BikeIO` backend and one `controller.loop.LoopCore`, and runs them on a
dedicated thread:

* **Timing.** Absolute deadlines every 1/sample_hz s: sleep until ~200 µs before the deadline,
  then spin. The real period, the lateness after the deadline and the compute time (read →
  write) are measured per tick (`controller.timing.LoopTiming`). A tick that ends after the
  next deadline **skips** the missed cycles (counted as overruns) instead of bursting to catch
  up (ros2_control's policy). With a backend paced by simulation (`sim`) and `free_run`, there
  is no sleeping at all; the numbers are the same either way because sim time is simulated.
* **Changes** (config, limits, sim knobs, estop, reset) are immutable objects put on a queue by
  the callers' threads and applied by the loop thread at a tick boundary; the caller waits for
  a future. Validation and the stability guard run in the caller's thread, serialised by a
  lock the loop thread never takes. No lock is held across hardware calls.
* **Reads** from other threads only see immutable snapshots the loop thread publishes by
  swapping a reference (config, sim config, safety, backend counters) plus the telemetry ring
  (seqlock-style reader) and the timing rings (copied on read).

CONTRACT (used by server/routers and by web/view.py):

    runner.telemetry                  controller.telemetry.TelemetryRing, one row per tick, FIELDS order:
                                      t_s, theta_h_rad, theta_m_rad, rider_torque_nm,
                                      rider_torque_est_nm, assist_cmd_nm, assist_torque_nm,
                                      roll_rad, roll_rate_rad_s, safe_state (0/1)
    runner.config_snapshot() -> dict  same body as GET /api/config
    runner.sim_snapshot() -> dict|None  same body as GET /api/sim (None unless the backend has sim knobs)
    runner.status_snapshot() -> dict  same body as GET /api/status
    runner.state_snapshot() -> dict   same body as GET /api/state
    runner.request_config_change(changes: dict, force: bool = False) -> dict
                                      applies at a tick boundary and returns the new config dict, or
                                      raises ChangeRefused(status_code, detail): 409 unstable (detail
                                      names the least-stable pole), 422 invalid, 503 loop not answering
    runner.request_sim_change(changes: dict) -> dict   (ChangeRefused 404 no sim backend / 422 invalid)
    runner.estop(cause: str) -> dict  enter the safe state; returns status_snapshot()["safety"]
    runner.reset(who: str = "operator") -> dict   leave the safe state (re-entered at once if a cause persists)
    runner.heartbeat() -> None        client heartbeat (only matters when heartbeat_timeout_s is set)
    runner.attach_sink(sink) / runner.detach_sink(sink)
                                      sink(row) is called on the LOOP THREAD right after each telemetry
                                      append (row = the same tuple, FIELDS order, None where absent); it must
                                      never block (Recorder.offer, CaptureBuffer.push). A sink that raises is
                                      detached and counted in status "sink_errors".
    runner.set_excitation(fn | None)  fn(t_s) N·m added to the law's command before the limiter (which
                                      bounds the sum; nothing in the safe state): the assist-path FRF
    runner.set_free_run(free: bool, until_t_s=None) -> bool   switch free-running on/off (sim-paced
                                      backends only), optionally back to paced at backend time until_t_s
                                      (by the loop thread itself); returns the state in force
    runner.subscribe(callback) -> unsubscribe
                                      callback(kind: str, payload: dict) with kind "config" (payload = new
                                      config dict), "sim" (new sim dict) or "event" (event dict: safe-state
                                      entries, resets, forced changes). Called on a separate notifier
                                      thread, never on the loop thread; keep it short. The view may
                                      equally poll config_snapshot() at display rate.
"""

from __future__ import annotations

import dataclasses
import math
import os
import queue
import sys
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any, Callable

from controller.analysis import PoleReport, discrete_stability
from controller.assist import AssistConfig, AssistMode, PreparedConfig
from controller.limiter import LimiterConfig
from controller.loop import Event, EventLog, LoopCore, SafeCause, TickInputs
from controller.params import SpringType
from controller.qfilter import QVariant
from controller.telemetry import TelemetryRing
from controller.timing import LoopTiming
from hwio.base import BikeIO
from server.gcstats import GcPauses

SPIN_S = 200e-6
"""Spin (busy-wait) for the last part of each period, s."""
GIL_SWITCH_INTERVAL_S = 2e-4
"""sys.setswitchinterval while the loop runs, so the loop thread gets the GIL back quickly."""
CHANGE_TIMEOUT_S = 2.0
"""How long a caller waits for the loop thread to apply a change, s."""
PUBLISH_EVERY_TICKS = 50
"""Backend counters are republished this often."""

Callback = Callable[[str, dict[str, Any]], None]


class ChangeRefused(Exception):
    """A change was not applied; `status_code` is the HTTP status to answer with, `detail` the body."""

    def __init__(self, status_code: int, detail: Any) -> None:
        super().__init__(f"{status_code}: {detail}")
        self.status_code = status_code
        self.detail = detail


CONFIG_FIELDS: tuple[str, ...] = (
    "omega_c_hz",
    "spring",
    "assist_mode",
    "proportional_gain",
    "q_variant",
    "torque_limit_nm",
    "torque_slew_nm_per_s",
    "safe_ramp_s",
    "sample_hz",
    "target_inertia_kgm2",
    "target_damping_nms_per_rad",
)
"""Keys accepted by request_config_change (sample_hz only if unchanged: it is fixed while running)."""


TARGET_RANGES: dict[str, tuple[float, float]] = {
    "target_inertia_kgm2": (0.005, 2.0),
    "target_damping_nms_per_rad": (0.0, 5.0),
}
"""Accepted ranges of the target handlebar (kg·m², N·m·s/rad)."""


def pole_detail(report: PoleReport, sample_hz: float | None) -> dict[str, Any]:
    """The least-stable pole of a report as plain data (z-plane or s-plane, and as Hz/damping)."""
    re, im = report.least_stable
    return {
        "pole": [re, im],
        "abs": math.hypot(re, im),
        "freq_hz": report.least_stable_freq_hz,
        "damping": report.least_stable_damping,
        "stability_margin": report.stability_margin,
        "plane": "z" if sample_hz else "s",
    }


def pole_report_dict(report: PoleReport, sample_hz: float | None = None) -> dict[str, Any]:
    """GET /api/analysis/stability body for one loop (`sample_hz` given for the discrete loop)."""
    body: dict[str, Any] = {
        "poles": [[float(r), float(i)] for r, i in report.poles],
        "stable": report.stable,
        "least_stable": pole_detail(report, sample_hz),
        "stability_margin": report.stability_margin,
        "rigid_body_poles": report.rigid_body_poles,
    }
    if sample_hz is not None:
        body["sample_hz"] = sample_hz
        body["max_abs"] = max(math.hypot(r, i) for r, i in report.poles) if report.poles else 0.0
    return body


def _require_number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def build_config(base: AssistConfig, limits: LimiterConfig, changes: dict[str, Any]) -> tuple[AssistConfig, LimiterConfig]:
    """Apply `changes` (CONFIG_FIELDS keys) to a configuration; ValueError with a clear message when invalid."""
    unknown = sorted(set(changes) - set(CONFIG_FIELDS))
    if unknown:
        raise ValueError(f"unknown field(s) {unknown}; allowed: {list(CONFIG_FIELDS)}")
    cfg_kw: dict[str, Any] = {}
    lim_kw: dict[str, Any] = {}
    cfg = base
    for key, value in changes.items():
        if key == "spring":
            try:
                spring = SpringType(value)
            except ValueError:
                raise ValueError(f"spring must be one of {[s.value for s in SpringType]}, got {value!r}") from None
            cfg = cfg.with_spring(spring)
        elif key == "assist_mode":
            try:
                cfg_kw["mode"] = AssistMode(value)
            except ValueError:
                raise ValueError(f"assist_mode must be one of {[m.value for m in AssistMode]}, got {value!r}") from None
        elif key == "q_variant":
            try:
                cfg_kw["q_variant"] = QVariant(value)
            except ValueError:
                raise ValueError(f"q_variant must be one of {[q.value for q in QVariant]}, got {value!r}") from None
        elif key == "sample_hz":
            if _require_number(key, value) != base.sample_hz:
                raise ValueError(f"sample_hz is fixed while the loop runs ({base.sample_hz} Hz); restart the server to change it")
        elif key in ("omega_c_hz", "proportional_gain"):
            cfg_kw[key] = _require_number(key, value)
        elif key in ("target_inertia_kgm2", "target_damping_nms_per_rad"):
            # The handlebar the rider should feel (G_R): Table I's empty handlebar by default; a
            # heavier, more damped target is a milder assist (see README, "assist level").
            v = _require_number(key, value)
            lo, hi = TARGET_RANGES[key]
            if not lo <= v <= hi:
                raise ValueError(f"{key} must be within {lo}…{hi}, got {value!r}")
            field_name = "inertia_kgm2" if key == "target_inertia_kgm2" else "viscous_nms_per_rad"
            cfg = replace(cfg, plant=replace(cfg.plant, ideal=replace(cfg.plant.ideal, **{field_name: v})))
        elif key == "torque_limit_nm":
            lim_kw["max_abs_nm"] = _require_number(key, value)
        elif key == "torque_slew_nm_per_s":
            lim_kw["max_slew_nm_per_s"] = _require_number(key, value)
        elif key == "safe_ramp_s":
            lim_kw["safe_ramp_s"] = _require_number(key, value)
    new_cfg = replace(cfg, **cfg_kw) if cfg_kw else cfg  # __post_init__ validates ranges
    new_lim = replace(limits, **lim_kw) if lim_kw else limits
    return new_cfg, new_lim


def config_dict(cfg: AssistConfig, limits: LimiterConfig, stable: bool | None, forced: bool) -> dict[str, Any]:
    """GET /api/config body."""
    return {
        "omega_c_hz": cfg.omega_c_hz,
        "spring": cfg.spring,
        "assist_mode": cfg.mode.value,
        "proportional_gain": cfg.proportional_gain,
        "torque_limit_nm": limits.max_abs_nm,
        "torque_slew_nm_per_s": limits.max_slew_nm_per_s,
        "safe_ramp_s": limits.safe_ramp_s,
        "sample_hz": cfg.sample_hz,
        "q_variant": cfg.q_variant.value,
        "discretization": cfg.discretization,
        "spring_stiffness_nm_per_rad": cfg.plant.spring_stiffness_nm_per_rad,
        "target_inertia_kgm2": cfg.plant.ideal.inertia_kgm2,
        "target_damping_nms_per_rad": cfg.plant.ideal.viscous_nms_per_rad,
        "stable": stable,
        "forced_unstable": forced,
    }


def _plain(value: Any) -> Any:
    """JSON-friendly copy of a backend's sim_config (dataclass / enum / dict / scalars)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# --- immutable change objects handed to the loop thread --------------------------------


@dataclass(frozen=True)
class _ConfigChange:
    config: AssistConfig | PreparedConfig
    limits: LimiterConfig


@dataclass(frozen=True)
class _SimChange:
    changes: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class _Estop:
    cause: str


@dataclass(frozen=True)
class _Reset:
    who: str


@dataclass(frozen=True)
class _TimingReset:
    """Start the timing statistics afresh (applied on the loop thread, which records them)."""


@dataclass(frozen=True)
class _SafetySnapshot:
    safe_state: bool
    cause: str | None
    detail: str
    since: float | None
    entries: dict[str, int]


class LoopRunner:
    """The fixed-rate loop thread around one backend (see the module docstring for the contract).

    Args:
        backend: an open `BikeIO`; the runner closes it in `stop()`.
        config: initial controller configuration (its sample_hz is the loop rate).
        limits: initial torque-limiter configuration.
        backend_name: "sim" / "can" (reported in the status).
        free_run: run as fast as possible (only honoured when the backend is paced by simulation).
        watchdog_s: tick-gap watchdog, s (None = off; not applied to a backend paced by simulation,
            whose time stands still while the loop stalls).
        heartbeat_timeout_s: client heartbeat lapse limit, s (None = not required).
        telemetry_capacity: rows in the telemetry ring.
        start_in_safe_state: latch the safe state before the first tick (needs reset()).
        rt_priority: SCHED_FIFO priority (1…99) for the loop thread, None = normal scheduling.
            Needs CAP_SYS_NICE; if refused, an event says so and the loop runs normally.
        spin_s: busy-wait this long before each deadline instead of sleeping, s (0…10 ms).
        gil_switch_s: sys.setswitchinterval while running, s (at most the interpreter's current one).
    """

    def __init__(
        self,
        backend: BikeIO,
        config: AssistConfig,
        limits: LimiterConfig,
        *,
        backend_name: str | None = None,
        free_run: bool = False,
        watchdog_s: float | None = 0.1,
        heartbeat_timeout_s: float | None = None,
        telemetry_capacity: int = 20_000,
        start_in_safe_state: bool = False,
        rt_priority: int | None = None,
        spin_s: float = SPIN_S,
        gil_switch_s: float = GIL_SWITCH_INTERVAL_S,
    ) -> None:
        self.backend = backend
        self.rt_priority = rt_priority
        if not (math.isfinite(spin_s) and 0.0 <= spin_s <= 0.01):
            raise ValueError(f"spin_s must be within 0…10 ms, got {spin_s!r}")
        self.spin_s = float(spin_s)
        if not (math.isfinite(gil_switch_s) and 1e-5 <= gil_switch_s <= 5e-3):
            raise ValueError(f"gil_switch_s must be within 10 µs…5 ms, got {gil_switch_s!r}")
        self.gil_switch_s = float(gil_switch_s)
        self.backend_name = backend_name or getattr(backend, "name", type(backend).__name__)
        self.free_run = bool(free_run and backend.paced_by_simulation)
        self.period_s = 1.0 / config.sample_hz
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.telemetry = TelemetryRing(telemetry_capacity)
        self.events = EventLog()
        self.timing = LoopTiming(None if self.free_run else self.period_s, window_s=10.0, ring_ticks=16384)
        self.gc_pauses = GcPauses()
        self._core = LoopCore(
            config,
            limits,
            # sim time does not run while the loop stalls, so the tick-gap watchdog guards real hardware only
            watchdog_s=None if backend.paced_by_simulation else watchdog_s,
            heartbeat_timeout_s=heartbeat_timeout_s,
            events=self.events,
        )
        initial = discrete_stability(config)
        if start_in_safe_state:
            self._core.estop("started in the safe state")
        elif not initial.stable:
            # never start assisting with a configuration the guard would refuse: the operator must reset
            least = pole_detail(initial, config.sample_hz)
            self._core.estop(
                f"initial configuration unstable (|z| = {least['abs']:.6f} at {least['freq_hz']:.2f} Hz); reset to run it"
            )
        # request-side state (written only under _change_lock, by callers' threads)
        self._change_lock = threading.Lock()
        self._target_config = config
        self._target_limits = limits
        self._config_snap = config_dict(config, limits, initial.stable, forced=not initial.stable)
        self._sim_snap: dict[str, Any] | None = self._read_sim_config()
        self._counters_snap: dict[str, Any] = self._read_counters()
        self._safety_snap = self._make_safety_snapshot()
        self._last_health: str = ""
        # loop-thread plumbing
        self._queue: queue.SimpleQueue[tuple[object, Future[Any]]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started_mono: float | None = None
        self._last_tick_mono: float | None = None
        self._last_heartbeat = time.monotonic()
        self._loop_error: str | None = None
        self._prev_switch_interval: float | None = None
        # per-tick sinks (recorders, capture buffer): an immutable tuple swapped by attach/detach,
        # so the loop thread iterates without a lock
        self._sinks: tuple[Callable[[tuple[Any, ...]], Any], ...] = ()
        self._sink_lock = threading.Lock()
        self.sink_errors = 0
        self._excitation: Callable[[float], float] | None = None
        self._free_until_t_s: float | None = None
        self.free_run_stopped_at_t_s: float | None = None
        """Backend time of the sample at which a set_free_run(True, until_t_s) returned to pacing, s."""
        # notifications
        self._subscribers: list[Callback] = []
        self._notify_q: queue.SimpleQueue[tuple[str, dict[str, Any]] | None] = queue.SimpleQueue()
        self._notifier: threading.Thread | None = None
        self.events.add_listener(lambda ev: self._notify_q.put(("event", ev.as_dict())))

    # --- lifecycle --------------------------------------------------------------------

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start the loop and notifier threads."""
        if self.running:
            return
        self._stop.clear()
        self.gc_pauses.install()
        self._prev_switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._prev_switch_interval, self.gil_switch_s))
        self._notifier = threading.Thread(target=self._notify_loop, name="powersteer-notify", daemon=True)
        self._notifier.start()
        self._thread = threading.Thread(target=self._run, name="powersteer-loop", daemon=True)
        self._started_mono = time.monotonic()
        self._last_heartbeat = time.monotonic()
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ramp the torque to 0 (safe-state ramp), stop the thread, close the backend."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._thread = None
        try:
            self.backend.write(0.0)
        except Exception:  # noqa: BLE001 - closing anyway
            pass
        try:
            self.backend.close()
        finally:
            self._notify_q.put(None)
            if self._notifier is not None:
                self._notifier.join(1.0)
            if self._prev_switch_interval is not None:
                sys.setswitchinterval(self._prev_switch_interval)
            self.gc_pauses.uninstall()

    # --- the loop thread --------------------------------------------------------------

    def _wait_until(self, deadline: float) -> None:
        # Sleep most of the wait (yielding the GIL and the core), then spin: waking from a
        # sleep is late by the kernel's timer slack plus a wait for the GIL; the spin absorbs it.
        remaining = deadline - time.perf_counter()
        spin = self.spin_s
        if remaining > spin:
            time.sleep(remaining - spin)
        while time.perf_counter() < deadline:
            pass

    def _drain(self) -> None:
        while True:
            try:
                item, fut = self._queue.get_nowait()
            except queue.Empty:
                return
            if not fut.set_running_or_notify_cancel():
                continue  # the requester timed out and was told "not applied": never apply it late
            try:
                fut.set_result(self._apply_item(item))
            except Exception as exc:  # noqa: BLE001 - handed back to the caller
                fut.set_exception(exc)

    def _apply_item(self, item: object) -> Any:
        """Apply one change object (loop thread, at a tick boundary; or inline when not running)."""
        core = self._core
        if isinstance(item, _ConfigChange):
            core.apply(item.config, item.limits)
            return None
        if isinstance(item, _SimChange):
            configure = getattr(self.backend, "configure")
            configure(**dict(item.changes))
            self._sim_snap = self._read_sim_config()
            return self._sim_snap
        if isinstance(item, _Estop):
            core.estop(item.cause)
            self._safety_snap = self._make_safety_snapshot()
            return None
        if isinstance(item, _Reset):
            core.request_reset(item.who)
            return None
        if isinstance(item, _TimingReset):
            self.timing.reset()
            self.gc_pauses.reset()
            return None
        raise TypeError(f"unknown change {item!r}")

    def _run(self) -> None:
        """Thread body: the tick loop, guarded so that an escaping error still leaves the drive at 0 N·m."""
        if self.rt_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))  # this thread only
            except (OSError, AttributeError, ValueError) as exc:
                self.events.append(Event(time.time(), "rt_priority_unavailable", "scheduler", repr(exc)))
        try:
            self._tick_loop()
        except BaseException as exc:  # noqa: BLE001 - last line of defence
            self._loop_error = f"loop thread died: {exc!r}"
            self.events.append(Event(time.time(), "loop_died", SafeCause.BACKEND_ERROR.value, self._loop_error))
            try:
                self.backend.write(0.0)
            except Exception:  # noqa: BLE001
                pass
            raise

    def _tick_loop(self) -> None:
        core, backend, telemetry, timing = self._core, self.backend, self.telemetry, self.timing
        period = self.period_s
        paced = backend.paced_by_simulation
        free = self.free_run
        perf = time.perf_counter
        next_deadline = perf()
        prev_start: float | None = None
        held = 1
        events_seen = -1
        stopping_since: float | None = None
        hb_timeout = self.heartbeat_timeout_s
        tick = 0
        while True:
            if self.free_run != free:  # set_free_run(): re-read once per tick
                free = self.free_run
                next_deadline = perf()  # paced again: start a fresh deadline grid, no catch-up burst
                prev_start = None
            if not free:
                self._wait_until(next_deadline)
            start = perf()
            self._drain()
            if self._stop.is_set():
                core.estop("server shutdown")  # every tick: a reset arriving meanwhile cannot undo it
                if stopping_since is None:
                    stopping_since = start
                elif core.limiter.last_applied_nm == 0.0 or start - stopping_since > core.limits.safe_ramp_s + 0.05:
                    break
            error: str | None = None
            try:
                sample = backend.read()
            except Exception as exc:  # noqa: BLE001 - a backend bug must not stop the loop
                sample, error = None, f"read() raised {exc!r}"
            hb_age = (time.monotonic() - self._last_heartbeat) if hb_timeout is not None else None
            gap = (start - prev_start) if (prev_start is not None and not free) else None
            extra = 0.0
            excitation = self._excitation
            if excitation is not None and sample is not None:
                # experimental FRF on the assist path: a known torque added to the law's command
                # before the limiter (which bounds the sum, slew included); the law is committed
                # without it, so it enters the plant like a disturbance at the motor
                try:
                    extra = float(excitation(sample.t_s))
                except Exception:  # noqa: BLE001 - a broken excitation is dropped, the loop goes on
                    self._excitation = None
            inputs = TickInputs(
                wall_t=time.time(),
                dt_s=period if paced else period * held,
                gap_s=gap,
                heartbeat_age_s=hb_age,
                error=error,
                extra_torque_nm=extra,
            )
            try:
                result = core.tick(sample, inputs)
                applied = result.applied_nm
                row = result.row
            except Exception as exc:  # noqa: BLE001 - never leave the drive with a stale command
                core._enter(SafeCause.BACKEND_ERROR, f"tick raised {exc!r}", inputs.wall_t, None)
                applied = core.limiter.step(0.0, inputs.dt_s, safe=True).applied_nm
                row = (None, None, None, None, None, None, applied, None, None, 1.0)
                self._loop_error = repr(exc)
            try:
                backend.write(applied)
            except Exception as exc:  # noqa: BLE001
                core._enter(SafeCause.BACKEND_ERROR, f"write() raised {exc!r}", inputs.wall_t, None)
            telemetry.append(row)
            sinks = self._sinks
            if sinks:
                for sink in sinks:
                    try:
                        sink(row)
                    except Exception:  # noqa: BLE001 - a broken sink must not stop the loop
                        self.sink_errors += 1
                        self.detach_sink(sink)
            end = perf()
            missed = 0
            if free:
                lateness = 0.0
            else:
                lateness = start - next_deadline
                next_deadline += period
                if end > next_deadline:
                    missed = int((end - next_deadline) // period) + 1
                    next_deadline += missed * period
            timing.record(start, gap if not free else (start - prev_start if prev_start is not None else None), lateness, end - start, missed)
            held = 1 + missed
            prev_start = start
            self._last_tick_mono = time.monotonic()
            if self.events.total != events_seen:
                events_seen = self.events.total
                self._safety_snap = self._make_safety_snapshot()
            tick += 1
            if tick % PUBLISH_EVERY_TICKS == 0:
                self._counters_snap = self._read_counters()
                if sample is not None:
                    self._last_health = sample.detail if not sample.usable else ""
            if free:
                until = self._free_until_t_s
                if until is not None and sample is not None and sample.t_s >= until:
                    self._free_until_t_s = None
                    self.free_run_stopped_at_t_s = sample.t_s
                    self.free_run = False  # paced from the next tick (re-read at the top)
            if free and tick % 64 == 0:
                time.sleep(0)  # let the request threads in

    # --- snapshots (any thread) -------------------------------------------------------

    def _read_sim_config(self) -> dict[str, Any] | None:
        if not hasattr(self.backend, "configure"):
            return None
        cfg = getattr(self.backend, "sim_config", None)
        if cfg is None:
            return None
        if callable(cfg):
            cfg = cfg()
        return _plain(cfg)

    def _read_counters(self) -> dict[str, Any]:
        try:
            return _plain(self.backend.counters)
        except Exception as exc:  # noqa: BLE001
            return {"error": repr(exc)}

    def _make_safety_snapshot(self) -> _SafetySnapshot:
        s = self._core.safety
        return _SafetySnapshot(
            safe_state=s.latched,
            cause=s.cause.value if s.cause else None,
            detail=s.detail,
            since=s.entered_t,
            entries=dict(s.entries),
        )

    def current_configs(self) -> tuple[AssistConfig, LimiterConfig]:
        """The (immutable) controller and limiter configurations last applied."""
        return self._target_config, self._target_limits

    def since_last_tick_s(self) -> float | None:
        """Wall time since the loop last finished a tick, s (None before the first)."""
        last = self._last_tick_mono
        return (time.monotonic() - last) if last is not None else None

    def config_snapshot(self) -> dict[str, Any]:
        """Same body as GET /api/config."""
        return dict(self._config_snap)

    def sim_snapshot(self) -> dict[str, Any] | None:
        """Same body as GET /api/sim, or None when the backend has no sim knobs."""
        snap = self._sim_snap
        return dict(snap) if snap is not None else None

    def safety_snapshot(self) -> dict[str, Any]:
        s = self._safety_snap
        return {
            "safe_state": s.safe_state,
            "cause": s.cause,
            "detail": s.detail,
            "since": s.since,
            "entries": dict(s.entries),
        }

    def state_snapshot(self) -> dict[str, Any]:
        """Same body as GET /api/state: the newest telemetry row (None where absent)."""
        row = self.telemetry.latest()
        names = ("t_s", "theta_h_rad", "theta_m_rad", "rider_torque_nm", "rider_torque_est_nm", "assist_cmd_nm",
                 "assist_torque_nm", "roll_rad", "roll_rate_rad_s")
        if row is None:
            body: dict[str, Any] = {n: None for n in names}
            body["safe_state"] = self._safety_snap.safe_state
            body["tick"] = 0
            return body
        body = {n: (row[n] if math.isfinite(row[n]) else None) for n in names}
        body["safe_state"] = bool(row["safe_state"] >= 0.5)
        body["tick"] = self.telemetry.count
        return body

    def status_snapshot(self) -> dict[str, Any]:
        """Same body as GET /api/status."""
        now = time.perf_counter()
        timing = self.timing.summary(now)
        hb_age = time.monotonic() - self._last_heartbeat
        last = self._last_tick_mono
        return {
            "backend": self.backend_name,
            "running": self.running,
            "free_run": self.free_run,
            "rt_priority": self.rt_priority,
            "spin_s": self.spin_s,
            "gil_switch_s": sys.getswitchinterval(),
            "gc": self.gc_pauses.snapshot(),
            "sample_hz": 1.0 / self.period_s,
            "uptime_s": (time.monotonic() - self._started_mono) if self._started_mono else 0.0,
            "ticks": self.timing.ticks,
            "since_last_tick_s": (time.monotonic() - last) if last is not None else None,
            "overruns": self.timing.overruns,
            "timing": timing,
            "safety": self.safety_snapshot(),
            "fault_counts": dict(self._safety_snap.entries),
            "nonfinite_resets": self._core.nonfinite_resets,
            "saturated_ticks": self._core.saturated_ticks,
            "backend_counters": dict(self._counters_snap),
            "last_unusable_detail": self._last_health,
            "heartbeat": {
                "required": self.heartbeat_timeout_s is not None,
                "timeout_s": self.heartbeat_timeout_s,
                "age_s": hb_age,
            },
            "loop_error": self._loop_error,
            "sink_errors": self.sink_errors,
            "events": [e.as_dict() for e in self.events.recent(50)],
        }

    # --- requests (callers' threads) --------------------------------------------------

    def _submit(self, item: object, timeout_s: float = CHANGE_TIMEOUT_S, cancel_on_timeout: bool = True) -> Any:
        """Hand a change to the loop and wait for it to be applied at a tick boundary.

        On timeout a change that the loop has not started is withdrawn (so the 503 answer is
        true: nothing changed, and the published config stays right); one it is applying is
        waited for. An e-stop (`cancel_on_timeout=False`) is never withdrawn: late is better.
        """
        if not self.running:
            return self._apply_item(item)
        fut: Future[Any] = Future()
        self._queue.put((item, fut))
        try:
            return fut.result(timeout_s)
        except TimeoutError:
            if cancel_on_timeout and fut.cancel():
                raise ChangeRefused(503, "the loop thread did not apply the change in time; nothing was changed") from None
            if not cancel_on_timeout:
                raise ChangeRefused(503, "the loop thread has not applied the e-stop yet; it stays queued") from None
        return fut.result()  # it was being applied when the wait ran out

    def request_config_change(self, changes: dict[str, Any], force: bool = False) -> dict[str, Any]:
        """Validate, check stability (unless unchanged), apply at a tick boundary; the new config dict.

        Raises ChangeRefused(422) for invalid changes, ChangeRefused(409) when the new discrete
        closed loop is unstable and `force` is false.
        """
        if not isinstance(changes, dict):
            raise ChangeRefused(422, "changes must be an object")
        with self._change_lock:
            try:
                new_cfg, new_lim = build_config(self._target_config, self._target_limits, changes)
            except ValueError as exc:
                raise ChangeRefused(422, str(exc)) from None
            stable = self._config_snap.get("stable")
            forced = bool(self._config_snap.get("forced_unstable"))
            controller_changed = new_cfg != self._target_config
            forced_now = False
            if controller_changed:
                report = discrete_stability(new_cfg)
                stable = report.stable
                if not report.stable and not force:
                    least = pole_detail(report, new_cfg.sample_hz)
                    raise ChangeRefused(
                        409,
                        {
                            "message": (
                                f"refused: the discrete closed loop would be unstable (least-stable pole "
                                f"z = {least['pole'][0]:.6f}{least['pole'][1]:+.6f}j, |z| = {least['abs']:.6f}, "
                                f"{least['freq_hz']:.2f} Hz, damping {least['damping']:.4f}); "
                                'send "force": true to apply anyway'
                            ),
                            "least_stable_pole": least,
                            "requested": changes,
                        },
                    )
                forced = forced_now = not report.stable
            # discretise the new filters here, off the loop; the loop only places states (floats)
            prepared: AssistConfig | PreparedConfig = new_cfg
            if controller_changed:
                prepared = self._core.controller.prepare(new_cfg)
            self._submit(_ConfigChange(prepared, new_lim))
            self._target_config, self._target_limits = new_cfg, new_lim
            self._config_snap = config_dict(new_cfg, new_lim, stable, forced)
            if forced_now:
                self.events.append(
                    Event(time.time(), "config_forced", "force", f"unstable configuration applied with force: {changes!r}")
                )
            else:
                self.events.append(Event(time.time(), "config_changed", "request", f"changes {changes!r}"))
            snap = dict(self._config_snap)
        self._notify_q.put(("config", dict(snap)))
        return snap

    def request_sim_change(self, changes: dict[str, Any]) -> dict[str, Any]:
        """Forward sim knobs to the backend's configure() at a tick boundary; the new sim dict.

        Raises ChangeRefused(404) when the backend has no sim knobs, ChangeRefused(422) when the
        backend rejects a value (ValueError/TypeError).
        """
        if self._sim_snap is None:
            raise ChangeRefused(404, f"backend {self.backend_name!r} has no simulation knobs")
        if not isinstance(changes, dict) or not changes:
            raise ChangeRefused(422, "changes must be a non-empty object")
        with self._change_lock:
            try:
                snap = self._submit(_SimChange(tuple(changes.items())))
            except (ValueError, TypeError) as exc:
                raise ChangeRefused(422, str(exc)) from None
            self.events.append(Event(time.time(), "sim_changed", "request", f"changes {changes!r}"))
        self._notify_q.put(("sim", dict(snap)))
        return dict(snap)

    def estop(self, cause: str = "emergency stop") -> dict[str, Any]:
        """Enter the safe state (torque ramps to 0 within safe_ramp_s); the safety snapshot."""
        self._submit(_Estop(cause or "emergency stop"), cancel_on_timeout=False)
        self._safety_snap = self._make_safety_snapshot() if not self.running else self._safety_snap
        self._wait_ticks(2)
        return self.safety_snapshot()

    def reset(self, who: str = "operator") -> dict[str, Any]:
        """Leave the safe state at the next tick boundary; the safety snapshot after that tick.

        If a cause persists (stale sensor, lapsed heartbeat…) the loop re-enters at once.
        """
        self._last_heartbeat = time.monotonic()  # a reset counts as a heartbeat
        self._submit(_Reset(who))
        if not self.running:
            self._core.safety.reset(time.time(), who)
            self._core._pending_reset = None
            self._safety_snap = self._make_safety_snapshot()
        self._wait_ticks(2)
        return self.safety_snapshot()

    def reset_timing(self) -> dict[str, Any]:
        """Start the loop timing statistics afresh (at the next tick boundary); the status after it."""
        if self.running:
            self._submit(_TimingReset())
        else:
            self.timing.reset()
        self._wait_ticks(1)
        return self.status_snapshot()

    def heartbeat(self) -> None:
        """A client is alive (see heartbeat_timeout_s)."""
        self._last_heartbeat = time.monotonic()

    def _wait_ticks(self, n: int, timeout_s: float = 0.5) -> None:
        """Wait until the loop has run `n` more ticks (so snapshots reflect a change)."""
        if not self.running:
            return
        target = self.timing.ticks + n
        deadline = time.monotonic() + timeout_s
        while self.timing.ticks < target and time.monotonic() < deadline:
            time.sleep(0.0005)

    # --- per-tick sinks and free-running (any thread) ------------------------------------

    def attach_sink(self, sink: Callable[[tuple[Any, ...]], Any]) -> None:
        """Call `sink(row)` on the loop thread after every telemetry append (see the contract)."""
        with self._sink_lock:
            self._sinks = (*self._sinks, sink)

    def detach_sink(self, sink: Callable[[tuple[Any, ...]], Any]) -> None:
        """Stop calling `sink` (from the next tick on; no effect if not attached)."""
        with self._sink_lock:
            self._sinks = tuple(s for s in self._sinks if s != sink)

    def set_excitation(self, excitation: Callable[[float], float] | None) -> None:
        """Add `excitation(t_s)` (N·m, backend time t_s) to the law's command from the next tick on,
        before the limiter (magnitude and slew bound the sum), not in the safe state; None = off.
        For the assist-path frequency response; the telemetry's assist_torque_nm includes it."""
        self._excitation = excitation

    def set_free_run(self, free: bool, until_t_s: float | None = None) -> bool:
        """Run as fast as possible (True) or paced in real time (False), from the next tick on.

        With `until_t_s` (s of backend time) the loop thread itself returns to pacing at the first
        sample at or after that time: a caller that waits for a sim time to act must not depend on
        its own wake-up latency (free-running, 50 ms late is a second of sim time).
        Only honoured when the backend is paced by simulation; returns the state in force.
        """
        self._free_until_t_s = until_t_s if free else None
        self.free_run = bool(free and self.backend.paced_by_simulation)
        return self.free_run

    # --- notifications ----------------------------------------------------------------

    def subscribe(self, callback: Callback) -> Callable[[], None]:
        """callback(kind, payload) on every change/event (see the contract); returns an unsubscribe function."""
        self._subscribers.append(callback)

        def unsubscribe() -> None:
            try:
                self._subscribers.remove(callback)
            except ValueError:
                pass

        return unsubscribe

    def _notify_loop(self) -> None:
        while True:
            item = self._notify_q.get()
            if item is None:
                return
            kind, payload = item
            for cb in list(self._subscribers):
                try:
                    cb(kind, payload)
                except Exception:  # noqa: BLE001 - a subscriber must not break the others
                    pass
