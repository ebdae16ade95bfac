"""controller/loop.py at its bounds: the safe-state machine and its latching, which cause wins, the
strict thresholds of every check, the graded gap and supervision responses, the e-stop's cut, the
excitation path, and the events (tests/controller/test_loop_core.py has the behaviour on a bike)."""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest

from controller.assist import AssistConfig, AssistOutput
from controller.limiter import LimiterConfig
from controller.loop import (
    Event,
    EventTrail,
    GapStats,
    LoopCore,
    SafeCause,
    SafetyState,
    SensorGapPolicy,
    SupervisionPolicy,
    TickInputs,
    TickResult,
    cause_from_health,
)
from controller.oscillation import OscillationConfig
from controller.sample import Health, SensorSample
from controller.telemetry import COLUMN

DT = 1e-3
LIMITS = LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=1000.0, safe_ramp_s=0.05)


def _sample(t: float = 0.0, health: Health = Health.OK, theta: float = 0.02, age: float = 0.0, detail: str = "",
            torque: float | None = 0.5) -> SensorSample:
    return SensorSample(t_s=t, theta_h_rad=theta, theta_m_rad=theta, rider_torque_nm=torque, health=health, detail=detail, age_s=age)


def _inputs(**kw: Any) -> TickInputs:
    return TickInputs(**{"wall_t": 10.0, "dt_s": DT, **kw})


def _constant_law(core: LoopCore, value: float) -> list[tuple[float, float]]:
    """The law returns `value`; returns the (θ, τ) it was asked with, in order."""
    asked: list[tuple[float, float]] = []
    real = core.controller.compute

    def compute(theta: float, tau: float = 0.0, *bicycle_inputs: float) -> AssistOutput:
        asked.append((theta, tau))
        out = real(theta, tau, *bicycle_inputs)
        return AssistOutput(motor_torque_cmd_nm=value, rider_torque_est_nm=out.rider_torque_est_nm)

    core.controller.compute = compute  # type: ignore[method-assign]
    return asked


def _core(value: float | None = 2.0, **kw: Any) -> LoopCore:
    core = LoopCore(AssistConfig(mode="proportional", proportional_gain=1.0), LIMITS, **kw)
    if value is not None:
        _constant_law(core, value)
    return core


def _run(core: LoopCore, n: int, **inputs: Any) -> list[float]:
    return [core.tick(_sample(k * DT), _inputs(**inputs)).applied_nm for k in range(n)]


# --- which cause a sample's health means ----------------------------------------------------------

FLAGS = [Health.STALE, Health.IMPLAUSIBLE, Health.HW_FAULT, Health.BUS_ERROR, Health.NO_TORQUE_SENSOR, Health.STATUS_STALE]


def _expected_cause(health: Health) -> SafeCause | None:
    for flags, cause in ((Health.HW_FAULT, SafeCause.HW_FAULT), (Health.BUS_ERROR, SafeCause.BUS_ERROR),
                         (Health.STALE | Health.STATUS_STALE, SafeCause.STALE), (Health.IMPLAUSIBLE, SafeCause.IMPLAUSIBLE)):
        if health & flags:
            return cause
    return None


@pytest.mark.parametrize("combo", [c for n in range(len(FLAGS) + 1) for c in itertools.combinations(FLAGS, n)])
def test_the_most_serious_flag_names_the_cause(combo: tuple[Health, ...]) -> None:
    health = Health.OK
    for flag in combo:
        health |= flag
    assert cause_from_health(health) is _expected_cause(health)


# --- the latch ------------------------------------------------------------------------------------


