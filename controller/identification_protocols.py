"""The identification experiments: what torque the motor applies, for how long, within which limits.

Each protocol is frozen, validated data with a pure `torque(t_s)` (N·m on the motor, t_s in s since
the protocol's start, floats only: it runs on the 1 kHz tick), its `duration_s`, its `limits`
(checked every tick by the engine, `Limits.violation`), the SimBike knobs that put the simulated
bike in the required state (`sim_knobs`) and the instructions for the operator of a real bike,
who puts it in that state by hand (`instructions`). The engine applies the torque with the
assist law off, through the limiter, records one row per tick and hands the arrays to the fits
of `controller.identification`.

    spring     `SpringProtocol`     bar clamped; slow triangular ramp ±2.5 N·m, 1 N·m/s, 2 cycles (21 s)
    motor      `MotorProtocol`      bar clamped; steps 0 → ±a → 0, four sizes twice, 0.6 s each (20 s);
                                    `for_stiffness(k)` sizes them for the spring just identified
    handlebar  `HandlebarProtocol`  bar free, hands off, front wheel lifted; chirp 0.3 → 3 Hz (41 s)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Mapping, Sequence

import numpy as np

SEQUENCE: tuple[str, ...] = ("spring", "motor", "handlebar")
"""The order of kind "all": the motor steps are sized, and the later fits are scaled, by the k of the spring test."""

KINDS: tuple[str, ...] = SEQUENCE + ("all",)


@dataclass(frozen=True)
class Limits:
    """What the engine aborts a protocol on (checked every tick; `violation` moves floats only).

    Attributes:
        peak_torque_nm: the excitation never exceeds this (validated at construction), N·m.
        peak_twist_rad: |twist − twist at the start| allowed, rad (the spring's travel).
        peak_travel_rad: |θ_H − θ_H at the start| allowed, rad (with the bar clamped: the
            clamp must hold; with the bar free: the steering range the test may use).
    """

    peak_torque_nm: float
    peak_twist_rad: float
    peak_travel_rad: float

    def violation(self, twist_rad: float, travel_rad: float) -> str | None:
        """None, or why the run must stop (twist and travel relative to the protocol's start)."""
        if not (abs(twist_rad) <= self.peak_twist_rad):  # also catches NaN
            return f"spring twist {twist_rad:.3f} rad beyond ±{self.peak_twist_rad:.3f} rad"
        if not (abs(travel_rad) <= self.peak_travel_rad):
            return f"handlebar travel {travel_rad:.3f} rad beyond ±{self.peak_travel_rad:.3f} rad"
        return None

    def as_dict(self) -> dict[str, float]:
        return {"peak_torque_nm": self.peak_torque_nm, "peak_twist_rad": self.peak_twist_rad,
                "peak_travel_rad": self.peak_travel_rad}


HELD_SIM_KNOBS: Mapping[str, Any] = {"handlebar_held": True}
"""SimBike knobs of the clamped-handlebar tests."""

FREE_SIM_KNOBS: Mapping[str, Any] = {
    "handlebar_held": False,
    "rider_profile": "torque_sine",  # an open-loop rider applying nothing: hands off
    "rider_params": {"amplitude_nm": 0.0},
    "ground": {"scrub_lever_m": 0.0, "speed_m_s": 0.0, "static_roll_rad": 0.0},  # wheel lifted, upright
}
"""SimBike knobs of the handlebar test."""

HELD_INSTRUCTIONS = (
    "Clamp the handlebar to the frame (a steering lock or a clamp between bar and head tube) so "
    "that it cannot turn; nobody touches the bar. The test stops if the handlebar encoder moves "
    "more than the travel limit, i.e. if the clamp slips."
)
FREE_INSTRUCTIONS = (
    "Put the bike upright on a stand with the front wheel off the ground (no tyre contact: the "
    "tyre's scrub would be taken for handlebar friction), remove the clamp, load the front seat "
    "with the mass to identify, and keep the hands off the bar (or, with a torque sensor, rest "
    "them lightly and record its signal). The handlebar swings by up to the travel limit."
)
_MAX_EXCITATION_NM = 5.0
_DEFAULT_TWIST_LIMIT_RAD = 0.35
_CLAMP_TRAVEL_LIMIT_RAD = math.radians(2.0)


def _check(name: str, value: float, low: float, high: float) -> None:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and low <= value <= high):
        raise ValueError(f"{name} must be within {low}…{high}, got {value!r}")


@dataclass(frozen=True)
class SpringProtocol:
    """Fig 7's experiment: a slow triangular motor-torque ramp 0 → +T → −T → … → 0, bar clamped.

    The ramp is slow enough that the motor is quasi-static (J_M·θ̈_M and C_M·θ̇_M are µN·m), so
    the twist follows (T_M − f_M·direction − b_M)/k: two parallel lines, one per direction.

    Attributes:
        peak_torque_nm: T, N·m (2.5 twists spring B by 0.074 rad, spring A by 0.16 rad).
        ramp_rate_nm_per_s: |dT_M/dt|, N·m/s.
        cycles: full triangles.
        settle_s: zero torque before and after, s.
    """

    peak_torque_nm: float = 2.5
    ramp_rate_nm_per_s: float = 1.0
    cycles: int = 2
    settle_s: float = 0.5
    kind: str = field(default="spring", init=False)

    def __post_init__(self) -> None:
        _check("peak_torque_nm", self.peak_torque_nm, 0.2, _MAX_EXCITATION_NM)
        _check("ramp_rate_nm_per_s", self.ramp_rate_nm_per_s, 0.05, 5.0)
        if not (isinstance(self.cycles, int) and 1 <= self.cycles <= 10):
            raise ValueError(f"cycles must be an integer within 1…10, got {self.cycles!r}")
        _check("settle_s", self.settle_s, 0.0, 10.0)

    @property
    def _quarter_s(self) -> float:
        return self.peak_torque_nm / self.ramp_rate_nm_per_s

    @property
    def duration_s(self) -> float:
        return 2.0 * self.settle_s + 4.0 * self._quarter_s * self.cycles

    def torque(self, t_s: float) -> float:
        """Motor torque at t_s (s since the protocol's start), N·m."""
        tau = t_s - self.settle_s
        quarter = self._quarter_s
        if not 0.0 < tau < 4.0 * quarter * self.cycles:
            return 0.0
        x = (tau % (4.0 * quarter)) / quarter  # 0…4 along one triangle
        peak = self.peak_torque_nm
        return peak * x if x < 1.0 else (peak * (2.0 - x) if x < 3.0 else peak * (x - 4.0))

    @property
    def limits(self) -> Limits:
        return Limits(self.peak_torque_nm, _DEFAULT_TWIST_LIMIT_RAD, _CLAMP_TRAVEL_LIMIT_RAD)

    @property
    def sim_knobs(self) -> Mapping[str, Any]:
        return HELD_SIM_KNOBS

    @property
    def instructions(self) -> str:
        return HELD_INSTRUCTIONS

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "peak_torque_nm": self.peak_torque_nm, "ramp_rate_nm_per_s": self.ramp_rate_nm_per_s,
                "cycles": self.cycles, "settle_s": self.settle_s, "duration_s": self.duration_s,
                "limits": self.limits.as_dict(), "sim_knobs": dict(self.sim_knobs), "instructions": self.instructions}


