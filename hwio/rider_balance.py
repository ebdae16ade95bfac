"""A rider who balances the rolling bike and follows a slalom, and the slalom course.

**The rider of the slalom: Sharp's optimal preview controller** (`preview_rider`, per tick
`preview_rider_step`): R. S. Sharp, *Optimal stabilization and path-following controls for a
bicycle*, Proc. IMechE C 221(4):415–427, 2007 — a discrete linear-quadratic regulator on the bicycle's
states and on the path ahead (a shift register of preview points), its steer torque applied at the
handlebar, so the assist motor acts on it exactly as on a real rider's. Here with the arms'
neuromuscular filter of Hess et al. (below), G_nm = ω_nm²/(s² + 2ζ_nm·ω_nm·s + ω_nm²), ω_nm = 30 rad/s,
ζ_nm = 0.707, between the regulator's command and the torque; the command is renewed every 20 ms
(held in between: a 0–20 ms sampling delay), the preview reaches 1.5 s ahead, the torque is limited to
±25 N·m. The regulator is designed on the rider's view of the bike without assist (the spring's rotor
rigid on the bar, which the rider does not feel): a rider who knows the bike, toddler included, and
meets the assist unprepared. `learned_torque_gain` models a rider who has adapted to a proportional
assist instead.

**Also here, validated but not used for the slalom: Hess, Moore & Hubbard's model** (`hess_gains`):
R. Hess, J. K. Moore, M. Hubbard, *Modeling the manually controlled bicycle*, IEEE Trans. SMC-A
42(3):545–557, 2012, reference implementation J. K. Moore's HumanControl (github.com/moorepants/
HumanControl). Nested loops ψ_c = k_y(y_c − y_Q), φ_c = k_ψ(ψ_c − ψ), φ̇_c = k_φ(φ_c − φ),
δ_c = k_φ̇(φ̇_c − φ̇), T_H = G_nm·k_δ(δ_c − δ); k_δ, k_φ̇ give the closed δ and φ̇ loops a 10 dB
neuromuscular peak, k_φ, k_ψ, k_y put the open loops' crossovers at 2, 1, 0.5 rad/s. `hess_gains`
reproduces HumanControl's published benchmark gains (tests), but on the toddler e-bike its rules give
an unstable rider at 2 m/s (HumanControl itself warns below 2.5 m/s) and a lateral bandwidth of
0.5 rad/s, a quarter of a 5 m slalom's 1.9 rad/s at 3 m/s — hence the preview rider.

Signs: this project's (roll, steer, heading, y all left/counter-clockwise positive) are the negatives
of Meijaard's; every law here is linear, so gains are the same (k_φ̇ < 0: to lean left, steer right).

**Slalom** (`SlalomCourse`): cones on the line y = 0 at x_i = x_0 + i·L, i = 0…n−1; the path passes
them alternately on the left and on the right at a lateral offset A,
y(x) = A·w(x)·cos(π(x − x_0)/L), with w a raised-cosine window rising over the cone spacing before
the first cone and falling over the one after the last (a smooth entry and exit). Like Fig 9 of
the paper (whose spacing is not given): the defaults are L = 5 m, A = 0.5 m, 8 cones after a
10 m run-up.

Per-tick kernels (`controller.kernels`, compiled): `preview_rider_step` and `course_lateral_m` take
plain floats and float64 arrays laid out by the index constants, and use no objects or allocation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from controller.kernels import kernel

if TYPE_CHECKING:  # scipy and controller.bicycle are imported where used: the per-tick kernels need neither
    from controller.assist import AssistConfig
    from controller.bicycle import Canonical, SteerDrive, WhippleParameters
    from controller.assist import AssistController
    from controller.limiter import TorqueLimiter
    from hwio.rolling import RollingBike

NEURO_FREQ_RAD_S = 30.0
NEURO_DAMPING = 0.707
CROSSOVER_RAD_S = {"roll": 2.0, "heading": 1.0, "lateral": 0.5}
"""Hess et al.'s open-loop crossover frequencies for steer-torque control (HumanControl's find_open_gain)."""
PEAK_RATIO = math.sqrt(10.0)
"""10 dB resonant peak over the flat part of the closed inner loops."""

@dataclass(frozen=True)
class SlalomCourse:
    """The cones and the path around them (see the module docstring). Lengths in m."""

    cone_spacing_m: float = 5.0
    lateral_offset_m: float = 0.5
    cones: int = 8
    first_cone_x_m: float = 10.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cone_spacing_m) and 1.0 <= self.cone_spacing_m <= 50.0):
            raise ValueError(f"cone_spacing_m must be within 1…50 m, got {self.cone_spacing_m!r}")
        if not (math.isfinite(self.lateral_offset_m) and 0.0 <= self.lateral_offset_m <= 5.0):
            raise ValueError(f"lateral_offset_m must be within 0…5 m, got {self.lateral_offset_m!r}")
        if not (isinstance(self.cones, int) and 1 <= self.cones <= 100):
            raise ValueError(f"cones must be an integer within 1…100, got {self.cones!r}")
        if not (math.isfinite(self.first_cone_x_m) and self.first_cone_x_m >= self.cone_spacing_m):
            raise ValueError(f"first_cone_x_m must be ≥ the cone spacing, got {self.first_cone_x_m!r}")

    @property
    def length_m(self) -> float:
        """From the start to the end of the exit window, m."""
        return self.first_cone_x_m + self.cone_spacing_m * self.cones

    def cone_x_m(self) -> list[float]:
        return [self.first_cone_x_m + i * self.cone_spacing_m for i in range(self.cones)]

    def lateral_m(self, x_m: float) -> float:
        return course_lateral_m(x_m, self.first_cone_x_m, self.cone_spacing_m, self.lateral_offset_m, self.cones)


@kernel("float64(float64, float64, float64, float64, float64)")
def course_lateral_m(x_m: float, first_cone_x_m: float, spacing_m: float, offset_m: float, cones: float) -> float:
    """The slalom path y(x), m (pure float function; see the module docstring)."""
    u = (x_m - first_cone_x_m) / spacing_m  # in cone spacings from the first cone
    last = cones - 1.0
    if u <= -1.0 or u >= last + 1.0:
        return 0.0
    if u < 0.0:
        window = 0.5 - 0.5 * math.cos(math.pi * (u + 1.0))
    elif u > last:
        window = 0.5 + 0.5 * math.cos(math.pi * (u - last))
    else:
        window = 1.0
    return offset_m * window * math.cos(math.pi * u)


def _second_order_zoh(omega: float, zeta: float, dt_s: float) -> tuple[float, ...]:
    """Φ (row-major) and Γ of ω²/(s² + 2ζωs + ω²) in states [y, ẏ], input held over dt_s."""
    A = np.array([[0.0, 1.0], [-omega**2, -2.0 * zeta * omega]])
    B = np.array([[0.0], [omega**2]])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A, B
    from scipy.linalg import expm

    E = expm(M * dt_s)
    return (*E[:2, :2].ravel(), *E[:2, 2])


@dataclass(frozen=True)
class HessGains:
    """k_δ (N·m/rad), k_φ̇ (rad·s/rad), k_φ (1/s), k_ψ (rad/rad), k_y (rad/m)."""

    k_delta: float
    k_phidot: float
    k_phi: float
    k_psi: float
    k_y: float


# --- the linear plant the rider closes his loops around ---------------------------------------------

PLANT_OUTPUTS = ("steer", "roll_rate", "roll", "heading", "y_front")


def rider_plant(can: Canonical, drive: SteerDrive | None, bike: WhippleParameters, speed_m_s: float,
                assist: AssistConfig | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(A, b, C) from T_H to `PLANT_OUTPUTS`: the bicycle (with drive and the assist's continuous
    closed loop, when given) plus heading and rear-contact lateral position,
    ψ̇ = (v·δ + c·δ̇)·cos λ / w, ẏ_P = v·ψ, y_Q = y_P + w·ψ − c·cos λ·δ (linearised)."""
    from controller.bicycle import assisted_closed_loop, coupled_state_space, whipple_state_space

    if drive is None:
        A0, B0 = whipple_state_space(can, speed_m_s)
        b0 = B0[:, 1]
        n_q, roll_i, steer_i = 2, 0, 1
    elif assist is None:
        A0, B0, _ = coupled_state_space(can, drive, speed_m_s)
        b0 = B0[:, 1]
        n_q, roll_i, steer_i = 3, 0, 1
    else:
        A0 = assisted_closed_loop(can, drive, speed_m_s, assist, discrete=False)
        _, B0, _ = coupled_state_space(can, drive, speed_m_s)
        from controller.assist import controller_state_space

        _, Bc, _, _ = controller_state_space(assist, discrete=False)
        b0 = np.concatenate([B0[:, 1], Bc[:, 2]])  # T_H drives the bike and the torque-sensor input
        n_q, roll_i, steer_i = 3, 0, 1
    n = A0.shape[0]
    A = np.zeros((n + 2, n + 2))
    A[:n, :n] = A0
    k = bike.c * math.cos(bike.lam) / bike.w
    A[n, steer_i] = speed_m_s * math.cos(bike.lam) / bike.w  # ψ̇
    A[n, n_q + steer_i] = k
    A[n + 1, n] = speed_m_s  # ẏ_P = v ψ
    b = np.concatenate([b0, [0.0, 0.0]])
    C = np.zeros((5, n + 2))
    C[0, steer_i] = 1.0
    C[1, n_q + roll_i] = 1.0
    C[2, roll_i] = 1.0
    C[3, n] = 1.0
    C[4, n + 1], C[4, n], C[4, steer_i] = 1.0, bike.w, -bike.c * math.cos(bike.lam)
    return A, b, C