def test_the_safety_state_latches_the_first_cause_and_records_the_others_once() -> None:
    state = SafetyState()
    assert state.as_dict() == {"safe_state": False, "cause": None, "detail": "", "since": None, "entries": {}}
    first = state.enter(SafeCause.STALE, "frames stopped", 5.0, 1.5)
    assert first == Event(5.0, "safe_state_entered", "stale", "frames stopped", 1.5)
    again = state.enter(SafeCause.STALE, "still", 6.0, None)
    other = state.enter(SafeCause.HW_FAULT, "drive", 7.0, 2.0)
    assert again is None and other == Event(7.0, "safe_state_cause", "hw_fault", "drive", 2.0)
    assert state.enter(SafeCause.HW_FAULT, "drive", 8.0, None) is None
    assert state.as_dict() == {"safe_state": True, "cause": "stale", "detail": "frames stopped", "since": 5.0, "entries": {"stale": 1}}
    reset = state.reset(9.0, "bob")
    assert reset == Event(9.0, "safe_state_reset", "stale", "reset by bob")
    assert state.as_dict() == {"safe_state": False, "cause": None, "detail": "", "since": None, "entries": {"stale": 1}}
    assert state.reset(10.0, "bob") is None  # nothing to reset
    state.enter(SafeCause.HW_FAULT, "again", 11.0, None)
    state.enter(SafeCause.STALE, "x", 11.0, None)
    assert state.as_dict()["entries"] == {"stale": 1, "hw_fault": 1} and state.causes_seen == {SafeCause.HW_FAULT, SafeCause.STALE}
    state.reset(12.0, "bob")
    state.enter(SafeCause.HW_FAULT, "third", 13.0, None)
    assert state.entries == {"stale": 1, "hw_fault": 2}


def test_the_event_trail_is_bounded_counts_everything_and_passes_each_on() -> None:
    seen: list[Event] = []
    trail = EventTrail(seen.append, capacity=3)
    events = [Event(float(k), "k", "c", str(k)) for k in range(5)]
    for e in events:
        trail.append(e)
    assert trail.total == 5 and seen == events
    assert trail.recent() == events[2:] and trail.recent(2) == events[3:]
    assert events[0].as_dict() == {"t": 0.0, "kind": "k", "cause": "c", "detail": "0", "sample_t_s": None}
    quiet = EventTrail()
    quiet.append(events[0])
    assert quiet.total == 1 and quiet.recent(50) == [events[0]]
    assert len(EventTrail().recent()) == 0 and EventTrail(capacity=256)._events.maxlen == 256


def test_a_latched_core_stays_latched_until_a_reset_and_resumes_from_zero_after() -> None:
    core = _core(2.0)
    _run(core, 10)
    assert core.limiter.last_applied_nm == pytest.approx(2.0)
    core.enter_safe_state(SafeCause.HW_FAULT, "drive", 1.0, None)
    applied = _run(core, 200)
    assert applied[-1] == 0.0 and all(b <= a for a, b in zip(applied, applied[1:]))
    core.request_reset("op")
    r = core.tick(_sample(), _inputs())
    assert not r.safe and r.applied_nm == pytest.approx(LIMITS.max_slew_nm_per_s * DT)  # the slew from zero
    assert core.events.recent()[-1].kind == "safe_state_reset" and core.events.recent()[-1].detail == "reset by op"
    assert core.ticks == 211


def test_a_reset_requested_before_a_fault_does_not_clear_it() -> None:
    core = _core(2.0)
    core.request_reset("early")
    core.enter_safe_state(SafeCause.BUS_ERROR, "bus-off", 1.0, None)
    assert core.tick(_sample(), _inputs()).safe
    core.request_reset("late")
    assert not core.tick(_sample(), _inputs()).safe


def test_the_estop_cuts_to_zero_at_once_and_a_reset_lifts_the_cut() -> None:
    core = _core(2.0)
    _run(core, 10)
    core.estop("", wall_t=3.0)
    assert core.safety.detail == "emergency stop" and core.safety.entered_t == 3.0 and core.safety.cause is SafeCause.ESTOP
    assert _run(core, 3) == [0.0, 0.0, 0.0]
    assert core.fail_safe(DT) == 0.0
    core.request_reset("op")
    _run(core, 10)
    core.enter_safe_state(SafeCause.HW_FAULT, "drive", 1.0, None)  # a fault after the reset ramps, no cut
    assert 0.0 < core.tick(_sample(), _inputs()).applied_nm < 2.0