@dataclass(frozen=True)
class MotorProtocol:
    """Torque steps 0 → +a → 0 → −a → 0 for each a in `step_torques_nm`, `repeats` times, bar
    clamped. Each step sets the motor ringing on the spring at √(k/J_M); the ringing's frequency
    gives J_M, its decay C_M (∝ amplitude) and f_M (constant per cycle).

    Attributes:
        step_torques_nm: step sizes, N·m (growing: the viscous share of the decay grows with it).
        repeats: passes through the list.
        dwell_s: time at each level, s (the ringing must die out within it).
        settle_s: zero torque before and after, s.
    """

    step_torques_nm: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0)
    repeats: int = 2
    dwell_s: float = 0.6
    settle_s: float = 0.5
    kind: str = field(default="motor", init=False)
    _levels: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "step_torques_nm", tuple(float(a) for a in self.step_torques_nm))
        if not 1 <= len(self.step_torques_nm) <= 10:
            raise ValueError("step_torques_nm needs 1…10 step sizes")
        for a in self.step_torques_nm:
            _check("step_torques_nm", a, 0.05, _MAX_EXCITATION_NM)
        if not (isinstance(self.repeats, int) and 1 <= self.repeats <= 10):
            raise ValueError(f"repeats must be an integer within 1…10, got {self.repeats!r}")
        _check("dwell_s", self.dwell_s, 0.1, 5.0)
        _check("settle_s", self.settle_s, 0.0, 10.0)
        levels: list[float] = []
        for _ in range(self.repeats):
            for a in self.step_torques_nm:
                levels += [a, 0.0, -a, 0.0]
        object.__setattr__(self, "_levels", tuple(levels))

    @classmethod
    def for_stiffness(cls, k_nm_per_rad: float, ringing_twists_rad: Sequence[float] = (0.03, 0.06, 0.09, 0.12),
                      max_torque_nm: float = 4.5, **kwargs: Any) -> MotorProtocol:
        """Steps sized for a spring of stiffness k (N·m/rad, e.g. the spring test's): each rings
        with the amplitude given in `ringing_twists_rad` (peak twist about twice that), scaled
        down together if the largest would need more than `max_torque_nm`."""
        _check("k_nm_per_rad", k_nm_per_rad, 1.0, 1000.0)
        steps = [k_nm_per_rad * twist for twist in ringing_twists_rad]
        scale = min(1.0, max_torque_nm / max(steps))
        return cls(step_torques_nm=tuple(round(a * scale, 3) for a in steps), **kwargs)

    @property
    def duration_s(self) -> float:
        return 2.0 * self.settle_s + len(self._levels) * self.dwell_s

    def torque(self, t_s: float) -> float:
        """Motor torque at t_s (s since the protocol's start), N·m."""
        tau = t_s - self.settle_s
        if tau < 0.0:
            return 0.0
        index = int(tau / self.dwell_s)
        return self._levels[index] if index < len(self._levels) else 0.0

    @property
    def limits(self) -> Limits:
        return Limits(max(self.step_torques_nm), _DEFAULT_TWIST_LIMIT_RAD, _CLAMP_TRAVEL_LIMIT_RAD)

    @property
    def sim_knobs(self) -> Mapping[str, Any]:
        return HELD_SIM_KNOBS

    @property
    def instructions(self) -> str:
        return HELD_INSTRUCTIONS

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "step_torques_nm": list(self.step_torques_nm), "repeats": self.repeats,
                "dwell_s": self.dwell_s, "settle_s": self.settle_s, "duration_s": self.duration_s,
                "limits": self.limits.as_dict(), "sim_knobs": dict(self.sim_knobs), "instructions": self.instructions}


