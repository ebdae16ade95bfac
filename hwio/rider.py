"""The simulated rider: a target handlebar-angle profile tracked by a human-like impedance.

A rider does not apply a torque profile; they aim the handlebar at an angle and their arms
act as a spring–damper around that aim (an impedance, as in the human motor-control
literature). So the rider torque is

    T_H = sat( K·(θ_ref − θ_H) + B·(ω_ref − ω_H),  ±T_max )

with human-scale gains: K of tens of N·m/rad, B of a few N·m·s/rad, T_max ≈ 25 N·m (two
arms on a ~0.3 m lever). Defaults K = 20, B = 6 (docs/hwio.md: a stiffer or less damped
rider destabilises the DOB-assisted handlebar, whose closed loop lags G_R above ~0.1 Hz). T_H is the quantity the assist should make smaller: the rider
aims the same way whatever the load, and a heavier or stickier handlebar lags the aim
more, which the impedance turns into more torque — as a person feels it.

Profiles (`PROFILES`) give θ_ref(t) (rad) and its rate ω_ref(t) (rad/s):

    hold               constant angle
    alternating_30deg  the paper's experiment (Section VI): 30° counter-clockwise, then
                       clockwise, alternately, with minimum-jerk strokes and dwells
    sine               A·sin(2π f t)
    chirp              linear chirp f0 → f1 over a duration, then repeats
    step               0 until t_step, then a constant angle
    recorded           a CSV of (t_s, theta_deg) samples, linearly interpolated

and open-loop torque riders (`TORQUE_PROFILES`), who apply a torque whatever the bar does —
the input of the paper's Section V-B simulation, used to check SimBike against the linear
model, and the excitation of the measured frequency response:

    torque_sine        T_H = A·sin(2π f t), faded in over ramp_s (controller.linear_sim's default)
    torque_chirp       the repeated logarithmic chirp of controller.conditions.torque_chirp

and one rider who balances a rolling bike (`BALANCE_PROFILES`; `hwio.sim` with speed_m_s > 0):

    slalom             Sharp's optimal preview rider on a slalom course (hwio.rider_balance)

**Kernels.** Every profile is evaluated by the kernels `profile_aim`, `open_loop_torque` and
`rider_torque` (`controller.kernels`) from a packed parameter array (`R_*` layout: the profile's
kind, its start time, the impedance, then the profile's own parameters) and a table (the
samples of a recorded profile, else empty). The factories below validate and pack; `Rider`
and the simulated bike call the same kernels, so the profiles have one implementation.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from controller.kernels import kernel, torque_chirp_kernel

ProfileFn = Callable[[float], tuple[float, float]]
"""t (s) → (θ_ref rad, ω_ref rad/s)."""

# profile kinds (R_KIND)
(HOLD, ALTERNATING, SINE, CHIRP, STEP, RECORDED, TORQUE_SINE, TORQUE_CHIRP, SLALOM) = range(9)  # fmt: skip
FIRST_TORQUE_KIND = TORQUE_SINE
"""Kinds from here on are open-loop torque riders (SLALOM is neither: `hwio.sim` steps it)."""
# rider array layout: header, then the profile's parameters from R_P on
R_KIND, R_T0, R_STIFFNESS, R_DAMPING, R_MAX_TORQUE, R_HELD_AIM = range(6)
R_P = 6
EMPTY_TABLE = np.zeros(0)


def _finite(name: str, value: Any, low: float | None = None, high: float | None = None) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if low is not None and v < low:
        raise ValueError(f"{name} must be ≥ {low}, got {v}")
    if high is not None and v > high:
        raise ValueError(f"{name} must be ≤ {high}, got {v}")
    return v


# --- the kernels ------------------------------------------------------------------------------


@kernel("UniTuple(float64, 2)(float64)")
def _min_jerk(fraction):
    """Minimum-jerk blend s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and ds/dτ, for τ in [0, 1]."""
    t = 0.0 if fraction < 0.0 else (1.0 if fraction > 1.0 else fraction)  # = min(max(fraction, 0.0), 1.0)
    s = t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
    ds = 30.0 * t * t * (1.0 - t) * (1.0 - t)
    return s, ds


@kernel("UniTuple(float64, 2)(float64[::1], float64[::1], float64)")
def profile_aim(rp, table, t):
    """(θ_ref rad, ω_ref rad/s) of the aim profile packed in `rp` at profile time t (s); see each factory."""
    kind = int(rp[R_KIND])
    p = R_P
    if kind == HOLD:
        return rp[p], 0.0
    if kind == ALTERNATING:
        amp, t_ccw, t_cw, dwell, t0, first, cycle = rp[p], rp[p + 1], rp[p + 2], rp[p + 3], rp[p + 4], rp[p + 5], rp[p + 6]
        if t < t0:
            return 0.0, 0.0
        tau = t - t0
        if tau < first:
            s, ds = _min_jerk(tau / first)
            return amp * s, amp * ds / first
        tau -= first
        if tau < dwell:
            return amp, 0.0
        tau = (tau - dwell) % cycle
        if tau < t_cw:  # +A → −A
            s, ds = _min_jerk(tau / t_cw)
            return amp - 2.0 * amp * s, -2.0 * amp * ds / t_cw
        tau -= t_cw
        if tau < dwell:
            return -amp, 0.0
        tau -= dwell
        if tau < t_ccw:  # −A → +A
            s, ds = _min_jerk(tau / t_ccw)
            return -amp + 2.0 * amp * s, 2.0 * amp * ds / t_ccw
        return amp, 0.0
    if kind == SINE:
        amp, w = rp[p], rp[p + 1]
        return amp * math.sin(w * t), amp * w * math.cos(w * t)
    if kind == CHIRP:
        amp, f0, period, rate = rp[p], rp[p + 1], rp[p + 2], rp[p + 3]
        tau = t % period
        phase = 2.0 * math.pi * (f0 * tau + 0.5 * rate * tau * tau)
        freq = f0 + rate * tau
        return amp * math.sin(phase), amp * 2.0 * math.pi * freq * math.cos(phase)
    if kind == STEP:
        return (rp[p], 0.0) if t >= rp[p + 1] else (0.0, 0.0)
    if kind == RECORDED:  # times table[:n], angles table[n:]; linear, the end values held
        n = table.shape[0] // 2
        if t <= table[0]:
            return table[n], 0.0
        if t >= table[n - 1]:
            return table[2 * n - 1], 0.0
        lo, hi = 0, n  # bisect.bisect_right(times, t) − 1
        while lo < hi:
            mid = (lo + hi) // 2
            if t < table[mid]:
                hi = mid
            else:
                lo = mid + 1
        i = lo - 1
        slope = (table[n + i + 1] - table[n + i]) / (table[i + 1] - table[i])
        return table[n + i] + slope * (t - table[i]), slope
    return math.nan, math.nan


@kernel("float64[::1](float64[::1], float64[::1], float64[::1])")
def profile_aims(rp, table, t_s):
    """θ_ref (rad) of the aim profile packed in `rp` at each sim time of `t_s` (s): the profile time
    is t − rp[R_T0], held at 0 before it (as `Rider.aim_rad`, for a whole run's samples at once)."""
    out = np.empty(t_s.shape[0])
    for i in range(t_s.shape[0]):
        tau = t_s[i] - rp[R_T0]
        out[i] = profile_aim(rp, table, 0.0 if tau < 0.0 else tau)[0]
    return out


@kernel("float64(float64[::1], float64)")
def open_loop_torque(rp, t):
    """T_H (N·m) of the open-loop torque profile packed in `rp` at profile time t (s)."""
    kind = int(rp[R_KIND])
    p = R_P
    if kind == TORQUE_SINE:
        amp, w, ramp = rp[p], rp[p + 1], rp[p + 2]
        fade = 1.0
        if ramp > 0.0:
            fade = t / ramp
            fade = 1.0 if fade > 1.0 else fade  # = min(t / ramp, 1.0)
        return amp * fade * math.sin(w * t)
    if kind == TORQUE_CHIRP:
        return torque_chirp_kernel(t, rp[p], rp[p + 1], rp[p + 2], rp[p + 3], rp[p + 4], rp[p + 5])
    return math.nan


@kernel("float64(float64[::1], float64[::1], float64, float64, float64)")
def rider_torque(rp, table, t_s, theta_rad, omega_rad_s):
    """T_H (N·m) at sim time t_s with the handlebar at θ_H (rad), ω_H (rad/s): an open-loop torque
    rider's profile, or the impedance around an aim (see `Rider`). NaN for the slalom rider."""
    kind = int(rp[R_KIND])
    tau = t_s - rp[R_T0]
    if kind == SLALOM:
        return math.nan
    if kind >= FIRST_TORQUE_KIND:
        return open_loop_torque(rp, tau) if tau >= 0.0 else 0.0
    if tau >= 0.0:
        theta_ref, omega_ref = profile_aim(rp, table, tau)
    else:  # before t0 the rider holds the profile's initial aim
        theta_ref, omega_ref = rp[R_HELD_AIM], 0.0
    t = rp[R_STIFFNESS] * (theta_ref - theta_rad) + rp[R_DAMPING] * (omega_ref - omega_rad_s)
    limit = rp[R_MAX_TORQUE]
    return limit if t > limit else (-limit if t < -limit else t)


# --- the profiles -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Profile:
    """A validated, packed profile: `kind`, its parameters (from R_P on) and its table.

    Calling an aim profile gives (θ_ref rad, ω_ref rad/s) at t (s) — a `ProfileFn`; calling a
    torque profile gives T_H (N·m). Both through the kernels.
    """

    kind: int
    params: tuple[float, ...]
    table: NDArray[np.float64] = field(default_factory=lambda: EMPTY_TABLE)

    def array(self, t0_s: float = 0.0, impedance: RiderImpedance | None = None) -> NDArray[np.float64]:
        """The rider array (R_* layout) of this profile with a start time and an impedance."""
        imp = impedance or RiderImpedance()
        rp = np.zeros(R_P + len(self.params))
        rp[R_KIND], rp[R_T0] = self.kind, t0_s
        rp[R_STIFFNESS], rp[R_DAMPING], rp[R_MAX_TORQUE] = imp.stiffness_nm_per_rad, imp.damping_nms_per_rad, imp.max_torque_nm
        rp[R_P:] = self.params
        if self.kind < FIRST_TORQUE_KIND:
            rp[R_HELD_AIM] = profile_aim(rp, self.table, 0.0)[0]
        return rp

    def __call__(self, t: float) -> Any:
        rp = self.array()
        if self.kind >= FIRST_TORQUE_KIND:
            return open_loop_torque(rp, t)
        return profile_aim(rp, self.table, t)


def hold_profile(angle_deg: float = 0.0) -> Profile:
    return Profile(HOLD, (math.radians(_finite("angle_deg", angle_deg, -90.0, 90.0)),))


def alternating_profile(
    amplitude_deg: float = 30.0,
    ccw_stroke_s: float = 1.0,
    cw_stroke_s: float = 1.0,
    dwell_s: float = 0.5,
    start_s: float = 0.5,
) -> Profile:
    """The paper's "30 degrees counterclockwise, clockwise alternately".

    From 0 the rider turns to +A (counter-clockwise, half a stroke), dwells, turns to −A
    over `cw_stroke_s`, dwells, turns back to +A over `ccw_stroke_s`, and so on. Each
    stroke is a minimum-jerk move. Stroke times of the two directions may differ: the
    calibration (docs/hwio.md) uses that to reproduce the paper's asymmetric torque range.
    """
    amp = math.radians(_finite("amplitude_deg", amplitude_deg, 0.0, 90.0))
    t_ccw = _finite("ccw_stroke_s", ccw_stroke_s, 0.05, 60.0)
    t_cw = _finite("cw_stroke_s", cw_stroke_s, 0.05, 60.0)
    dwell = _finite("dwell_s", dwell_s, 0.0, 60.0)
    t0 = _finite("start_s", start_s, 0.0, 60.0)
    first = 0.5 * t_ccw  # 0 → +A covers half the angle of a full stroke
    cycle = t_cw + dwell + t_ccw + dwell
    return Profile(ALTERNATING, (amp, t_ccw, t_cw, dwell, t0, first, cycle))


def sine_profile(amplitude_deg: float = 30.0, freq_hz: float = 0.5) -> Profile:
    amp = math.radians(_finite("amplitude_deg", amplitude_deg, 0.0, 90.0))
    w = 2.0 * math.pi * _finite("freq_hz", freq_hz, 0.0, 20.0)
    return Profile(SINE, (amp, w))


def chirp_profile(
    amplitude_deg: float = 10.0, f0_hz: float = 0.1, f1_hz: float = 3.0, duration_s: float = 20.0
) -> Profile:
    """Linear chirp: phase φ(t) = 2π(f0·t + (f1 − f0)·t²/(2T)), repeating every T."""
    amp = math.radians(_finite("amplitude_deg", amplitude_deg, 0.0, 90.0))
    f0 = _finite("f0_hz", f0_hz, 0.0, 20.0)
    f1 = _finite("f1_hz", f1_hz, 0.0, 20.0)
    period = _finite("duration_s", duration_s, 0.1, 3600.0)
    return Profile(CHIRP, (amp, f0, period, (f1 - f0) / period))


def step_profile(step_deg: float = 10.0, at_s: float = 0.5) -> Profile:
    return Profile(STEP, (math.radians(_finite("step_deg", step_deg, -90.0, 90.0)), _finite("at_s", at_s, 0.0, 3600.0)))


def recorded_profile(path: str) -> Profile:
    """A recorded aim from a CSV with a header `t_s,theta_deg` (extra columns ignored).

    Linear interpolation between samples; before the first and after the last sample the
    end values are held. ω_ref is the slope of the segment.
    """
    file = Path(str(path))
    if not file.is_file():
        raise ValueError(f"recorded profile {file} does not exist")
    times: list[float] = []
    angles: list[float] = []
    with file.open(newline="") as handle:
        reader = csv.DictReader(handle)
        if reader.fieldnames is None or not {"t_s", "theta_deg"} <= set(reader.fieldnames):
            # the header is not echoed: the path is a client's, and the first line of any file the
            # server can read (a key, a password hash) would come back in the refusal
            raise ValueError(f"{file}: not a recorded profile (a CSV whose header names the columns t_s and theta_deg)")
        for line, row in enumerate(reader, start=2):
            t = _finite(f"{file}:{line} t_s", row["t_s"])
            if times and t <= times[-1]:
                raise ValueError(f"{file}:{line}: t_s must increase strictly")
            times.append(t)
            angles.append(math.radians(_finite(f"{file}:{line} theta_deg", row["theta_deg"], -90.0, 90.0)))
    if len(times) < 2:
        raise ValueError(f"{file}: a recorded profile needs at least two samples")
    return Profile(RECORDED, (), np.array(times + angles, dtype=np.float64))


def torque_sine_profile(amplitude_nm: float = 0.02, freq_hz: float = 0.2, ramp_s: float = 5.0) -> Profile:
    """T_H = A·sin(2π f t), N·m, faded in linearly over ramp_s (as controller.linear_sim.sine_torque)."""
    amp = _finite("amplitude_nm", amplitude_nm, -50.0, 50.0)
    w = 2.0 * math.pi * _finite("freq_hz", freq_hz, 0.0, 50.0)
    ramp = _finite("ramp_s", ramp_s, 0.0, 3600.0)
    return Profile(TORQUE_SINE, (amp, w, ramp))


def torque_chirp_profile(
    amplitude_nm: float = 0.1, f0_hz: float = 0.3, f1_hz: float = 4.0, period_s: float = 10.0, ramp_s: float = 1.0,
    amplitude_exponent: float = 1.0,
) -> Profile:
    """Repeated logarithmic torque chirp f0 → f1 (controller.conditions.torque_chirp), N·m: the
    excitation of the experimental frequency response."""
    from controller.conditions import ChirpExcitation  # pure; imported late to keep hwio light

    exc = ChirpExcitation(amplitude_nm=_finite("amplitude_nm", amplitude_nm), f0_hz=_finite("f0_hz", f0_hz),
                          f1_hz=_finite("f1_hz", f1_hz), period_s=_finite("period_s", period_s), ramp_s=_finite("ramp_s", ramp_s),
                          amplitude_exponent=_finite("amplitude_exponent", amplitude_exponent))
    return Profile(TORQUE_CHIRP, (exc.amplitude_nm, exc.f0_hz, exc.f1_hz, exc.period_s, exc.ramp_s, exc.amplitude_exponent))


TORQUE_PROFILES: dict[str, Callable[..., Profile]] = {"torque_sine": torque_sine_profile, "torque_chirp": torque_chirp_profile}

PROFILES: dict[str, Callable[..., Profile]] = {
    "hold": hold_profile,
    "alternating_30deg": alternating_profile,
    "sine": sine_profile,
    "chirp": chirp_profile,
    "step": step_profile,
    "recorded": recorded_profile,
}


MAX_PREVIEW_POINTS = 250


@dataclass(frozen=True)
class SlalomRider:
    """The parameters of the `slalom` rider (hwio.rider_balance; its gains are designed by the
    simulated bike for its own load, spring and speed): the course and the preview.

    Attributes:
        cone_spacing_m, lateral_offset_m, cones, first_cone_x_m: the `SlalomCourse`, m, with x
            from where the bike is when the rider takes over.
        preview_s: how far the rider looks ahead, s.
        sample_s: the rider's sample period, s (a whole number of controller periods).
    """

    cone_spacing_m: float = 5.0
    lateral_offset_m: float = 0.5
    cones: int = 8
    first_cone_x_m: float = 10.0
    preview_s: float = 1.5
    sample_s: float = 0.02

    def __post_init__(self) -> None:
        self.course()  # validates the course
        _finite("preview_s", self.preview_s, 0.1, 5.0)
        _finite("sample_s", self.sample_s, 0.001, 0.1)
        if self.preview_s / self.sample_s > MAX_PREVIEW_POINTS:
            raise ValueError(f"preview_s/sample_s must be ≤ {MAX_PREVIEW_POINTS} (the rider's design is a Riccati "
                             f"solve of that many states), got {self.preview_s / self.sample_s:g}")

    def check_period(self, dt_s: float) -> None:
        """ValueError unless the rider's sample period is a whole number of periods dt_s (s)."""
        ticks = self.sample_s / dt_s
        if abs(ticks - round(ticks)) > 1e-9 or round(ticks) < 1:
            raise ValueError(f"the slalom rider's sample_s {self.sample_s} s must be a whole number of periods {dt_s} s")

    def course(self) -> Any:
        from hwio.rider_balance import SlalomCourse  # heavy (scipy, controller.bicycle): only for this rider

        return SlalomCourse(self.cone_spacing_m, self.lateral_offset_m, self.cones, self.first_cone_x_m)


BALANCE_PROFILES: dict[str, type[SlalomRider]] = {"slalom": SlalomRider}


def make_profile(name: str, params: Mapping[str, Any] | None = None) -> Profile:
    """Build an aim or torque profile by name; ValueError names the bad profile or parameter."""
    factory = PROFILES.get(name) or TORQUE_PROFILES.get(name)
    if factory is None:
        raise ValueError(f"unknown rider profile {name!r}; known: {sorted(PROFILES | TORQUE_PROFILES | BALANCE_PROFILES)}")
    try:
        return factory(**dict(params or {}))
    except TypeError as exc:
        raise ValueError(f"bad parameters for rider profile {name!r}: {exc}") from None


@dataclass(frozen=True)
class RiderImpedance:
    """The rider's arms as a spring–damper around the aimed angle (the law is `rider_torque`'s):
    T_H = clip(K·(θ_ref − θ_H) + B·(ω_ref − ω_H), ±max_torque_nm).

    Attributes:
        stiffness_nm_per_rad: K, N·m/rad.
        damping_nms_per_rad: B, N·m·s/rad.
        max_torque_nm: |T_H| limit, N·m (what two arms can give on the bar).
    """

    stiffness_nm_per_rad: float = 20.0
    damping_nms_per_rad: float = 6.0
    max_torque_nm: float = 25.0

    def __post_init__(self) -> None:
        _finite("stiffness_nm_per_rad", self.stiffness_nm_per_rad, 0.0, 1000.0)
        _finite("damping_nms_per_rad", self.damping_nms_per_rad, 0.0, 100.0)
        _finite("max_torque_nm", self.max_torque_nm, 0.0, 200.0)


class Rider:
    """The simulated rider as the sim sees it: T_H at (t, θ_H, ω_H), and the aim if there is one.

    An aim profile is tracked through the impedance; a torque profile is applied as is; the
    slalom rider (`slalom` is set) balances a rolling bike, which `hwio.sim` steps (it has no
    T_H of (t, θ_H, ω_H): `torque` gives NaN for it).

    The parameter `t0_s` (any profile; s of sim time, default 0) starts the profile at t0_s
    instead of t = 0: before it an aim rider holds the profile's initial aim and a torque rider
    applies nothing. An experiment uses it to start a condition at the current sim time.

    Profile, impedance and t0_s are fixed at construction (the sim builds a new Rider on a change).
    `array` and `table` are what the kernels take.
    """

    def __init__(self, name: str, params: Mapping[str, Any] | None, impedance: RiderImpedance) -> None:
        self.name = name
        self.impedance = impedance
        params = dict(params or {})
        self.t0_s = _finite("t0_s", params.pop("t0_s", 0.0), 0.0, 1e9)
        self.slalom: SlalomRider | None = None
        if name in BALANCE_PROFILES:
            try:
                self.slalom = BALANCE_PROFILES[name](**params)
            except TypeError as exc:
                raise ValueError(f"bad parameters for rider profile {name!r}: {exc}") from None
            profile = Profile(SLALOM, ())
        else:
            profile = make_profile(name, params)
        self.profile = profile
        self.array = profile.array(self.t0_s, impedance)
        self.table = profile.table

    @property
    def aims(self) -> bool:
        """True for an aim rider (a profile of θ_ref), False for a torque or slalom rider."""
        return self.profile.kind < FIRST_TORQUE_KIND

    @property
    def torque_function(self) -> Callable[[float, float, float], float]:
        """`torque` as a plain function (t_s, θ_H, ω_H) → T_H."""
        return self.torque

    def torque(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        """T_H, N·m, at time t_s with the handlebar at θ_H (rad), ω_H (rad/s)."""
        return float(rider_torque(self.array, self.table, t_s, theta_rad, omega_rad_s))

    def aim_rad(self, t_s: float) -> float | None:
        """θ_ref, rad (None for a rider who aims at nothing: open-loop torque, slalom)."""
        if not self.aims:
            return None
        tau = t_s - self.t0_s
        return float(profile_aim(self.array, self.table, 0.0 if tau < 0.0 else tau)[0])  # max(t − t0, 0)

    def aims_rad(self, t_s: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """`aim_rad` at every time of `t_s` (s) at once, rad (None for a rider who aims at nothing)."""
        if not self.aims:
            return None
        return profile_aims(self.array, self.table, np.ascontiguousarray(t_s, dtype=np.float64))