def test_fail_safe_ramps_from_what_was_applied() -> None:
    core = _core(2.0)
    _run(core, 10)
    first = core.fail_safe(DT)
    assert 0.0 < first < 2.0 and first == pytest.approx(2.0 - LIMITS.safe_ramp_rate_nm_per_s * DT)


def _oscillate_until_safe(core: LoopCore, start: int = 0) -> int:
    """Feed a 10 Hz handlebar oscillation (far above the steering band) until the core latches; the tick."""
    for k in range(start, start + 3000):
        theta = 0.2 * math.sin(2 * math.pi * 10.0 * k * DT)
        if core.tick(_sample(k * DT, theta=theta), _inputs()).safe:
            return k
    raise AssertionError("never latched")


def test_reset_restarts_the_oscillation_monitor() -> None:
    core = _core(None, oscillation=OscillationConfig(half_cycles=2))
    _oscillate_until_safe(core)
    assert core.monitor is not None and core.monitor.tripped
    core.request_reset("op")
    core.tick(_sample(theta=0.0), _inputs())
    assert not core.monitor.tripped and not core.safety.latched
    assert max(core.monitor.longest_runs.values()) == 0
    assert LoopCore(AssistConfig(), LIMITS, oscillation=None).monitor is None


def test_an_oscillation_latches_the_safe_state_with_the_monitors_detail() -> None:
    core = _core(None, oscillation=OscillationConfig(half_cycles=2))
    k = _oscillate_until_safe(core)
    assert core.safety.cause is SafeCause.OSCILLATION and k < 500
    assert core.safety.detail == core.monitor.detail and "handlebar_oscillation" in core.safety.detail  # type: ignore[union-attr]


# --- every check is strict at its bound ------------------------------------------------------------


@pytest.mark.parametrize("age, latched", [(0.010, False), (0.0, False)])
def test_the_heartbeat_latches_strictly_beyond_its_timeout(age: float, latched: bool) -> None:
    core = _core(heartbeat_timeout_s=0.010)
    assert core.tick(_sample(), _inputs(heartbeat_age_s=age)).safe is latched
    assert core.tick(_sample(), _inputs(heartbeat_age_s=0.010 + 1e-9)).safe
    assert core.safety.cause is SafeCause.HEARTBEAT and core.safety.detail == "no heartbeat for 0.010 s"


def test_no_heartbeat_rule_without_a_timeout_or_an_age() -> None:
    assert not _core().tick(_sample(), _inputs(heartbeat_age_s=1e9)).safe
    assert not _core(heartbeat_timeout_s=0.01).tick(_sample(), _inputs(heartbeat_age_s=None)).safe


def test_the_watchdog_latches_strictly_beyond_its_gap() -> None:
    core = _core(watchdog_s=0.005)
    assert not core.tick(_sample(), _inputs(gap_s=0.005)).safe
    assert not core.tick(_sample(), _inputs(gap_s=None)).safe
    assert core.tick(_sample(), _inputs(gap_s=0.0051)).safe
    assert core.safety.cause is SafeCause.WATCHDOG and core.safety.detail == "loop gap 5.1 ms > 5.0 ms"
    assert not _core(watchdog_s=None).tick(_sample(), _inputs(gap_s=10.0)).safe