def _loop_response(A: NDArray[np.float64], b: NDArray[np.float64], C: NDArray[np.float64], gains: list[float],
                   loop: int, closed: bool, w: NDArray[np.float64]) -> NDArray[np.complex128]:
    """Frequency response of loop `loop` (0 = δ … 4 = y) with loops 0…loop−1 closed with `gains`
    and the neuromuscular filter in: closed (output/command of this loop with its gain `gains[loop]`)
    or open (output per unit error with the loop's gain set to 1)."""
    wn, z = NEURO_FREQ_RAD_S, NEURO_DAMPING
    n = A.shape[0]
    # the rider's T_H as a state pair [T, Ṫ]; its input u = k_δ·(δ_c − δ)
    Af = np.zeros((n + 2, n + 2))
    Af[:n, :n] = A
    Af[:n, n] = b
    Af[n, n + 1] = 1.0
    Af[n + 1, n] = -wn**2
    Af[n + 1, n + 1] = -2 * z * wn
    Cf = np.hstack([C, np.zeros((5, 2))])
    # δ_c (or the innermost open command) as a linear function of the state, built outward-in:
    # command_j = k_j·(command_{j+1} − out_j); the loops above `loop` are open.
    k = list(gains)
    if not closed:
        k[loop] = 1.0
    # u = k_δ(δ_c − δ) with δ_c = k_φ̇(φ̇_c − φ̇), … down to this loop's command r:
    # u = G_r·r − Σ (feedback of the closed loops' outputs)
    feedback = np.zeros(n + 2)
    gain_r = 1.0
    for j in range(loop + 1):
        # product of the gains from loop 0 up to j
        prod = float(np.prod(k[: j + 1]))
        feedback += prod * Cf[j]
        gain_r = prod
    Acl = Af.copy()
    Acl[n + 1] -= wn**2 * feedback
    bcl = np.zeros(n + 2)
    bcl[n + 1] = wn**2 * gain_r
    out = Cf[loop]
    eye = np.eye(n + 2)
    H = np.array([out @ np.linalg.solve(1j * wk * eye - Acl, bcl) for wk in w])
    if closed:
        return H
    # open loop of this loop: the error e = r − out drives out through H_e; with loop closed at unit
    # gain H = L/(1+L) ⇒ L = H/(1 − H)
    return H / (1.0 - H)


