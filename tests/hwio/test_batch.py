"""The batch engine: the compiled run gives the live loop's rows, bit for bit, and is a pure function of its spec.

Reference: `run(spec, compiled=False)` — every tick `SimBike.read()` → `LoopCore.tick` → `SimBike.write()`
in Python with the inputs of a free-running loop, the loop process's tick (server/loop/engine.py)
without its shared memory. The compiled run must give identical rows (NaN positions included),
events, safe state and saturation count, in scenarios that exercise every hand-over to Python.
Beside it: the compiled loop against its Python form (`fast_ticks.py_func`), and a whole run with
numba switched off (every kernel as plain Python) against the compiled one.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from controller.assist import AssistConfig
from controller.conditions import ChirpExcitation, named_condition
from controller.limiter import LimiterConfig
from controller.telemetry import COLUMN
from hwio import batch
from hwio.batch import Excitation, InitialState, RunSpec, Segment, run
from hwio.sim import SimConfig, apply_knobs

CONDITION_3 = named_condition("3").sim_changes()  # 10 kg, the calibrated alternating rider


def sim(**knobs: object) -> SimConfig:
    return apply_knobs(SimConfig(), knobs)


def assert_same_runs(spec: RunSpec) -> tuple[batch.BatchRun, batch.BatchRun]:
    compiled, python = run(spec), run(spec, compiled=False)
    assert compiled.rows.shape == (spec.ticks, len(COLUMN))
    assert np.array_equal(compiled.rows, python.rows, equal_nan=True)
    assert [e.as_dict() for e in compiled.events] == [e.as_dict() for e in python.events]
    assert compiled.safety == python.safety and compiled.saturated_ticks == python.saturated_ticks
    assert python.compiled_ticks == 0
    return compiled, python


def test_condition_3_with_the_dob() -> None:
    """A DOB that does something (ω_c 8 Hz, a 0.2 kg·m² felt handlebar: stable against the stuck tyre)."""
    dob = AssistConfig(mode="dob", omega_c_hz=8.0, target_inertia_kgm2=0.2)
    spec = RunSpec(sim=sim(**CONDITION_3), config=dob, segments=(Segment(4000),))
    compiled, _ = assert_same_runs(spec)
    assert compiled.compiled_ticks == spec.ticks - 1  # only the first (settling) tick ran in Python
    assert not compiled.safety["safe_state"] and np.ptp(compiled.rows[:, COLUMN["assist_torque_nm"]]) > 0.1
    assert np.all(compiled.rows[:, COLUMN["speed_m_s"]] == 0.0)  # the standstill rig's wheel speed


def assert_same_truth(compiled: batch.BatchRun, python: batch.BatchRun) -> None:
    assert compiled.rider_torque_true_nm.shape == (compiled.rows.shape[0],)
    assert np.array_equal(compiled.rider_torque_true_nm, python.rider_torque_true_nm, equal_nan=True)


@pytest.mark.parametrize("torque_sensor", [True, False])
def test_the_torque_sensor_knob_on_off_and_changed_mid_run(torque_sensor: bool) -> None:
    """Without a torque sensor the column is NaN and the ticks stay compiled (a healthy sample with
    the law given 0 N·m), the true rider torque is beside the rows; the knob may change between ticks."""
    dob = AssistConfig(mode="dob", omega_c_hz=8.0, target_inertia_kgm2=0.2)
    spec = RunSpec(sim=sim(**CONDITION_3, torque_sensor=torque_sensor), config=dob,
                   segments=(Segment(2000), Segment(2000, sim={"torque_sensor": not torque_sensor})))
    compiled, python = assert_same_runs(spec)
    assert_same_truth(compiled, python)
    assert compiled.compiled_ticks == spec.ticks - 1 and not compiled.safety["safe_state"]
    measured, true = compiled.rows[:, COLUMN["rider_torque_nm"]], compiled.rider_torque_true_nm
    present, absent = (slice(0, 2000), slice(2000, None)) if torque_sensor else (slice(2000, None), slice(0, 2000))
    assert np.isnan(measured[absent]).all() and np.isfinite(measured[present]).all()
    assert np.isfinite(true).all() and np.ptp(true[absent]) > 1.0  # the rider still steers the bar
    # where there is a sensor, it reads the truth plus its 0.5 N·m offset and 0.02 N·m noise
    assert np.abs(measured[present] - 0.5 - true[present]).max() < 0.2
    assert np.ptp(compiled.rows[absent, COLUMN["assist_torque_nm"]]) > 0.1  # the DOB needs no sensor


def test_the_torque_sensor_law_without_a_sensor_commands_nothing() -> None:
    spec = RunSpec(sim=sim(**CONDITION_3, torque_sensor=False), config=AssistConfig(mode="proportional", proportional_gain=1.0),
                   segments=(Segment(2000),))
    compiled, python = assert_same_runs(spec)
    assert_same_truth(compiled, python)
    assert np.all(compiled.rows[:, COLUMN["assist_cmd_nm"]] == 0.0) and compiled.compiled_ticks == spec.ticks - 1


def test_the_torque_sensor_proportional_law() -> None:
    spec = RunSpec(sim=sim(**CONDITION_3), config=AssistConfig(mode="proportional", proportional_gain=1.0),
                   segments=(Segment(3000),))
    compiled, _ = assert_same_runs(spec)
    applied = compiled.rows[:, COLUMN["assist_torque_nm"]]
    assert compiled.saturated_ticks > 0 and np.abs(applied).max() <= LimiterConfig().max_abs_nm


def test_a_forced_unstable_dob_trips_the_oscillation_monitor_and_a_reset_resumes() -> None:
    """The paper's DOB at 8 Hz limit-cycles against the sticking tyre (README): the monitor trips,
    the safe state ramps the assist to zero, the estimator runs on; a reset later re-arms it."""
    unstable = AssistConfig(omega_c_hz=8.0).with_paper_target()
    spec = RunSpec(sim=sim(**CONDITION_3), config=unstable, segments=(Segment(5000), Segment(1500, reset=True)))
    compiled, _ = assert_same_runs(spec)
    kinds = [(e.kind, e.cause) for e in compiled.events]
    assert ("safe_state_entered", "oscillation") in kinds and ("safe_state_reset", "oscillation") in kinds
    safe = compiled.rows[:, COLUMN["safe_state"]]
    assert safe[:5000].max() == 1.0 and safe[5000] == 0.0
    assert compiled.compiled_ticks > 0.99 * spec.ticks  # the latched safe state runs compiled too


def test_changes_mid_run_apply_at_the_segment_boundary() -> None:
    spec = RunSpec(
        sim=sim(**CONDITION_3), config=AssistConfig(mode="dob"),
        segments=(
            Segment(1500),
            Segment(1500, config=AssistConfig(mode="dob", omega_c_hz=2.0), limits=LimiterConfig(max_abs_nm=2.0)),
            Segment(1500, sim={"mass_kg": 0.0, "seed": 9, "rider_profile": "sine"},
                    config=AssistConfig(mode="proportional_estimated", omega_c_hz=2.0)),
        ))
    compiled, _ = assert_same_runs(spec)
    applied = compiled.rows[:, COLUMN["assist_torque_nm"]]
    assert np.abs(applied[1500:3000]).max() <= 2.0 + 1e-12


def test_the_assist_path_chirp() -> None:
    """The frf_assist condition: hands off, friction and scrub off, the chirp added to the law's command."""
    condition = named_condition("frf_assist")
    chirp = ChirpExcitation(amplitude_nm=0.5)
    spec = RunSpec(sim=sim(**condition.sim_changes()), config=AssistConfig(mode="dob"),
                   segments=(Segment(500), Segment(3000, excitation=Excitation(chirp, t0_s=0.5)),
                             Segment(500, excitation=None)))
    compiled, _ = assert_same_runs(spec)
    applied = compiled.rows[:, COLUMN["assist_torque_nm"]]
    law = compiled.rows[:, COLUMN["assist_cmd_nm"]]
    assert np.abs(applied[600:3500] - law[600:3500]).max() > 0.1  # the chirp is in the applied torque, not the law's