def test_the_supervisor_latches_strictly_beyond_latch_s_and_ramps_strictly_beyond_ramp_s() -> None:
    core = _core(2.0, supervision=SupervisionPolicy(ramp_s=0.1, latch_s=0.5))
    _run(core, 10)
    held = core.tick(_sample(), _inputs(supervisor_age_s=0.1))
    assert held.applied_nm == pytest.approx(2.0) and core.supervisor_gaps == 0
    ramped = core.tick(_sample(), _inputs(supervisor_age_s=0.1001))
    assert ramped.applied_nm == pytest.approx(2.0 - LIMITS.safe_ramp_rate_nm_per_s * DT) and not ramped.safe
    assert core.supervisor_gaps == 1
    assert not core.tick(_sample(), _inputs(supervisor_age_s=0.5, wall_t=10.25)).safe
    assert core.supervisor_gaps == 1  # one silence, one count
    back = core.tick(_sample(), _inputs(supervisor_age_s=0.0, wall_t=10.5))
    gap = core.events.recent()[-1]
    assert gap.kind == "supervisor_gap" and gap.detail == "the server was silent for more than 100 ms (assist ramped down for 500 ms)"
    assert back.applied_nm > ramped.applied_nm - 3 * LIMITS.safe_ramp_rate_nm_per_s * DT  # resumes, slew-limited
    assert core.tick(_sample(), _inputs(supervisor_age_s=0.5001)).safe
    assert core.safety.cause is SafeCause.SUPERVISOR and core.safety.detail == "server silent for 500 ms"
    assert not _core(supervision=None).tick(_sample(), _inputs(supervisor_age_s=1e9)).safe


def test_a_read_that_failed_is_a_backend_error_with_its_text() -> None:
    core = _core()
    r = core.tick(None, _inputs(error="adapter gone"))
    assert r.safe and core.safety.cause is SafeCause.BACKEND_ERROR and core.safety.detail == "adapter gone"
    assert r.row[COLUMN["rider_torque_est_nm"]] is None and r.row[COLUMN["safe_state"]] == 1.0 and r.applied_nm == 0.0
    core2 = _core()
    core2.tick(None, _inputs())
    assert core2.safety.detail == "read() failed"
    core3 = _core()
    core3.tick(_sample(), _inputs(error="write failed"))  # a sample, but the backend raised too
    assert core3.safety.cause is SafeCause.BACKEND_ERROR and core3.safety.detail == "write failed"


def test_an_unusable_sample_without_detail_names_its_health() -> None:
    core = _core()
    core.tick(_sample(health=Health.BUS_ERROR), _inputs())
    assert core.safety.cause is SafeCause.BUS_ERROR and core.safety.detail == f"sample health {Health.BUS_ERROR!r}"


def test_an_informational_flag_alone_does_not_stop_the_assist() -> None:
    core = _core(2.0)
    applied = [core.tick(_sample(health=Health.NO_TORQUE_SENSOR, torque=None), _inputs()).applied_nm for _ in range(5)]
    assert not core.safety.latched and applied[-1] == pytest.approx(2.0)


def test_a_non_finite_rider_torque_is_taken_as_zero() -> None:
    core = _core(2.0)
    asked = _constant_law(core, 2.0)
    core.tick(_sample(torque=math.nan), _inputs())
    core.tick(_sample(torque=None), _inputs())
    core.tick(_sample(torque=0.75), _inputs())
    assert [tau for _, tau in asked] == [0.0, 0.0, 0.75]


# --- the sensor gap ----------------------------------------------------------------------------------


def test_the_gap_bounds_are_inclusive_hold_then_ramp_then_latch() -> None:
    policy = SensorGapPolicy(hold_s=0.004, latch_s=0.020)
    core = _core(2.0, gap_policy=policy)
    _run(core, 10)
    hold = core.tick(_sample(health=Health.STALE, age=0.004), _inputs())
    assert hold.applied_nm == pytest.approx(2.0) and not hold.safe
    ramp = core.tick(_sample(health=Health.STALE, age=0.0041), _inputs())
    assert ramp.applied_nm == pytest.approx(2.0 - LIMITS.safe_ramp_rate_nm_per_s * DT)
    edge = core.tick(_sample(health=Health.STALE, age=0.020), _inputs())
    assert not edge.safe and core.gap_stats.stale_ticks == 3 and core.gap_stats.longest_s == 0.020
    assert core.tick(_sample(health=Health.STALE, age=0.0201, detail="Encoders 20.1 ms old"), _inputs()).safe
    assert core.safety.cause is SafeCause.STALE and core.safety.detail == "Encoders 20.1 ms old"
    core.tick(_sample(), _inputs())
    assert core.gap_stats.as_dict() == {"gaps": 0, "ramped": 0, "latched": 1, "stale_ticks": 3, "longest_s": 0.020}


