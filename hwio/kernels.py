"""The simulated bike's per-tick kernels: one period of the rig, the sensors, the noise, the toddler.

`SimBike` (`hwio.sim`) keeps its whole state in one float64 array (`S_*` layout) and its
configuration in another (`P_*`), with the rider's packed profile (`hwio.rider`, `R_*`) and its
table beside them. `sim_read` advances one period (after the first call) and measures;
`sim_write` holds the motor command. The batch engine (`hwio.batch`) calls the same two
kernels. See `controller.kernels` for what a kernel is and why the compiled and the pure-Python
form give the same bits.

**The standstill rig** (`standstill_period`, speed_m_s = 0): `hwio.sim`'s module docstring — the
two-mass model with Karnopp dry friction, the tyre patch, the lean torque, the roll lag, the
rider's impedance, the toddler, the clamped handlebar. **The rolling bike** (`rolling_period`,
speed_m_s > 0): `hwio.rolling.step`, one substep at a time so the rider is evaluated every
substep as on the rig, or the slalom rider's torque held over the period (`hwio.rider_balance`).

**Sensor noise** (`gaussian_noise`): counter-based, so the noise of tick k depends only on the
seed and k, however a run is cut into pieces — Philox4x32-10 (Salmon et al., *Parallel random
numbers: as easy as 1, 2, 3*, SC 2011; the Random123 known-answer vectors are in the tests) of
the counter (k, 0, 0, 0) under the 64-bit key = seed, its four words made into two uniforms of
53 bits in (0, 1) and one standard normal by Box–Muller, z = √(−2 ln u₁)·cos(2π u₂). The
integer arithmetic is done on uint64 holding 32-bit words, so no product overflows (in numba
and in numpy alike). It replaced `random.Random(seed).gauss`, which depends on how many draws
came before: the noise numbers changed with it, not their distribution.
"""

from __future__ import annotations

import math

import numpy as np

from controller.kernels import kernel
from hwio import rolling
from hwio.rider import R_KIND, R_P, SLALOM, rider_torque
from hwio.rider_balance import preview_rider_step

# --- the state array -----------------------------------------------------------------------------
(S_THETA_H, S_OMEGA_H, S_THETA_M, S_OMEGA_M, S_TWIST, S_ROLL, S_ROLL_RATE,  # the standstill rig
 S_MOTOR_CMD, S_TICK, S_T, S_STARTED, S_WRITES, S_NONFINITE_COMMANDS,
 S_MEAS_THETA_H, S_MEAS_THETA_M, S_MEAS_TORQUE, S_MEAS_AGE, S_HEALTH,  # the sample of the last read
 S_PREV_VALID, S_PREV_THETA_H, S_PREV_THETA_M, S_PREV_TORQUE,  # the measurement the transport delay holds back
 S_RIDER_HELD,  # the slalom rider's torque held over the current period, N·m
 S_RIDER_TRUE) = range(24)  # fmt: skip
"""S_RIDER_TRUE: the rider torque T_H at the last sample's t_k before the sensor (no offset, noise or delay), N·m:
the simulation's truth, kept for analysis (`hwio.batch`), never part of the sample."""
S_ROLLING = 24
"""The rolling bike's state (`hwio.rolling`, STATE_SIZE values) from here."""
S_PREVIEW = S_ROLLING + rolling.STATE_SIZE
"""The slalom rider's state (`hwio.rider_balance`, PREVIEW_STATE_SIZE values) from here."""
S_SIZE = S_PREVIEW + 4
HEALTH_OK, HEALTH_NOT_FINITE, HEALTH_FALLEN = 0.0, 1.0, 2.0
"""S_HEALTH of the last sample: usable, the state not finite, the rolling bike fallen over."""

