"""The bicycle law (controller.bicycle_assist): the speed schedule's invariants, the hand-over, the
load estimate, missing inputs, and that it never reads the torque sensor (end to end on the
simulated rolling bike through the batch engine, whose rows are the live loop's)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller import bicycle_assist as ba
from controller.assist import AssistConfig, AssistController, AssistMode
from controller.conditions import custom_condition
from controller.limiter import LimiterConfig
from controller.telemetry import COLUMN
from hwio.batch import RunSpec, run
from server.experiments.offline import resolve

BICYCLE = AssistConfig(mode=AssistMode.BICYCLE)
FIXED_LOAD = replace(BICYCLE, estimate_load=False)
"""For the schedule's tests on synthetic inputs: the load known, so the blend does not wait for an estimate."""


def _slalom_spec(mass_kg: float, speed_m_s: float, torque_sensor: bool, duration_s: float = 8.0, **config: object) -> RunSpec:
    spec = custom_condition(mass_kg=mass_kg, assist_mode="bicycle", rider_profile="slalom", rider_params={},
                            duration_s=duration_s,
                            sim_knobs={"ground": {"speed_m_s": speed_m_s}, "torque_sensor": torque_sensor})
    return resolve(spec, replace(BICYCLE, **config), LimiterConfig()).run_spec()  # type: ignore[arg-type]


def _tick(controller: AssistController, speed_m_s: float, theta: float = 0.01, roll: float = 0.02,
          sensor_nm: float = 0.0) -> float:
    out = controller.compute(theta, sensor_nm, theta + 0.001, roll, 0.0, speed_m_s)
    controller.commit(out.motor_torque_cmd_nm)
    return out.motor_torque_cmd_nm


def test_the_law_never_reads_the_torque_sensor() -> None:
    """The same slalom with the sensor fitted (noise and offset on it) and removed: every row the
    same but the rider-torque column, which is NaN without the sensor."""
    with_sensor = run(_slalom_spec(10.0, 3.0, torque_sensor=True, standstill_mode=AssistMode.DOB))
    without = run(_slalom_spec(10.0, 3.0, torque_sensor=False, standstill_mode=AssistMode.DOB))
    rider = COLUMN["rider_torque_nm"]
    assert np.isfinite(with_sensor.rows[:, rider]).all() and np.isnan(without.rows[:, rider]).all()
    others = [c for c in range(with_sensor.rows.shape[1]) if c != rider]
    assert np.array_equal(with_sensor.rows[:, others], without.rows[:, others], equal_nan=True)
    assist = np.abs(without.rows[:, COLUMN["assist_torque_nm"]])
    assert assist.max() > 0.5  # it did assist: the comparison is not between two idle laws


def test_compiled_rows_are_the_python_loops_rows() -> None:
    spec = _slalom_spec(10.0, 4.0, torque_sensor=False, duration_s=3.0)
    fast, slow = run(spec), run(spec, compiled=False)
    assert fast.compiled_ticks > 0.9 * spec.ticks
    assert np.array_equal(fast.rows, slow.rows, equal_nan=True)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 6.0, allow_nan=False), min_size=1, max_size=60), st.floats(0.1, 3.0))
def test_the_blend_stays_in_its_bounds_and_moves_at_most_its_rate(speeds: list[float], handover_time_s: float) -> None:
    cfg = replace(FIXED_LOAD, handover_time_s=handover_time_s, standstill_mode=AssistMode.OFF)
    controller = AssistController(cfg)
    step = cfg.dt_s / handover_time_s
    previous = 0.0
    for v in speeds:
        for _ in range(20):
            _tick(controller, v)
            blend = controller.bicycle_state["blend"]
            assert 0.0 <= blend <= 1.0
            assert abs(blend - previous) <= step * (1 + 1e-9)
            previous = blend


def test_the_hand_over_has_hysteresis() -> None:
    cfg = replace(FIXED_LOAD, handover_speed_m_s=2.0, handover_hysteresis_m_s=0.5, handover_time_s=0.1)
    controller = AssistController(cfg)
    ticks = int(0.2 * cfg.sample_hz)  # longer than the blend takes

    def ride(v: float) -> float:
        for _ in range(ticks):
            _tick(controller, v)
        return controller.bicycle_state["blend"]

    assert ride(1.8) == 0.0  # between v_off and v_on from rest: still the standstill law
    assert ride(2.1) == 1.0  # above v_on: the bicycle law
    assert ride(1.6) == 1.0  # back between: it stays
    assert ride(1.4) == 0.0  # below v_off: handed over
    assert ride(1.9) == 0.0