def test_a_gap_ignores_the_excitation_and_the_law_and_counts_its_ticks() -> None:
    core = _core(2.0)
    asked = _constant_law(core, 2.0)
    _run(core, 10)
    n = len(asked)
    for _ in range(3):
        r = core.tick(_sample(health=Health.STALE, age=0.001), _inputs(extra_torque_nm=3.0))
        assert r.applied_nm == pytest.approx(2.0)
    assert len(asked) == n  # the law paused
    core.tick(_sample(), _inputs())
    event = core.events.recent()[-1]
    assert event.kind == "sensor_gap" and event.detail == "3 stale ticks; torque held" and event.cause == "stale"
    assert core.gap_stats.gaps == 1 and core.gap_stats.ramped == 0


def test_a_stale_sample_with_another_fault_latches_at_once() -> None:
    core = _core()
    assert core.tick(_sample(health=Health.STALE | Health.IMPLAUSIBLE, age=0.001), _inputs()).safe
    assert core.safety.cause is SafeCause.STALE
    core2 = _core()
    assert core2.tick(_sample(health=Health.STALE | Health.NO_TORQUE_SENSOR, age=0.001, torque=None), _inputs()).safe is False


def test_bad_policies_are_refused() -> None:
    for hold, latch in ((0.01, 0.005), (-0.001, 0.01), (0.0, 1.5), (math.nan, 0.02), (0.004, math.inf)):
        with pytest.raises(ValueError):
            SensorGapPolicy(hold, latch)
    assert SensorGapPolicy(0.0, 0.0) and SensorGapPolicy(0.02, 0.02) and SensorGapPolicy(1.0, 1.0)
    for ramp, latch in ((0.0, 1.0), (-0.1, 1.0), (0.5, 0.1), (0.1, 61.0), (math.nan, 1.0), (0.1, math.inf)):
        with pytest.raises(ValueError):
            SupervisionPolicy(ramp, latch)
    assert SupervisionPolicy(1.0, 1.0) and SupervisionPolicy(0.1, 60.0)
    assert SensorGapPolicy() == SensorGapPolicy(0.004, 0.020) and SupervisionPolicy() == SupervisionPolicy(0.09, 1.0)


def test_gap_stats_start_at_zero() -> None:
    assert GapStats().as_dict() == {"gaps": 0, "ramped": 0, "latched": 0, "stale_ticks": 0, "longest_s": 0.0}


# --- the law, the excitation and the limiter -----------------------------------------------------------


def test_the_excitation_adds_to_the_command_under_the_limiter_and_is_not_committed() -> None:
    core = _core(1.0)
    committed: list[float] = []
    real_commit = core.controller.commit
    core.controller.commit = lambda t: (committed.append(t), real_commit(t))[1]  # type: ignore[method-assign]
    applied = _run(core, 10, extra_torque_nm=0.5)
    assert applied[-1] == pytest.approx(1.5)
    assert committed[-1] == pytest.approx(1.0)  # the law is told what it asked for; the excitation is a disturbance
    applied = _run(core, 20, extra_torque_nm=9.0)
    assert applied[-1] == pytest.approx(5.0) and committed[-1] == pytest.approx(5.0 - 9.0)