# --- the parameter array -------------------------------------------------------------------------
(P_DT, P_SUBSTEPS, P_ROLLING_BIKE,
 P_K, P_JH, P_CH, P_FH, P_FH_STATIC, P_JM, P_CM, P_FM, P_FM_STATIC, P_HELD,
 P_KT, P_MAX_TWIST, P_LEAN_PER_SIN, P_STATIC_ROLL, P_TAU_ROLL,
 P_MOTOR_MAX, P_PER_COUNT, P_NOISE, P_OFFSET, P_DELAY, P_SEED_LO, P_SEED_HI,
 P_TODDLER, P_TODDLER_AMPLITUDE, P_TODDLER_START, P_TODDLER_END, P_TODDLER_WINDOW_RATE, P_TODDLER_SHAKE_RATE,
 P_SPEED_SET, P_FALLEN_ROLL, P_TORQUE_SENSOR) = range(34)  # fmt: skip
"""P_TORQUE_SENSOR: 1.0 when the bike has a rider-torque sensor; 0.0: the measured torque is NaN (the
sample's health stays HEALTH_OK: a bike without the sensor is a normal bike, SimBike flags it)."""
P_ROLLING = 34
"""The rolling bike's parameters (`hwio.rolling.pack_params`, PARAM_SIZE values) from here."""
P_SIZE = P_ROLLING + rolling.PARAM_SIZE
TODDLER_NONE, TODDLER_SHOVE, TODDLER_SHAKE = 0.0, 1.0, 2.0
# the slalom rider's array after the rider header (hwio.rider.R_P): the course origin, then the preview rider
SLALOM_X0, SLALOM_Y0 = R_P, R_P + 1
SLALOM_PREVIEW = R_P + 2

# --- noise ---------------------------------------------------------------------------------------
_M32 = np.uint64(0xFFFFFFFF)
_S32 = np.uint64(32)
_S5, _S6 = np.uint64(5), np.uint64(6)
_PHILOX_M0, _PHILOX_M1 = np.uint64(0xD2511F53), np.uint64(0xCD9E8D57)
_PHILOX_W0, _PHILOX_W1 = np.uint64(0x9E3779B9), np.uint64(0xBB67AE85)


@kernel("UniTuple(uint64, 4)(uint64, uint64, uint64, uint64, uint64, uint64)")
def philox4x32_10(c0, c1, c2, c3, k0, k1):
    """Philox4x32 with 10 rounds of the counter (c0…c3) under the key (k0, k1), 32-bit words in uint64."""
    for _ in range(10):
        p0 = _PHILOX_M0 * c0
        p1 = _PHILOX_M1 * c2
        c0, c1, c2, c3 = (p1 >> _S32) ^ c1 ^ k0, p1 & _M32, (p0 >> _S32) ^ c3 ^ k1, p0 & _M32
        k0 = (k0 + _PHILOX_W0) & _M32
        k1 = (k1 + _PHILOX_W1) & _M32
    return c0, c1, c2, c3


@kernel("float64(float64, float64, float64)")
def gaussian_noise(seed_lo, seed_hi, counter):
    """A standard normal that depends only on the 64-bit seed (two 32-bit halves) and the counter."""
    k = np.uint64(counter)
    w0, w1, w2, w3 = philox4x32_10(k & _M32, k >> _S32, np.uint64(0), np.uint64(0), np.uint64(seed_lo), np.uint64(seed_hi))
    u1 = (float(w0 >> _S5) * 67108864.0 + float(w1 >> _S6) + 0.5) / 9007199254740992.0
    u2 = (float(w2 >> _S5) * 67108864.0 + float(w3 >> _S6) + 0.5) / 9007199254740992.0
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


def seed_words(seed: int) -> tuple[float, float]:
    """The two 32-bit halves of seed mod 2⁶⁴ (as floats, exact), the key of `gaussian_noise`."""
    s = seed % (1 << 64)
    return float(s & 0xFFFFFFFF), float(s >> 32)


# --- the toddler ---------------------------------------------------------------------------------


@kernel("float64(float64[::1], float64)")
def toddler_torque(p, t_s):
    """T_c (N·m) at t_s of the grab packed in `p` (`hwio.toddler.ToddlerGrab`: shove or shake)."""
    kind = p[P_TODDLER]
    start = p[P_TODDLER_START]
    if kind == TODDLER_NONE or t_s <= start or t_s >= p[P_TODDLER_END]:
        return 0.0
    if kind == TODDLER_SHOVE:
        return p[P_TODDLER_AMPLITUDE] * 0.5 * (1.0 - math.cos(p[P_TODDLER_WINDOW_RATE] * (t_s - start)))
    tau = t_s - start
    return p[P_TODDLER_AMPLITUDE] * 0.5 * (1.0 - math.cos(p[P_TODDLER_WINDOW_RATE] * tau)) * math.sin(p[P_TODDLER_SHAKE_RATE] * tau)


