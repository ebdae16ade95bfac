"""One tick of the assist loop, the safe-state machine and the loop's events. Pure: no threads, no I/O.

Per tick (`LoopCore.tick`), after the loop process has read a `SensorSample`:

    1. safety checks: sample unusable (implausible / hardware fault / bus error, or stale
       beyond the sensor-gap bound), backend exception, loop watchdog (gap since the previous
       tick), supervisor (the server) silent beyond `SupervisionPolicy.latch_s`, client
       heartbeat lapsed
    2. a brief sensor gap (stale sample within `SensorGapPolicy.latch_s`) is not a fault:
       the torque is held, then ramped towards zero, without latching (see `SensorGapPolicy`);
       nor is a server silent for less than `SupervisionPolicy.latch_s`: the torque is ramped
       towards zero while it is silent longer than `SupervisionPolicy.ramp_s`
    3. estimator + assist law: `AssistController.compute(θ_H, T_H)` — in every state but a
       gap, so the estimator keeps running in the safe state
    4. non-finite command or controller state → safe state, `controller.reset()`
    5. `TorqueLimiter.step` (magnitude + slew; in the safe state a ramp to 0 N·m, after an
       operator's e-stop 0 N·m at once)
    6. `AssistController.commit(T_M applied)` — the torque actually handed to the drive
    7. the oscillation monitor (`controller.oscillation`) on θ_H and the applied T_M: a sustained
       limit cycle is a fault (cause "oscillation"), defence in depth behind the guard

Configuration changes (`apply`) use `AssistController.reconfigure()`, which is bumpless by
itself. The filters are settled on the first sample (and after a non-finite reset), so a
handlebar that is not at 0 rad when the loop starts does not look like a step.

The safe state is latched: whatever caused it, only an explicit reset (`request_reset`)
leaves it, and a reset while the cause persists re-enters it on the same tick (before any
torque is applied). Every entry is an `Event` {t, kind, cause, detail} handed to `on_event`.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from collections.abc import Callable

from controller.assist import AssistConfig, AssistController, PreparedConfig
from controller.limiter import LimiterConfig, TorqueLimiter
from controller.oscillation import OscillationConfig, OscillationMonitor, OscillationReason
from controller.sample import UNUSABLE, Health, SensorSample
from controller.telemetry import Row, telemetry_row


class SafeCause(str, Enum):
    """Why the loop entered the safe state."""

    STALE = "stale"
    """Sensor values older than the gap bound (`SensorGapPolicy.latch_s`)."""
    IMPLAUSIBLE = "implausible"
    HW_FAULT = "hw_fault"
    BUS_ERROR = "bus_error"
    BACKEND_ERROR = "backend_error"
    """read()/write() raised (a backend bug or an adapter gone)."""
    WATCHDOG = "watchdog"
    """The loop itself missed its watchdog (gap between ticks too long)."""
    NONFINITE = "nonfinite"
    """The law's command or the controller state became NaN/inf (the controller is reset)."""
    ESTOP = "estop"
    HEARTBEAT = "heartbeat"
    """A client heartbeat is required and lapsed."""
    OSCILLATION = "oscillation"
    """A sustained limit cycle of the assist (controller.oscillation), whatever the guard said."""
    SUPERVISOR = "supervisor"
    """The server process that supervises the loop died or stopped answering."""
    STARTUP = "startup"
    """Started latched: by setting, after a loop restart, or with a configuration the guard refuses."""
    SHUTDOWN = "shutdown"
    """The loop is stopping (torque ramped to zero before the backend closes)."""
    SIM_REST = "sim_rest"
    """The simulated bike was put at rest (POST /api/sim/rest): a deliberate stop, not a fault."""
    INJECTION_LIMIT = "injection_limit"
    """An injected test torque (an identification protocol) twisted the spring or moved the bar
    beyond the protocol's limits."""


def _or_nan(value: float | None) -> float:
    """A sample's optional value as the kernels take it: NaN when absent."""
    return math.nan if value is None else value


def cause_from_health(health: Health) -> SafeCause | None:
    """The safe-state cause implied by a sample's health flags (None when usable)."""
    if health & Health.HW_FAULT:
        return SafeCause.HW_FAULT
    if health & Health.BUS_ERROR:
        return SafeCause.BUS_ERROR
    if health & (Health.STALE | Health.STATUS_STALE):
        return SafeCause.STALE
    if health & Health.IMPLAUSIBLE:
        return SafeCause.IMPLAUSIBLE
    return None