def test_no_excitation_in_the_safe_state() -> None:
    core = _core(0.0)
    core.enter_safe_state(SafeCause.HW_FAULT, "x", 1.0, None)
    assert _run(core, 5, extra_torque_nm=3.0) == [0.0] * 5


def test_saturated_ticks_are_counted() -> None:
    core = _core(50.0)
    _run(core, 20)
    assert core.saturated_ticks == 20
    core2 = _core(0.0)
    _run(core2, 5)
    assert core2.saturated_ticks == 0


def test_apply_changes_limits_and_reconfigures_only_a_different_config() -> None:
    core = _core(None)
    calls: list[Any] = []
    real = core.controller.reconfigure
    core.controller.reconfigure = lambda cfg: (calls.append(cfg), real(cfg))[1]  # type: ignore[method-assign]
    core.apply(config=core.config)
    assert calls == []
    new = AssistConfig(mode="proportional", proportional_gain=2.0)
    core.apply(config=new)
    assert calls == [new] and core.config == new
    core.apply(limits=LimiterConfig(max_abs_nm=1.0))
    assert core.limits.max_abs_nm == 1.0 and core.config == new
    core.apply()
    assert len(calls) == 1


def test_the_row_says_what_was_computed_and_applied() -> None:
    core = _core(2.0)
    r = core.tick(_sample(t=0.5, theta=0.03), _inputs())
    assert r.row[COLUMN["t_s"]] == 0.5 and r.row[COLUMN["theta_h_rad"]] == 0.03
    assert r.row[COLUMN["assist_cmd_nm"]] == 2.0 and r.row[COLUMN["assist_torque_nm"]] == r.applied_nm == pytest.approx(1.0)
    assert not r.row[COLUMN["safe_state"]]


def test_record_event_passes_it_on() -> None:
    seen: list[Event] = []
    core = LoopCore(AssistConfig(), LIMITS, on_event=seen.append)
    event = Event(1.0, "scheduler", "x", "y")
    core.record_event(event)
    assert seen == [event] and core.events.total == 1


# --- what the first mutation runs found untested -------------------------------------------------


def test_the_event_trail_keeps_256_by_default() -> None:
    trail = EventTrail()
    for k in range(300):
        trail.append(Event(float(k), "k", "c", ""))
    assert len(trail.recent(1000)) == 256 and trail.recent(1000)[0].t == 44.0 and trail.total == 300
    assert len(trail.recent()) == 50 and trail.recent()[0].t == 250.0  # the last 50 by default


@pytest.mark.parametrize("cls, kwargs", [(Event, {"t": 0.0, "kind": "k", "cause": "c", "detail": ""}),
                                         (TickInputs, {"wall_t": 0.0, "dt_s": DT}), (SensorGapPolicy, {}), (SupervisionPolicy, {}),
                                         (TickResult, {"applied_nm": 0.0, "row": (), "safe": False})])
def test_the_loops_values_are_immutable(cls: type, kwargs: dict) -> None:
    import dataclasses

    value = cls(**kwargs)
    field = dataclasses.fields(value)[0].name
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(value, field, getattr(value, field))


def test_the_watchdogs_detail_gives_the_gap_in_ms() -> None:
    core = _core(watchdog_s=0.05)
    core.tick(_sample(), _inputs(gap_s=0.0999))
    assert core.safety.detail == "loop gap 99.9 ms > 50.0 ms"


def test_a_silent_server_is_an_event_when_the_ramp_starts() -> None:
    core = _core(2.0, supervision=SupervisionPolicy(ramp_s=0.1, latch_s=1.0))
    core.tick(_sample(), _inputs(supervisor_age_s=0.2345))
    event = core.events.recent()[-1]
    assert (event.kind, event.cause, event.detail) == ("supervisor_silent", "supervisor", "no heartbeat for 234 ms; assist ramping down")
    core.tick(_sample(), _inputs(supervisor_age_s=0.3))
    assert [e.kind for e in core.events.recent()].count("supervisor_silent") == 1  # once per silence


