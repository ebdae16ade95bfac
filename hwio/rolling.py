"""The rolling simulated bike: Whipple–Carvallo roll and steer with the paper's spring and motor.

Equations (`controller.bicycle`, module docstring), with what the linear analysis leaves out —
dry friction on the steering bearing and the motor, a varying forward speed, the ground track:

    M·q̈ = [T_φ, T_H + k·(θ_M − δ) − C_s·δ̇ − F_s] − v·C1·q̇ − (g·K0 + v²·K2)·q,   q = [φ, δ]
    J_M·θ̈_M = T_M − k·(θ_M − δ) − C_M·θ̇_M − F_M
    v̇ = (v_set − v)/τ_v                                  (the rider pedals, the drive holds the speed)
    ψ̇ = (v·δ + c·δ̇)·cos λ / w,   ẋ = v·cos ψ,   ẏ = v·sin ψ  (rear contact point; Meijaard et al. 2007, eq. for the yaw rate)

Signs as in the rest of the project: roll left, steer (θ_H) counter-clockwise seen from above,
heading ψ counter-clockwise, y to the left are positive. The handlebar is the front frame, θ_H = δ.
The matrices are evaluated at the current v (they are linear in v and v²); position and heading
are kinematic and nonlinear in ψ. The standstill tyre scrub of `hwio.ground` is not applied: on a
rolling wheel the knife-edge contact of the Whipple model is the ground's reaction (so v > 0:
`hwio.sim` runs this model when its speed_m_s > 0, the standstill rig otherwise).

Dry friction F_s, F_M (Karnopp, as on the standstill rig, `hwio.kernels.standstill_period`): inside
a velocity window an axis sticks while the friction needed to hold it stays below the static level;
else it slides against the Coulomb level; friction may stop an axis within a substep but never
reverse it. The motor, on its spring alone, takes the one-axis step `dry_friction_step`, which the
standstill rig's two axes take too. For the steer, which is inertially coupled to the roll through
M, "holding it" means δ̈ = 0: the roll then moves with φ̈ = F_φ/M_φφ, and the bearing must supply
M_δφ·φ̈ − F_δ.

**Kernel** (`controller.kernels`, compiled): `step(state, params, rider_torque_nm, motor_torque_nm,
roll_torque_nm, speed_set_m_s, period_s, substeps)` advances `state` in place; both arrays are
float64 numpy arrays laid out by the index constants below; the body uses only floats, indexing,
arithmetic and `math` functions — no objects, dicts, callbacks or allocation. Inputs are held over
the period (zero-order hold). Integration: `substeps` semi-implicit (symplectic) Euler steps, each
with h = period_s/substeps, so `substeps` calls of one substep of period_s/substeps give the same
bits as one call (`hwio.sim` steps it so, to evaluate its rider every substep).
"""

from __future__ import annotations

import math

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from controller.kernels import kernel
from controller.params import SpringType

if TYPE_CHECKING:  # controller.bicycle (scipy, bicycleparameters) is needed to build a bike, not to step one
    from controller.bicycle import BicycleParameterSet, Canonical, SteerDrive

# state layout
ROLL, STEER, MOTOR, ROLL_RATE, STEER_RATE, MOTOR_RATE, SPEED, X, Y, HEADING = range(10)
STATE_SIZE = 10
# parameter layout
(MINV00, MINV01, MINV10, MINV11, M00, M10, C100, C101, C110, C111, GK000, GK001, GK010, GK011,
 K200, K201, K210, K211, SPRING_K, MOTOR_J, MOTOR_C, MOTOR_F, STEER_C, STEER_F, STICTION_RATIO,
 WHEELBASE, TRAIL, COS_TILT, SPEED_TAU, STICK_WINDOW) = range(30)  # fmt: skip
PARAM_SIZE = 30
STICK_WINDOW_RAD_S = 1e-5
"""Karnopp's velocity window, rad/s (as `hwio.sim`)."""


@kernel("float64(float64, float64, float64, float64, float64, float64, float64)")
def dry_friction_step(rate: float, force: float, inertia: float, coulomb: float, static: float, h: float,
                      window: float) -> float:
    """One semi-implicit Euler substep h (s) of an axis's rate (rad/s) under Karnopp dry friction.

    `force` is the sum of every other torque on the axis, N·m; `inertia` kg·m²; `coulomb` and
    `static` the sliding and breakaway friction levels, N·m; `window` the velocity window, rad/s.
    Inside the window the axis sticks while |force| ≤ the static level (friction balances it
    exactly), else it accelerates against the Coulomb level in the direction of `force`; outside
    it slides against the Coulomb level, and friction may stop the axis but never reverse it.
    One function for the motor of both bikes and the standstill rig's handlebar, so the two
    physics kernels cannot drift apart.
    """
    if -window < rate < window:
        if -static <= force <= static:
            return 0.0
        return rate + h * (force - (coulomb if force > 0.0 else -coulomb)) / inertia
    new = rate + h * (force - (coulomb if rate > 0.0 else -coulomb)) / inertia
    return 0.0 if (new > 0.0) != (rate > 0.0) else new


