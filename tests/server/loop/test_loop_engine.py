"""The loop process's engine, ticked by hand on a real SimBike: the injected test torque and its limits.

No process and no pacing here (the engine's read → update → write only); the process around it is
tested in test_loop_process.py.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from controller.assist import AssistConfig, AssistMode
from controller.identification_protocols import Limits
from controller.limiter import LimiterConfig
from controller.loop import LoopCore
from hwio.base import BackendCapabilities
from hwio.sim import SimBike
from server.loop import messages as m
from server.loop.engine import LoopEngine
from server.loop.shm import LoopShm, ShmLayout

PERIOD_S = 1e-3


@dataclass(frozen=True)
class ConstantTorque:
    """A step of `torque_nm` at t = 0 (an Excitation: a pure torque(t))."""

    torque_nm: float

    def torque(self, t_s: float) -> float:
        return self.torque_nm


@pytest.fixture
def engine() -> Iterator[LoopEngine]:
    shm = LoopShm.create(ShmLayout(telemetry_rows=4096), PERIOD_S)
    bike = SimBike(mass_kg=10.0, handlebar_held=True, rider_profile="hold")
    core = LoopCore(AssistConfig(mode=AssistMode.OFF), LimiterConfig(max_slew_nm_per_s=1e4))
    eng = LoopEngine(bike, core, shm, 1.0 / PERIOD_S)
    try:
        yield eng
    finally:
        eng.close()
        shm.close()


def _tick(eng: LoopEngine, n: int) -> list[float]:
    applied = []
    for _ in range(n):
        sample, error = eng.read()
        result = eng.update_and_write(sample, error, dt_s=PERIOD_S, gap_s=None, supervisor_age_s=None, heartbeat_age_s=None)
        eng.publish_status_if_due()  # as the loop process does after each tick's write
        applied.append(result.applied_nm)
    return applied


def test_injected_torque_reaches_the_drive_from_its_start_time(engine: LoopEngine) -> None:
    t_now = engine.read()[0].t_s
    engine.apply(m.SetExcitation(ConstantTorque(0.8), t0_s=t_now + 0.05))
    applied = _tick(engine, 200)
    assert max(abs(a) for a in applied[:45]) == 0.0  # law off, before t0: nothing
    assert applied[-1] == pytest.approx(0.8)  # after the slew: the injected torque, through the limiter
    assert engine.core.safety.latched is False
    engine.apply(m.SetExcitation(None))
    assert _tick(engine, 50)[-1] == 0.0


def test_injection_beyond_its_twist_limit_ends_in_the_safe_state(engine: LoopEngine) -> None:
    # the bar is held: 3 N·m twists spring B (k ≈ 34 N·m/rad) by ≈ 0.09 rad, beyond a 0.02 rad limit
    limits = Limits(peak_torque_nm=3.0, peak_twist_rad=0.02, peak_travel_rad=0.05)
    engine.apply(m.SetExcitation(ConstantTorque(3.0), t0_s=0.0, limits=limits))
    applied = _tick(engine, 400)
    assert engine.core.safety.latched
    assert engine.core.safety.cause.value == "injection_limit"
    assert "spring twist" in engine.core.safety.detail
    assert applied[-1] == 0.0  # ramped to zero
    tripped_at = max(i for i, a in enumerate(applied) if a == 3.0)
    assert tripped_at < 100  # within 0.1 s: the motor swings the spring past 0.02 rad long before it settles at 0.09


def test_limits_are_relative_to_the_state_at_the_start(engine: LoopEngine) -> None:
    _tick(engine, 20)
    held_twist = engine.read()[0]
    assert math.isfinite(held_twist.theta_m_rad)
    limits = Limits(peak_torque_nm=0.5, peak_twist_rad=0.05, peak_travel_rad=0.05)
    engine.apply(m.SetExcitation(ConstantTorque(0.5), t0_s=0.0, limits=limits))
    _tick(engine, 500)  # 0.5 N·m twists the spring ≈ 0.015 rad: inside the limit
    assert engine.core.safety.latched is False


def test_a_simulated_bike_catches_up_to_the_gap_policys_hold_and_counts_the_rest(engine: LoopEngine) -> None:
    assert engine.catch_up_periods == 4  # the gap policy's hold, 4 ms, at 1 kHz
    engine.count_late_periods(3, 0)  # a tick 3 periods over: caught up
    engine.count_late_periods(0, 0)
    engine.count_late_periods(46, 42)  # a 46 ms stall: 4 caught up, 42 lost to the bike's time
    engine.publish_status()
    assert engine.shm.snapshot.read()["sim_missed_periods"] == {"caught_up": 7, "dropped": 42}


class _HardwareLike(SimBike):
    """A SimBike standing in for hardware whose time runs by itself (its missed cycles are gone)."""

    capabilities = BackendCapabilities(real_hardware=True)


def test_real_hardware_is_never_caught_up() -> None:
    shm = LoopShm.create(ShmLayout(telemetry_rows=64), PERIOD_S)
    eng = LoopEngine(_HardwareLike(mass_kg=10.0), LoopCore(AssistConfig(mode=AssistMode.OFF), LimiterConfig()), shm, 1.0 / PERIOD_S)
    try:
        assert eng.catch_up_periods == 0
        eng.count_late_periods(5, 5)
        assert (eng.caught_up_periods, eng.dropped_periods) == (0, 0)  # not a simulated bike's figures
    finally:
        eng.close()
        shm.close()


# --- the simulated bike at rest (POST /api/sim/rest) ------------------------------------------------


def _assisting(bike: SimBike) -> LoopEngine:
    shm = LoopShm.create(ShmLayout(telemetry_rows=4096), PERIOD_S)
    return LoopEngine(bike, LoopCore(AssistConfig(mode=AssistMode.DOB), LimiterConfig()), shm, 1.0 / PERIOD_S)


def _closed(eng: LoopEngine) -> None:
    eng.close()
    eng.shm.close()


def test_rest_latches_cuts_the_torque_at_once_rests_the_bike_and_settles_the_filters() -> None:
    eng = _assisting(SimBike(mass_kg=10.0, rider_profile="sine"))
    try:
        core, bike = eng.core, eng.backend
        assert isinstance(bike, SimBike)
        _tick(eng, 800)
        assert abs(bike.truth.theta_h_rad) > 0.05 and core.limiter.last_applied_nm != 0.0
        eng.apply(m.SetExcitation(ConstantTorque(0.5)))
        _tick(eng, 5)
        fresh = LoopCore(AssistConfig(mode=AssistMode.DOB), LimiterConfig()).controller
        fresh.settle(0.0, 0.0)
        assert not np.array_equal(core.controller.arrays.state, fresh.arrays.state)  # the filters moved
        result = eng.apply(m.SimRest("the simulated bike put at rest by a test"))
        # before any tick: latched (cause estop, the detail), 0 N·m already at the drive, the bike at rest
        assert result["safe_state"] is True and result["cause"] == "sim_rest"
        assert result["detail"] == "the simulated bike put at rest by a test"
        truth = bike.truth
        assert (truth.theta_h_rad, truth.omega_h_rad_s, truth.theta_m_rad, truth.omega_m_rad_s) == (0.0, 0.0, 0.0, 0.0)
        assert truth.motor_torque_nm == 0.0 and truth.tyre_twist_rad == 0.0
        assert core.limiter.last_applied_nm == 0.0
        assert not np.any(core.monitor.arrays[1])  # the oscillation monitor forgot the motion
        # the filters settled at rest: a fresh controller settled at 0 rad, 0 N·m has the same state
        assert np.array_equal(core.controller.arrays.state, fresh.arrays.state)
        events = [e for e in core.events.recent() if e.kind == "safe_state_entered"]
        assert events[-1].cause == "sim_rest" and events[-1].detail == result["detail"]
        eng.publish_status()
        assert eng.shm.snapshot.read()["excitation_active"] is False  # the injected torque ended
        applied = _tick(eng, 200)
        assert applied == [0.0] * 200 and core.safety.latched  # cut, not ramped; latched until a reset
    finally:
        _closed(eng)


def test_with_the_rider_holding_0_the_bike_stays_at_rest_after_the_reset() -> None:
    eng = _assisting(SimBike(mass_kg=10.0, rider_profile="sine"))
    try:
        _tick(eng, 600)
        eng.apply(m.SimChange((("rider_profile", "hold"), ("rider_params", {"angle_deg": 0.0}))))
        eng.apply(m.SimRest("rest"))
        eng.apply(m.Reset("test"))
        thetas = []
        for _ in range(500):
            sample, error = eng.read()
            thetas.append(sample.theta_h_rad)
            eng.update_and_write(sample, error, dt_s=PERIOD_S, gap_s=None, supervisor_age_s=None, heartbeat_age_s=None)
        assert not eng.core.safety.latched
        assert max(abs(t) for t in thetas) == 0.0 and eng.core.limiter.last_applied_nm == 0.0
    finally:
        _closed(eng)


def test_the_rolling_bike_at_rest_is_upright_and_still_at_its_speed_and_the_slalom_rider_starts_afresh() -> None:
    from hwio import kernels as kn

    eng = _assisting(SimBike(mass_kg=10.0, speed_m_s=4.0, rider_profile="slalom"))
    try:
        bike = eng.backend
        assert isinstance(bike, SimBike)
        _tick(eng, 1500)
        assert abs(bike.truth.roll_rate_rad_s) > 0.01 and abs(bike.position[2]) > 0.01
        x, y, _ = bike.position
        eng.apply(m.SimRest("rest"))
        truth = bike.truth
        assert (truth.theta_h_rad, truth.omega_h_rad_s, truth.theta_m_rad, truth.omega_m_rad_s) == (0.0, 0.0, 0.0, 0.0)
        assert (truth.roll_rad, truth.roll_rate_rad_s, truth.rider_torque_nm) == (0.0, 0.0, 0.0)
        assert bike.position == (x, y, 0.0)  # where it is, heading 0
        state, _, rider, _ = bike.arrays
        assert state[kn.S_ROLLING + 6] == 4.0  # rolling.SPEED: its configured speed
        assert not np.any(state[kn.S_PREVIEW:kn.S_PREVIEW + 4])
        assert (rider[kn.SLALOM_X0], rider[kn.SLALOM_Y0]) == (x, y)  # the course from where it is
        eng.apply(m.Reset("test"))
        _tick(eng, 2000)  # and the rider rides on, the bike up
        assert not eng.core.safety.latched and abs(bike.truth.roll_rad) < 0.3
    finally:
        _closed(eng)


@pytest.mark.parametrize("backend", ["HardwareBike", "FakeBike"])  # real hardware; sim knobs without rest()
def test_a_backend_without_a_simulated_bike_to_rest_refuses_the_rest_and_nothing_changes(backend: str) -> None:
    from tests.server import fake_backends

    shm = LoopShm.create(ShmLayout(telemetry_rows=64), PERIOD_S)
    bike = getattr(fake_backends, backend)()
    eng = LoopEngine(bike, LoopCore(AssistConfig(mode=AssistMode.OFF), LimiterConfig()), shm, 1.0 / PERIOD_S)
    try:
        _tick(eng, 3)
        with pytest.raises(ValueError, match="no simulated bike to put at rest"):
            eng.apply(m.SimRest("rest"))
        assert not eng.core.safety.latched and eng.core.events.total == 0
    finally:
        _closed(eng)
