"""The ground reaction torque T_ℓ on the steering axis (eq (2)'s disturbance).

At walking speed or standstill — the paper's Section VI experiment — the dominant ground
torque is **tyre scrub**: the contact patch does not roll, so turning the handlebar twists
the tyre until the patch slides. We model the patch as one elasto-plastic bristle:

    twist δ follows the handlebar, δ̇ = ω_H, while |k_t·δ| < T_scrub;
    once the patch slides, |k_t·δ| stays at T_scrub (the excess motion is slip);
    T_scrub = r_scrub · N_f

k_t is the tyre's torsional stiffness before sliding (N·m/rad), r_scrub the effective
friction lever of the patch (for a circular patch of radius a and friction μ,
r_scrub = 2/3·μ·a, in m), N_f the front-wheel normal force (N). This is the standing wheel
only: rolling makes the patch roll instead of twist, and in `hwio.sim` a moving bike
(`speed_m_s` > 0) is the rolling Whipple bike of `hwio.rolling`, which has no scrub and its own
geometry (wheelbase, trail, steering-axis tilt: `controller.bicycle.TODDLER_EBIKE_BASE`).

A **lean torque** adds to it when the bike is held leaning by φ (rad, left positive): the
front-wheel load acting at the trail and the front-seat load ahead of the steering axis
both steer into the lean, T_lean = (N_f·trail + m_load·g·e_load)·sin φ. In eq (2) T_ℓ is
subtracted, so T_ℓ = k_t·δ − T_lean.

`load_on_tyre_fraction` says how much of the front-seat weight the calibration puts on the
contact patch (it raises N_f, hence scrub). The DOB cannot remove T_ℓ — it is part of
what the rider would feel on an unloaded bike too — so this choice decides whether
condition 3 of the paper can come back to condition 1 (see docs/hwio.md).

**Roll** (for the IMU, and for T_lean) at standstill: the rider holds the bike at the static
lean φ_static; a displaced lean returns to it through the first-order lag τ of the rider's
balancing, τ·φ̇ = φ_static − φ. A moving bike (speed_m_s > 0) is not this model but the rolling
Whipple bike of `hwio.rolling` (`hwio.sim`), with its own roll dynamics and no tyre scrub.

Omitted (documented, not modelled): wheel flop and the self-aligning torque of the standing wheel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.params import LOAD_RADIUS_M

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class GroundParams:
    """Parameters of T_ℓ; see the module docstring for the model.

    Attributes:
        front_normal_force_n: N_f without the front-seat load, N.
        scrub_lever_m: r_scrub = 2/3·μ·a, m.
        tyre_torsional_stiffness_nm_per_rad: k_t, N·m/rad.
        speed_m_s: forward speed v, m/s (0 = standstill, the paper's experiment and this module's
            model; > 0 selects the rolling bike in `hwio.sim`).
        trail_m: mechanical trail of the standing bike's lean torque, m.
        static_roll_rad: lean φ the bike is held at, rad (left positive).
        load_on_tyre_fraction: share of the front-seat weight on the front contact patch, 0…1.
        load_lever_m: distance of the front-seat load ahead of the steering axis, m.
        roll_time_constant_s: τ of the rider's balancing, s.
    """

    front_normal_force_n: float = 300.0
    scrub_lever_m: float = 0.0105
    tyre_torsional_stiffness_nm_per_rad: float = 40.0
    speed_m_s: float = 0.0
    trail_m: float = 0.06
    static_roll_rad: float = 0.0
    load_on_tyre_fraction: float = 0.0
    load_lever_m: float = LOAD_RADIUS_M
    roll_time_constant_s: float = 0.3

    def __post_init__(self) -> None:
        checks = {
            "front_normal_force_n": (0.0, 5000.0),
            "scrub_lever_m": (0.0, 0.1),
            "tyre_torsional_stiffness_nm_per_rad": (1e-3, 1e4),
            "speed_m_s": (0.0, 15.0),
            "trail_m": (-0.2, 0.3),
            "static_roll_rad": (-0.5, 0.5),
            "load_on_tyre_fraction": (0.0, 1.0),
            "load_lever_m": (0.0, 1.0),
            "roll_time_constant_s": (0.01, 10.0),
        }
        for name, (low, high) in checks.items():
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high):
                raise ValueError(f"ground.{name} must be within {low}…{high}, got {value!r}")

    def normal_force_n(self, load_mass_kg: float) -> float:
        """N_f with the front-seat load, N."""
        return self.front_normal_force_n + self.load_on_tyre_fraction * load_mass_kg * GRAVITY_M_S2

    def scrub_limit_nm(self, load_mass_kg: float) -> float:
        """T_scrub: the torque at which the standing wheel's contact patch slides, N·m."""
        return self.scrub_lever_m * self.normal_force_n(load_mass_kg)

    def lean_torque_nm(self, load_mass_kg: float, roll_rad: float) -> float:
        """T_lean at lean φ = roll_rad: gravity steering the bar into the lean, N·m (CCW positive)."""
        lever = self.normal_force_n(load_mass_kg) * self.trail_m + load_mass_kg * GRAVITY_M_S2 * self.load_lever_m
        return lever * math.sin(roll_rad)