def _peak_ratio_error(mag: NDArray[np.float64], w: NDArray[np.float64], loop: int) -> float:
    """HumanControl's delta_mag_closed: the neuromuscular peak over the flat point just left of it,
    minus √10. The flat point is the inflection of |H| left of the peak (zero crossing of the second
    difference on the grid); if there is none, the steepest-descent point (δ loop) or 3 rad/s (φ̇)."""
    i_peak = int(np.argmax(mag))
    trunc = mag[: i_peak + 1]
    dmag = np.concatenate([[0.0], np.diff(trunc)])
    ddmag = np.concatenate([[0.0], np.diff(dmag)])
    i_dd = int(np.argmax(ddmag))
    i_flat = 0
    for i in range(i_dd, 0, -1):
        if ddmag[i - 1] < 0.0 < ddmag[i]:
            i_flat = i
            break
    if i_flat == 0:
        i_flat = int(np.argmin(dmag)) if loop == 0 else int(np.argmin(np.abs(3.0 - w[: i_peak + 1])))
    return float(mag[i_peak] / trunc[i_flat] - PEAK_RATIO)


def hess_gains(A: NDArray[np.float64], b: NDArray[np.float64], C: NDArray[np.float64],
               guess: tuple[float, float] = (40.0, -0.05), lateral_crossover_rad_s: float = CROSSOVER_RAD_S["lateral"],
               ) -> HessGains:
    """The five gains by Hess et al.'s rules (module docstring) for the plant (A, b, C) of `rider_plant`.

    k_δ and k_φ̇ are roots of the 10 dB peak condition, bracketed by scanning multiplicatively from
    `guess` (HumanControl uses fzero from a tabulated guess); ValueError if no root is found.
    """
    w_closed = np.logspace(-2, 2, 1000)
    gains = [0.0] * 5
    for loop, start in ((0, guess[0]), (1, guess[1])):
        def err(kk: float, loop: int = loop) -> float:
            gains[loop] = kk
            return _peak_ratio_error(np.abs(_loop_response(A, b, C, gains, loop, True, w_closed)), w_closed, loop)

        gains[loop] = _bracketed_root(err, start)
    scale = lateral_crossover_rad_s / CROSSOVER_RAD_S["lateral"]  # Hess's ratios 4 : 2 : 1 kept
    for loop, name in ((2, "roll"), (3, "heading"), (4, "lateral")):
        wc = CROSSOVER_RAD_S[name] * scale
        gains[loop] = 1.0 / abs(_loop_response(A, b, C, gains, loop, False, np.array([wc]))[0])
    return HessGains(*gains)


