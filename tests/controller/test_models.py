"""The two-mass model: corrected spring sign, transfer functions against the state space,
and the closed loop (8) tending to G_R as ω_c grows."""

import math

import numpy as np
import pytest

from controller.models import closed_loop_eq8, g_h, g_m, g_r, plant_state_space
from controller.params import (
    LOAD_RADIUS_M,
    TABLE_I_IDEAL,
    TABLE_I_LOADED,
    SpringType,
    default_params,
    handlebar_for_mass,
)
from controller.qfilter import QFilter

SPRINGS = [SpringType.A, SpringType.B]


def _ss_tf(A, B, C, s, inp):
    eye = np.eye(A.shape[0])
    return np.array([C[0] @ np.linalg.solve(p * eye - A, B[:, inp]) for p in s])


@pytest.mark.parametrize("spring", SPRINGS)
def test_transfer_functions_equal_the_state_space(spring: SpringType) -> None:
    params = default_params(spring)
    A, B, C, _ = plant_state_space(params)
    s = 2j * np.pi * np.logspace(-2, 2, 40)
    np.testing.assert_allclose(g_m(s, params), _ss_tf(A, B, C, s, 0), rtol=1e-9)
    np.testing.assert_allclose(g_h(s, params), _ss_tf(A, B, C, s, 1), rtol=1e-9)


@pytest.mark.parametrize("spring", SPRINGS)
def test_corrected_spring_sign_gives_a_stable_plant_with_the_two_mass_resonance(spring: SpringType) -> None:
    params = default_params(spring)
    A = plant_state_space(params)[0]
    eig = np.linalg.eigvals(A)
    assert np.max(eig.real) <= 1e-12  # the printed sign (−k on the handlebar) gives Re > 0
    k = params.spring_stiffness_nm_per_rad
    expected = math.sqrt(k * (1 / params.motor.inertia_kgm2 + 1 / params.loaded.inertia_kgm2))
    assert np.max(np.abs(eig.imag)) == pytest.approx(expected, rel=0.01)
    # Action and reaction: the spring's torques on the two bodies are equal and opposite, so
    # the stiffness matrix (inertia × position block of A) is symmetric. The printed sign of
    # eq (2) breaks that (it is not even unstable here, since J_H ≫ J_M, but not physical).
    inertia = np.diag([params.motor.inertia_kgm2, params.loaded.inertia_kgm2])
    stiffness = -inertia @ A[np.ix_([1, 3], [0, 2])]
    np.testing.assert_allclose(stiffness, stiffness.T, rtol=1e-12)
    np.testing.assert_allclose(stiffness, k * np.array([[1.0, -1.0], [-1.0, 1.0]]), rtol=1e-12)


def test_low_frequency_asymptotes() -> None:
    """Below the spring resonance both bodies move together: G_H ≈ G_M ≈ 1/((C_H+C_M)s)."""
    params = default_params()
    s = np.array([2j * np.pi * 1e-6])
    together = 1.0 / ((params.loaded.viscous_nms_per_rad + params.motor.viscous_nms_per_rad) * s)
    assert g_h(s, params)[0] == pytest.approx(together[0], rel=1e-3)
    assert g_m(s, params)[0] == pytest.approx(together[0], rel=1e-3)
    assert g_r(s, params)[0] == pytest.approx(1.0 / (params.ideal.viscous_nms_per_rad * s[0]), rel=1e-3)


@pytest.mark.parametrize("spring", SPRINGS)
def test_closed_loop_tends_to_ideal_as_cutoff_grows(spring: SpringType) -> None:
    params = default_params(spring)
    f = np.logspace(-2, -1, 20)  # 0.01–0.1 Hz: the band where Q ≈ 1 for every ω_c below
    s = 2j * np.pi * f
    errors = []
    for fc in [5.0, 25.0, 100.0, 200.0]:
        cl = closed_loop_eq8(s, params, QFilter(fc).response(s))
        errors.append(float(np.max(np.abs(cl / g_r(s, params) - 1.0))))
    assert all(later < earlier for earlier, later in zip(errors, errors[1:]))
    assert errors[-1] < 0.05


def test_eq8_matches_ideal_where_q_is_one() -> None:
    params = default_params()
    s = 2j * np.pi * np.logspace(-2, 1, 30)
    np.testing.assert_allclose(closed_loop_eq8(s, params, np.ones_like(s)), g_r(s, params), rtol=1e-10)


def test_mass_interpolation_hits_table_i_and_grows_as_a_point_mass() -> None:
    empty, ten = handlebar_for_mass(0.0), handlebar_for_mass(10.0)
    assert empty == TABLE_I_IDEAL
    assert ten.inertia_kgm2 == pytest.approx(TABLE_I_LOADED.inertia_kgm2, rel=1e-12)
    assert ten.viscous_nms_per_rad == pytest.approx(TABLE_I_LOADED.viscous_nms_per_rad, rel=1e-12)
    assert ten.coulomb_nm == pytest.approx(TABLE_I_LOADED.coulomb_nm, rel=1e-12)
    j5, j20 = handlebar_for_mass(5.0).inertia_kgm2, handlebar_for_mass(20.0).inertia_kgm2
    assert j5 - empty.inertia_kgm2 == pytest.approx(5.0 * LOAD_RADIUS_M**2)
    assert j20 - empty.inertia_kgm2 == pytest.approx(4 * (j5 - empty.inertia_kgm2))
    assert 0.2 < LOAD_RADIUS_M < 0.4  # a plausible seat position in front of the steering axis
    with pytest.raises(ValueError):
        handlebar_for_mass(-1.0)


def test_custom_parameter_sets_without_editing_code() -> None:
    params = default_params().with_stiffness(25.0).with_load_mass(15.0)
    assert params.spring_stiffness_nm_per_rad == 25.0
    assert params.loaded.inertia_kgm2 > TABLE_I_LOADED.inertia_kgm2
    assert default_params("A").spring_stiffness_nm_per_rad == 16.0711
    with pytest.raises(ValueError):
        default_params().with_stiffness(-3.0)