# --- one period ----------------------------------------------------------------------------------


@kernel("void(float64[::1], float64[::1], float64[::1], float64[::1])")
def standstill_period(st, p, rp, table):
    """Integrate the standstill rig over one period (`substeps` semi-implicit Euler steps).

    Dry friction (Karnopp), per axis, with F the sum of every non-friction torque on it: the
    one-axis step `hwio.rolling.dry_friction_step`, which the rolling bike's motor takes too (stick
    or slip, decided again every substep); the clamped handlebar stays where it is. The patch twist
    δ follows ω_H and is held at ±T_scrub/k_t (the patch slides there). The roll relaxes to the
    static lean through the rider's balancing lag τ.
    """
    n = int(p[P_SUBSTEPS])
    h = p[P_DT] / n
    k = p[P_K]
    jh, ch, fh, fh_static = p[P_JH], p[P_CH], p[P_FH], p[P_FH_STATIC]
    jm, cm, fm, fm_static = p[P_JM], p[P_CM], p[P_FM], p[P_FM_STATIC]
    window = rolling.STICK_WINDOW_RAD_S
    held = p[P_HELD] != 0.0
    toddler = p[P_TODDLER] != TODDLER_NONE
    kt, max_twist, twist = p[P_KT], p[P_MAX_TWIST], st[S_TWIST]
    lean_per_sin = p[P_LEAN_PER_SIN]
    static_roll, tau_roll = p[P_STATIC_ROLL], p[P_TAU_ROLL]
    roll, roll_rate = st[S_ROLL], st[S_ROLL_RATE]
    t_m = st[S_MOTOR_CMD]
    th, wh, tm, wm = st[S_THETA_H], st[S_OMEGA_H], st[S_THETA_M], st[S_OMEGA_M]
    t0 = st[S_T]
    for i in range(n):
        t_h = rider_torque(rp, table, t0 + i * h, th, wh)
        spring = k * (tm - th)
        force_h = t_h + spring - ch * wh - kt * twist + lean_per_sin * math.sin(roll)
        if toddler:  # the child's torque on the bar (hwio.toddler)
            force_h += toddler_torque(p, t0 + i * h)
        force_m = t_m - spring - cm * wm
        # dry friction on the handlebar, then the same law on the motor (see the docstring)
        if held:  # clamped to the frame: the clamp takes whatever torque the bar gets
            wh = 0.0
        else:
            wh = rolling.dry_friction_step(wh, force_h, jh, fh, fh_static, h, window)
        wm = rolling.dry_friction_step(wm, force_m, jm, fm, fm_static, h, window)
        th += h * wh
        tm += h * wm
        twist = twist + wh * h
        twist = max_twist if twist > max_twist else (-max_twist if twist < -max_twist else twist)
        roll_rate = (static_roll - roll) / tau_roll
        roll += h * roll_rate
    st[S_TWIST] = twist
    st[S_THETA_H], st[S_OMEGA_H], st[S_THETA_M], st[S_OMEGA_M] = th, wh, tm, wm
    st[S_ROLL], st[S_ROLL_RATE] = roll, roll_rate


