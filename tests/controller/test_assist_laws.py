"""The DOB's law family: the felt-handlebar target, damping injection, friction compensation and
the Q lead, each checked against an independent reference (the rendered impedance, the
analytic law, the linear state space), plus the target curve and matching-band claims."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.analysis import (
    continuous_closed_loop_response,
    discrete_closed_loop_response,
    felt_inertia_kgm2,
    frequency_response,
    g_target,
    target_match,
)
from controller.assist import (
    DEFAULT_TARGET_DAMPING_NMS_PER_RAD,
    DEFAULT_TARGET_INERTIA_KGM2,
    AssistConfig,
    AssistController,
    AssistMode,
    controller_state_space,
    friction_compensation_torque_nm,
)
from controller.params import TABLE_I_IDEAL

PAPER = AssistConfig(omega_c_hz=8.0).with_paper_target()


def _rendered_impedance(config: AssistConfig, f_hz: np.ndarray) -> np.ndarray:
    """Z = T_H′/θ_H of the continuous design loop, N·m/rad."""
    return 1.0 / continuous_closed_loop_response(config, f_hz)


def test_the_target_is_what_the_loop_renders_far_below_the_cutoff() -> None:
    """Well inside Q's band the rendered impedance is J_T·s² + C_T·s: its inertia and damping
    read off the loop equal the configured ones (for targets the paper never used)."""
    f = np.array([0.02, 0.05])
    for j_t, c_t in ((0.3, 0.05), (0.5, 0.8)):
        config = replace(PAPER, omega_c_hz=40.0, plant=PAPER.plant.with_spring("B"), target_inertia_kgm2=j_t, target_damping_nms_per_rad=c_t)
        z = _rendered_impedance(config, f)
        w = 2 * np.pi * f
        np.testing.assert_allclose(-z.real / w**2, j_t, rtol=0.05)
        np.testing.assert_allclose(z.imag / w, c_t, rtol=0.05, atol=0.01)


def test_damping_injection_adds_its_damping_at_every_steering_frequency() -> None:
    """B_inj is added after the DOB, so it reaches the bar unfiltered: ΔIm(Z)/ω = B_inj from
    0.05 to 2 Hz (the DOB's own residue cancels in the difference), where C_T, inside Q, fades."""
    f = np.logspace(math.log10(0.05), math.log10(2.0), 12)
    base = replace(PAPER, target_inertia_kgm2=0.3)
    injected = replace(base, injected_damping_nms_per_rad=0.8, velocity_filter_hz=40.0)
    dz = _rendered_impedance(injected, f) - _rendered_impedance(base, f)
    np.testing.assert_allclose(dz.imag / (2 * np.pi * f), 0.8, rtol=0.05)


def test_friction_compensation_is_a_bounded_odd_monotone_smooth_sign() -> None:
    v = np.linspace(-20.0, 20.0, 4001)
    t = np.array([friction_compensation_torque_nm(x, 0.25, 0.5) for x in v])
    assert np.all(np.abs(t) < 0.25) and np.all(np.diff(t) > 0)
    np.testing.assert_allclose(t, -t[::-1])
    assert friction_compensation_torque_nm(0.0, 0.25, 0.5) == 0.0
    assert friction_compensation_torque_nm(1e-6, 0.25, 0.5) / 1e-6 == pytest.approx(0.25 / 0.5, rel=1e-5)  # slope f_c/ω_s
    assert friction_compensation_torque_nm(1e6, 0.25, 0.5) == pytest.approx(0.25, rel=1e-5)


def test_the_tick_adds_the_friction_compensation_of_its_own_velocity_estimate() -> None:
    """With f_c the command differs from the same law without it by exactly T_fc(ω̂_H), ω̂_H the
    velocity block's output; ω̂_H tracks the true rate of a smooth motion."""
    plain = AssistController(replace(PAPER, target_inertia_kgm2=0.3))
    comp = AssistController(replace(PAPER, target_inertia_kgm2=0.3, friction_compensation_nm=0.2, friction_velocity_rad_s=0.3))
    for k in range(3000):
        theta = 0.4 * math.sin(2 * math.pi * 0.5 * k * 1e-3)
        plain.compute(theta)
        comp.compute(theta)
        plain.commit(0.0)
        comp.commit(0.0)
    theta = 0.4 * math.sin(2 * math.pi * 0.5 * 3.0)  # the block's output this tick, state untouched
    omega_hat = comp.blocks["velocity_theta"].output(theta)
    a, b = plain.compute(theta), comp.compute(theta)
    assert b.motor_torque_cmd_nm - a.motor_torque_cmd_nm == pytest.approx(friction_compensation_torque_nm(omega_hat, 0.2, 0.3), rel=1e-9)
    assert omega_hat == pytest.approx(0.4 * 2 * math.pi * 0.5 * math.cos(2 * math.pi * 0.5 * 3.0), abs=0.02)


def test_the_linear_analysis_sees_the_friction_compensation_at_its_steepest_slope() -> None:
    """controller_state_space puts f_c/ω_s on ω̂_H: for a motion far slower than ω_s the
    nonlinear tick and the linear matrices agree."""
    config = replace(PAPER, target_inertia_kgm2=0.3, friction_compensation_nm=0.2, friction_velocity_rad_s=2.0)
    A, B, C, D = controller_state_space(config, discrete=True)
    A0, B0, C0, D0 = controller_state_space(replace(config, friction_compensation_nm=0.0), discrete=True)
    controller = AssistController(config)
    x = np.zeros(A.shape[0])
    worst = worst_without_slope = 0.0
    v_max = 1e-3 * 2 * math.pi  # |ω̂_H| of the motion below ≪ ω_s
    for k in range(2000):
        theta = 1e-3 * math.sin(2 * math.pi * 1.0 * k * 1e-3)
        u = np.array([theta, 0.0, 0.0])
        got = controller.compute(theta).motor_torque_cmd_nm
        controller.commit(0.0)
        worst = max(worst, abs(got - float(C[0] @ x + D[0] @ u)))
        worst_without_slope = max(worst_without_slope, abs(got - float(C0[0] @ x + D0[0] @ u)))
        x = A @ x + B @ u
    # the rational law departs from its slope by f_c·v²/ω_s² at most
    assert worst < 1.5 * 0.2 * v_max**2 / 2.0**2
    assert worst_without_slope > 0.5 * 0.2 * v_max / 2.0


def test_a_target_change_is_bumpless_at_rest_and_weights_need_no_retune() -> None:
    controller = AssistController(PAPER)
    controller.settle(0.3)
    for _ in range(500):
        controller.compute(0.3)
        controller.commit(0.0)
    controller.reconfigure(replace(PAPER, target_inertia_kgm2=0.4, target_damping_nms_per_rad=0.5, q_lead=1.0))
    controller.reconfigure(replace(PAPER, target_inertia_kgm2=0.4, target_damping_nms_per_rad=0.5, q_lead=1.0,
                                   injected_damping_nms_per_rad=1.0, friction_compensation_nm=0.1))
    for _ in range(200):
        out = controller.compute(0.3)
        assert abs(out.motor_torque_cmd_nm) < 1e-9
        controller.commit(0.0)


@pytest.mark.parametrize(
    "kwargs",
    [{"target_inertia_kgm2": 0.0}, {"target_inertia_kgm2": 12.0}, {"target_damping_nms_per_rad": -0.1},
     {"q_lead": -0.1}, {"q_lead": 3.0}, {"injected_damping_nms_per_rad": math.nan}, {"velocity_filter_hz": 0.5},
     {"velocity_filter_hz": 480.0}, {"friction_compensation_nm": 2.0}, {"friction_velocity_rad_s": 0.0}],
)
def test_new_fields_out_of_range_are_rejected(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        AssistConfig(**kwargs)


def test_frequency_response_returns_the_target_beside_the_closed_loop() -> None:
    config = AssistConfig(target_inertia_kgm2=0.4, target_damping_nms_per_rad=0.2)
    f = np.logspace(-1, 1, 9)
    r = frequency_response(config, f)
    want = g_target(2j * np.pi * f, config)
    np.testing.assert_allclose(r["target"]["mag_db"], 20 * np.log10(np.abs(want)), rtol=1e-12)
    assert set(r) >= {"ideal", "target", "with_mass", "closed_loop", "closed_loop_discrete"}
    paper = frequency_response(PAPER, f)
    np.testing.assert_allclose(paper["target"]["mag_db"], paper["ideal"]["mag_db"], rtol=1e-12)


def test_the_paper_dob_misses_its_target_by_what_the_issue_measured() -> None:
    """Independent reference: the issue's numbers from eq (8) at ω_c 8 Hz, the gain against G_R:
    −4.6 dB at 0.1 Hz, −15 dB at 0.5 Hz, −21 dB at 1 Hz."""
    f = np.array([0.1, 0.5, 1.0])
    gain_db = 20 * np.log10(np.abs(continuous_closed_loop_response(PAPER, f) / g_target(2j * np.pi * f, PAPER)))
    np.testing.assert_allclose(gain_db, [-4.6, -15.0, -21.0], atol=0.6)
    assert not target_match(PAPER).within()


def test_the_default_tuning_delivers_its_own_target_from_005_to_2_hz() -> None:
    """Within 1 dB and 10° in the continuous design and in the discrete loop as run; the felt
    inertia at 0.5 Hz is the target's (the loaded handlebar with the motor: no assist)."""
    match = target_match(AssistConfig(), felt_at_hz=(0.5,))
    assert match.within(1.0, 10.0), match
    assert match.felt_inertia_kgm2[0.5] == pytest.approx(DEFAULT_TARGET_INERTIA_KGM2, rel=0.05)
    assert DEFAULT_TARGET_DAMPING_NMS_PER_RAD > 0.3  # the loaded handlebar's damping, not C_R
    assert 30 * TABLE_I_IDEAL.inertia_kgm2 < DEFAULT_TARGET_INERTIA_KGM2


def test_felt_inertia_of_a_pure_mass_damper_is_its_mass_at_every_frequency() -> None:
    f = np.logspace(-2, 1, 7)
    s = 2j * np.pi * f
    np.testing.assert_allclose(felt_inertia_kgm2(1.0 / (0.37 * s**2 + 0.2 * s), f), 0.37, rtol=1e-12)


def test_only_the_dob_uses_the_added_terms() -> None:
    """Damping injection and friction compensation belong to the DOB: the proportional laws stay
    K_p·T_H and K_p·T̂_H exactly."""
    extras = dict(injected_damping_nms_per_rad=2.0, friction_compensation_nm=0.5)
    for mode in (AssistMode.PROPORTIONAL, AssistMode.PROPORTIONAL_ESTIMATED, AssistMode.OFF):
        plain = AssistController(AssistConfig(mode=mode))
        extra = AssistController(AssistConfig(mode=mode, **extras))
        for k in range(300):
            theta = 0.3 * math.sin(k * 0.02)
            a, b = plain.compute(theta, 1.0), extra.compute(theta, 1.0)
            assert a.motor_torque_cmd_nm == b.motor_torque_cmd_nm
            plain.commit(0.0)
            extra.commit(0.0)
    d_plain = discrete_closed_loop_response(replace(PAPER, target_inertia_kgm2=0.3), np.array([0.5]))
    d_extra = discrete_closed_loop_response(replace(PAPER, target_inertia_kgm2=0.3, **extras), np.array([0.5]))
    assert abs(d_extra[0] - d_plain[0]) > 0.01 * abs(d_plain[0])