def _bracketed_root(f: Callable[[float], float], start: float, ratio: float = 1.1, steps: int = 100) -> float:
    """The root of f nearest to `start` (log scale, same sign): scan start·ratio^±i outward, both ways
    alternately, until f changes sign between neighbours; then Brent's method between them."""
    f_start = f(start)
    ends = {ratio: (start, f_start), 1.0 / ratio: (start, f_start)}
    for _ in range(steps):
        for direction, (previous, f_previous) in list(ends.items()):
            candidate = previous * direction
            f_candidate = f(candidate)
            if (f_candidate < 0.0) != (f_previous < 0.0):
                lo, hi = sorted((previous, candidate))
                from scipy.optimize import brentq

                return float(brentq(f, lo, hi, xtol=1e-12, rtol=1e-10))
            ends[direction] = (candidate, f_candidate)
    raise ValueError(f"no gain with a 10 dB peak found near {start}")


# --- Sharp's optimal preview rider (the one the slalom uses) -------------------------------------

# layout of the preview rider's arrays (the preview gains follow the fixed part)
(S_K_ROLL, S_K_STEER, S_K_ROLL_RATE, S_K_STEER_RATE, S_K_HEADING, S_K_Y, S_K_TORQUE, S_K_TORQUE_RATE,
 S_POINTS, S_SAMPLE_TICKS, S_SPACING_S, S_TORQUE_MAX, S_NM00, S_NM01, S_NM10, S_NM11, S_NMG0, S_NMG1,
 S_COURSE_X0, S_COURSE_SPACING, S_COURSE_OFFSET, S_COURSE_CONES) = range(22)  # fmt: skip
S_PREVIEW_GAINS = 22
(S_TORQUE, S_TORQUE_RATE, S_COMMAND, S_COUNTDOWN) = range(4)
PREVIEW_STATE_SIZE = 4


