"""A simulated condition on a bike without a torque sensor (sim knob torque_sensor false): the
telemetry's rider_torque_nm is NaN (what such a bike records), the metrics come from the
simulation's true rider torque (`BatchRun.rider_torque_true_nm`), the sweep table gets numbers."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.assist import AssistConfig
from controller.conditions import ChirpExcitation, named_condition
from controller.limiter import LimiterConfig
from controller.telemetry import COLUMN
from server.experiments.offline import TRUE_RIDER_TORQUE_SOURCE, point_metrics, resolve, run_condition

DOB = AssistConfig(mode="dob")  # the law needs no torque sensor: both bikes below move the same


def _condition_3(torque_sensor: bool) -> dict:
    spec = replace(named_condition("3", duration_s=4.0), sim_knobs={"torque_sensor": torque_sensor})
    cond = resolve(spec, DOB, LimiterConfig(), seed=0)
    assert cond.sim.torque_sensor is torque_sensor
    result = run_condition(cond)
    assert result.rows is not None
    return {"rows": result.rows, "summary": result.summary}


def test_a_sensorless_condition_reports_the_true_rider_torque() -> None:
    with_sensor, without = _condition_3(True), _condition_3(False)
    rider = COLUMN["rider_torque_nm"]
    assert np.isnan(without["rows"][:, rider]).all()  # the recording holds what the bike measured: nothing
    assert np.isfinite(with_sensor["rows"][:, rider]).all()
    others = [i for name, i in COLUMN.items() if name != "rider_torque_nm"]
    assert np.array_equal(with_sensor["rows"][:, others], without["rows"][:, others], equal_nan=True)  # the same ride

    measured, true = with_sensor["summary"], without["summary"]
    assert measured["rider_torque_source"] == "torque sensor" and true["rider_torque_source"] == TRUE_RIDER_TORQUE_SOURCE
    stats = true["rider_torque_nm"]
    assert all(isinstance(stats[k], float) for k in ("min", "max", "rms", "peak"))
    assert true["rider_torque_range_nm"] == [stats["min"], stats["max"]] and stats["max"] - stats["min"] > 3.0
    # the sensor reads the truth + its 0.5 N·m offset + 0.02 N·m noise
    assert measured["rider_torque_nm"]["max"] == pytest.approx(stats["max"] + 0.5, abs=0.1)
    assert measured["rider_torque_nm"]["min"] == pytest.approx(stats["min"] + 0.5, abs=0.1)
    # the estimate is judged against the true torque, so without the sensor's offset
    assert true["estimate_error_nm"] is not None
    assert true["estimate_error_nm"]["bias"] == pytest.approx(measured["estimate_error_nm"]["bias"] + 0.5, abs=0.01)


def test_the_sweep_table_of_a_sensorless_point_has_its_rider_torque_metrics() -> None:
    metrics = point_metrics(_condition_3(False)["summary"])
    for key in ("rider_torque_min_nm", "rider_torque_max_nm", "rider_torque_rms_nm"):
        assert isinstance(metrics[key], float) and math.isfinite(metrics[key]), key


def test_a_sensorless_frf_condition_measures_from_the_true_rider_torque() -> None:
    spec = named_condition("frf", duration_s=None, excitation=ChirpExcitation(f0_hz=0.5, f1_hz=4.0, period_s=4.0))
    spec = replace(spec, sim_knobs={**dict(spec.sim_knobs), "torque_sensor": False})
    result = run_condition(resolve(spec, DOB, LimiterConfig(), seed=0), keep_rows=False)
    frf = result.frequency_response
    assert frf is not None and "no torque sensor" in frf["input"]
    assert frf["band"]["f_hz"] and frf["band"]["max_abs_mag_error_db"] is not None