def pack_params(can: Canonical, drive: SteerDrive | None, wheelbase_m: float, trail_m: float, tilt_rad: float,
                stiction_ratio: float = 1.0, dry_friction_scale: float = 1.0, speed_time_constant_s: float = 2.0,
                ) -> NDArray[np.float64]:
    """The kernel's parameter array. `drive` None = the bare Whipple bicycle (no spring, motor or
    bearing terms: the motor state then stays where it is)."""
    p = np.zeros(PARAM_SIZE)
    m_inv = np.linalg.inv(can.M)
    p[MINV00], p[MINV01], p[MINV10], p[MINV11] = m_inv.ravel()
    p[M00], p[M10] = can.M[0, 0], can.M[1, 0]
    p[C100], p[C101], p[C110], p[C111] = can.C1.ravel()
    p[GK000], p[GK001], p[GK010], p[GK011] = (can.g * can.K0).ravel()
    p[K200], p[K201], p[K210], p[K211] = can.K2.ravel()
    if drive is not None:
        p[SPRING_K] = drive.spring_stiffness_nm_per_rad
        p[MOTOR_J] = drive.motor.inertia_kgm2
        p[MOTOR_C] = drive.motor.viscous_nms_per_rad
        p[MOTOR_F] = drive.motor.coulomb_nm * dry_friction_scale
        p[STEER_C] = drive.steer_viscous_nms_per_rad
        p[STEER_F] = drive.steer_coulomb_nm * dry_friction_scale
    else:
        p[MOTOR_J] = 1.0  # placeholder inertia: with k = 0 nothing couples the motor state to the bike
    p[STICTION_RATIO] = stiction_ratio
    p[WHEELBASE], p[TRAIL], p[COS_TILT] = wheelbase_m, trail_m, math.cos(tilt_rad)
    p[SPEED_TAU] = speed_time_constant_s
    p[STICK_WINDOW] = STICK_WINDOW_RAD_S
    return p


@kernel("void(float64[::1], float64[::1], float64, float64, float64, float64, float64, int64)")
def step(state: NDArray[np.float64], params: NDArray[np.float64], rider_torque_nm: float, motor_torque_nm: float,
         roll_torque_nm: float, speed_set_m_s: float, period_s: float, substeps: int) -> None:
    """Advance `state` by one period (s) with the inputs held (N·m, m/s); see the module docstring."""
    h = period_s / substeps
    mi00, mi01, mi10, mi11 = params[MINV00], params[MINV01], params[MINV10], params[MINV11]
    m00, m10 = params[M00], params[M10]
    c00, c01, c10, c11 = params[C100], params[C101], params[C110], params[C111]
    g00, g01, g10, g11 = params[GK000], params[GK001], params[GK010], params[GK011]
    k00, k01, k10, k11 = params[K200], params[K201], params[K210], params[K211]
    k = params[SPRING_K]
    jm, cm, fm = params[MOTOR_J], params[MOTOR_C], params[MOTOR_F]
    cs, fs = params[STEER_C], params[STEER_F]
    fs_static, fm_static = fs * params[STICTION_RATIO], fm * params[STICTION_RATIO]
    wheelbase, trail, cos_tilt = params[WHEELBASE], params[TRAIL], params[COS_TILT]
    tau_v, window = params[SPEED_TAU], params[STICK_WINDOW]
    phi, delta, tm = state[ROLL], state[STEER], state[MOTOR]
    wphi, wdelta, wm = state[ROLL_RATE], state[STEER_RATE], state[MOTOR_RATE]
    v, x, y, psi = state[SPEED], state[X], state[Y], state[HEADING]
    for _ in range(substeps):
        vv = v * v
        spring = k * (tm - delta)
        # generalised forces without the bearing's dry friction
        f_phi = roll_torque_nm - v * (c00 * wphi + c01 * wdelta) - (g00 + vv * k00) * phi - (g01 + vv * k01) * delta
        f_delta = (rider_torque_nm + spring - cs * wdelta - v * (c10 * wphi + c11 * wdelta)
                   - (g10 + vv * k10) * phi - (g11 + vv * k11) * delta)
        # steering bearing, Karnopp (see the module docstring)
        if -window < wdelta < window:
            holding = f_delta - m10 * f_phi / m00  # friction torque needed to keep δ̈ = 0
            if -fs_static <= holding <= fs_static:
                friction = -holding
                stuck = True
            else:
                friction = -fs if holding > 0.0 else fs
                stuck = False
        else:
            friction = -fs if wdelta > 0.0 else fs
            stuck = False
        f_delta += friction
        if stuck:
            acc_phi, acc_delta = f_phi / m00, 0.0
        else:
            acc_phi = mi00 * f_phi + mi01 * f_delta
            acc_delta = mi10 * f_phi + mi11 * f_delta
        wphi += h * acc_phi
        new = 0.0 if stuck else wdelta + h * acc_delta
        if (new > 0.0) != (wdelta > 0.0) and not (-window < wdelta < window):
            new = 0.0  # friction stops the bar, never reverses it
        wdelta = new
        # motor on its spring, the same Karnopp law
        wm = dry_friction_step(wm, motor_torque_nm - spring - cm * wm, jm, fm, fm_static, h, window)
        phi += h * wphi
        delta += h * wdelta
        tm += h * wm
        psi += h * (v * delta + trail * wdelta) * cos_tilt / wheelbase
        x += h * v * math.cos(psi)
        y += h * v * math.sin(psi)
        v += h * (speed_set_m_s - v) / tau_v
    state[ROLL], state[STEER], state[MOTOR] = phi, delta, tm
    state[ROLL_RATE], state[STEER_RATE], state[MOTOR_RATE] = wphi, wdelta, wm
    state[SPEED], state[X], state[Y], state[HEADING] = v, x, y, psi