@dataclass(frozen=True)
class PreviewRider:
    """Gains of the optimal preview rider (Sharp 2007), for one bike at one speed.

    Attributes:
        state_gains: on [φ, δ, φ̇, δ̇, ψ, y_P, T, Ṫ] (SI), the command is u = −K_x·x − K_r·r.
        preview_gains: on the path's lateral position at the front contact point and ahead of it,
            one per sample spacing (N·m/m).
        sample_s: the rider's sample period, s (the command is held in between).
        speed_m_s: the speed the gains were computed for.
    """

    state_gains: tuple[float, ...]
    preview_gains: tuple[float, ...]
    sample_s: float
    speed_m_s: float


def preview_rider(can: Canonical, drive: SteerDrive | None, bike: WhippleParameters, speed_m_s: float,
                  preview_s: float = 1.5, sample_s: float = 0.02, path_weight_per_m2: float = 1.0,
                  torque_weight_per_nm2: float = 0.002, roll_weight_per_rad2: float = 0.0,
                  learned_torque_gain: float = 1.0) -> PreviewRider:
    """The discrete LQR preview controller of R. S. Sharp, *Optimal stabilization and path-following
    controls for a bicycle*, Proc. IMechE C 221(4):415–427 (2007), on this bike, with Hess et al.'s
    neuromuscular filter G_nm in front of the handlebar (its two states are the rider's own).

    Design model: the rider's view of the bike — the drive's rotor rigidly on the bar (k → ∞: J_M
    added to the steer inertia, C_M to the bearing's C_s; the rider does not feel the rotor), the
    heading and rear-contact lateral position, G_nm; sampled at `sample_s` (ZOH). The path ahead is a
    shift register of N + 1 = preview_s/sample_s + 1 lateral positions at the front contact point's
    distance v·sample_s·i ahead, i = 0…N. Cost per sample: q_y·(y_Q − r_0)² + q_φ·φ² + r_T·u²
    (u the neuromuscular command, N·m). Gains from the discrete Riccati equation (scipy).
    `learned_torque_gain` is how much steer torque the rider expects per N·m of his own — 1 on an
    unassisted bike, 1 + K_p for a rider who has adapted to the torque-sensor proportional assist.
    """
    from scipy.linalg import expm, solve_discrete_are

    m = can.M.copy()
    damping = can.damping(speed_m_s).copy()
    if drive is not None:
        m[1, 1] += drive.motor.inertia_kgm2
        damping[1, 1] += drive.steer_viscous_nms_per_rad + drive.motor.viscous_nms_per_rad
    m_inv = np.linalg.inv(m)
    wn, zeta = NEURO_FREQ_RAD_S, NEURO_DAMPING
    cos_lam = math.cos(bike.lam)
    A = np.zeros((8, 8))
    A[0:2, 2:4] = np.eye(2)
    A[2:4, 0:2] = -m_inv @ can.stiffness(speed_m_s)
    A[2:4, 2:4] = -m_inv @ damping
    A[2:4, 6] = m_inv[:, 1] * learned_torque_gain  # T acts on the steer
    A[4, 1] = speed_m_s * cos_lam / bike.w
    A[4, 3] = bike.c * cos_lam / bike.w
    A[5, 4] = speed_m_s
    A[6, 7] = 1.0
    A[7, 6], A[7, 7] = -wn**2, -2 * zeta * wn
    B = np.zeros((8, 1))
    B[7, 0] = wn**2
    M = np.zeros((9, 9))
    M[:8, :8], M[:8, 8:] = A, B
    E = expm(M * sample_s)
    Phi, Gamma = E[:8, :8], E[:8, 8:]
    n_points = int(round(preview_s / sample_s)) + 1
    n = 8 + n_points
    Az = np.zeros((n, n))
    Az[:8, :8] = Phi
    Az[8 : n - 1, 9:n] = np.eye(n_points - 1)  # the preview moves one sample closer each sample
    Bz = np.vstack([Gamma, np.zeros((n_points, 1))])
    error = np.zeros(n)  # y_Q − r_0
    error[5], error[4], error[1] = 1.0, bike.w, -bike.c * cos_lam
    error[8] = -1.0
    Q = path_weight_per_m2 * np.outer(error, error)
    Q[0, 0] += roll_weight_per_rad2
    Q += 1e-9 * np.eye(n)  # keeps the Riccati solve regular; far below every physical weight
    R = np.array([[torque_weight_per_nm2]])
    P = solve_discrete_are(Az, Bz, Q, R)
    K = np.linalg.solve(R + Bz.T @ P @ Bz, Bz.T @ P @ Az)[0]
    return PreviewRider(tuple(float(k) for k in K[:8]), tuple(float(k) for k in K[8:]), sample_s, speed_m_s)


