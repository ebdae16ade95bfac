"""Physical parameters of the power-steering rig (the paper's Table I) and the springs.

Every value is referred to the handlebar axis (MODEL_NOTES 5): inertias in kg·m²,
viscous coefficients in N·m·s/rad, Coulomb friction torques in N·m, stiffness in N·m/rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum


def _require_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")


def _require_non_negative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be a finite non-negative number, got {value!r}")


class SpringType(str, Enum):
    """The two interchangeable spring sets of the modified spring mechanism (Section II-D)."""

    A = "A"
    B = "B"


SPRING_STIFFNESS_NM_PER_RAD: dict[SpringType, float] = {
    SpringType.A: 16.0711,
    SpringType.B: 33.6805,
}
"""Identified stiffness of the whole spring mechanism, N·m/rad (Table I's k is spring B)."""

TABLE_I_LOAD_MASS_KG = 10.0
"""Front-seat mass the paper's J_H, C_H, f_H were identified with, kg."""


@dataclass(frozen=True)
class AxisParams:
    """One axis on either side of the spring: the handlebar (with whatever sits on the front seat) or
    the motor (rotor, gear and spring holder), referred to the handlebar axis.

    Both sides are the same three numbers under the same rules, so they are one class; which side
    an instance is says where it is held (`PlantParams.loaded`, `.ideal`, `.motor`; the TABLE_I_*
    values below).

    Attributes:
        inertia_kgm2: moment of inertia about the steering axis (J_H, J_R, J_M), kg·m².
        viscous_nms_per_rad: viscous friction coefficient (C_H, C_R, C_M), N·m·s/rad.
        coulomb_nm: dry (Coulomb) friction torque (f_H, f_R, f_M), N·m (used by the simulated bike only).
    """

    inertia_kgm2: float
    viscous_nms_per_rad: float
    coulomb_nm: float

    def __post_init__(self) -> None:
        _require_positive("inertia_kgm2", self.inertia_kgm2)
        _require_non_negative("viscous_nms_per_rad", self.viscous_nms_per_rad)
        _require_non_negative("coulomb_nm", self.coulomb_nm)


TABLE_I_LOADED = AxisParams(inertia_kgm2=0.783815, viscous_nms_per_rad=0.340948, coulomb_nm=0.269411)
"""J_H, C_H, f_H: the handlebar with the 10 kg load on the front seat."""

TABLE_I_IDEAL = AxisParams(inertia_kgm2=0.022394, viscous_nms_per_rad=0.006992, coulomb_nm=0.009039)
"""J_R, C_R, f_R: the handlebar without the load, the dynamics the assist must recover."""

TABLE_I_MOTOR = AxisParams(inertia_kgm2=0.002975, viscous_nms_per_rad=0.002530, coulomb_nm=0.095591)
"""J_M, C_M, f_M of Table I."""


@dataclass(frozen=True)
class PlantParams:
    """Everything the linear design and the simulated bike need.

    Attributes:
        loaded: the handlebar as it is (with the toddler), used by G_H and the estimator.
        ideal: the handlebar the rider should feel (no toddler), used by G_R.
        motor: the motor side of the spring.
        spring_stiffness_nm_per_rad: k, N·m/rad.
    """

    loaded: AxisParams
    ideal: AxisParams
    motor: AxisParams
    spring_stiffness_nm_per_rad: float

    def __post_init__(self) -> None:
        _require_positive("spring_stiffness_nm_per_rad", self.spring_stiffness_nm_per_rad)

    def with_spring(self, spring: SpringType | str) -> PlantParams:
        """The same rig with the other spring set fitted."""
        return replace(self, spring_stiffness_nm_per_rad=SPRING_STIFFNESS_NM_PER_RAD[SpringType(spring)])

    def with_stiffness(self, stiffness_nm_per_rad: float) -> PlantParams:
        """The same rig with a custom spring, k in N·m/rad."""
        return replace(self, spring_stiffness_nm_per_rad=stiffness_nm_per_rad)

    def with_load_mass(self, mass_kg: float) -> PlantParams:
        """The same rig with another front-seat mass as the `loaded` handlebar (see `handlebar_for_mass`)."""
        return replace(self, loaded=handlebar_for_mass(mass_kg, self.ideal, TABLE_I_LOADED))

    @property
    def motor_natural_freq_rad_s(self) -> float:
        """sqrt(k/J_M): the motor-on-spring resonance with the handlebar held, rad/s."""
        return math.sqrt(self.spring_stiffness_nm_per_rad / self.motor.inertia_kgm2)


def default_params(spring: SpringType | str = SpringType.B) -> PlantParams:
    """Table I with the chosen spring (Table I itself uses spring B)."""
    return PlantParams(
        loaded=TABLE_I_LOADED,
        ideal=TABLE_I_IDEAL,
        motor=TABLE_I_MOTOR,
        spring_stiffness_nm_per_rad=SPRING_STIFFNESS_NM_PER_RAD[SpringType(spring)],
    )


LOAD_RADIUS_M = math.sqrt((TABLE_I_LOADED.inertia_kgm2 - TABLE_I_IDEAL.inertia_kgm2) / TABLE_I_LOAD_MASS_KG)
"""Distance of the front-seat load from the steering axis, m (≈ 0.276 m).

Not given by the paper: it is the radius at which a point mass of 10 kg adds exactly
J_H − J_R to the handlebar inertia, so that 0 kg and 10 kg reproduce Table I."""


def handlebar_for_mass(
    mass_kg: float,
    ideal: AxisParams = TABLE_I_IDEAL,
    loaded_10kg: AxisParams = TABLE_I_LOADED,
) -> AxisParams:
    """Handlebar parameters for a front-seat load of `mass_kg` (0 … 40 kg).

    The inertia is the empty handlebar plus a point mass at `LOAD_RADIUS_M`
    (J = J_R + m·r²), exact at 0 kg and 10 kg. The viscous and Coulomb terms grow
    linearly with the mass between the same two identified points (the load presses
    the steering bearing, so both scale with the weight it carries).
    """
    if not math.isfinite(mass_kg) or mass_kg < 0.0 or mass_kg > 40.0:
        raise ValueError(f"front-seat mass must be within 0…40 kg, got {mass_kg!r}")
    fraction = mass_kg / TABLE_I_LOAD_MASS_KG
    return AxisParams(
        inertia_kgm2=ideal.inertia_kgm2 + mass_kg * LOAD_RADIUS_M**2,
        viscous_nms_per_rad=ideal.viscous_nms_per_rad
        + fraction * (loaded_10kg.viscous_nms_per_rad - ideal.viscous_nms_per_rad),
        coulomb_nm=ideal.coulomb_nm + fraction * (loaded_10kg.coulomb_nm - ideal.coulomb_nm),
    )
