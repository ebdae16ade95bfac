"""controller.rolling_robustness: the bicycle law's linear model is what the kernels compute, and the
verdicts of the rolling envelope (the default passes, a law that feeds the load's torques back or
amplifies the estimate at every frequency does not)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controller import bicycle_assist as ba
from controller import rolling_robustness as rr
from controller.assist import AssistConfig, AssistMode

BICYCLE = AssistConfig(mode=AssistMode.BICYCLE)
SMALL = rr.RollingEnvelope(speeds_m_s=(2.0, 5.0, 7.0), loads_kg=(0.0, 10.0, 15.0))


@pytest.mark.parametrize("delay", [0, 1])
def test_the_linear_loop_is_what_the_kernels_compute(delay: int) -> None:
    """The closed-loop matrix of the bicycle law on the rolling bike, iterated, against the kernels
    stepped on the same (linear, frictionless) bike: the same motor torques tick for tick."""
    cfg = replace(BICYCLE, estimate_load=False, seat_load_kg=7.5, load_share=0.3, bicycle_gain=0.4,
                  bicycle_damping_nms_per_rad=0.2)
    v, load = 4.0, 10.0
    plant = rr._plant(load, v, cfg, (5.0, 0.5))
    ad, bd, cy, _ = plant
    closed = rr._bicycle_law_loop(cfg, plant, v, cfg.seat_load_kg, delay)
    table, coefficients = ba.bicycle_tables(cfg.plant.spring_stiffness_nm_per_rad, cfg.plant.motor.inertia_kgm2,
                                            cfg.plant.motor.viscous_nms_per_rad, cfg.dt_s)
    bp = ba.pack_parameters(cfg.bicycle_law, cfg.dt_s, coefficients)
    bs = ba.new_state()
    x = np.array([0.02, 0.01, 0.012, 0.05, -0.1, 0.0])
    # the matrix model's state [x, x̂⁻ (the observer's restart from the first sample), l, (u delayed)]
    start = np.zeros(ba.N_X)
    start[ba.X_ROLL], start[ba.X_STEER], start[ba.X_MOTOR], start[ba.X_ROLL_RATE] = x[0], x[1], x[2], x[3]
    z = np.concatenate([x, start, [0.0], [0.0] * delay])
    pending = 0.0
    kernel_u, matrix_u = [], []
    for _ in range(400):
        y = cy @ x
        u, _ = ba.bicycle_compute(table, bp, bs, y[2], y[3], y[0], y[1], v)
        ba.bicycle_commit(table, bp, bs, u)
        applied = pending if delay else u
        pending = u
        x = ad @ x + bd * applied
        kernel_u.append(u)
        z_next = closed @ z
        # the commanded u of the matrix model: what the delay state holds next (or the plant's input)
        matrix_u.append(z_next[-1] if delay else float((z_next[:6] - ad @ z[:6]) @ bd / (bd @ bd)))
        z = z_next
    assert np.allclose(kernel_u, matrix_u, rtol=1e-6, atol=1e-9)
    assert max(abs(u) for u in kernel_u) > 1e-3  # the law did act


def test_the_assist_off_changes_nothing() -> None:
    report = rr.rolling_guard(AssistConfig(mode=AssistMode.OFF), SMALL)
    assert all(p.sigma_assisted_per_s == p.sigma_off_per_s for p in report.points)
    assert report.stable_everywhere


def test_hands_off_with_the_load_known_the_bicycle_law_leaves_the_bikes_modes_alone() -> None:
    """It acts on the estimated rider torque only: hands off that estimate is the observer's error, zero
    when its model is the bike (no delay)."""
    envelope = replace(SMALL, arms=((0.0, 0.0),), delays=(0,))
    for load in SMALL.loads_kg:
        cfg = replace(BICYCLE, estimate_load=False, seat_load_kg=load)
        for p in rr.rolling_guard(cfg, replace(envelope, loads_kg=(load,))).points:
            if p.law == "bicycle":
                assert abs(p.sigma_assisted_per_s - p.sigma_off_per_s) < 1e-3, p


def test_the_default_bicycle_law_passes_the_rolling_envelope() -> None:
    report = rr.rolling_guard(BICYCLE)
    assert report.stable_everywhere, report.worst
    assert {p.law for p in report.points} == {"bicycle", BICYCLE.standstill_mode.value}
    observed = {p.observer_load_kg for p in report.points if p.law == "bicycle" and p.load_kg == 10.0}
    assert observed == {10.0 - rr.LOAD_ESTIMATE_ERROR_KG, 10.0, 10.0 + rr.LOAD_ESTIMATE_ERROR_KG}


@pytest.mark.parametrize("changes", [{"load_share": 0.4}, {"bicycle_gain": 1.0}, {"bicycle_low_gain": 3.0}])
def test_laws_that_make_the_bike_less_stable_are_refused(changes: dict[str, float]) -> None:
    report = rr.rolling_guard(replace(BICYCLE, **changes))
    assert not report.stable_everywhere
    assert report.worst.margin_per_s > 0.0


def test_a_fixed_load_is_judged_within_its_band() -> None:
    report = rr.rolling_guard(replace(BICYCLE, estimate_load=False, seat_load_kg=10.0), SMALL)
    assert {p.load_kg for p in report.points} == {10.0}  # 0 and 15 kg are more than 3 kg off
    assert {p.observer_load_kg for p in report.points if p.law == "bicycle"} == {10.0}


def test_the_report_body_names_its_worst_point() -> None:
    body = rr.rolling_report_dict(BICYCLE, with_points=True)
    assert body["stable_everywhere"] is True and body["tolerance_per_s"] == rr.TOLERANCE_PER_S
    assert body["worst"]["margin_per_s"] == max(p["margin_per_s"] for p in body["grid"])
    assert body["points"] == len(body["grid"])
