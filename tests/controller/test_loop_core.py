"""The pure tick logic and the latched safe-state machine (no threads)."""

from __future__ import annotations

import math
from typing import Any

import pytest

from controller.assist import AssistConfig, AssistOutput
from controller.limiter import LimiterConfig
from controller.loop import LoopCore, SafeCause, SupervisionPolicy, TickInputs
from controller.sample import Health, SensorSample
from hwio.sim import SimBike

DT = 1e-3


def _sample(t: float = 0.0, health: Health = Health.OK, theta: float = 0.01, detail: str = "", age: float | None = None) -> SensorSample:
    if age is None:  # a stale sample in these tests is stale beyond the gap bound unless it says otherwise
        age = 0.05 if health & Health.STALE else 0.0
    return SensorSample(t_s=t, theta_h_rad=theta, theta_m_rad=theta, rider_torque_nm=0.5, health=health, detail=detail, age_s=age)


def _inputs(**kw: Any) -> TickInputs:
    base: dict[str, Any] = {"wall_t": 1.0, "dt_s": DT}
    base.update(kw)
    return TickInputs(**base)


def _core(**kw: Any) -> LoopCore:
    return LoopCore(AssistConfig(), LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=1000.0, safe_ramp_s=0.05), **kw)


def _force_law(core: LoopCore, value: float) -> None:
    """Make the law return `value` (huge / NaN / inf) while the estimator state stays real."""
    real = core.controller.compute

    def compute(theta: float, tau: float = 0.0, *bicycle_inputs: float) -> AssistOutput:
        out = real(theta, tau, *bicycle_inputs)
        return AssistOutput(motor_torque_cmd_nm=value, rider_torque_est_nm=out.rider_torque_est_nm)

    core.controller.compute = compute  # type: ignore[method-assign]


@pytest.mark.parametrize("value", [1e12, -1e300, math.inf, -math.inf, math.nan])
def test_limit_never_exceeded_with_a_crazy_law(value: float) -> None:
    core = _core()
    _force_law(core, value)
    previous = 0.0
    for k in range(200):
        result = core.tick(_sample(k * DT), _inputs())
        assert math.isfinite(result.applied_nm)
        assert abs(result.applied_nm) <= 5.0
        assert abs(result.applied_nm - previous) <= max(1000.0, 5.0 / 0.05) * DT + 1e-9
        previous = result.applied_nm
    if not math.isfinite(value):
        assert core.safety.latched and core.safety.cause is SafeCause.NONFINITE
        assert result.applied_nm == 0.0
    else:
        assert not core.safety.latched
        assert abs(result.applied_nm) == pytest.approx(5.0)


def test_nonfinite_controller_state_resets_controller() -> None:
    core = _core()
    core.tick(_sample(0.0), _inputs())
    # poison one section's state
    block = next(iter(core.controller.blocks.values()))
    block.sections[0].x1 = math.nan
    for k in range(3):
        core.tick(_sample((k + 1) * DT), _inputs())
    assert core.safety.latched and core.safety.cause is SafeCause.NONFINITE
    assert core.controller.state_is_finite()
    assert core.nonfinite_resets >= 1


@pytest.mark.parametrize(
    ("health", "cause"),
    [
        (Health.STALE, SafeCause.STALE),
        (Health.STATUS_STALE, SafeCause.STALE),
        (Health.IMPLAUSIBLE, SafeCause.IMPLAUSIBLE),
        (Health.HW_FAULT, SafeCause.HW_FAULT),
        (Health.BUS_ERROR, SafeCause.BUS_ERROR),
        (Health.STALE | Health.HW_FAULT, SafeCause.HW_FAULT),
    ],
)
def test_unusable_sample_latches_until_reset(health: Health, cause: SafeCause) -> None:
    core = _core()
    for k in range(50):
        core.tick(_sample(k * DT), _inputs())
    result = core.tick(_sample(0.05, health, detail="frames stopped"), _inputs())
    assert result.safe and core.safety.cause is cause
    events = core.events.recent()
    assert events[-1].kind == "safe_state_entered" and events[-1].cause == cause.value
    assert events[-1].detail == "frames stopped"
    # the condition clears: still latched
    for k in range(10):
        assert core.tick(_sample(0.06 + k * DT), _inputs()).safe
    core.request_reset("test")
    result = core.tick(_sample(0.1), _inputs())
    assert not result.safe
    assert core.events.recent()[-1].kind == "safe_state_reset"


def test_reset_while_cause_persists_reenters_same_tick() -> None:
    core = _core()
    core.tick(_sample(0.0, Health.STALE), _inputs())
    core.request_reset("test")
    result = core.tick(_sample(DT, Health.STALE), _inputs())
    assert result.safe
    assert result.applied_nm == 0.0
    assert core.safety.entries["stale"] == 2