def test_the_rolling_slalom_with_the_assist() -> None:
    spec = RunSpec(sim=sim(mass_kg=10.0, speed_m_s=3.0, rider_profile="slalom", rider_params={"cones": 3}),
                   config=AssistConfig(mode="proportional", proportional_gain=1.0), segments=(Segment(4000),))
    compiled, python = assert_same_runs(spec)
    assert_same_truth(compiled, python)
    roll = compiled.rows[:, COLUMN["roll_rad"]]
    assert compiled.compiled_ticks == spec.ticks - 1 and 0.005 < np.abs(roll).max() < 0.5
    assert np.abs(compiled.rows[:, COLUMN["speed_m_s"]] - 3.0).max() < 0.05  # the wheel speed: held near 3 m/s


def test_a_rolling_bike_that_falls_over_and_a_non_finite_start_hand_their_ticks_to_python() -> None:
    """An aim rider does not balance a rolling bike: it falls over, the samples turn implausible, the
    safe state latches, and every unusable sample is a tick for LoopCore.tick. A NaN start likewise."""
    fall = RunSpec(sim=sim(mass_kg=10.0, speed_m_s=3.0, rider_profile="hold", static_roll_rad=0.02),  # leaning a little
                   config=AssistConfig(mode="dob"), segments=(Segment(3000),))
    compiled, _ = assert_same_runs(fall)
    assert compiled.safety["cause"] == "implausible" and "fell over" in compiled.safety["detail"]
    assert 0 < compiled.compiled_ticks < fall.ticks
    roll = compiled.rows[:, COLUMN["roll_rad"]]
    assert abs(roll[-1]) > 1.0 and np.all(roll[-100:] == roll[-1])  # lying where it fell
    nan = RunSpec(sim=sim(**CONDITION_3), initial=InitialState(theta_h_rad=math.nan), segments=(Segment(200),))
    compiled, _ = assert_same_runs(nan)
    assert compiled.compiled_ticks == 0 and np.isnan(compiled.rows[:, COLUMN["theta_h_rad"]]).all()