def pack_preview_rider(rider: PreviewRider, course: SlalomCourse, dt_s: float, torque_max_nm: float = 25.0,
                       ) -> NDArray[np.float64]:
    """The parameter array of `preview_rider_step` at the controller period dt_s (s)."""
    ticks = rider.sample_s / dt_s
    if abs(ticks - round(ticks)) > 1e-9 or round(ticks) < 1:
        raise ValueError(f"the rider's sample period {rider.sample_s} s must be a whole number of periods {dt_s} s")
    p = np.zeros(S_PREVIEW_GAINS + len(rider.preview_gains))
    p[S_K_ROLL : S_K_TORQUE_RATE + 1] = rider.state_gains
    p[S_POINTS] = len(rider.preview_gains)
    p[S_SAMPLE_TICKS] = round(ticks)
    p[S_SPACING_S] = rider.sample_s
    p[S_TORQUE_MAX] = torque_max_nm
    p[S_NM00 : S_NMG1 + 1] = _second_order_zoh(NEURO_FREQ_RAD_S, NEURO_DAMPING, dt_s)
    p[S_COURSE_X0], p[S_COURSE_SPACING] = course.first_cone_x_m, course.cone_spacing_m
    p[S_COURSE_OFFSET], p[S_COURSE_CONES] = course.lateral_offset_m, float(course.cones)
    p[S_PREVIEW_GAINS:] = rider.preview_gains
    return p


@kernel("float64(float64[::1], float64[::1], float64, float64, float64, float64, float64, float64, float64, float64)")
def preview_rider_step(rs: NDArray[np.float64], p: NDArray[np.float64], roll: float, steer: float, roll_rate: float,
                       steer_rate: float, heading: float, y_rear: float, x_front: float, speed: float) -> float:
    """One controller period of the preview rider: returns T_H (N·m) to hold over it and advances
    the neuromuscular filter (exact ZOH per period). Every `S_SAMPLE_TICKS` periods the rider looks
    at the path ahead and renews the command u (held in between)."""
    torque = rs[S_TORQUE]
    limit = p[S_TORQUE_MAX]
    torque = limit if torque > limit else (-limit if torque < -limit else torque)
    if rs[S_COUNTDOWN] <= 0.0:
        u = -(p[S_K_ROLL] * roll + p[S_K_STEER] * steer + p[S_K_ROLL_RATE] * roll_rate
              + p[S_K_STEER_RATE] * steer_rate + p[S_K_HEADING] * heading + p[S_K_Y] * y_rear
              + p[S_K_TORQUE] * rs[S_TORQUE] + p[S_K_TORQUE_RATE] * rs[S_TORQUE_RATE])
        ahead = speed * p[S_SPACING_S]
        x0, spacing, offset, cones = p[S_COURSE_X0], p[S_COURSE_SPACING], p[S_COURSE_OFFSET], p[S_COURSE_CONES]
        for i in range(int(p[S_POINTS])):
            u -= p[S_PREVIEW_GAINS + i] * course_lateral_m(x_front + i * ahead, x0, spacing, offset, cones)
        rs[S_COMMAND] = u
        rs[S_COUNTDOWN] = p[S_SAMPLE_TICKS]
    rs[S_COUNTDOWN] -= 1.0
    u = rs[S_COMMAND]
    a, b = rs[S_TORQUE], rs[S_TORQUE_RATE]
    rs[S_TORQUE] = p[S_NM00] * a + p[S_NM01] * b + p[S_NMG0] * u
    rs[S_TORQUE_RATE] = p[S_NM10] * a + p[S_NM11] * b + p[S_NMG1] * u
    return torque