def test_missing_inputs_hand_over_to_the_standstill_law_and_the_output_stays_finite() -> None:
    cfg = replace(FIXED_LOAD, handover_time_s=0.1, standstill_mode=AssistMode.OFF)
    controller = AssistController(cfg)
    for _ in range(200):
        _tick(controller, 3.0)
    assert controller.bicycle_state["blend"] == 1.0
    for missing in ("speed", "roll"):
        for _ in range(200):
            out = controller.compute(0.01, 0.0, 0.011, math.nan if missing == "roll" else 0.02, 0.0,
                                     math.nan if missing == "speed" else 3.0)
            controller.commit(out.motor_torque_cmd_nm)
            assert math.isfinite(out.motor_torque_cmd_nm) and math.isfinite(out.rider_torque_est_nm)
        assert controller.bicycle_state["blend"] == 0.0 and out.motor_torque_cmd_nm == 0.0  # the off law's 0
        for _ in range(200):
            _tick(controller, 3.0)
        assert controller.bicycle_state["blend"] == 1.0  # back once the inputs are


def test_the_hand_over_is_bumpless() -> None:
    """Speeding up through v_on and slowing down through v_off with the bar and the bike moving: no
    step in the commanded torque beyond what the blend's rate and the laws' own motion give."""
    controller = AssistController(FIXED_LOAD)
    n = 8000
    commands, blends = [], []
    for k in range(n):
        t = k * BICYCLE.dt_s
        v = 4.0 * (1.0 - abs(2.0 * k / n - 1.0))  # 0 → 4 → 0 m/s
        theta, roll = 0.05 * math.sin(2.0 * t), 0.04 * math.sin(2.0 * t + 0.5)
        out = controller.compute(theta, 0.0, theta + 0.02 * math.sin(2.0 * t), roll, 0.08 * math.cos(2.0 * t + 0.5), v)
        controller.commit(out.motor_torque_cmd_nm)
        commands.append(out.motor_torque_cmd_nm)
        blends.append(controller.bicycle_state["blend"])
    assert max(blends) == 1.0 and blends[-1] == 0.0 and blends[0] == 0.0
    assert max(abs(c) for c in commands) > 0.3  # the bicycle law did act
    steps = np.abs(np.diff(commands))
    blend = np.array(blends[1:])
    handing_over = (blend > 0.0) & (blend < 1.0)
    assert handing_over.sum() >= 2 * FIXED_LOAD.handover_time_s * FIXED_LOAD.sample_hz - 2  # both ways, at the blend's rate
    # while the laws hand over, the command moves no faster than the laws themselves move outside it
    assert steps[handing_over].max() <= 1.5 * steps[~handing_over].max() + 1e-3


def test_the_law_enters_without_a_step_on_the_rolling_bike() -> None:
    """The slalom switches from assist off to the bicycle law while rolling: the command ramps in."""
    spec = _slalom_spec(10.0, 3.0, torque_sensor=False, duration_s=4.0)
    rows = run(spec).rows
    command = rows[:, COLUMN["assist_cmd_nm"]]
    assert np.abs(command).max() > 0.3
    start = int(np.flatnonzero(command != 0.0)[0])
    ramp = int(BICYCLE.handover_time_s * BICYCLE.sample_hz)
    steps = np.abs(np.diff(command[start:]))
    # while the law ramps in, the command moves no faster than the law itself moves once it is in
    # (its own steps come from the rider's torque, renewed every 20 ms)
    assert steps[:ramp].max() <= steps[ramp:].max()
    assert not rows[:, COLUMN["safe_state"]].any()


@pytest.mark.parametrize("mass_kg", [0.0, 10.0])
def test_the_load_is_estimated_from_the_roll_row(mass_kg: float) -> None:
    spec = _slalom_spec(mass_kg, 3.0, torque_sensor=False, duration_s=10.0)
    from hwio.batch import _Run  # the run's controller, to read the estimate at the end

    r = _Run(spec)
    for segment in spec.segments:
        r.apply(segment)
        for _ in range(segment.ticks):
            r.python_tick(fresh=True)
    estimate = r.core.controller.bicycle_state["load_kg"]
    assert abs(estimate - mass_kg) < 2.5, estimate


