"""Scaled sections: conditioning over 0.5–200 Hz, discrete ≈ continuous below Nyquist/10, stepping
consistent with the matrices used for analysis, bumpless retune."""

import math

import numpy as np
import pytest
from scipy.signal import tf2ss

from controller.assist import AssistConfig, AssistController, block_specs
from controller.qfilter import QFilter
from controller.sections import SectionCascade, SectionSpec

CUTOFFS_HZ = [0.5, 2.0, 8.0, 25.0, 100.0, 200.0]
SAMPLE_HZ = [1000.0, 2000.0]


def _ss_response(A, B, C, D, points):
    eye = np.eye(A.shape[0])
    return np.array([(C @ np.linalg.solve(p * eye - A, B) + D)[0, 0] for p in points])


@pytest.mark.parametrize("fs", SAMPLE_HZ)
@pytest.mark.parametrize("fc", CUTOFFS_HZ)
@pytest.mark.parametrize("method", ["bilinear", "zoh"])
def test_discrete_blocks_match_continuous_below_nyquist_over_10(fc: float, fs: float, method: str) -> None:
    config = AssistConfig(omega_c_hz=fc, sample_hz=fs, discretization=method)
    controller = AssistController(config)
    f = np.logspace(-2, math.log10(fs / 20.0), 80)  # up to Nyquist/10
    for name, block in controller.blocks.items():
        if method == "zoh" and not block.sections[0].spec.strictly_proper:
            # ZOH assumes the input is held between samples; for a differentiating (biproper)
            # filter of a sampled angle that assumption fails badly, which is why "bilinear"
            # is the default (and the analysis shows "zoh" destabilising the slow mode).
            continue
        continuous = block.continuous_response(2j * np.pi * f)
        if block.sections[0].method == "zoh":
            # Hold-then-filter: the continuous equivalent of a ZOH-fed block includes the hold.
            jwt = 2j * np.pi * f / fs
            continuous = continuous * (1.0 - np.exp(-jwt)) / jwt
        discrete = _ss_response(*block.discrete_ss(), np.exp(2j * np.pi * f / fs))
        # Relative to the block's own peak, so the deep stop band does not dominate.
        err = np.abs(discrete - continuous) / np.max(np.abs(continuous))
        # Tustin warps frequency by (πfT)²/3 (≈0.8 % at Nyquist/10); ZOH on a section fed by a
        # sampled (not held) signal adds a half-sample delay, a phase of up to π/20 there.
        tol_band, tol_low = (0.05, 0.01) if method == "bilinear" else (0.17, 0.06)
        assert np.max(err) < tol_band, (name, float(np.max(err)))
        low = f < fs / 100.0  # Nyquist/50
        assert np.max(err[low]) < tol_low, (name, float(np.max(err[low])))


@pytest.mark.parametrize("fc", CUTOFFS_HZ)
def test_discrete_poles_are_exact_images_of_the_analytic_poles(fc: float) -> None:
    """The realisation keeps the poles to near machine precision at every ω_c (conditioning)."""
    q = QFilter(fc)
    w = q.omega_c_rad_s
    analytic = []
    for a in q.damping:
        analytic += list(np.roots([1.0 / w**2, a / w, 1.0]))
    dt = 1e-3
    cascade = SectionCascade(q.sections(), dt, method="zoh")
    A, _, _, _ = cascade.discrete_ss()
    got = np.sort_complex(np.linalg.eigvals(A))
    want = np.sort_complex(np.exp(np.array(analytic) * dt))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # And the state matrix stays well scaled: every entry of the continuous A is O(ω).
    Ac, Bc, _, _ = cascade.continuous_ss()
    assert np.max(np.abs(Ac)) / w < 10 and np.max(np.abs(Bc)) / w < 10


@pytest.mark.parametrize("fc", CUTOFFS_HZ)
def test_section_realisation_condition_number_is_independent_of_cutoff(fc: float) -> None:
    """Why the sections exist: `tf2ss` of the expanded Q(s) has cond(A) ≈ 2.5e12 at 200 Hz
    (scipy itself warns rcond ≈ 3e-18 when discretising it); the sections stay O(1)."""
    q = QFilter(fc)
    w = q.omega_c_rad_s
    a1, a2 = q.damping
    den = np.polymul([1 / w**2, a1 / w, 1.0], [1 / w**2, a2 / w, 1.0])
    naive_A = tf2ss([1.0], den)[0]
    ours_A = SectionCascade(q.sections(), 1e-3).continuous_ss()[0]
    assert np.linalg.cond(ours_A) < 20.0
    if fc >= 100.0:
        assert np.linalg.cond(naive_A) > 1e9


@pytest.mark.parametrize("method", ["bilinear", "zoh"])
def test_float_stepping_equals_the_analysis_matrices(method: str) -> None:
    config = AssistConfig(omega_c_hz=25.0, discretization=method)
    rng = np.random.default_rng(1)
    u = rng.standard_normal(400)
    for name, specs in block_specs(config).items():
        cascade = SectionCascade(specs, config.dt_s, method=method, first_method="zoh" if "torque" in name else None)
        A, B, C, D = cascade.discrete_ss()
        x = np.zeros(A.shape[0])
        for uk in u:
            want = (C @ x + D[:, 0] * uk)[0]
            got = cascade.step(float(uk))
            assert got == pytest.approx(want, rel=1e-9, abs=1e-9 * (1 + abs(want)))
            x = A @ x + B[:, 0] * uk


def test_torque_fed_blocks_have_no_feedthrough() -> None:
    controller = AssistController(AssistConfig(omega_c_hz=200.0))
    assert not controller.blocks["q_torque"].has_feedthrough
    assert not controller.blocks["q_motor_torque"].has_feedthrough
    assert controller.blocks["q_ph_theta"].has_feedthrough


@pytest.mark.parametrize("method", ["bilinear", "zoh"])
def test_retune_at_rest_keeps_output(method: str) -> None:
    old, new = QFilter(5.0).sections(gain=2.0), QFilter(40.0).sections(gain=2.0)
    cascade = SectionCascade(old, 1e-3, method=method)
    cascade.steady_state(0.7)
    before = cascade.output(0.7)
    assert before == pytest.approx(1.4, rel=1e-12)
    cascade.retune(new)
    assert cascade.output(0.7) == pytest.approx(before, rel=1e-12)
    for _ in range(100):
        y = cascade.step(0.7)
    assert y == pytest.approx(1.4, rel=1e-9)


def test_section_rejects_unstable_or_bad_coefficients() -> None:
    with pytest.raises(ValueError):
        SectionSpec(10.0, -0.1)
    with pytest.raises(ValueError):
        SectionSpec(math.nan, 1.0)
