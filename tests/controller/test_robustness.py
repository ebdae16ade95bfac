"""Robust analysis over the envelope: the verdict against simulation (unstable points grow, stable
ones decay, at the rates the analysis states), the guard against the full search, the target
floor the lightest load imposes, the default tuning proven with margin."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.assist import AssistConfig, AssistController, AssistMode
from controller.robustness import (
    DEFAULT_ENVELOPE,
    Envelope,
    EnvelopePoint,
    LoopFamily,
    _least_stable,
    robust_guard,
    robust_stability,
    target_floor,
)
from hwio.sim import SimBike

PAPER = AssistConfig(omega_c_hz=8.0).with_paper_target()


def _simulated_rate(config: AssistConfig, point: EnvelopePoint, expected_rate: float, freq_hz: float) -> float:
    """Growth rate (1/s, < 0 = decay) of the handlebar's motion after a tap, on SimBike set up as
    the linear loop of `point`: no dry friction, the tyre a spring that never slides, the arms
    a spring–damper holding 0 rad, ideal sensors, the real AssistController ticking (with the
    command held one tick when the point has a computation delay). An independent integration
    of the same loop (semi-implicit Euler at 0.1 ms instead of the ZOH matrices).

    The rate compares the peak |θ̇_H| of two windows a span apart in which the expected rate
    changes the amplitude by e³. A growing mode soon dominates, so the rate is its own; for a
    decaying loop the early window still holds the quicker modes, so the rate is at least the
    slowest mode's.
    """
    k_tyre = point.tyre_stiffness_nm_per_rad
    ground = {"tyre_torsional_stiffness_nm_per_rad": max(k_tyre, 1e-3), "scrub_lever_m": 0.1 if k_tyre > 0 else 0.0,
              "front_normal_force_n": 5000.0}
    if point.hands_off:
        rider = {"rider_profile": "torque_sine", "rider_params": {"amplitude_nm": 0.0}}
    else:
        rider = {"rider_profile": "hold", "rider_params": {},
                 "rider": {"stiffness_nm_per_rad": point.arm_stiffness_nm_per_rad,
                           "damping_nms_per_rad": point.arm_damping_nms_per_rad, "max_torque_nm": 200.0}}
    # small for a growing loop (it must not reach the drive's clip), big for a decaying one (its
    # motion must stay far above the encoder's 0.4 µrad)
    tap_s = 0.05
    tap = {"grab_torque_nm": 2.0 if expected_rate > 0 else 0.2, "grab_start_s": tap_s, "grab_duration_s": 0.02}
    bike = SimBike(mass_kg=point.mass_kg, spring=point.spring, dry_friction_scale=0.0, ground=ground,
                   sensors={"encoder_counts_per_rev": 1 << 24, "torque_noise_nm": 0.0, "torque_offset_nm": 0.0},
                   toddler=tap, motor_max_torque_nm=100.0, **rider)
    controller = AssistController(config.with_spring(point.spring))
    span = min(3.0 / max(abs(expected_rate), 1e-3), 8.0)
    window = max(1.5 / freq_hz if freq_hz > 0 else 0.0, 0.2 * span, 0.01)
    start = tap_s + 0.05 + window
    n = int((start + span) * 1000) + 1
    rate = np.empty(n)
    held = previous = 0.0
    for k in range(n):
        theta = bike.read().theta_h_rad
        out = controller.compute(theta)
        applied = held if point.delay_samples else out.motor_torque_cmd_nm
        held = out.motor_torque_cmd_nm
        controller.commit(applied)
        bike.write(applied)
        rate[k] = (theta - previous) * 1000.0  # the bar's rate: free of the rest angle a free bar keeps
        previous = theta
    t = np.arange(n) * 1e-3
    early = np.max(np.abs(rate[(t > start - window) & (t <= start)]))
    late = np.max(np.abs(rate[(t > start + span - window) & (t <= start + span)]))
    return math.log(late / early) / span


def _loop_margin(config: AssistConfig, point: EnvelopePoint):
    return LoopFamily(config, (point.spring,)).margin(point)


@pytest.mark.parametrize(
    "point",
    [
        EnvelopePoint(0.0, 0.0, 0.0, 0.0, "B", 0),  # empty seat, hands off, wheel lifted: a real pole
        EnvelopePoint(10.0, 60.0, 0.0, 0.0, "B", 1),  # the load, hands off, tyre stuck: ≈ 1.7 Hz
        EnvelopePoint(10.0, 40.0, 20.0, 6.0, "A", 0),  # the simulated rider on the stuck patch
    ],
    ids=["empty_seat_real_pole", "hands_off_stuck_tyre", "rider_on_stuck_tyre"],
)
def test_points_the_analysis_calls_unstable_grow_at_its_rate_in_simulation(point: EnvelopePoint) -> None:
    margin = _loop_margin(PAPER, point)
    assert margin.decay_rate_per_s < 0.0
    measured = _simulated_rate(PAPER, point, margin.decay_rate_per_s, margin.freq_hz)
    assert measured == pytest.approx(-margin.decay_rate_per_s, rel=0.15)


@pytest.mark.parametrize(
    ("config", "point"),
    [
        (AssistConfig(), EnvelopePoint(0.0, 60.0, 0.0, 0.0, "A", 1)),
        (AssistConfig(), EnvelopePoint(15.0, 60.0, 0.0, 0.0, "B", 0)),
        (PAPER, EnvelopePoint(10.0, 0.0, 20.0, 6.0, "B", 0)),
    ],
    ids=["default_empty_seat_stuck_tyre", "default_heavy_load_stuck_tyre", "paper_rolling_with_rider"],
)
def test_points_the_analysis_calls_stable_decay_at_its_rate_in_simulation(config: AssistConfig, point: EnvelopePoint) -> None:
    margin = _loop_margin(config, point)
    assert margin.decay_rate_per_s > 0.0
    measured = _simulated_rate(config, point, margin.decay_rate_per_s, margin.freq_hz)
    # the least-stable mode sets the slowest decay: the motion decays at least about that fast
    assert -measured >= 0.75 * margin.decay_rate_per_s


def test_the_default_tuning_is_stable_everywhere_with_margin() -> None:
    """Over the default envelope the default tuning decays everywhere at least half as fast as
    the same bike with the assist off (ρ ≥ 0.5; that bike itself is slow: a barely damped bar on
    a stuck patch, a soft contact)."""
    report = robust_stability(AssistConfig())
    assert report.stable_everywhere and report.free_handlebar_stable
    assert report.worst.margin >= 0.5 and report.worst.decay_rate_per_s > 0.0
    assert all(g.margin >= report.worst.margin for g in report.grid)
    for g in report.grid:  # ρ is what it says: σ over the assist-off loop's σ₀
        assert g.margin == pytest.approx(g.decay_rate_per_s / g.unassisted_decay_rate_per_s)
    body = report.as_dict()
    assert body["stable_everywhere"] is True
    assert set(body["worst_case"]) >= {"margin", "decay_rate_per_s", "point", "pole"}
    assert set(body["worst_case"]["point"]) >= {"mass_kg", "tyre_stiffness_nm_per_rad", "arm_stiffness_nm_per_rad",
                                                 "arm_damping_nms_per_rad", "spring", "delay_samples", "hands_off"}
    assert len(body["grid"]) == len(report.grid) > 100


def test_the_paper_dob_is_stable_on_the_free_handlebar_but_not_over_the_envelope() -> None:
    """What the old guard missed: eq (7) at 8 Hz passes the free-handlebar check and fails the
    envelope at its lightest load (a real pole: the 10 kg model renders a negative inertia)."""
    report = robust_stability(PAPER)
    assert report.free_handlebar_stable and not report.stable_everywhere
    worst = report.worst
    assert worst.point.mass_kg == 0.0 and worst.freq_hz == 0.0 and worst.pole_z[0] > 1.0


@pytest.mark.parametrize(
    "config",
    [
        AssistConfig(),
        PAPER,
        replace(AssistConfig(), omega_c_hz=5.0),  # still stable (ρ 0.22)
        replace(AssistConfig(), omega_c_hz=6.0),  # just past the default's limit (σ −0.11 1/s at 0 kg, spring A)
        replace(AssistConfig(), mode=AssistMode.OFF),
        replace(PAPER, target_inertia_kgm2=0.5, target_damping_nms_per_rad=1.2, injected_damping_nms_per_rad=3.0),
    ],
    ids=["default", "paper", "default_at_5hz", "default_at_6hz", "off", "damped_light_target"],
)
def test_the_guard_agrees_with_the_full_search(config: AssistConfig) -> None:
    guard, full = robust_guard(config), robust_stability(config)
    assert guard.stable_everywhere == full.stable_everywhere
    assert guard.evaluations < full.evaluations / 2
    if full.stable_everywhere:  # the coarser search finds the same worst margin, or a milder one
        assert guard.worst.margin >= full.worst.margin - 0.02


def test_below_the_target_floor_the_empty_seat_is_unstable_at_any_cutoff() -> None:
    """target_floor: J_T must exceed J_model − J(m_min) (the 0 kg bar's inertia is all there is to
    remove). Just below it (and the damping well above its floor) the hands-off, lifted, empty bar
    has a real unstable pole whatever ω_c; just above it, that point is stable at a low ω_c."""
    floor = target_floor(AssistConfig())
    assert floor.inertia_kgm2 == pytest.approx(0.783815 - 0.022394)
    assert floor.damping_nms_per_rad == pytest.approx(0.340948 - 0.006992)
    empty = EnvelopePoint(0.0, 0.0, 0.0, 0.0, "B", 0)
    for omega_c_hz in (0.5, 2.0, 8.0):
        below = replace(AssistConfig(), omega_c_hz=omega_c_hz, target_inertia_kgm2=floor.inertia_kgm2 - 0.05,
                        target_damping_nms_per_rad=floor.damping_nms_per_rad + 0.02)
        m = _loop_margin(below, empty)
        assert m.decay_rate_per_s < 0.0 and m.damping < -0.5  # a real or nearly real pole, not an oscillation
    above = replace(AssistConfig(), omega_c_hz=0.5, target_inertia_kgm2=floor.inertia_kgm2 + 0.03,
                    target_damping_nms_per_rad=floor.damping_nms_per_rad + 0.01)
    assert _loop_margin(above, empty).decay_rate_per_s > 0.0
    occupied = target_floor(AssistConfig(), Envelope(mass_kg=(8.0, 15.0)))
    assert occupied.inertia_kgm2 == pytest.approx(2.0 * (0.783815 - 0.022394) / 10.0)


def test_a_point_splits_its_stiffness_between_tyre_and_arms_within_their_ranges() -> None:
    env = DEFAULT_ENVELOPE
    p = env.point(10.0, 80.0, 2.0, "A", 1)
    assert (p.tyre_stiffness_nm_per_rad, p.arm_stiffness_nm_per_rad) == (60.0, 20.0)
    assert p.environment == (80.0, 2.0) and not p.hands_off
    assert env.point(10.0, 30.0, None, "B", 0).hands_off
    assert env.stiffness_range == (0.0, 100.0)


@pytest.mark.parametrize(
    "kwargs",
    [{"mass_kg": (5.0, 1.0)}, {"mass_kg": (0.0, 50.0)}, {"tyre_stiffness_nm_per_rad": (-1.0, 10.0)},
     {"arm_damping_nms_per_rad": (0.0, math.nan)}, {"springs": ("C",)}, {"springs": ()}, {"delay_samples": (2,)}],
)
def test_bad_envelopes_are_rejected(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        Envelope(**kwargs)


def test_one_rigid_body_pole_is_left_out_and_a_second_one_is_a_drift() -> None:
    """The least-stable pole leaves out the bar's free rotation (one pole at z = 1); two of them
    are a double integrator that drifts, so the decay rate is then 0 at best, never positive."""
    dt = 1e-3
    sigma, worst, rigid = _least_stable(np.array([1.0, 0.5, 0.9 + 0.0j]), dt)
    assert rigid == 1 and worst == 0.9 and sigma == pytest.approx(-math.log(0.9) / dt)
    sigma, worst, rigid = _least_stable(np.array([1.0, 1.0 + 1e-12, 0.9]), dt)
    assert rigid == 2 and worst == 0.9 and sigma == 0.0
    sigma, _, rigid = _least_stable(np.array([1.0, 1.0, 1.01]), dt)  # growing already: stays negative
    assert rigid == 2 and sigma == pytest.approx(-math.log(1.01) / dt)
    # a reference decay rate (a denominator of the margin): the drift rule is off, the rest decides
    sigma, worst, rigid = _least_stable(np.array([1.0, 1.0 + 1e-12, 0.9]), dt, drift_is_unstable=False)
    assert rigid == 2 and worst == 0.9 and sigma == pytest.approx(-math.log(0.9) / dt)