@kernel("void(float64[::1], float64[::1], float64[::1], float64[::1])")
def rolling_period(st, p, rp, table):
    """Integrate the rolling bike over one period: `hwio.rolling.step` one substep at a time, the
    rider (impedance or open-loop torque) and the toddler evaluated every substep, or the slalom
    rider's torque held over the period. A bike that has fallen over (|roll| beyond P_FALLEN_ROLL)
    lies where it fell: the linear model ends there."""
    n = int(p[P_SUBSTEPS])
    h = p[P_DT] / n
    bike = st[S_ROLLING:S_ROLLING + rolling.STATE_SIZE]
    if abs(bike[rolling.ROLL]) > p[P_FALLEN_ROLL]:
        bike[rolling.ROLL_RATE] = bike[rolling.STEER_RATE] = bike[rolling.MOTOR_RATE] = bike[rolling.SPEED] = 0.0
        return
    params = p[P_ROLLING:P_ROLLING + rolling.PARAM_SIZE]
    slalom = int(rp[R_KIND]) == SLALOM
    toddler = p[P_TODDLER] != TODDLER_NONE
    t0 = st[S_T]
    for i in range(n):
        if slalom:
            t_h = st[S_RIDER_HELD]
        else:
            t_h = rider_torque(rp, table, t0 + i * h, bike[rolling.STEER], bike[rolling.STEER_RATE])
        if toddler:
            t_h += toddler_torque(p, t0 + i * h)
        rolling.step(bike, params, t_h, st[S_MOTOR_CMD], 0.0, p[P_SPEED_SET], h, 1)


@kernel("float64(float64[::1], float64[::1], float64[::1], float64[::1])")
def rider_torque_now(st, p, rp, table):
    """T_H (N·m) the rider applies at the current t_k (the slalom rider: the one held from t_k)."""
    if p[P_ROLLING_BIKE] != 0.0:
        if int(rp[R_KIND]) == SLALOM:
            return st[S_RIDER_HELD]
        return rider_torque(rp, table, st[S_T], st[S_ROLLING + rolling.STEER], st[S_ROLLING + rolling.STEER_RATE])
    return rider_torque(rp, table, st[S_T], st[S_THETA_H], st[S_OMEGA_H])


@kernel("UniTuple(float64, 2)(float64[::1], float64[::1])")
def roll_now(st, p):
    """(roll rad, roll rate rad/s) of whichever model runs: what the (ideal) IMU reads."""
    if p[P_ROLLING_BIKE] != 0.0:
        return st[S_ROLLING + rolling.ROLL], st[S_ROLLING + rolling.ROLL_RATE]
    return st[S_ROLL], st[S_ROLL_RATE]


@kernel("void(float64[::1], float64[::1], float64[::1], float64[::1])")
def measure(st, p, rp, table):
    """The sample at t_k into S_MEAS_*: quantised encoders, the torque sensor (offset, seeded noise
    of this tick; NaN on a bike without one), the transport delay, and the health of the state; the
    true rider torque into S_RIDER_TRUE."""
    if p[P_ROLLING_BIKE] != 0.0:
        bike = st[S_ROLLING:S_ROLLING + rolling.STATE_SIZE]
        if int(rp[R_KIND]) == SLALOM:  # the rider looks at the bike now and decides the torque for the period
            x_front = rolling.front_contact_x(bike, p[P_ROLLING:P_ROLLING + rolling.PARAM_SIZE])
            st[S_RIDER_HELD] = preview_rider_step(
                st[S_PREVIEW:S_PREVIEW + 4], rp[SLALOM_PREVIEW:], bike[rolling.ROLL], bike[rolling.STEER],
                bike[rolling.ROLL_RATE], bike[rolling.STEER_RATE], bike[rolling.HEADING], bike[rolling.Y] - rp[SLALOM_Y0],
                x_front - rp[SLALOM_X0], bike[rolling.SPEED])
        theta_h, theta_m = bike[rolling.STEER], bike[rolling.MOTOR]
        health = HEALTH_OK
        for i in range(rolling.STATE_SIZE):
            if not math.isfinite(bike[i]):
                health = HEALTH_NOT_FINITE
        if health == HEALTH_OK and abs(bike[rolling.ROLL]) > p[P_FALLEN_ROLL]:
            health = HEALTH_FALLEN
    else:
        theta_h, theta_m = st[S_THETA_H], st[S_THETA_M]
        finite = (math.isfinite(theta_h) and math.isfinite(st[S_OMEGA_H]) and math.isfinite(theta_m)
                  and math.isfinite(st[S_OMEGA_M]))
        health = HEALTH_OK if finite else HEALTH_NOT_FINITE
    per_count = p[P_PER_COUNT]
    if math.isfinite(theta_h) and math.isfinite(theta_m):
        theta_h = np.rint(theta_h / per_count) * per_count
        theta_m = np.rint(theta_m / per_count) * per_count
    true_torque = rider_torque_now(st, p, rp, table)
    st[S_RIDER_TRUE] = true_torque
    torque = true_torque + p[P_OFFSET]
    if p[P_NOISE] > 0.0:
        torque += gaussian_noise(p[P_SEED_LO], p[P_SEED_HI], st[S_TICK]) * p[P_NOISE]
    age = 0.0
    if p[P_DELAY] != 0.0:
        current_h, current_m, current_t = theta_h, theta_m, torque
        if st[S_PREV_VALID] != 0.0:
            theta_h, theta_m, torque, age = st[S_PREV_THETA_H], st[S_PREV_THETA_M], st[S_PREV_TORQUE], p[P_DT]
        st[S_PREV_THETA_H], st[S_PREV_THETA_M], st[S_PREV_TORQUE] = current_h, current_m, current_t
        st[S_PREV_VALID] = 1.0
    else:
        st[S_PREV_VALID] = 0.0
    if p[P_TORQUE_SENSOR] == 0.0:  # no sensor: after the delay line, so fitting one later delivers at once
        torque = math.nan
    st[S_MEAS_THETA_H], st[S_MEAS_THETA_M], st[S_MEAS_TORQUE], st[S_MEAS_AGE] = theta_h, theta_m, torque, age
    st[S_HEALTH] = health


