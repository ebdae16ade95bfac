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

and one open-loop torque rider (`TORQUE_PROFILES`), who applies a torque whatever the bar
does — the input of the paper's Section V-B simulation, used to check SimBike against the
linear model:

    torque_sine        T_H = A·sin(2π f t), faded in over ramp_s (controller.linear_sim's default)
"""

from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

ProfileFn = Callable[[float], tuple[float, float]]
"""t (s) → (θ_ref rad, ω_ref rad/s)."""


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


def _min_jerk(fraction: float) -> tuple[float, float]:
    """Minimum-jerk blend s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and ds/dτ, for τ in [0, 1]."""
    # = min(max(fraction, 0.0), 1.0), without two builtin calls (it runs every sim substep)
    t = 0.0 if 0.0 > fraction else (1.0 if 1.0 < fraction else fraction)
    s = t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
    ds = 30.0 * t * t * (1.0 - t) * (1.0 - t)
    return s, ds


def hold_profile(angle_deg: float = 0.0) -> ProfileFn:
    theta = math.radians(_finite("angle_deg", angle_deg, -90.0, 90.0))
    return lambda t: (theta, 0.0)


def alternating_profile(
    amplitude_deg: float = 30.0,
    ccw_stroke_s: float = 1.0,
    cw_stroke_s: float = 1.0,
    dwell_s: float = 0.5,
    start_s: float = 0.5,
) -> ProfileFn:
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

    def profile(t: float) -> tuple[float, float]:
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

    return profile


def sine_profile(amplitude_deg: float = 30.0, freq_hz: float = 0.5) -> ProfileFn:
    amp = math.radians(_finite("amplitude_deg", amplitude_deg, 0.0, 90.0))
    w = 2.0 * math.pi * _finite("freq_hz", freq_hz, 0.0, 20.0)
    return lambda t: (amp * math.sin(w * t), amp * w * math.cos(w * t))


def chirp_profile(
    amplitude_deg: float = 10.0, f0_hz: float = 0.1, f1_hz: float = 3.0, duration_s: float = 20.0
) -> ProfileFn:
    """Linear chirp: phase φ(t) = 2π(f0·t + (f1 − f0)·t²/(2T)), repeating every T."""
    amp = math.radians(_finite("amplitude_deg", amplitude_deg, 0.0, 90.0))
    f0 = _finite("f0_hz", f0_hz, 0.0, 20.0)
    f1 = _finite("f1_hz", f1_hz, 0.0, 20.0)
    period = _finite("duration_s", duration_s, 0.1, 3600.0)
    rate = (f1 - f0) / period

    def profile(t: float) -> tuple[float, float]:
        tau = t % period
        phase = 2.0 * math.pi * (f0 * tau + 0.5 * rate * tau * tau)
        freq = f0 + rate * tau
        return amp * math.sin(phase), amp * 2.0 * math.pi * freq * math.cos(phase)

    return profile


def step_profile(step_deg: float = 10.0, at_s: float = 0.5) -> ProfileFn:
    theta = math.radians(_finite("step_deg", step_deg, -90.0, 90.0))
    t_step = _finite("at_s", at_s, 0.0, 3600.0)
    return lambda t: ((theta, 0.0) if t >= t_step else (0.0, 0.0))


def recorded_profile(path: str) -> ProfileFn:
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
            raise ValueError(f"{file}: CSV needs the columns t_s and theta_deg, got {reader.fieldnames}")
        for line, row in enumerate(reader, start=2):
            t = _finite(f"{file}:{line} t_s", row["t_s"])
            if times and t <= times[-1]:
                raise ValueError(f"{file}:{line}: t_s must increase strictly")
            times.append(t)
            angles.append(math.radians(_finite(f"{file}:{line} theta_deg", row["theta_deg"], -90.0, 90.0)))
    if len(times) < 2:
        raise ValueError(f"{file}: a recorded profile needs at least two samples")

    def profile(t: float) -> tuple[float, float]:
        if t <= times[0]:
            return angles[0], 0.0
        if t >= times[-1]:
            return angles[-1], 0.0
        i = bisect.bisect_right(times, t) - 1
        slope = (angles[i + 1] - angles[i]) / (times[i + 1] - times[i])
        return angles[i] + slope * (t - times[i]), slope

    return profile


TorqueFn = Callable[[float], float]
"""t (s) → T_H (N·m)."""


def torque_sine_profile(amplitude_nm: float = 0.02, freq_hz: float = 0.2, ramp_s: float = 5.0) -> TorqueFn:
    """T_H = A·sin(2π f t), N·m, faded in linearly over ramp_s (as controller.linear_sim.sine_torque)."""
    amp = _finite("amplitude_nm", amplitude_nm, -50.0, 50.0)
    w = 2.0 * math.pi * _finite("freq_hz", freq_hz, 0.0, 50.0)
    ramp = _finite("ramp_s", ramp_s, 0.0, 3600.0)
    return lambda t: amp * (min(t / ramp, 1.0) if ramp > 0.0 else 1.0) * math.sin(w * t)


def torque_chirp_profile(
    amplitude_nm: float = 0.1, f0_hz: float = 0.3, f1_hz: float = 4.0, period_s: float = 10.0, ramp_s: float = 1.0,
    amplitude_exponent: float = 1.0,
) -> TorqueFn:
    """Repeated logarithmic torque chirp f0 → f1 (controller.conditions.torque_chirp), N·m: the
    excitation of the experimental frequency response."""
    from controller.conditions import ChirpExcitation, torque_chirp  # pure; imported late to keep hwio light

    exc = ChirpExcitation(amplitude_nm=_finite("amplitude_nm", amplitude_nm), f0_hz=_finite("f0_hz", f0_hz),
                          f1_hz=_finite("f1_hz", f1_hz), period_s=_finite("period_s", period_s), ramp_s=_finite("ramp_s", ramp_s),
                          amplitude_exponent=_finite("amplitude_exponent", amplitude_exponent))
    params = exc.params()
    return lambda t: torque_chirp(t, **params)


TORQUE_PROFILES: dict[str, Callable[..., TorqueFn]] = {"torque_sine": torque_sine_profile, "torque_chirp": torque_chirp_profile}

PROFILES: dict[str, Callable[..., ProfileFn]] = {
    "hold": hold_profile,
    "alternating_30deg": alternating_profile,
    "sine": sine_profile,
    "chirp": chirp_profile,
    "step": step_profile,
    "recorded": recorded_profile,
}


def make_profile(name: str, params: Mapping[str, Any] | None = None) -> ProfileFn:
    """Build an aim profile by name; ValueError names the bad profile or parameter."""
    try:
        factory = PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown rider profile {name!r}; known: {sorted(PROFILES | TORQUE_PROFILES)}") from None
    try:
        return factory(**dict(params or {}))
    except TypeError as exc:
        raise ValueError(f"bad parameters for rider profile {name!r}: {exc}") from None


@dataclass(frozen=True)
class RiderImpedance:
    """The rider's arms as a spring–damper around the aimed angle (the law is `Rider.torque`'s):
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

    An aim profile is tracked through the impedance; a torque profile is applied as is.

    The parameter `t0_s` (any profile; s of sim time, default 0) starts the profile at t0_s
    instead of t = 0: before it an aim rider holds the profile's initial aim and a torque rider
    applies nothing. An experiment uses it to start a condition at the current sim time.

    Profile, impedance and t0_s are fixed at construction (the sim builds a new Rider on a change).
    """

    def __init__(self, name: str, params: Mapping[str, Any] | None, impedance: RiderImpedance) -> None:
        self.name = name
        self.impedance = impedance
        self._torque_fn: TorqueFn | None = None
        self._profile: ProfileFn | None = None
        params = dict(params or {})
        self.t0_s = _finite("t0_s", params.pop("t0_s", 0.0), 0.0, 1e9)
        if name in TORQUE_PROFILES:
            try:
                self._torque_fn = TORQUE_PROFILES[name](**dict(params or {}))
            except TypeError as exc:
                raise ValueError(f"bad parameters for rider profile {name!r}: {exc}") from None
        else:
            self._profile = make_profile(name, params)
        self._fast_torque = self._make_torque_function()

    def _make_torque_function(self) -> Callable[[float, float, float], float]:
        """`torque` as one closure over locals: the sim calls it every substep (10 per tick), where a
        chain of method calls (rider → profile → impedance) cost a third of the substep."""
        t0 = self.t0_s
        profile, torque_fn = self._profile, self._torque_fn
        if profile is None:
            assert torque_fn is not None

            def open_loop(t_s: float, theta_rad: float, omega_rad_s: float) -> float:
                tau = t_s - t0
                return torque_fn(tau) if tau >= 0.0 else 0.0

            return open_loop
        stiffness = self.impedance.stiffness_nm_per_rad
        damping = self.impedance.damping_nms_per_rad
        limit = self.impedance.max_torque_nm
        held_aim = profile(0.0)[0]  # before t0 the rider holds the profile's initial aim (profiles are pure)

        def impedance(t_s: float, theta_rad: float, omega_rad_s: float) -> float:
            tau = t_s - t0
            if tau >= 0.0:
                theta_ref, omega_ref = profile(tau)
            else:
                theta_ref, omega_ref = held_aim, 0.0
            t = stiffness * (theta_ref - theta_rad) + damping * (omega_ref - omega_rad_s)
            return limit if t > limit else (-limit if t < -limit else t)

        return impedance

    @property
    def torque_function(self) -> Callable[[float, float, float], float]:
        """`torque` as a plain function (t_s, θ_H, ω_H) → T_H, for hot loops that call it many times."""
        return self._fast_torque

    def torque(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        """T_H, N·m, at time t_s with the handlebar at θ_H (rad), ω_H (rad/s)."""
        return self._fast_torque(t_s, theta_rad, omega_rad_s)

    def aim_rad(self, t_s: float) -> float | None:
        """θ_ref, rad (None for an open-loop torque rider, who aims at nothing)."""
        if self._profile is None:
            return None
        return self._profile(max(t_s - self.t0_s, 0.0))[0]