def test_a_run_is_a_pure_function_of_its_spec_however_it_is_cut() -> None:
    spec = RunSpec(sim=sim(**CONDITION_3, seed=3), segments=(Segment(3000),))
    cut = replace(spec, segments=(Segment(1000), Segment(1), Segment(1999)))
    once, again, pieces = run(spec).rows, run(spec).rows, run(cut).rows
    assert np.array_equal(once, again) and np.array_equal(once, pieces)
    other_seed = run(replace(spec, sim=replace(spec.sim, sensors=replace(spec.sim.sensors, seed=4)))).rows
    torque = COLUMN["rider_torque_nm"]
    assert not np.array_equal(once[:, torque], other_seed[:, torque])


def test_the_compiled_loop_equals_its_python_form(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = RunSpec(sim=sim(**CONDITION_3), config=AssistConfig(omega_c_hz=8.0).with_paper_target(),
                   segments=(Segment(1500), Segment(1500, excitation=Excitation(ChirpExcitation(), 1.0))))
    compiled = run(spec)
    monkeypatch.setattr(batch, "fast_ticks", batch.fast_ticks.py_func)
    python_loop = run(spec)
    assert np.array_equal(compiled.rows, python_loop.rows, equal_nan=True)
    assert compiled.compiled_ticks == python_loop.compiled_ticks


SPECS_IN_PURE_PYTHON = '''
import sys
import numpy as np
from tests.hwio.test_batch import pure_python_specs
from hwio.batch import run
np.save(sys.argv[1], np.concatenate([run(spec).rows for spec in pure_python_specs()]))
'''


def pure_python_specs() -> list[RunSpec]:
    chirp = Excitation(ChirpExcitation(amplitude_nm=0.5), t0_s=0.2)
    return [
        RunSpec(sim=sim(**CONDITION_3, grab_torque_nm=3.0, grab_start_s=0.1),
                config=AssistConfig(omega_c_hz=8.0, target_inertia_kgm2=0.2, friction_compensation_nm=0.2),
                segments=(Segment(300), Segment(300, excitation=chirp, limits=LimiterConfig(max_abs_nm=1.0)))),
        RunSpec(sim=sim(mass_kg=10.0, speed_m_s=3.0, rider_profile="slalom", rider_params={"cones": 2}),
                config=AssistConfig(mode="proportional"), segments=(Segment(400),)),
        RunSpec(sim=sim(**CONDITION_3, torque_sensor=False, transport_delay_samples=1), config=AssistConfig(mode="dob"),
                segments=(Segment(200), Segment(100, sim={"torque_sensor": True}))),
    ]


def test_with_numba_off_every_kernel_runs_as_plain_python_and_gives_the_same_rows(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """NUMBA_DISABLE_JIT=1 in a fresh interpreter: the whole run — every kernel and the kernels they
    call — as the Python source reads; the compiled run gives the same bits."""
    out = tmp_path / "rows.npy"
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    subprocess.run([sys.executable, "-c", SPECS_IN_PURE_PYTHON, str(out)], cwd=Path(__file__).resolve().parents[2],
                   env=env, check=True, timeout=300)
    compiled = np.concatenate([run(spec).rows for spec in pure_python_specs()])
    assert np.array_equal(np.load(out), compiled, equal_nan=True)