@dataclass(frozen=True)
class HandlebarProtocol:
    """A logarithmic chirp f0 → f1 through the motor, bar free, hands off, wheel lifted.

    The torque is J_guess·ẍ_ref for a handlebar path x_ref(t) = w(t)·X(f)·sin φ(t): a chirp in
    *angle* with amplitude X(f) = travel/√(1 + (f/f_x)⁴), i.e. `travel_rad` at low frequency and a
    torque of `torque_nm` above f_x, faded in and out (w) over `fade_s`. Because the torque is the
    second derivative of a path that starts and ends at rest, it has no net impulse: an open-loop
    torque on a bar without centring stiffness would otherwise leave it drifting. With the true
    J_H ≠ J_guess the bar moves by J_guess/J_H of the path (bounded, back where it started).

    Attributes:
        f0_hz, f1_hz: sweep band, Hz.
        sweep_s: sweep length, s.
        travel_rad: handlebar amplitude at low frequency for J_guess, rad.
        torque_nm: motor-torque amplitude above the crossover, N·m.
        inertia_guess_kgm2: J_guess, kg·m² (the running parameter set's J_H is good enough).
        fade_s: fade in/out, s.
        settle_s: zero torque before and after, s.
    """

    f0_hz: float = 0.3
    f1_hz: float = 3.0
    sweep_s: float = 40.0
    travel_rad: float = 0.2
    torque_nm: float = 2.0
    inertia_guess_kgm2: float = 0.8
    fade_s: float = 2.0
    settle_s: float = 0.5
    kind: str = field(default="handlebar", init=False)
    _peak_torque_nm: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check("f0_hz", self.f0_hz, 0.05, 10.0)
        _check("f1_hz", self.f1_hz, self.f0_hz * 1.5, 20.0)
        _check("sweep_s", self.sweep_s, 5.0, 600.0)
        _check("travel_rad", self.travel_rad, 0.01, 0.5)
        _check("torque_nm", self.torque_nm, 0.1, _MAX_EXCITATION_NM)
        _check("inertia_guess_kgm2", self.inertia_guess_kgm2, 0.005, 10.0)
        _check("fade_s", self.fade_s, 0.1, 0.25 * self.sweep_s)
        _check("settle_s", self.settle_s, 0.0, 10.0)
        grid = np.arange(0.0, self.duration_s, 0.002)
        peak = max(abs(self.torque(t)) for t in grid.tolist())
        if peak > _MAX_EXCITATION_NM:
            raise ValueError(f"this chirp needs {peak:.2f} N·m, more than {_MAX_EXCITATION_NM} N·m")
        object.__setattr__(self, "_peak_torque_nm", float(peak))

    @property
    def duration_s(self) -> float:
        return 2.0 * self.settle_s + self.sweep_s

    @property
    def crossover_hz(self) -> float:
        """f_x, where the path's amplitude turns from constant angle to constant torque, Hz."""
        return math.sqrt(self.torque_nm / (self.inertia_guess_kgm2 * self.travel_rad)) / (2.0 * math.pi)

    def path_rad(self, t_s: float) -> float:
        """x_ref(t): the handlebar angle the torque would give a bar of inertia J_guess, rad."""
        tau = t_s - self.settle_s
        if not 0.0 < tau < self.sweep_s:
            return 0.0
        ratio = math.log(self.f1_hz / self.f0_hz)
        growth = math.exp(tau / self.sweep_s * ratio)  # f(τ)/f0
        phase = 2.0 * math.pi * self.f0_hz * self.sweep_s / ratio * (growth - 1.0)
        amplitude = self.travel_rad / math.sqrt(1.0 + (self.f0_hz * growth / self.crossover_hz) ** 4)
        edge = min(tau, self.sweep_s - tau)
        fade = math.sin(0.5 * math.pi * edge / self.fade_s) ** 2 if edge < self.fade_s else 1.0
        return fade * amplitude * math.sin(phase)

    def torque(self, t_s: float) -> float:
        """Motor torque at t_s (s since the protocol's start), N·m: J_guess·ẍ_ref by a central
        difference over ±1 ms (relative error (2πf·1 ms)²/12 < 10⁻⁴ up to 3 Hz)."""
        h = 1e-3
        return self.inertia_guess_kgm2 * (self.path_rad(t_s + h) - 2.0 * self.path_rad(t_s) + self.path_rad(t_s - h)) / (h * h)

    @property
    def limits(self) -> Limits:
        return Limits(self._peak_torque_nm, _DEFAULT_TWIST_LIMIT_RAD, 2.5 * self.travel_rad)

    @property
    def sim_knobs(self) -> Mapping[str, Any]:
        return FREE_SIM_KNOBS

    @property
    def instructions(self) -> str:
        return FREE_INSTRUCTIONS

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "f0_hz": self.f0_hz, "f1_hz": self.f1_hz, "sweep_s": self.sweep_s,
                "travel_rad": self.travel_rad, "torque_nm": self.torque_nm, "inertia_guess_kgm2": self.inertia_guess_kgm2,
                "fade_s": self.fade_s, "settle_s": self.settle_s, "duration_s": self.duration_s,
                "limits": self.limits.as_dict(), "sim_knobs": {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in self.sim_knobs.items()},
                "instructions": self.instructions}


IdentificationProtocol = SpringProtocol | MotorProtocol | HandlebarProtocol




def default_protocol(kind: str, *, k_nm_per_rad: float | None = None, inertia_guess_kgm2: float | None = None) -> IdentificationProtocol:
    """The protocol of one kind with its defaults: the motor steps sized for k (when known, e.g.
    from the spring test just run), the chirp for the guessed handlebar inertia."""
    if kind == "spring":
        return SpringProtocol()
    if kind == "motor":
        return MotorProtocol.for_stiffness(k_nm_per_rad) if k_nm_per_rad is not None else MotorProtocol()
    if kind == "handlebar":
        return HandlebarProtocol(inertia_guess_kgm2=inertia_guess_kgm2) if inertia_guess_kgm2 is not None else HandlebarProtocol()
    raise ValueError(f"unknown identification kind {kind!r}; known: {list(SEQUENCE)}")