@dataclass(frozen=True)
class Event:
    """Something worth a line in the log.

    Attributes:
        t: wall-clock time, s since the Unix epoch.
        kind: "safe_state_entered", "safe_state_cause" (another cause while already safe),
            "safe_state_reset", "sensor_gap", "config_changed", "config_forced", "sim_changed", …
        cause: the `SafeCause` value for safety events, otherwise a short tag.
        detail: human-readable text.
        sample_t_s: backend time of the sample when it happened, s (None if not from the loop).
    """

    t: float
    kind: str
    cause: str
    detail: str
    sample_t_s: float | None = None

    def as_dict(self) -> dict[str, object]:
        return {"t": self.t, "kind": self.kind, "cause": self.cause, "detail": self.detail, "sample_t_s": self.sample_t_s}


class EventTrail:
    """The loop's recent events (bounded) and their total; each is passed on to `sink` as it happens."""

    def __init__(self, sink: Callable[[Event], None] | None = None, capacity: int = 256) -> None:
        self._events: deque[Event] = deque(maxlen=capacity)
        self._sink = sink
        self.total = 0

    def append(self, event: Event) -> None:
        self._events.append(event)
        self.total += 1
        if self._sink is not None:
            self._sink(event)

    def recent(self, n: int = 50) -> list[Event]:
        return list(self._events)[-n:]


@dataclass
class SafetyState:
    """The latched safe-state machine: NORMAL ⇄ SAFE (enter on any cause, leave only by reset)."""

    latched: bool = False
    cause: SafeCause | None = None
    detail: str = ""
    entered_t: float | None = None
    causes_seen: set[SafeCause] = field(default_factory=set)
    entries: dict[str, int] = field(default_factory=dict)
    """Entries per cause since start (the first cause of each latch period)."""

    def enter(self, cause: SafeCause, detail: str, t: float, sample_t_s: float | None) -> Event | None:
        """Latch the safe state; returns the event to record (None for a cause already seen this latch)."""
        if not self.latched:
            self.latched, self.cause, self.detail, self.entered_t = True, cause, detail, t
            self.causes_seen = {cause}
            self.entries[cause.value] = self.entries.get(cause.value, 0) + 1
            return Event(t, "safe_state_entered", cause.value, detail, sample_t_s)
        if cause not in self.causes_seen:
            self.causes_seen.add(cause)
            return Event(t, "safe_state_cause", cause.value, detail, sample_t_s)
        return None

    def reset(self, t: float, who: str) -> Event | None:
        """Leave the safe state (explicit operator action). None when it was not latched."""
        if not self.latched:
            return None
        previous = self.cause.value if self.cause else ""
        self.latched, self.cause, self.detail, self.entered_t = False, None, "", None
        self.causes_seen = set()
        return Event(t, "safe_state_reset", previous, f"reset by {who}")

    def as_dict(self) -> dict[str, object]:
        """Plain data for the status: safe_state, cause, detail, since, entries."""
        return {"safe_state": self.latched, "cause": self.cause.value if self.cause else None,
                "detail": self.detail, "since": self.entered_t, "entries": dict(self.entries)}


@dataclass(frozen=True)
class SensorGapPolicy:
    """What a stale sample (a late sensor frame or a few) does, by the age of its oldest value.

        age ≤ hold_s            hold: the applied torque stays as it was, the controller pauses
        hold_s < age ≤ latch_s  ramp: the torque ramps towards 0 at the safe-state rate, unlatched
        age > latch_s           latch the safe state (cause "stale"), as for any fault

    When fresh samples return the assist resumes from where its filters paused (the limiter's
    slew bounds the way back). Defaults: `latch_s` = 20 ms is the drive's own command timeout
    (the hard stop, hwio.emulator / docs/hwio.md): a sensor silence as long as the drive
    tolerates for commands is a fault; `hold_s` = 4 ms covers the tail of a late frame on
    this machine (BENCHMARKS.md, sensor gaps) without letting a stale command act for long.

    Attributes:
        hold_s: longest gap that only holds the torque, s.
        latch_s: longest gap that does not latch the safe state, s.
    """

    hold_s: float = 0.004
    latch_s: float = 0.020

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hold_s) and math.isfinite(self.latch_s) and 0.0 <= self.hold_s <= self.latch_s <= 1.0):
            raise ValueError(f"need 0 ≤ hold_s ≤ latch_s ≤ 1 s, got {self.hold_s!r}, {self.latch_s!r}")