# --- a slalom ride -------------------------------------------------------------------------------


@dataclass(frozen=True)
class SlalomSummary:
    """Statistics over the cone section (first to last cone), SI units (rad, rad/s, N·m, m).

    Attributes:
        rider_torque_rms_nm, rider_torque_peak_nm: T_H.
        roll_rms_rad, roll_peak_rad, roll_rate_rms_rad_s, roll_rate_peak_rad_s: the bike's lean.
        assist_torque_rms_nm: T_M applied.
        path_error_rms_m: front contact point from the path.
        finite: the ride stayed finite (the rider kept the bike up).
    """

    rider_torque_rms_nm: float
    rider_torque_peak_nm: float
    roll_rms_rad: float
    roll_peak_rad: float
    roll_rate_rms_rad_s: float
    roll_rate_peak_rad_s: float
    assist_torque_rms_nm: float
    path_error_rms_m: float
    finite: bool


def ride_slalom(bike: RollingBike, rider: NDArray[np.float64], course: SlalomCourse,
                controller: AssistController | None = None, limiter: TorqueLimiter | None = None,
                record: dict[str, list[float]] | None = None) -> SlalomSummary:
    """Ride `course` once with the preview rider `rider` (`pack_preview_rider`) on `bike`, the assist
    (if given) closed around it tick by tick as the loop runs it: read → rider → compute(θ_H, T_H)
    → limiter → commit → write. The torque sensor reads T_H exactly. `record` (if given) collects
    t, T_H, T_M, roll, roll rate, x, y per tick (for plots like the paper's Figs 10–11)."""
    from hwio.rolling import HEADING, ROLL, ROLL_RATE, SPEED, STEER, STEER_RATE, Y

    dt = bike.period_s
    state = bike.state
    rider_state = np.zeros(PREVIEW_STATE_SIZE)
    if controller is not None:
        controller.settle(bike.theta_h_rad)
    x_first, x_last = course.first_cone_x_m, course.first_cone_x_m + course.cone_spacing_m * (course.cones - 1)
    stats = np.zeros(8)  # sums of squares and peaks over the cone section
    count = 0
    motor = 0.0
    while True:
        x_front, y_front = bike.front_contact
        if x_front > course.length_m or not math.isfinite(x_front):
            break
        rider_torque = preview_rider_step(rider_state, rider, state[ROLL], state[STEER], state[ROLL_RATE],
                                          state[STEER_RATE], state[HEADING], state[Y], x_front, state[SPEED])
        if controller is not None and limiter is not None:
            command = controller.compute(state[STEER], rider_torque).motor_torque_cmd_nm
            motor = limiter.step(command, dt).applied_nm
            controller.commit(motor)
        if x_first <= x_front <= x_last:
            values = (rider_torque, state[ROLL], state[ROLL_RATE], y_front - course.lateral_m(x_front), motor)
            for i, value in enumerate(values):
                stats[i] += value * value
            for i, value in enumerate(values[:3]):
                stats[5 + i] = max(stats[5 + i], abs(value))
            count += 1
        if record is not None:
            for key, value in (("t_s", bike.t_s), ("rider_torque_nm", rider_torque), ("motor_torque_nm", motor),
                               ("roll_rad", state[ROLL]), ("roll_rate_rad_s", state[ROLL_RATE]),
                               ("x_m", x_front), ("y_m", y_front)):
                record.setdefault(key, []).append(float(value))
        bike.tick(rider_torque, motor)
        if bike.t_s > 10.0 * course.length_m / state[SPEED] + 60.0 or abs(state[ROLL]) > 1.0:
            break  # fallen over (|φ| > 57°) or going nowhere
    rms = np.sqrt(stats[:5] / max(count, 1))
    return SlalomSummary(float(rms[0]), float(stats[5]), float(rms[1]), float(stats[6]), float(rms[2]),
                         float(stats[7]), float(rms[4]), float(rms[3]),
                         finite=bool(np.all(np.isfinite(bike.state)) and abs(state[ROLL]) <= 1.0))