def test_a_stop_restarts_the_load_estimate_from_zero() -> None:
    controller = AssistController(replace(BICYCLE, handover_time_s=0.1))
    state = controller.bicycle_arrays.state  # type: ignore[union-attr]
    for _ in range(300):
        _tick(controller, 3.0)
    state[ba.BS_LOAD], state[ba.BS_KNOWN] = 9.0, 1.0  # as learnt while riding
    for _ in range(10):
        _tick(controller, 0.5)  # below v_off: handed over
    assert controller.bicycle_state["load_kg"] == 0.0 and state[ba.BS_KNOWN] == 0.0


def test_the_law_waits_for_the_load_estimate() -> None:
    """Rolling with too little steering for the roll row to tell the load: the standstill law stays."""
    controller = AssistController(replace(BICYCLE, handover_time_s=0.1, standstill_mode=AssistMode.OFF))
    for _ in range(2000):
        _tick(controller, 3.0)  # a bike that does not move: no information
    assert controller.bicycle_state["blend"] == 0.0
    controller.bicycle_arrays.state[ba.BS_S11] = 2 * ba.LOAD_INFORMATION_MIN  # type: ignore[union-attr]
    for _ in range(200):
        _tick(controller, 3.0)
    assert controller.bicycle_state["blend"] == 1.0


def test_a_fixed_load_is_used_when_not_estimated() -> None:
    controller = AssistController(replace(BICYCLE, estimate_load=False, seat_load_kg=7.5))
    _tick(controller, 3.0)
    assert controller.bicycle_state["load_kg"] == 7.5


def test_the_standstill_guard_judges_the_standstill_law() -> None:
    """At standstill the bicycle law is its standstill law, so the guard's linear analysis is that law's."""
    from controller.assist import controller_state_space

    for standstill in (AssistMode.DOB, AssistMode.OFF, AssistMode.PROPORTIONAL):
        mine = controller_state_space(replace(BICYCLE, standstill_mode=standstill))
        theirs = controller_state_space(replace(BICYCLE, mode=standstill))
        for a, b in zip(mine, theirs):
            assert np.array_equal(a, b)


@pytest.mark.parametrize("bad", [
    {"standstill_mode": AssistMode.BICYCLE}, {"bicycle_gain": -0.1}, {"load_share": 1.5}, {"seat_load_kg": 20.0},
    {"handover_speed_m_s": 1.0, "handover_hysteresis_m_s": 1.0}, {"handover_time_s": 0.0}, {"estimate_load": 1},
    {"bicycle_gain": math.nan},
])
def test_bad_settings_are_refused(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        replace(BICYCLE, **bad)  # type: ignore[arg-type]


def test_the_kernels_give_the_bits_of_their_python_form() -> None:
    table, coefficients = ba.bicycle_tables(33.6805, 0.002975, 0.00253, 1e-3)
    bp = ba.pack_parameters(ba.BicycleLaw(), 1e-3, coefficients)
    fast, slow = ba.new_state(), ba.new_state()
    rng = np.random.default_rng(3)
    for k in range(400):
        inputs = (0.01 * math.sin(k / 50), 0.012 * math.sin(k / 50), 0.03 * math.cos(k / 70), 0.1 * math.sin(k / 70),
                  2.5 + k / 200)
        base = tuple(rng.normal(size=2))
        a = ba.blend_bicycle(table, bp, fast, *base, *inputs)
        b = ba.blend_bicycle.py_func(table, bp, slow, *base, *inputs)
        assert a == b
        ba.bicycle_commit(table, bp, fast, a[0])
        ba.bicycle_commit.py_func(table, bp, slow, b[0])
        assert np.array_equal(fast, slow)


def test_a_loop_started_from_a_prepared_configuration_builds_no_table_itself() -> None:
    """The loop process gets its configuration prepared by the server: the bicycle law's table is that one."""
    from controller.loop import LoopCore

    prepared = AssistController(AssistConfig()).prepare(BICYCLE)
    assert prepared.bicycle_tables is not None
    core = LoopCore(prepared, LimiterConfig())
    assert core.controller.bicycle_arrays is not None
    assert core.controller.bicycle_arrays.table is prepared.bicycle_tables[0]