@dataclass(frozen=True)
class SupervisionPolicy:
    """What the loop does while the server (its supervisor) is silent, by the silence's length.

        silence ≤ ramp_s            nothing: the server answers at least every 10 ms
        ramp_s < silence ≤ latch_s  the assist ramps to zero (safe-state rate), unlatched:
                                    nobody could e-stop it meanwhile
        silence > latch_s           latch the safe state (cause "supervisor"): the server hangs

    The server's end of the channel closing (it died) latches at once, whatever this says.
    Defaults: ramp after 90 ms of silence, so that the loop acts within 100 ms of the server
    falling silent (issue 11's bound): the last heartbeat came up to one heartbeat period (10 ms)
    before that (at 100 ms the benchmark measured 94–102 ms); latch after 1 s, because a busy
    machine can stall a healthy server longer than 100 ms — a browser rendering the view in
    software on this 2-core VM stalled the whole server process 60–360 ms (PREEMPT_NONE kernel:
    its kernel work is not preempted even for real-time threads) — and an assist latched by such
    a stall would need an operator's reset each time, the drop-outs issue 11 set out to end.

    Attributes:
        ramp_s: silence after which the assist ramps to zero, s.
        latch_s: silence after which the safe state latches, s.
    """

    ramp_s: float = 0.09
    latch_s: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ramp_s) and math.isfinite(self.latch_s) and 0.0 < self.ramp_s <= self.latch_s <= 60.0):
            raise ValueError(f"need 0 < ramp_s ≤ latch_s ≤ 60 s, got {self.ramp_s!r}, {self.latch_s!r}")


@dataclass
class GapStats:
    """Sensor gaps since start: episodes of stale samples that did not latch (counts and lengths)."""

    gaps: int = 0
    """Gap episodes that ended with fresh samples again."""
    ramped: int = 0
    """Of those, how many lasted past hold_s (the torque was ramped down)."""
    latched: int = 0
    """Gaps that grew beyond latch_s (the safe state was entered)."""
    stale_ticks: int = 0
    longest_s: float = 0.0

    def as_dict(self) -> dict[str, object]:
        return {"gaps": self.gaps, "ramped": self.ramped, "latched": self.latched,
                "stale_ticks": self.stale_ticks, "longest_s": self.longest_s}


@dataclass(frozen=True)
class TickInputs:
    """What the loop knows about this tick besides the sample.

    Attributes:
        wall_t: wall-clock time, s since the epoch (for events).
        dt_s: time the previous applied torque was held, s (nominal period × (1 + skipped cycles)).
        gap_s: measured time since the previous tick started, s (None on the first tick or when free-running).
        heartbeat_age_s: time since the last client heartbeat, s (None when not required).
        supervisor_age_s: time since the server last spoke to the loop, s (None: not supervised).
        error: text of an exception raised by read(), or None.
        extra_torque_nm: a known torque added to the law's command before the limiter, N·m (the
            assist-path excitation of a frequency-response experiment). The limiter bounds the
            sum; the controller is committed without it, so for the law it is a disturbance at
            the motor. Ignored in the safe state and in a sensor gap.
    """

    wall_t: float
    dt_s: float
    gap_s: float | None = None
    heartbeat_age_s: float | None = None
    supervisor_age_s: float | None = None
    error: str | None = None
    extra_torque_nm: float = 0.0


@dataclass(frozen=True)
class TickResult:
    """One tick's outcome: the torque to write and the telemetry row (controller.telemetry.FIELDS order)."""

    applied_nm: float
    row: Row
    safe: bool


