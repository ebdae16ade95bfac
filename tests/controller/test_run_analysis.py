"""Run summaries and the measured frequency response against known signals and the model."""

import math

import numpy as np
import pytest

from controller.analysis import discrete_closed_loop_response
from controller.assist import AssistConfig
from controller.linear_sim import simulate
from controller.run_analysis import measured_frequency_response, summarize_run
from controller.telemetry import FIELDS


def _columns(n: int, **overrides):
    t = np.arange(n) * 1e-3
    cols = {name: np.zeros(n) for name in FIELDS}
    cols["t_s"] = t
    cols["roll_rad"] = np.full(n, np.nan)
    cols["roll_rate_rad_s"] = np.full(n, np.nan)
    cols.update(overrides)
    return cols


def test_summary_of_known_signals() -> None:
    n = 10_000
    t = np.arange(n) * 1e-3
    rider = 4.0 * np.sin(2 * np.pi * 0.5 * t) + 1.0
    est = np.roll(rider, 20)  # a 20 ms late estimate
    cols = _columns(n, rider_torque_nm=rider, rider_torque_est_nm=est, theta_h_rad=np.radians(30) * np.sin(t))
    s = summarize_run(cols, target_theta_rad=np.zeros(n))
    assert s["rider_torque_nm"]["min"] == pytest.approx(-3.0, abs=1e-3)
    assert s["rider_torque_nm"]["max"] == pytest.approx(5.0, abs=1e-3)
    assert s["rider_torque_nm"]["rms"] == pytest.approx(math.sqrt(8.0 + 1.0), rel=1e-2)
    assert s["estimate_error_nm"]["lag_ms"] == pytest.approx(20.0, abs=1.0)
    assert s["roll_rms_deg"] is None  # no IMU: no number, not zero
    assert s["tracking_error_deg"]["peak"] == pytest.approx(30.0, rel=1e-3)


def test_summary_without_torque_sensor_reports_none() -> None:
    n = 100
    cols = _columns(n, rider_torque_nm=np.full(n, np.nan))
    assert summarize_run(cols)["estimate_error_nm"] is None


def test_measured_response_of_the_linear_loop_matches_the_model() -> None:
    """White-noise rider torque through the discrete loop: the H1 estimate equals the model's
    discrete closed loop where the coherence is high. (Below ~0.3 Hz the free handlebar angle
    wanders like a random walk, which leaks into the lowest bins and lowers the coherence.)"""
    config = AssistConfig(omega_c_hz=8.0)
    rng = np.random.default_rng(7)
    white = rng.standard_normal(120_000) * 0.01
    run = simulate(config, duration_s=120.0, rider_torque=lambda t: white[: t.size])
    m = measured_frequency_response(run.rider_torque_nm, run.theta_assisted_rad, config.sample_hz)
    f = np.array(m["f_hz"])
    band = (f > 0.5) & (f < 5.0)
    model = discrete_closed_loop_response(config, f[band])
    err_db = np.array(m["mag_db"])[band] - 20 * np.log10(np.abs(model))
    assert np.all(np.array(m["coherence"])[band] > 0.9)
    assert np.max(np.abs(err_db)) < 1.0