def _assisting_core() -> tuple[SimBike, LoopCore]:
    bike = SimBike(mass_kg=10.0)
    # K_p·T̂_H: a law that assists whatever the DOB's default tuning (controller.assist) is
    core = LoopCore(AssistConfig(mode="proportional_estimated"), LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=200.0, safe_ramp_s=0.05))
    for _ in range(1500):
        s = bike.read()
        bike.write(core.tick(s, _inputs()).applied_nm)
    assert abs(core.limiter.last_applied_nm) > 0.1  # the assist is working
    return bike, core


def test_estop_cuts_the_torque_at_once_and_estimator_keeps_running() -> None:
    bike, core = _assisting_core()
    core.estop("test")
    estimates = []
    for _ in range(60):
        s = bike.read()
        r = core.tick(s, _inputs())
        bike.write(r.applied_nm)
        estimates.append(r.row[4])
        assert r.applied_nm == 0.0 and r.safe  # stop category 0: from the first tick after the e-stop
    assert all(math.isfinite(e) for e in estimates)
    assert len(set(estimates)) > 10  # T̂_H still computed in the safe state
    assert core.events.recent()[-1].cause == "estop"
    core.request_reset("test")
    assert not core.tick(bike.read(), _inputs()).safe


def test_a_fault_ramps_to_zero_within_the_ramp_time() -> None:
    bike, core = _assisting_core()
    start = abs(core.limiter.last_applied_nm)
    applied = []
    for _k in range(60):
        s = bike.read()
        r = core.tick(_sample(s.t_s, Health.HW_FAULT, detail="drive over-temperature"), _inputs())
        bike.write(r.applied_nm)
        applied.append(abs(r.applied_nm))
    assert applied[0] > 0.0  # a ramp, not a cut: the first tick still carries torque
    assert all(b <= a for a, b in zip(applied, applied[1:]))  # monotonically down
    assert applied[49] == 0.0 and start > 0.1  # at zero within safe_ramp_s = 50 ticks
    assert core.safety.cause is SafeCause.HW_FAULT


def test_sensor_gap_holds_then_ramps_then_latches() -> None:
    """The graded response of SensorGapPolicy: hold ≤ hold_s, ramp ≤ latch_s, latch beyond, by the sample's age."""
    bike, core = _assisting_core()
    policy = core.gap_policy
    held = core.limiter.last_applied_nm
    fresh = bike.read()
    t = fresh.t_s
    r = core.tick(_sample(t, Health.STALE, age=policy.hold_s), _inputs())
    assert r.applied_nm == held and not r.safe  # held exactly, no law computed (row: NaN estimate)
    assert math.isnan(r.row[4]) and math.isnan(r.row[5])
    ramp = []
    for k in range(5):
        r = core.tick(_sample(t, Health.STALE, age=policy.hold_s + (k + 1) * DT), _inputs())
        ramp.append(abs(r.applied_nm))
        assert not r.safe
    assert ramp[0] < abs(held) and all(b <= a for a, b in zip(ramp, ramp[1:]))
    # fresh samples again: the gap is counted and recorded, the assist resumes (slew-limited)
    r = core.tick(bike.read(), _inputs())
    assert not r.safe and math.isfinite(r.row[5])
    assert core.gap_stats.gaps == 1 and core.gap_stats.ramped == 1 and core.gap_stats.stale_ticks == 6
    assert core.events.recent()[-1].kind == "sensor_gap"
    # a gap longer than latch_s latches, and is counted as such
    core.tick(_sample(t, Health.STALE, age=policy.hold_s), _inputs())
    r = core.tick(_sample(t, Health.STALE, age=policy.latch_s + DT), _inputs())
    assert r.safe and core.safety.cause is SafeCause.STALE
    r = core.tick(bike.read(), _inputs())
    assert r.safe and core.gap_stats.latched == 1  # latched until reset, like any fault


def test_a_silent_supervisor_ramps_the_assist_down_then_latches() -> None:
    """SupervisionPolicy: silence beyond ramp_s ramps to zero unlatched (and counts); beyond latch_s latches."""
    bike, core = _assisting_core()
    core.supervision = SupervisionPolicy(ramp_s=0.1, latch_s=1.0)
    start = abs(core.limiter.last_applied_nm)
    r = core.tick(bike.read(), _inputs(supervisor_age_s=0.09))
    assert not r.safe and abs(r.applied_nm) > 0.0
    ramp = []
    for k in range(60):
        s = bike.read()
        r = core.tick(s, _inputs(supervisor_age_s=0.11 + k * DT, extra_torque_nm=3.0))  # no excitation either
        bike.write(r.applied_nm)
        ramp.append(abs(r.applied_nm))
        assert not r.safe
    assert start > 0.1 and ramp[0] < start and ramp[-1] == 0.0 and all(b <= a for a, b in zip(ramp, ramp[1:]))
    assert math.isfinite(r.row[4])  # the estimator runs on
    r = core.tick(bike.read(), _inputs(supervisor_age_s=0.0))  # the server speaks again: the assist resumes
    assert not r.safe and core.supervisor_gaps == 1 and core.events.recent()[-1].kind == "supervisor_gap"
    assert core.tick(bike.read(), _inputs(supervisor_age_s=1.01)).safe
    assert core.safety.cause is SafeCause.SUPERVISOR
