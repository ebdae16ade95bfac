"""The rolling-bike assist without a torque sensor: a bicycle-model observer of the rider's torque,
an online estimate of the seat's load, and a speed schedule that hands over to the standstill law.

Why: the paper's DOB models the handlebar as a two-mass rig. On a rolling bicycle the bar also
carries the bicycle's own steering torques (the load's weight ahead of and above the steering
axis, trail, lean, gyroscopic and speed-dependent terms: the steer row of Meijaard et al.'s
M·q̈ + v·C1·q̇ + (g·K0 + v²·K2)·q = f), so its T̂_H is wrong by about the rider's whole torque.
This law estimates T_H on the model that has them (`controller.bicycle.coupled_state_space`,
roll + steer + the spring and motor), from the sensors the bike has without a torque sensor:
both encoders, the IMU (roll, roll rate), the applied motor torque and the wheel speed.

**Observer** (a steady-state Kalman filter in current-estimator form, one per grid point of speed
and load, interpolated bilinearly each tick). States [φ, δ, θ_M, φ̇, δ̇, θ̇_M, T_H, d_M]: the coupled
bicycle, the rider's torque and a torque disturbance at the motor (its friction, a torque-constant
error) as random walks; measurements [φ, φ̇, θ_H = δ, θ_M]; input the applied T_M (held over the
period, ZOH). Per tick: x̂ = x̂⁻ + L·(y − C·x̂⁻) in `compute`, x̂⁻ = A_d·x̂ + B_d·T_M in `commit`.

**Load** (the seat's load m, kg). Every matrix of the loaded bicycle is affine in m (the toddler is
lumped into the front frame by the parallel-axis theorem: sums of masses and mass moments), and
the roll row of the bicycle carries no rider torque. So on the roll row
(a₀ + m·a₁)·z = T_φ ≈ 0, z = [φ̈, δ̈, v·φ̇, v·δ̇, g·φ, g·δ, v²·φ, v²·δ] (each signal through the same
second-order low-pass, so the derivatives exist), and m̂ = −S₀₁/S₁₁ with S₀₁ = Σ λᵏ(a₀·z)(a₁·z),
S₁₁ = Σ λᵏ(a₁·z)²: exponentially forgetting least squares (memory LOAD_MEMORY_S), updated only
while the window's information S₁₁ is at least LOAD_INFORMATION_MIN (riding straight tells nothing
of the load: the estimate holds). The sums restart whenever the law hands over to the standstill
law (a stop, where the toddler may be lifted off), and the bicycle law waits for the estimate
before it takes over: a wrong load is fed back as if the rider made its torques, and a few kg
either way make the bike less stable (`controller.rolling_robustness`). A rider's lean (a roll
torque from the hips) biases it; the simulated rider has none (see the README's findings).

**Law** (what reaches the motor while rolling):

    T_bike = τ(v)·(K_b·T̂_H + K_lf·LP(T̂_H)) − B_b·δ̂̇ + c_L·(v·ΔC1_δ·q̂̇ + (g·ΔK0_δ + v²·ΔK2_δ)·q̂ + ΔC_s·δ̂̇)

K_b amplifies the rider's estimated torque (electric power steering's assist gain) and K_lf adds more
of it below f_lf (LP: first order): the gain where the rider steers (a slalom's 0.2–1 Hz) is
K_b + K_lf, where the rider's arms and reflexes close their own loop (3–5 Hz) only K_b — the
amplified arm loop buzzes there otherwise (measured on the simulated rider at a flat gain of 1.3:
0.8 N·m of 3–5 Hz assist at 5 m/s, 15 kg, which the oscillation monitor ends). B_b is the EPS's
damping compensation. Because these terms act on T̂_H (and δ̂̇) only, hands off (T_H = 0, T̂_H → 0)
the bike keeps its own modes — with the load known exactly; τ(v) (`speed_taper`) lowers the gains
above 5 m/s, where a load estimate off by a kilogram already shows. c_L (default 0) would return a share of the load's own steering
stiffness and damping (Δ = the loaded bike minus the empty one at m̂, the steer row): it lowers the
rider's torque too but makes the hands-off bike less self-stable, so the rolling guard refuses it.
No acceleration is fed back (rendering a smaller inertia is what the standstill DOB cannot do
robustly).

**Speed schedule.** T_M = (1 − s)·T_standstill + s·T_bike, the blend s moving towards 1 above
v_on once the load is known (the estimator's information S₁₁ has reached LOAD_INFORMATION_MIN
since the last hand-over), towards 0 below v_off = v_on − hysteresis (and whenever roll, roll
rate or speed are missing or the observer is not finite) at 1/τ per second: continuous in every signal, so the
hand-over is bumpless; the standstill law (today's robust DOB, or the torque-sensor law when a
sensor is fitted) keeps running underneath, as every block does in every mode.

Everything per tick is in two kernels (`bicycle_compute`, `bicycle_commit`) on float64 arrays laid
out by the constants below; the tables are built off the loop (`bicycle_tables`, scipy, ≈ 0.3 s,
cached), like `AssistController.prepare`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from controller.kernels import kernel

GRAVITY_M_S2 = 9.81
N_X = 8
"""Observer states [φ, δ, θ_M, φ̇, δ̇, θ̇_M, T_H, d_M]."""
N_Y = 4
"""Measurements [φ, φ̇, θ_H, θ_M]."""
X_ROLL, X_STEER, X_MOTOR, X_ROLL_RATE, X_STEER_RATE, X_MOTOR_RATE, X_RIDER, X_MOTOR_DIST = range(N_X)
POINT_SIZE = N_X * N_X + N_X + N_X * N_Y
"""Floats per grid point in the table: A_d (row-major), B_d, L (row-major)."""
SPEED_GRID_M_S = tuple(0.5 * i for i in range(21))
"""Speeds of the observer table, m/s (0 … 10; beyond 10 m/s the last point is used)."""
LOAD_GRID_KG = tuple(2.5 * i for i in range(7))
"""Loads of the observer table, kg (0 … 15, the front seat's rating)."""
LOAD_MAX_KG = LOAD_GRID_KG[-1]

# observer noise model (what the Kalman gains are designed for; see the module docstring)
RIDER_TORQUE_RATE_VAR = 1.0
"""Intensity of the random walk of T_H, (N·m)²/s per step."""
MOTOR_DISTURBANCE_VAR = 1.0
ANGLE_VAR_RAD2 = (2.0 * math.pi / 10_000) ** 2 / 12.0
"""Encoder quantisation (10 000 counts per turn) as a variance, rad²."""
IMU_VAR = 1e-8
"""IMU roll (rad²) and roll-rate ((rad/s)²) noise."""

LOAD_FILTER_HZ = 5.0
"""Corner of the low-pass the load estimator's regressors go through, Hz."""
LOAD_MEMORY_S = 0.5
"""Time constant of the load estimator's forgetting, s."""
LOAD_INFORMATION_MIN = 20.0
"""S₁₁ ((N·m/kg)²) the load estimate needs before the bicycle law may take over: until the rider has
steered enough for the roll row to tell the load, the law waits (an estimate off by a few kg
makes the bike less stable, see `controller.rolling_robustness`)."""
TAPER_START_M_S, TAPER_END_M_S, TAPER_FLOOR = 5.0, 7.0, 0.25
"""The assist gains K_b, K_lf fall linearly from 1× at TAPER_START_M_S to TAPER_FLOOR× at TAPER_END_M_S
and stay there (car EPS lowers its assist with speed too): at 7–8 m/s a load estimate 1 kg off
made the hands-off bike measurably less stable at the full gain (`controller.rolling_robustness`)."""
LOAD_WARMUP_S = 0.5
"""After the observer (re)starts the estimator's filters settle this long (s) before it learns: they
start at the measured angles with no rates, so a bike already leaning and steering looks like a
jolt to them."""
ESTIMATOR_MIN_SPEED_M_S = 1.0
"""Below this speed the load estimator does not learn (the bicycle model is not what holds the bike up)."""

# parameter array layout
(BP_DT, BP_GAIN, BP_LOAD_SHARE, BP_LOAD_KG, BP_ESTIMATE_LOAD, BP_V_ON, BP_V_OFF, BP_BLEND_RATE,
 BP_FILTER_W, BP_FILTER_Z, BP_FORGET, BP_EST_MIN_V, BP_D_C10, BP_D_C11, BP_D_K0_10, BP_D_K0_11,
 BP_D_K2_10, BP_D_K2_11, BP_D_CS, BP_DAMPING, BP_LF_GAIN, BP_LF_ALPHA, BP_A0, ) = range(23)  # fmt: skip
BP_A1 = BP_A0 + 8
BP_SIZE = BP_A1 + 8
# state array layout
BS_X = 0
(BS_LOAD, BS_S01, BS_S11, BS_PHI_F, BS_PHI_DF, BS_DELTA_F, BS_DELTA_DF, BS_BLEND, BS_TARGET, BS_VALID,
 BS_SPEED, BS_I0, BS_I1, BS_W00, BS_W01, BS_W10, BS_W11, BS_LOW, BS_KNOWN, BS_AGE) = range(N_X, N_X + 20)  # fmt: skip
BS_SIZE = BS_AGE + 1


@dataclass(frozen=True)
class BicycleLaw:
    """The rolling law's settings (validated by `controller.assist.AssistConfig`).

    Attributes:
        gain: K_b, N·m of assist per N·m of estimated rider torque, at every frequency.
        low_gain: K_lf, further assist per N·m of the estimate below `low_hz` (a first-order low-pass).
        low_hz: f_lf, the corner of that low-pass, Hz.
        load_share: c_L, the share of the load's steering stiffness and damping returned (0 … 1;
            it makes the bike less self-stable hands off, so the rolling guard refuses it).
        seat_load_kg: the load on the front seat when it is not estimated, kg.
        estimate_load: estimate the load online (else `seat_load_kg`).
        handover_speed_m_s: v_on, above which the rolling law takes over, m/s.
        handover_hysteresis_m_s: v_on − v_off, m/s.
        handover_time_s: τ, the blend's time from one law to the other, s.
        damping_nms_per_rad: B_b, steering damping the law adds, N·m·s/rad (on the observer's δ̇).
    """

    gain: float = 0.0
    low_gain: float = 1.4
    low_hz: float = 1.0
    load_share: float = 0.0
    seat_load_kg: float = 10.0
    estimate_load: bool = True
    handover_speed_m_s: float = 1.5
    handover_hysteresis_m_s: float = 0.5
    handover_time_s: float = 1.0
    damping_nms_per_rad: float = 0.0


@lru_cache(maxsize=8)
def bicycle_tables(spring_nm_per_rad: float, motor_inertia_kgm2: float, motor_viscous_nms_per_rad: float,
                   dt_s: float, parameter_set: str = "toddler_ebike") -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(observer table, model coefficients) for a drive and a sample period: scipy, off the loop.

    The table holds, for every (speed, load) of the grids, A_d, B_d and the Kalman gain L (see
    POINT_SIZE). The coefficients are, per kg of load, the steer row's ΔC1 (φ̇, δ̇), ΔK0 (φ, δ),
    ΔK2 (φ, δ), ΔC_s, then the roll row's a₀ and a₁ (8 each; `load_regressor` order).
    """
    import scipy.linalg

    from controller.bicycle import SteerDrive, canonical, coupled_state_space, loaded_bicycle
    from controller.bicycle import parameter_set as bicycle_parameter_set
    from controller.models import zoh
    from controller.params import AxisParams, handlebar_for_mass

    pset = bicycle_parameter_set(parameter_set)
    motor = AxisParams(motor_inertia_kgm2, motor_viscous_nms_per_rad, 0.0)
    cans = {m: canonical(loaded_bicycle(pset, m)) for m in LOAD_GRID_KG}
    table = np.zeros(len(SPEED_GRID_M_S) * len(LOAD_GRID_KG) * POINT_SIZE)
    c = np.zeros((N_Y, N_X))
    c[0, X_ROLL] = c[1, X_ROLL_RATE] = c[2, X_STEER] = c[3, X_MOTOR] = 1.0
    q = np.diag([0.0] * 6 + [RIDER_TORQUE_RATE_VAR, MOTOR_DISTURBANCE_VAR])
    r = np.diag([IMU_VAR, IMU_VAR, ANGLE_VAR_RAD2, ANGLE_VAR_RAD2])
    for j, m in enumerate(LOAD_GRID_KG):
        bearing = handlebar_for_mass(m)
        drive = SteerDrive(spring_nm_per_rad, motor, bearing.viscous_nms_per_rad, 0.0)
        for i, v in enumerate(SPEED_GRID_M_S):
            a, b, _ = coupled_state_space(cans[m], drive, v)  # inputs [T_M, T_H, T_φ]
            aa = np.zeros((N_X, N_X))
            aa[:6, :6] = a
            aa[:6, X_RIDER] = b[:, 1]
            aa[:6, X_MOTOR_DIST] = b[:, 0]
            ad, bd = zoh(aa, np.vstack([b[:, 0:1], np.zeros((2, 1))]), dt_s)
            p = scipy.linalg.solve_discrete_are(ad.T, c.T, q, r)
            gain = p @ c.T @ np.linalg.inv(c @ p @ c.T + r)
            point = (i * len(LOAD_GRID_KG) + j) * POINT_SIZE
            table[point:point + POINT_SIZE] = np.concatenate([ad.ravel(), bd.ravel(), gain.ravel()])
    empty, full = cans[0.0], cans[LOAD_MAX_KG]
    per_kg = lambda name: (getattr(full, name) - getattr(empty, name)) / LOAD_MAX_KG  # noqa: E731 (affine in m)
    cs_per_kg = (handlebar_for_mass(LOAD_MAX_KG).viscous_nms_per_rad - handlebar_for_mass(0.0).viscous_nms_per_rad) / LOAD_MAX_KG

    def roll_row(can: object) -> NDArray[np.float64]:
        mm, c1, k0, k2 = (getattr(can, n) for n in ("M", "C1", "K0", "K2"))
        return np.array([mm[0, 0], mm[0, 1], c1[0, 0], c1[0, 1], k0[0, 0], k0[0, 1], k2[0, 0], k2[0, 1]])

    a0, a1 = roll_row(empty), (roll_row(full) - roll_row(empty)) / LOAD_MAX_KG
    coefficients = np.concatenate([
        [per_kg("C1")[1, 0], per_kg("C1")[1, 1], per_kg("K0")[1, 0], per_kg("K0")[1, 1],
         per_kg("K2")[1, 0], per_kg("K2")[1, 1], cs_per_kg], a0, a1])
    # the table stays writable only because the kernels' signature (float64[::1]) refuses a read-only
    # array: it is shared by every controller of this drive (the cache) and nothing ever writes it
    coefficients.flags.writeable = False
    return table, coefficients


def pack_parameters(law: BicycleLaw, dt_s: float, coefficients: NDArray[np.float64]) -> NDArray[np.float64]:
    """The kernels' parameter array for `law` at a sample period of dt_s (s)."""
    bp = np.zeros(BP_SIZE)
    bp[BP_DT], bp[BP_GAIN], bp[BP_LOAD_SHARE] = dt_s, law.gain, law.load_share
    bp[BP_LOAD_KG], bp[BP_ESTIMATE_LOAD] = law.seat_load_kg, 1.0 if law.estimate_load else 0.0
    bp[BP_V_ON], bp[BP_V_OFF] = law.handover_speed_m_s, law.handover_speed_m_s - law.handover_hysteresis_m_s
    bp[BP_BLEND_RATE] = dt_s / law.handover_time_s
    bp[BP_FILTER_W], bp[BP_FILTER_Z] = 2.0 * math.pi * LOAD_FILTER_HZ, math.sqrt(0.5)
    bp[BP_FORGET], bp[BP_EST_MIN_V] = math.exp(-dt_s / LOAD_MEMORY_S), ESTIMATOR_MIN_SPEED_M_S
    bp[BP_D_C10:BP_D_CS + 1] = coefficients[:7]
    bp[BP_DAMPING] = law.damping_nms_per_rad
    bp[BP_LF_GAIN] = law.low_gain
    bp[BP_LF_ALPHA] = 1.0 - math.exp(-2.0 * math.pi * law.low_hz * dt_s)
    bp[BP_A0:BP_A0 + 8] = coefficients[7:15]
    bp[BP_A1:BP_A1 + 8] = coefficients[15:23]
    bp[BP_A0 + 4], bp[BP_A0 + 5] = GRAVITY_M_S2 * bp[BP_A0 + 4], GRAVITY_M_S2 * bp[BP_A0 + 5]  # K0 → g·K0
    bp[BP_A1 + 4], bp[BP_A1 + 5] = GRAVITY_M_S2 * bp[BP_A1 + 4], GRAVITY_M_S2 * bp[BP_A1 + 5]
    return bp


def new_state() -> NDArray[np.float64]:
    """A fresh state array: observer at rest, no load learnt, the standstill law in force (blend 0)."""
    return np.zeros(BS_SIZE)


@kernel("float64(float64)")
def speed_taper(speed_m_s):
    """The assist gains' factor at a speed (m/s): 1 up to TAPER_START_M_S, TAPER_FLOOR from TAPER_END_M_S."""
    if speed_m_s <= TAPER_START_M_S:
        return 1.0
    if speed_m_s >= TAPER_END_M_S:
        return TAPER_FLOOR
    return 1.0 - (1.0 - TAPER_FLOOR) * (speed_m_s - TAPER_START_M_S) / (TAPER_END_M_S - TAPER_START_M_S)


@kernel("void(float64[::1], float64[::1], float64)")
def _locate(bp, bs, speed_m_s):
    """Grid cell and bilinear weights of (speed, load) into bs[BS_I0 …]: indices of the low corner."""
    v_step, m_step = 0.5, 2.5
    nv, nm = 21, 7
    v = speed_m_s if speed_m_s > 0.0 else 0.0
    fv = v / v_step
    i0 = int(math.floor(fv))
    if i0 >= nv - 1:
        i0, tv = nv - 2, 1.0
    else:
        tv = fv - i0
    m = bs[BS_LOAD]
    fm = m / m_step
    j0 = int(math.floor(fm))
    if j0 >= nm - 1:
        j0, tm = nm - 2, 1.0
    elif j0 < 0:
        j0, tm = 0, 0.0
    else:
        tm = fm - j0
    bs[BS_I0], bs[BS_I1] = i0, j0
    bs[BS_W00], bs[BS_W01] = (1.0 - tv) * (1.0 - tm), (1.0 - tv) * tm
    bs[BS_W10], bs[BS_W11] = tv * (1.0 - tm), tv * tm


@kernel("float64(float64[::1], float64[::1], int64)")
def _entry(table, bs, k):
    """Entry k of a grid point's block, interpolated bilinearly at the located cell."""
    nm = 7
    i0, j0 = int(bs[BS_I0]), int(bs[BS_I1])
    p00 = (i0 * nm + j0) * POINT_SIZE
    p01 = p00 + POINT_SIZE
    p10 = p00 + nm * POINT_SIZE
    p11 = p10 + POINT_SIZE
    return (bs[BS_W00] * table[p00 + k] + bs[BS_W01] * table[p01 + k]
            + bs[BS_W10] * table[p10 + k] + bs[BS_W11] * table[p11 + k])


@kernel("void(float64[::1], float64[::1], float64, float64, float64, boolean)")
def _learn_load(bp, bs, roll_rad, steer_rad, speed_m_s, learning):
    """One step of the load estimator (see the module docstring): its filters always, the sums and
    bs[BS_LOAD] only while `learning`."""
    h, w, z = bp[BP_DT], bp[BP_FILTER_W], bp[BP_FILTER_Z]
    pf, pdf, df, ddf = bs[BS_PHI_F], bs[BS_PHI_DF], bs[BS_DELTA_F], bs[BS_DELTA_DF]
    pa = w * w * (roll_rad - pf) - 2.0 * z * w * pdf
    da = w * w * (steer_rad - df) - 2.0 * z * w * ddf
    pdf += h * pa
    pf += h * pdf
    ddf += h * da
    df += h * ddf
    bs[BS_PHI_F], bs[BS_PHI_DF], bs[BS_DELTA_F], bs[BS_DELTA_DF] = pf, pdf, df, ddf
    if not learning:
        return
    v = speed_m_s
    r0 = (bp[BP_A0] * pa + bp[BP_A0 + 1] * da + bp[BP_A0 + 2] * v * pdf + bp[BP_A0 + 3] * v * ddf
          + bp[BP_A0 + 4] * pf + bp[BP_A0 + 5] * df + bp[BP_A0 + 6] * v * v * pf + bp[BP_A0 + 7] * v * v * df)
    r1 = (bp[BP_A1] * pa + bp[BP_A1 + 1] * da + bp[BP_A1 + 2] * v * pdf + bp[BP_A1 + 3] * v * ddf
          + bp[BP_A1 + 4] * pf + bp[BP_A1 + 5] * df + bp[BP_A1 + 6] * v * v * pf + bp[BP_A1 + 7] * v * v * df)
    lam = bp[BP_FORGET]
    bs[BS_S01] = lam * bs[BS_S01] + r0 * r1
    bs[BS_S11] = lam * bs[BS_S11] + r1 * r1
    if bs[BS_S11] >= LOAD_INFORMATION_MIN:  # else the window says too little: the estimate holds
        load = -bs[BS_S01] / bs[BS_S11]
        bs[BS_LOAD] = 0.0 if load < 0.0 else (LOAD_MAX_KG if load > LOAD_MAX_KG else load)


@kernel("UniTuple(float64, 2)(float64[::1], float64[::1], float64[::1], float64, float64, float64, float64, float64)")
def bicycle_compute(table, bp, bs, theta_h_rad, theta_m_rad, roll_rad, roll_rate_rad_s, speed_m_s):
    """One tick: (T_bike N·m, T̂_H N·m) from the sample; updates the observer, the load and the blend.

    Invariants: the blend bs[BS_BLEND] stays in [0, 1] and moves by at most BP_BLEND_RATE per tick;
    it heads for 0 whenever an input is missing (NaN) or the observer is not finite, and the
    observer restarts from the sample when the inputs come back; the load stays in [0, LOAD_MAX_KG]
    and restarts from 0 kg at every hand-over to the standstill law. The outputs are finite or
    the blend's target is 0 (the caller weighs T_bike by the blend).
    """
    inputs_ok = (math.isfinite(theta_h_rad) and math.isfinite(theta_m_rad) and math.isfinite(roll_rad)
                 and math.isfinite(roll_rate_rad_s) and math.isfinite(speed_m_s))
    if not inputs_ok:
        bs[BS_VALID] = 0.0
    elif bs[BS_VALID] == 0.0:  # (re)start the observer at the measured state, at rest, no rider torque
        for k in range(N_X):
            bs[BS_X + k] = 0.0
        bs[BS_LOW] = 0.0
        bs[BS_X + X_ROLL], bs[BS_X + X_ROLL_RATE] = roll_rad, roll_rate_rad_s
        bs[BS_X + X_STEER], bs[BS_X + X_MOTOR] = theta_h_rad, theta_m_rad
        bs[BS_PHI_F], bs[BS_DELTA_F] = roll_rad, theta_h_rad
        bs[BS_PHI_DF] = bs[BS_DELTA_DF] = 0.0
        bs[BS_AGE] = 0.0
        bs[BS_VALID] = 1.0
    command = 0.0
    estimate = 0.0
    if bs[BS_VALID] != 0.0:
        bs[BS_SPEED] = speed_m_s
        bs[BS_AGE] += bp[BP_DT]
        if bp[BP_ESTIMATE_LOAD] != 0.0:
            learning = speed_m_s >= bp[BP_EST_MIN_V] and bs[BS_TARGET] != 0.0 and bs[BS_AGE] >= LOAD_WARMUP_S
            _learn_load(bp, bs, roll_rad, theta_h_rad, speed_m_s, learning)
        else:
            bs[BS_LOAD] = bp[BP_LOAD_KG]
            bs[BS_KNOWN] = 1.0  # configured
        _locate(bp, bs, speed_m_s)
        # x̂ = x̂⁻ + L·(y − C·x̂⁻)
        r0 = roll_rad - bs[BS_X + X_ROLL]
        r1 = roll_rate_rad_s - bs[BS_X + X_ROLL_RATE]
        r2 = theta_h_rad - bs[BS_X + X_STEER]
        r3 = theta_m_rad - bs[BS_X + X_MOTOR]
        base = N_X * N_X + N_X
        for k in range(N_X):
            row = base + k * N_Y
            bs[BS_X + k] = (bs[BS_X + k] + _entry(table, bs, row) * r0 + _entry(table, bs, row + 1) * r1
                            + _entry(table, bs, row + 2) * r2 + _entry(table, bs, row + 3) * r3)
        finite = True
        for k in range(N_X):
            if not math.isfinite(bs[BS_X + k]):
                finite = False
        if not finite:
            bs[BS_VALID] = 0.0
        else:
            v, m = speed_m_s, bs[BS_LOAD]
            phi, delta = bs[BS_X + X_ROLL], bs[BS_X + X_STEER]
            wphi, wdelta = bs[BS_X + X_ROLL_RATE], bs[BS_X + X_STEER_RATE]
            load_torque = m * (v * (bp[BP_D_C10] * wphi + bp[BP_D_C11] * wdelta)
                               + (GRAVITY_M_S2 * bp[BP_D_K0_10] + v * v * bp[BP_D_K2_10]) * phi
                               + (GRAVITY_M_S2 * bp[BP_D_K0_11] + v * v * bp[BP_D_K2_11]) * delta
                               + bp[BP_D_CS] * wdelta)
            estimate = bs[BS_X + X_RIDER]
            bs[BS_LOW] = bs[BS_LOW] + bp[BP_LF_ALPHA] * (estimate - bs[BS_LOW])
            taper = speed_taper(v)
            command = (taper * (bp[BP_GAIN] * estimate + bp[BP_LF_GAIN] * bs[BS_LOW]) + bp[BP_LOAD_SHARE] * load_torque
                       - bp[BP_DAMPING] * wdelta)
    # the schedule: hysteresis on the speed, a rate-limited blend
    if bs[BS_VALID] == 0.0 or speed_m_s <= bp[BP_V_OFF]:
        target = 0.0
    elif speed_m_s >= bp[BP_V_ON]:
        target = 1.0
    else:
        target = bs[BS_TARGET]
    if target == 0.0 and bs[BS_TARGET] != 0.0:  # handed over to the standstill law: the load may change
        bs[BS_S01] = bs[BS_S11] = bs[BS_KNOWN] = 0.0
        if bp[BP_ESTIMATE_LOAD] != 0.0:
            bs[BS_LOAD] = 0.0
    bs[BS_TARGET] = target
    if bs[BS_S11] >= LOAD_INFORMATION_MIN:
        bs[BS_KNOWN] = 1.0  # until the next hand-over to the standstill law
    if target != 0.0 and bp[BP_ESTIMATE_LOAD] != 0.0 and bs[BS_KNOWN] == 0.0:
        target = 0.0  # rolling, but the load is not known yet: the blend waits (the estimator learns meanwhile)
    step = bp[BP_BLEND_RATE]
    blend = bs[BS_BLEND]
    blend = blend + step if blend + step < target else (blend - step if blend - step > target else target)
    bs[BS_BLEND] = blend
    return command, estimate


@kernel("void(float64[::1], float64[::1], float64[::1], float64)")
def bicycle_commit(table, bp, bs, motor_torque_applied_nm):
    """x̂⁻ = A_d·x̂ + B_d·T_M with the applied T_M (N·m), at the cell `bicycle_compute` located."""
    if bs[BS_VALID] == 0.0:
        return
    x0, x1, x2, x3 = bs[BS_X], bs[BS_X + 1], bs[BS_X + 2], bs[BS_X + 3]
    x4, x5, x6, x7 = bs[BS_X + 4], bs[BS_X + 5], bs[BS_X + 6], bs[BS_X + 7]
    for k in range(N_X):
        row = k * N_X
        bs[BS_X + k] = (_entry(table, bs, row) * x0 + _entry(table, bs, row + 1) * x1 + _entry(table, bs, row + 2) * x2
                        + _entry(table, bs, row + 3) * x3 + _entry(table, bs, row + 4) * x4 + _entry(table, bs, row + 5) * x5
                        + _entry(table, bs, row + 6) * x6 + _entry(table, bs, row + 7) * x7
                        + _entry(table, bs, N_X * N_X + k) * motor_torque_applied_nm)


@kernel("UniTuple(float64, 2)(float64[::1], float64[::1], float64[::1], float64, float64, float64, float64, float64, float64, float64)")
def blend_bicycle(table, bp, bs, command_nm, estimate_nm, theta_h_rad, theta_m_rad, roll_rad, roll_rate_rad_s, speed_m_s):
    """The bicycle law's tick on top of the standstill law's (T_M, T̂_H) (N·m): both blended by s,
    T = T_standstill + s·(T_bike − T_standstill), with s after this tick's schedule step."""
    bike_command, bike_estimate = bicycle_compute(table, bp, bs, theta_h_rad, theta_m_rad, roll_rad, roll_rate_rad_s,
                                                  speed_m_s)
    s = bs[BS_BLEND]
    return command_nm + s * (bike_command - command_nm), estimate_nm + s * (bike_estimate - estimate_nm)


def observer_matrices(table: NDArray[np.float64], speed_m_s: float, load_kg: float
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(A_d, B_d, L) the kernels interpolate at (speed m/s, load kg): for the linear analysis."""
    bs = new_state()
    bs[BS_LOAD] = load_kg
    _locate(np.zeros(BP_SIZE), bs, speed_m_s)
    entries = np.array([_entry(table, bs, k) for k in range(POINT_SIZE)])
    a = entries[:N_X * N_X].reshape(N_X, N_X)
    b = entries[N_X * N_X:N_X * N_X + N_X]
    gain = entries[N_X * N_X + N_X:].reshape(N_X, N_Y)
    return a, b, gain


def law_row(bp: NDArray[np.float64], speed_m_s: float, load_kg: float) -> tuple[NDArray[np.float64], float, float]:
    """The law's linear part at (speed, load): (g over x̂ so T_bike = g·x̂ + K_lf·l, K_lf, α of the low-pass l)."""
    v, m = speed_m_s, load_kg
    share = bp[BP_LOAD_SHARE] * m
    taper = speed_taper(v)
    g = np.zeros(N_X)
    g[X_RIDER] = taper * bp[BP_GAIN]
    g[X_ROLL_RATE] = share * v * bp[BP_D_C10]
    g[X_STEER_RATE] = share * (v * bp[BP_D_C11] + bp[BP_D_CS]) - bp[BP_DAMPING]
    g[X_ROLL] = share * (GRAVITY_M_S2 * bp[BP_D_K0_10] + v * v * bp[BP_D_K2_10])
    g[X_STEER] = share * (GRAVITY_M_S2 * bp[BP_D_K0_11] + v * v * bp[BP_D_K2_11])
    return g, float(taper * bp[BP_LF_GAIN]), float(bp[BP_LF_ALPHA])