def _estimates(core: LoopCore, thetas: list[float]) -> list[float]:
    """T̂_H of ticks at these handlebar angles (no rider torque), N·m."""
    return [core.tick(_sample(k * DT, theta=th, torque=0.0), _inputs()).row[COLUMN["rider_torque_est_nm"]] for k, th in enumerate(thetas)]


def test_the_first_sample_settles_the_filters_wherever_the_bar_is() -> None:
    """A bar at 0.3 rad when the loop starts is not a 0.3 rad step for the DOB's estimator."""
    settled = _estimates(LoopCore(AssistConfig(), LIMITS), [0.3] * 300)
    assert max(abs(e) for e in settled) < 0.05
    stepped = _estimates(LoopCore(AssistConfig(), LIMITS), [0.0] + [0.3] * 299)  # the step settling avoids
    assert max(abs(e) for e in stepped) > 1.0


def test_nonfinite_resets_count_from_zero_and_the_filters_settle_again_after_one() -> None:
    core = LoopCore(AssistConfig(), LIMITS)
    assert core.nonfinite_resets == 0
    _estimates(core, [0.0] * 10)
    block = next(iter(core.controller.blocks.values()))
    block.sections[0].x1 = math.nan
    core.tick(_sample(theta=0.3, torque=0.0), _inputs())
    assert core.nonfinite_resets == 1 and core.safety.cause is SafeCause.NONFINITE
    core.request_reset("op")
    after = _estimates(core, [0.3] * 300)  # the reset filters settle at the bar's 0.3 rad, no step
    assert max(abs(e) for e in after) < 0.05 and not core.safety.latched


@pytest.mark.parametrize("age, action, ramped", [(0.004, "torque held", 0), (0.0045, "torque ramped down", 1)])
def test_a_gap_is_counted_as_held_up_to_hold_s_and_ramped_beyond(age: float, action: str, ramped: int) -> None:
    core = _core(2.0)
    _run(core, 10)
    core.tick(_sample(health=Health.STALE, age=0.001), _inputs())
    core.tick(_sample(health=Health.STALE, age=age), _inputs())
    core.tick(_sample(), _inputs())
    assert core.events.recent()[-1].detail == f"2 stale ticks; {action}"
    assert core.gap_stats.ramped == ramped and core.gap_stats.gaps == 1


def test_fail_safe_uses_the_safe_state_rate_not_the_slew() -> None:
    slow = LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=10.0, safe_ramp_s=0.05)  # safe rate 100 N·m/s
    core = LoopCore(AssistConfig(mode="proportional"), slow)
    _constant_law(core, 2.0)
    _run(core, 300)
    assert core.limiter.last_applied_nm == pytest.approx(2.0)
    assert core.fail_safe(DT) == pytest.approx(2.0 - slow.safe_ramp_rate_nm_per_s * DT)


def test_steady_says_when_a_tick_needs_none_of_the_python_only_steps() -> None:
    core = _core(2.0, supervision=SupervisionPolicy(ramp_s=0.1, latch_s=1.0))
    assert core.steady() == (False, False)  # not settled yet
    core.tick(_sample(), _inputs())
    assert core.steady() == (True, False)
    core.request_reset("op")
    assert core.steady() == (False, False)
    core.tick(_sample(), _inputs())
    assert core.steady() == (True, False)
    core.tick(_sample(health=Health.STALE, age=0.001), _inputs())
    assert core.steady() == (False, False)  # a gap is being tracked
    core.tick(_sample(), _inputs())
    assert core.steady() == (True, False)
    core.tick(_sample(), _inputs(supervisor_age_s=0.2))
    assert core.steady() == (False, False)  # a silence is being tracked
    core.tick(_sample(), _inputs(supervisor_age_s=0.0))
    assert core.steady() == (True, False)
    core.estop("x", wall_t=1.0)
    assert core.steady()[1] is True
