"""The linear two-mass motor–spring–handlebar model, eqs (1)–(2) with the corrected sign.

    J_M·θ̈_M = T_M − k(θ_M − θ_H) − C_M·θ̇_M                 (1)
    J_H·θ̈_H = T_H′ + k(θ_M − θ_H) − C_H·θ̇_H,  T_H′ = T_H − T_ℓ   (2, MODEL_NOTES 1)

With P_H = J_H s² + C_H s + k, P_M = J_M s² + C_M s + k and Δ = P_H·P_M − k²:

    G_H(s) = θ_H/T_H′ = P_M/Δ,   G_M(s) = θ_H/T_M = k/Δ,   G_R(s) = 1/(J_R s² + C_R s).

Δ = s·(…) : the handlebar has no centring stiffness, so every G has a pole at s = 0.
Responses are evaluated from these factors directly, never from expanded polynomials.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from controller.params import AxisParams, PlantParams
from controller.sections import Matrix, SectionSpec

Complex = NDArray[np.complex128]


def handlebar_poly(s: Complex, bar: AxisParams, k: float) -> Complex:
    """P(s) = J s² + C s + k of one side, N·m/rad."""
    return bar.inertia_kgm2 * s**2 + bar.viscous_nms_per_rad * s + k


def motor_poly(s: Complex, params: PlantParams) -> Complex:
    m = params.motor
    return m.inertia_kgm2 * s**2 + m.viscous_nms_per_rad * s + params.spring_stiffness_nm_per_rad


def delta(s: Complex, params: PlantParams) -> Complex:
    k = params.spring_stiffness_nm_per_rad
    return handlebar_poly(s, params.loaded, k) * motor_poly(s, params) - k**2


def g_h(s: Complex, params: PlantParams) -> Complex:
    """G_H(s) = θ_H/T_H′ of the loaded handlebar, rad/(N·m)."""
    return motor_poly(s, params) / delta(s, params)


def g_m(s: Complex, params: PlantParams) -> Complex:
    """G_M(s) = θ_H/T_M, rad/(N·m)."""
    return params.spring_stiffness_nm_per_rad / delta(s, params)


def g_r(s: Complex, params: PlantParams) -> Complex:
    """G_R(s) = 1/(J_R s² + C_R s): the ideal (no-toddler) handlebar, rad/(N·m)."""
    bar = params.ideal
    return 1.0 / (bar.inertia_kgm2 * s**2 + bar.viscous_nms_per_rad * s)


def closed_loop_eq8(s: Complex, params: PlantParams, q: Complex) -> Complex:
    """Eq (8): θ_H/T_H′ = (G_H − Q·G_H + Q·G_M) / (1 − Q + Q·G_M·G_R⁻¹), with Q = Q(s) given."""
    gh, gm, gr = g_h(s, params), g_m(s, params), g_r(s, params)
    return (gh - q * gh + q * gm) / (1.0 - q + q * gm / gr)


def motor_section(params: PlantParams, gain: float = 1.0) -> SectionSpec:
    """k/P_M(s) (times `gain`) as one scaled section: the motor on its spring, handlebar held."""
    k = params.spring_stiffness_nm_per_rad
    w = params.motor_natural_freq_rad_s
    return SectionSpec(w, params.motor.viscous_nms_per_rad * w / k, b0=gain)


def plant_state_space(params: PlantParams) -> tuple[Matrix, Matrix, Matrix, Matrix]:
    """Continuous (A, B, C, D) of eqs (1)–(2).

    States [θ_M, θ̇_M, θ_H, θ̇_H] (rad, rad/s); inputs [T_M, T_H′] (N·m); outputs
    [θ_H, θ_M] (rad).
    """
    k = params.spring_stiffness_nm_per_rad
    jm, cm = params.motor.inertia_kgm2, params.motor.viscous_nms_per_rad
    jh, ch = params.loaded.inertia_kgm2, params.loaded.viscous_nms_per_rad
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k / jm, -cm / jm, k / jm, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [k / jh, 0.0, -k / jh, -ch / jh],
        ]
    )
    B = np.array([[0.0, 0.0], [1.0 / jm, 0.0], [0.0, 0.0], [0.0, 1.0 / jh]])
    C = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    D = np.zeros((2, 2))
    return A, B, C, D


def ideal_state_space(params: PlantParams) -> tuple[Matrix, Matrix, Matrix, Matrix]:
    """Continuous (A, B, C, D) of G_R: states [θ_H, θ̇_H], input T_H′, output θ_H."""
    jr, cr = params.ideal.inertia_kgm2, params.ideal.viscous_nms_per_rad
    A = np.array([[0.0, 1.0], [0.0, -cr / jr]])
    B = np.array([[0.0], [1.0 / jr]])
    return A, B, np.array([[1.0, 0.0]]), np.zeros((1, 1))


def zoh(A: Matrix, B: Matrix, dt_s: float) -> tuple[Matrix, Matrix]:
    """Exact discretisation of ẋ = A·x + B·u for inputs held over each period dt_s (s)."""
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * dt_s)
    return E[:n, :n], E[:n, n:]