class LoopCore:
    """Tick logic around one `AssistController` and one `TorqueLimiter` (see module docstring).

    Args:
        config: the controller configuration (or a `PreparedConfig` of it).
        limits: the torque limiter configuration.
        watchdog_s: a gap between ticks longer than this enters the safe state, s (None = off).
        heartbeat_timeout_s: client heartbeat lapse limit, s (None = not required).
        supervision: the graded response to a silent server (None = not supervised).
        gap_policy: the graded response to stale samples.
        on_event: called with every event as it happens (the loop process puts it in its ring).
        oscillation: the run-time oscillation monitor's thresholds (None: no monitor).
    """

    def __init__(
        self,
        config: AssistConfig | PreparedConfig,
        limits: LimiterConfig,
        watchdog_s: float | None = None,
        heartbeat_timeout_s: float | None = None,
        supervision: SupervisionPolicy | None = None,
        gap_policy: SensorGapPolicy | None = None,
        on_event: Callable[[Event], None] | None = None,
        oscillation: OscillationConfig | None = OscillationConfig(),
    ) -> None:
        self.controller = AssistController(config)  # the loop process's config comes prepared: no scipy here
        self._needs_settle = True
        self.limiter = TorqueLimiter(limits)
        self.safety = SafetyState()
        self.events = EventTrail(on_event)
        self.watchdog_s = watchdog_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.supervision = supervision
        self.supervisor_gaps = 0
        """Silences of the server longer than supervision.ramp_s (the assist was ramped down meanwhile)."""
        self._unsupervised_since: float | None = None
        self.gap_policy = gap_policy or SensorGapPolicy()
        self.gap_stats = GapStats()
        self.ticks = 0
        self.nonfinite_resets = 0
        self.saturated_ticks = 0
        self._pending_reset: str | None = None
        self._cut = False  # an operator's e-stop: zero torque at once until reset
        self._gap_start_t: float | None = None  # backend time of the first stale sample of a gap
        self._gap_ticks = 0
        self._gap_ramped = False
        self.monitor = OscillationMonitor(oscillation) if oscillation is not None else None

    @property
    def config(self) -> AssistConfig:
        return self.controller.config

    @property
    def limits(self) -> LimiterConfig:
        return self.limiter.config

    # --- changes, applied at a tick boundary -------------------------------------------

    def apply(self, config: AssistConfig | PreparedConfig | None = None, limits: LimiterConfig | None = None) -> None:
        """New controller configuration (bumpless, `AssistController.reconfigure`) and/or limits.

        Pass a `PreparedConfig` (`AssistController.prepare`, done off the loop) to keep this cheap.
        """
        target = config.config if isinstance(config, PreparedConfig) else config
        if config is not None and target != self.controller.config:
            self.controller.reconfigure(config)
        if limits is not None:
            self.limiter.reconfigure(limits)

    def estop(self, cause: str, wall_t: float | None = None) -> None:
        """Operator emergency stop: the safe state now, and 0 N·m from the next tick on (no ramp)."""
        self.cut(SafeCause.ESTOP, cause or "emergency stop", wall_t)

    def cut(self, cause: SafeCause, detail: str, wall_t: float | None = None) -> None:
        """The safe state now with `cause`, and 0 N·m from the next tick on (no ramp), as an e-stop's."""
        self._cut = True
        self.enter_safe_state(cause, detail, wall_t if wall_t is not None else time.time(), None)

    def request_reset(self, who: str = "operator") -> None:
        """Leave the safe state at the start of the next tick (re-entered there if a cause persists)."""
        self._pending_reset = who

    def enter_safe_state(self, cause: SafeCause, detail: str, wall_t: float, sample_t_s: float | None) -> None:
        """Latch the safe state with `cause` (the loop process uses it for faults outside the tick)."""
        # A reset requested before this cause must not clear it: only a reset issued after
        # the safe state was entered may leave it (an e-stop racing a reset must win).
        self._pending_reset = None
        event = self.safety.enter(cause, detail, wall_t, sample_t_s)
        if event is not None:
            self.events.append(event)

    def record_event(self, event: Event) -> None:
        """An event from outside the tick (the loop process: scheduler refusals, commands)."""
        self.events.append(event)

    def steady(self) -> tuple[bool, bool]:
        """(steady, cut): steady when the next tick of a healthy, fresh sample needs none of `tick`'s
        Python-only steps — no reset pending, the filters settled, no sensor gap or server silence
        being tracked — so a compiled loop (`hwio.batch`) may run it with the same kernels; cut
        when an e-stop holds the torque at 0 N·m."""
        steady = (self._pending_reset is None and not self._needs_settle and self._gap_start_t is None
                  and self._unsupervised_since is None)
        return steady, self._cut

    def fail_safe(self, dt_s: float) -> float:
        """The torque for a tick whose computation failed: the safe-state ramp (or cut) from what was applied."""
        return self.limiter.step(0.0, dt_s, safe=True, cut=self._cut).applied_nm

    # --- the tick ---------------------------------------------------------------------

    def _check(self, sample: SensorSample | None, inputs: TickInputs) -> bool:
        """Step 1: latch on faults; True when the sample is in a sensor gap (stale, within the bound)."""
        t = inputs.wall_t
        st = sample.t_s if sample is not None else None
        in_gap = False
        if sample is None:
            self.enter_safe_state(SafeCause.BACKEND_ERROR, inputs.error or "read() failed", t, st)
        elif sample.health and not sample.usable:  # health 0 (OK) is usable: skip the slow flag arithmetic
            cause = cause_from_health(sample.health) or SafeCause.IMPLAUSIBLE
            if (sample.health & UNUSABLE) == Health.STALE and sample.age_s <= self.gap_policy.latch_s:
                in_gap = True
            else:
                self.enter_safe_state(cause, sample.detail or f"sample health {sample.health!r}", t, st)
        elif not math.isfinite(sample.theta_h_rad):
            # A backend that failed to flag it: a NaN angle is implausible whatever the health says.
            self.enter_safe_state(SafeCause.IMPLAUSIBLE, f"handlebar angle {sample.theta_h_rad!r}", t, st)
        if inputs.error is not None and sample is not None:
            self.enter_safe_state(SafeCause.BACKEND_ERROR, inputs.error, t, st)
        if self.heartbeat_timeout_s is not None and inputs.heartbeat_age_s is not None \
                and inputs.heartbeat_age_s > self.heartbeat_timeout_s:
            self.enter_safe_state(SafeCause.HEARTBEAT, f"no heartbeat for {inputs.heartbeat_age_s:.3f} s", t, st)
        if self.supervision is not None and inputs.supervisor_age_s is not None \
                and inputs.supervisor_age_s > self.supervision.latch_s:
            self.enter_safe_state(SafeCause.SUPERVISOR, f"server silent for {inputs.supervisor_age_s * 1e3:.0f} ms", t, st)
        if self.watchdog_s is not None and inputs.gap_s is not None and inputs.gap_s > self.watchdog_s:
            self.enter_safe_state(SafeCause.WATCHDOG, f"loop gap {inputs.gap_s * 1e3:.1f} ms > {self.watchdog_s * 1e3:.1f} ms", t, st)
        self._track_gap(sample, in_gap, t)
        return in_gap

    def _track_gap(self, sample: SensorSample | None, in_gap: bool, wall_t: float) -> None:
        """Count gap episodes; an event when one ends (or turns into a latched fault)."""
        if in_gap:
            assert sample is not None
            if self._gap_start_t is None:
                self._gap_start_t, self._gap_ticks, self._gap_ramped = sample.t_s, 0, False
            self._gap_ticks += 1
            self.gap_stats.stale_ticks += 1
            self.gap_stats.longest_s = max(self.gap_stats.longest_s, sample.age_s)
            if sample.age_s > self.gap_policy.hold_s:
                self._gap_ramped = True
            return
        if self._gap_start_t is None:
            return
        stats = self.gap_stats
        if sample is not None and sample.usable:
            stats.gaps += 1
            stats.ramped += int(self._gap_ramped)
            action = "torque ramped down" if self._gap_ramped else "torque held"
            self.events.append(Event(wall_t, "sensor_gap", "stale", f"{self._gap_ticks} stale ticks; {action}",
                                     sample.t_s))
        else:
            stats.latched += 1
        self._gap_start_t = None

    def _unsupervised(self, inputs: TickInputs, sample_t_s: float | None) -> bool:
        """True while the server has been silent longer than supervision.ramp_s; an event when it speaks again."""
        policy, age = self.supervision, inputs.supervisor_age_s
        silent = policy is not None and age is not None and age > policy.ramp_s
        if silent and self._unsupervised_since is None:
            self._unsupervised_since = inputs.wall_t
            self.supervisor_gaps += 1
            assert age is not None  # silent: an age past ramp_s
            self.events.append(Event(inputs.wall_t, "supervisor_silent", "supervisor",
                                     f"no heartbeat for {age * 1e3:.0f} ms; assist ramping down", sample_t_s))
        elif not silent and self._unsupervised_since is not None:
            assert policy is not None  # a silence began, which takes a policy
            lasted = inputs.wall_t - self._unsupervised_since
            self.events.append(Event(inputs.wall_t, "supervisor_gap", "supervisor",
                                     f"the server was silent for more than {policy.ramp_s * 1e3:.0f} ms "
                                     f"(assist ramped down for {lasted * 1e3:.0f} ms)", sample_t_s))
            self._unsupervised_since = None
        return silent

    def tick(self, sample: SensorSample | None, inputs: TickInputs) -> TickResult:
        """Run one period (see module docstring); `sample` is None when read() raised."""
        if self._pending_reset is not None:
            event = self.safety.reset(inputs.wall_t, self._pending_reset)
            self._pending_reset = None
            self._cut = False
            if event is not None:
                self.events.append(event)
                if self.monitor is not None:
                    self.monitor.reset()
        in_gap = self._check(sample, inputs)
        t, st = inputs.wall_t, (sample.t_s if sample is not None else None)

        command = estimate = math.nan
        computed = False
        if sample is not None and not in_gap and math.isfinite(sample.theta_h_rad):
            tau = sample.rider_torque_nm
            if self._needs_settle:
                self.controller.settle(sample.theta_h_rad, self.limiter.last_applied_nm)
                self._needs_settle = False
            out = self.controller.compute(sample.theta_h_rad, tau if tau is not None and math.isfinite(tau) else 0.0,
                                          sample.theta_m_rad, _or_nan(sample.roll_rad), _or_nan(sample.roll_rate_rad_s),
                                          _or_nan(sample.speed_m_s))
            command, estimate = out.motor_torque_cmd_nm, out.rider_torque_est_nm
            computed = True
            if not (math.isfinite(command) and math.isfinite(estimate)):
                self.enter_safe_state(SafeCause.NONFINITE, f"law output {command!r}, estimate {estimate!r}", t, st)

        safe = self.safety.latched
        unsupervised = self._unsupervised(inputs, st)
        extra = inputs.extra_torque_nm if (computed and not safe and not unsupervised) else 0.0
        total = command + extra
        if computed and not math.isfinite(total):
            self.enter_safe_state(SafeCause.NONFINITE, f"law output {command!r} plus excitation {extra!r}", t, st)
            safe = True
        if unsupervised and not safe:
            # the server is silent: ramp towards zero, without latching (SupervisionPolicy)
            limited = self.limiter.step(0.0, inputs.dt_s, safe=True)
        elif in_gap and not safe:
            # hold, then ramp towards zero, without latching (SensorGapPolicy)
            assert sample is not None
            ramp = sample.age_s > self.gap_policy.hold_s
            limited = self.limiter.step(0.0 if ramp else self.limiter.last_applied_nm, inputs.dt_s, safe=ramp)
        else:
            limited = self.limiter.step(total if computed else 0.0, inputs.dt_s, safe=safe, cut=safe and self._cut)
        if limited.saturated:
            self.saturated_ticks += 1
        if computed:
            committed = limited.applied_nm - extra
            self.controller.commit(committed if math.isfinite(committed) else limited.applied_nm)
            if not self.controller.state_is_finite():
                self.enter_safe_state(SafeCause.NONFINITE, "controller state not finite; controller reset", t, st)
                self.controller.reset()
                self._needs_settle = True
                self.nonfinite_resets += 1
        if self.monitor is not None and computed and not self.safety.latched:
            assert sample is not None  # computed: there was a sample
            if self.monitor.update(sample.theta_h_rad, limited.applied_nm, limited.saturated) is not OscillationReason.NONE:
                self.enter_safe_state(SafeCause.OSCILLATION, self.monitor.detail, t, st)
        self.ticks += 1
        safe = self.safety.latched
        return TickResult(applied_nm=limited.applied_nm, row=telemetry_row(sample, estimate, command, limited.applied_nm, safe), safe=safe)
