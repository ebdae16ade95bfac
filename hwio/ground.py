"""The ground reaction torque T_ℓ on the steering axis (eq (2)'s disturbance).

At walking speed or standstill — the paper's Section VI experiment — the dominant ground
torque is **tyre scrub**: the contact patch does not roll, so turning the handlebar twists
the tyre until the patch slides. We model the patch as one elasto-plastic bristle:

    twist δ follows the handlebar, δ̇ = ω_H, while |k_t·δ| < T_scrub;
    once the patch slides, |k_t·δ| stays at T_scrub (the excess motion is slip);
    T_scrub = r_scrub · N_f / (1 + v / v_ref)

k_t is the tyre's torsional stiffness before sliding (N·m/rad), r_scrub the effective
friction lever of the patch (for a circular patch of radius a and friction μ,
r_scrub = 2/3·μ·a, in m), N_f the front-wheel normal force (N). Rolling makes the patch
roll instead of twist: scrub fades with speed v over v_ref.

A **lean torque** adds to it when the bike is held leaning by φ (rad, left positive): the
front-wheel load acting at the trail and the front-seat load ahead of the steering axis
both steer into the lean, T_lean = (N_f·trail + m_load·g·e_load)·sin φ. In eq (2) T_ℓ is
subtracted, so T_ℓ = k_t·δ − T_lean.

`load_on_tyre_fraction` says how much of the front-seat weight the calibration puts on the
contact patch (it raises N_f, hence scrub). The DOB cannot remove T_ℓ — it is part of
what the rider would feel on an unloaded bike too — so this choice decides whether
condition 3 of the paper can come back to condition 1 (see docs/hwio.md).

**Roll** (for the IMU, and for T_lean): the rider keeps the bike balanced, so the lean
follows the steady-turn balance lean of the current steer angle through a first-order lag
τ (the rider's balancing response), around the static lean:

    φ_bal = atan(v²·δ / (g·b)),  δ = θ_H·cos λ      (steer angle at the ground)
    τ·φ̇ = φ_static + φ_bal − φ

with wheelbase b and steering-axis tilt λ. At standstill φ = φ_static; in a slalom at
walking speed (1.5 m/s, ±20° of handlebar) it gives a few degrees of roll. This is a
kinematic balance model, not the unstable inverted-pendulum roll of a real bicycle.

Omitted (documented, not modelled): wheel flop, gyroscopic and self-aligning torques at
speed, and the capsize/weave dynamics of the roll.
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
        scrub_speed_ref_m_s: v_ref at which the scrub torque has halved, m/s.
        speed_m_s: forward speed v, m/s (0 = standstill, the paper's experiment).
        trail_m: mechanical trail, m.
        static_roll_rad: lean φ the bike is held at, rad (left positive).
        load_on_tyre_fraction: share of the front-seat weight on the front contact patch, 0…1.
        load_lever_m: distance of the front-seat load ahead of the steering axis, m.
        wheelbase_m: b, m.
        steering_axis_tilt_deg: λ, the steering axis from vertical, degrees.
        roll_time_constant_s: τ of the rider's balancing, s.
    """

    front_normal_force_n: float = 300.0
    scrub_lever_m: float = 0.0105
    tyre_torsional_stiffness_nm_per_rad: float = 40.0
    scrub_speed_ref_m_s: float = 0.5
    speed_m_s: float = 0.0
    trail_m: float = 0.06
    static_roll_rad: float = 0.0
    load_on_tyre_fraction: float = 0.0
    load_lever_m: float = LOAD_RADIUS_M
    wheelbase_m: float = 1.1
    steering_axis_tilt_deg: float = 20.0
    roll_time_constant_s: float = 0.3

    def __post_init__(self) -> None:
        checks = {
            "front_normal_force_n": (0.0, 5000.0),
            "scrub_lever_m": (0.0, 0.1),
            "tyre_torsional_stiffness_nm_per_rad": (1e-3, 1e4),
            "scrub_speed_ref_m_s": (1e-3, 100.0),
            "speed_m_s": (0.0, 15.0),
            "trail_m": (-0.2, 0.3),
            "static_roll_rad": (-0.5, 0.5),
            "load_on_tyre_fraction": (0.0, 1.0),
            "load_lever_m": (0.0, 1.0),
            "wheelbase_m": (0.3, 3.0),
            "steering_axis_tilt_deg": (0.0, 45.0),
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
        """T_scrub: the torque at which the contact patch slides, N·m."""
        return self.scrub_lever_m * self.normal_force_n(load_mass_kg) / (1.0 + self.speed_m_s / self.scrub_speed_ref_m_s)

    def lean_torque_nm(self, load_mass_kg: float, roll_rad: float) -> float:
        """T_lean at lean φ = roll_rad: gravity steering the bar into the lean, N·m (CCW positive)."""
        lever = self.normal_force_n(load_mass_kg) * self.trail_m + load_mass_kg * GRAVITY_M_S2 * self.load_lever_m
        return lever * math.sin(roll_rad)


class TyreScrub:
    """The elasto-plastic contact patch: one state, the tyre twist δ (rad).

    `hwio.sim.SimBike._advance` integrates δ (it follows ω_H, held at ±max_twist_rad, where the
    patch slides); this holds the state and its limits.
    """

    def __init__(self, stiffness_nm_per_rad: float, limit_nm: float) -> None:
        self.twist_rad = 0.0
        self.set_limits(stiffness_nm_per_rad, limit_nm)

    def set_limits(self, stiffness_nm_per_rad: float, limit_nm: float) -> None:
        """Retune k_t (N·m/rad) and T_scrub (N·m); an over-twisted patch slips back to the limit."""
        self.stiffness = stiffness_nm_per_rad
        self.max_twist_rad = limit_nm / stiffness_nm_per_rad
        self.twist_rad = min(max(self.twist_rad, -self.max_twist_rad), self.max_twist_rad)

    @property
    def torque_nm(self) -> float:
        return self.stiffness * self.twist_rad
