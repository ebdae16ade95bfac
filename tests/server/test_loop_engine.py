"""The loop process's engine, ticked by hand on a real SimBike: the injected test torque and its limits.

No process and no pacing here (the engine's read → update → write only); the process around it is
tested in test_loop_process.py.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from controller.assist import AssistConfig, AssistMode
from controller.identification_protocols import Limits
from controller.limiter import LimiterConfig
from controller.loop import LoopCore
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


def test_a_simulated_bike_lives_through_the_periods_a_tick_missed(engine: LoopEngine) -> None:
    # the bike's time keeps the wall clock's: 3 missed periods advance it by 3 periods more than the ticks
    _tick(engine, 5)
    t_before = engine.read()[0].t_s
    assert engine.elapse(3) == 3
    t_after = engine.read()[0].t_s
    assert t_after - t_before == pytest.approx(4 * PERIOD_S)
    assert (engine.elapsed_periods, engine.dropped_periods) == (3, 0)


def test_a_missed_period_holds_the_command_as_the_drive_does() -> None:
    # two bikes from the same state and command: elapse(n) on one equals n plain reads on the other
    bikes = [SimBike(mass_kg=10.0, handlebar_held=False, rider_profile="hold") for _ in range(2)]
    for bike in bikes:
        for _ in range(20):
            bike.read()
            bike.write(0.7)
    assert bikes[0].elapse(7) == 7
    for _ in range(7):
        bikes[1].read()
    a, b = bikes[0].read(), bikes[1].read()
    assert (a.t_s, a.theta_h_rad, a.theta_m_rad, a.rider_torque_nm) == (b.t_s, b.theta_h_rad, b.theta_m_rad, b.rider_torque_nm)
    assert bikes[0].truth.motor_torque_nm == 0.7


def test_a_long_stall_is_caught_up_only_to_its_bound_and_the_rest_counted(engine: LoopEngine) -> None:
    MAX_ELAPSE_PERIODS = engine.max_elapse_periods
    assert MAX_ELAPSE_PERIODS == 4  # the gap policy's hold, 4 ms, at 1 kHz
    _tick(engine, 2)
    t_before = engine.read()[0].t_s
    assert engine.elapse(MAX_ELAPSE_PERIODS + 40) == MAX_ELAPSE_PERIODS
    assert engine.read()[0].t_s - t_before == pytest.approx((MAX_ELAPSE_PERIODS + 1) * PERIOD_S)
    assert (engine.elapsed_periods, engine.dropped_periods) == (MAX_ELAPSE_PERIODS, 40)
    engine.publish_status()
    assert engine.shm.snapshot.read()["sim_missed_periods"] == {"lived_through": MAX_ELAPSE_PERIODS, "dropped": 40}


def test_nothing_is_lived_through_when_free_running_or_on_time(engine: LoopEngine) -> None:
    _tick(engine, 2)
    assert engine.elapse(0) == 0
    engine.set_free_run(True)
    assert engine.elapse(5) == 0  # free-running, simulated time is the loop's own
    assert (engine.elapsed_periods, engine.dropped_periods) == (0, 0)