SampleValues = "UniTuple(float64, 9)"
"""(t_s, θ_H, θ_M, T_H measured (NaN: no torque sensor), roll, roll rate, speed m/s, age_s, S_HEALTH): a
sample's numbers, as the kernels return them (the order of `controller.sample.SensorSample`'s fields)."""


@kernel("float64(float64[::1], float64[::1])")
def speed_now(st, p):
    """The forward speed (m/s) the (ideal) wheel-speed sensor reads: the rolling bike's, 0 on the standstill rig."""
    if p[P_ROLLING_BIKE] != 0.0:
        return st[S_ROLLING + rolling.SPEED]
    return 0.0


@kernel(f"{SampleValues}(float64[::1], float64[::1])")
def sample_values(st, p):
    """The numbers of the sample the last `sim_read` measured (see SampleValues)."""
    roll, roll_rate = roll_now(st, p)
    return (st[S_T], st[S_MEAS_THETA_H], st[S_MEAS_THETA_M], st[S_MEAS_TORQUE], roll, roll_rate, speed_now(st, p),
            st[S_MEAS_AGE], st[S_HEALTH])


@kernel(f"{SampleValues}(float64[::1], float64[::1], float64[::1], float64[::1])")
def sim_read(st, p, rp, table):
    """`SimBike.read`'s numerics: advance one period (not on the first call), then measure at t_k;
    the sample's numbers (see SampleValues)."""
    if st[S_STARTED] != 0.0:
        if p[P_ROLLING_BIKE] != 0.0:
            rolling_period(st, p, rp, table)
        else:
            standstill_period(st, p, rp, table)
        st[S_TICK] += 1.0
        st[S_T] = st[S_TICK] * p[P_DT]  # from the count, so time never drifts
    st[S_STARTED] = 1.0
    measure(st, p, rp, table)
    return sample_values(st, p)


@kernel("void(float64[::1], float64[::1], float64)")
def sim_write(st, p, motor_torque_nm):
    """`SimBike.write`'s numerics: hold T_M (N·m) over the coming period, clipped to the drive's
    limit; a non-finite command is counted and taken as zero."""
    st[S_WRITES] += 1.0
    if not math.isfinite(motor_torque_nm):
        st[S_NONFINITE_COMMANDS] += 1.0
        motor_torque_nm = 0.0
    limit = p[P_MOTOR_MAX]
    value = -limit if -limit > motor_torque_nm else motor_torque_nm  # = min(max(T_M, −limit), limit)
    st[S_MOTOR_CMD] = limit if limit < value else value