@kernel("float64(float64[::1], float64[::1])")
def front_contact_y(state: NDArray[np.float64], params: NDArray[np.float64]) -> float:
    """Lateral position of the front contact point, m, to first order in the angles:
    y_Q = y + w·sin ψ − c·δ·cos λ (the trail swings the patch opposite to the steer)."""
    return state[Y] + params[WHEELBASE] * math.sin(state[HEADING]) - params[TRAIL] * state[STEER] * params[COS_TILT]


@kernel("float64(float64[::1], float64[::1])")
def front_contact_x(state: NDArray[np.float64], params: NDArray[np.float64]) -> float:
    """Longitudinal position of the front contact point, m."""
    return state[X] + params[WHEELBASE] * math.cos(state[HEADING])


class RollingBike:
    """A thin driver around `step` for tests and the lead's integration: one controller period per `tick`.

    Args:
        pset: parameter set name or `BicycleParameterSet` (a set without a steering drive runs bare).
        front_load_kg: toddler mass on the front seat, kg.
        speed_m_s: initial and set forward speed, m/s (> 0).
        spring: "A" / "B".
        sample_hz: ticks per second.
        substeps: integration steps per tick (10: 0.1 ms at 1 kHz, as `hwio.sim`).
        stiction_ratio, dry_friction_scale: as `hwio.sim.SimConfig`.
        load_ahead_of_axis_m, load_height_m: the toddler's position (None = the Table I equivalent, the
            bicycle model's seated-toddler height).
    """

    def __init__(self, pset: str | BicycleParameterSet = "toddler_ebike", front_load_kg: float = 0.0, speed_m_s: float = 3.0,
                 spring: SpringType | str = SpringType.B, sample_hz: float = 1000.0, substeps: int = 10,
                 stiction_ratio: float = 1.0, dry_friction_scale: float = 1.0,
                 load_ahead_of_axis_m: float | None = None, load_height_m: float | None = None) -> None:
        from controller.bicycle import TODDLER_COM_HEIGHT_M, canonical, loaded_bicycle, parameter_set, steer_drive

        load_height_m = TODDLER_COM_HEIGHT_M if load_height_m is None else load_height_m

        if not (math.isfinite(speed_m_s) and 0.0 < speed_m_s <= 15.0):
            raise ValueError(f"speed_m_s must be within (0, 15] m/s, got {speed_m_s!r}")
        self.parameter_set = parameter_set(pset)  # a name, or a set already resolved
        self.bicycle = loaded_bicycle(self.parameter_set, front_load_kg, load_ahead_of_axis_m, load_height_m)
        self.canonical = canonical(self.bicycle)
        self.drive = steer_drive(front_load_kg, spring) if self.parameter_set.has_steer_drive else None
        self.params = pack_params(self.canonical, self.drive, self.bicycle.w, self.bicycle.c, self.bicycle.lam,
                                  stiction_ratio, dry_friction_scale)
        self.state = np.zeros(STATE_SIZE)
        self.state[SPEED] = speed_m_s
        self.speed_set_m_s = speed_m_s
        self.period_s = 1.0 / sample_hz
        self.substeps = substeps
        self.t_s = 0.0
        self._ticks = 0

    def tick(self, rider_torque_nm: float, motor_torque_nm: float = 0.0, roll_torque_nm: float = 0.0) -> None:
        """Advance one period with T_H, T_M and a roll disturbance T_φ (N·m) held over it."""
        step(self.state, self.params, rider_torque_nm, motor_torque_nm, roll_torque_nm, self.speed_set_m_s,
             self.period_s, self.substeps)
        self._ticks += 1
        self.t_s = self._ticks * self.period_s

    @property
    def roll_rad(self) -> float:
        return float(self.state[ROLL])

    @property
    def roll_rate_rad_s(self) -> float:
        return float(self.state[ROLL_RATE])

    @property
    def theta_h_rad(self) -> float:
        """Handlebar angle = steer angle δ, rad (counter-clockwise positive)."""
        return float(self.state[STEER])

    @property
    def theta_m_rad(self) -> float:
        return float(self.state[MOTOR])

    @property
    def front_contact(self) -> tuple[float, float]:
        return front_contact_x(self.state, self.params), front_contact_y(self.state, self.params)
