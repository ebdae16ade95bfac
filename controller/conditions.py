"""The experiment conditions of the paper's Section VI, plus a slalom and a frequency-response run.

Pure data and pure functions (no I/O, no threads): what a condition *is* — the front-seat load,
the assist law, the simulated rider and the extra simulation knobs — and the excitation signal of
the experimental frequency response. The server's experiment engine (`server/experiments/`) turns a `ConditionSpec` into
configuration and simulation changes on the live loop, or into a batch run of its own.

    "1"       no mass,  assist off             paper: rider torque −3 … 4 N·m
    "2"       10 kg,    assist off             paper: −3 … 6 N·m
    "3"       10 kg,    assist on (DOB at the current ω_c, or a chosen law)
                                               paper: back within condition 1's range
    "slalom"  10 kg,    assist on, the rolling bike at 3 m/s through 8 cones 5 m apart, balanced and steered
                        by the preview rider (hwio.rider_balance); roll and roll rate from the backend
    "frf"     10 kg,    assist on, an open-loop rider-torque chirp (sim only), friction and tyre
                        scrub switched off so the loop is the linear one the model describes
    "frf_assist"        the same chirp injected into the assist path instead (added to the law's motor
                        torque before the limiter, which bounds the sum; sim and real bike), hands off the bar

On the real (CAN) bike the mass is a label the operator states; only the assist law is applied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any
from collections.abc import Mapping

PAPER_RANGES_NM: dict[str, tuple[float, float]] = {"1": (-3.0, 4.0), "2": (-3.0, 6.0), "3": (-3.0, 4.0)}
"""Measured rider-torque ranges of the paper (N·m); condition 3's is 'within condition 1's'."""

CALIBRATED_ALTERNATING: dict[str, float] = {"amplitude_deg": 30.0, "ccw_stroke_s": 1.2, "cw_stroke_s": 2.5, "dwell_s": 0.5}
"""The calibrated Section VI rider of docs/hwio.md (same values as hwio.sim.CALIBRATED_ALTERNATING)."""

DEFAULT_DURATION_S = 12.0
"""Length of a named condition, s (the first `settle_s` are recorded but not analysed)."""
DEFAULT_SETTLE_S = 2.0
"""Start-up transient left out of the analysis, s (as in hwio/experiment.py)."""
HOLD_S = 1.5
"""Simulated protocol: the rider holds the bar still at the profile's start, the assist off, for this
long before the condition's t0 (s); these pre-roll rows are recorded but not analysed."""
LAW_LEAD_S = 0.4
"""Simulated protocol: the condition's law is switched on this long before t0 (s), with the bar at
rest. Switching a law on mid-stroke can throw this nonlinear rig into a limit cycle that a start
from rest avoids, and the paper's rider also starts each condition from the bar held still."""

SLALOM_SPEED_M_S = 3.0
"""Speed of the "slalom" condition, m/s (the rolling bike; the paper's Fig 9 does not state its speed)."""
SLALOM_CONE_SPACING_M, SLALOM_CONES, SLALOM_FIRST_CONE_M = 5.0, 8, 10.0
"""The course of the "slalom" rider's defaults (hwio.rider.SlalomRider), m: it lasts until the exit after the last cone."""

NAMED = ("1", "2", "3", "slalom", "frf", "frf_assist")
ASSISTED = frozenset({"3", "slalom", "frf", "frf_assist"})
"""Named conditions whose assist law the request may choose (1 and 2 are 'assist off' by definition)."""

TUNING_FIELDS: tuple[str, ...] = (
    "target_inertia_kgm2", "target_damping_nms_per_rad", "q_lead", "injected_damping_nms_per_rad",
    "velocity_filter_hz", "friction_compensation_nm", "friction_velocity_rad_s",
    "bicycle_gain", "load_share", "seat_load_kg", "handover_speed_m_s", "handover_hysteresis_m_s", "handover_time_s",
    "bicycle_damping_nms_per_rad", "bicycle_low_gain", "bicycle_low_hz",
)
"""`AssistConfig` fields a condition's `law` may set beside mode, ω_c and K_p (the target
handlebar, Q's lead, the terms after the DOB); their ranges are AssistConfig's."""


def _check_law(law: Mapping[str, Any]) -> dict[str, float]:
    unknown = sorted(set(law) - set(TUNING_FIELDS))
    if unknown:
        raise ValueError(f"unknown law field(s) {unknown}; known: {list(TUNING_FIELDS)}")
    out = {}
    for name, value in law.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"law field {name} must be a finite number, got {value!r}")
        out[name] = float(value)
    return out


@dataclass(frozen=True)
class ChirpExcitation:
    """A logarithmic rider-torque chirp f0 → f1 over `period_s`, repeated, faded in over `ramp_s`.

    Attributes:
        amplitude_nm: peak torque, N·m (small: the loop must stay linear and the motor far from
            its limits — the DOB's T_M/T_H reaches ~6 at 0.5 Hz).
        f0_hz, f1_hz: start and end frequency, Hz (0 < f0 < f1).
        period_s: one sweep, s; the Welch segment of the estimate is one period.
        ramp_s: linear fade-in of the amplitude, s.
        amplitude_exponent: the amplitude grows as (f/f0)^p with the instantaneous frequency f.
            p = 1 keeps the assist torque roughly level over the sweep (T_M/T_H of the DOB falls
            like 1/f) and lifts θ_H above the encoder's 0.63 mrad quantum at the top of the band
            (θ_H/T_H falls like 1/f² … 1/f³); p = 0 is a constant-amplitude chirp.
    """

    amplitude_nm: float = 0.1
    f0_hz: float = 0.3
    f1_hz: float = 4.0
    period_s: float = 10.0
    ramp_s: float = 1.0
    amplitude_exponent: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.amplitude_nm) and 0.0 < self.amplitude_nm <= 5.0):
            raise ValueError(f"amplitude_nm must be within (0, 5] N·m, got {self.amplitude_nm!r}")
        if not (math.isfinite(self.f0_hz) and math.isfinite(self.f1_hz) and 0.0 < self.f0_hz < self.f1_hz <= 100.0):
            raise ValueError(f"need 0 < f0_hz < f1_hz ≤ 100 Hz, got {self.f0_hz!r}, {self.f1_hz!r}")
        if not (math.isfinite(self.period_s) and 1.0 <= self.period_s <= 600.0):
            raise ValueError(f"period_s must be within 1…600 s, got {self.period_s!r}")
        if not (math.isfinite(self.ramp_s) and 0.0 <= self.ramp_s <= 60.0):
            raise ValueError(f"ramp_s must be within 0…60 s, got {self.ramp_s!r}")
        if not (math.isfinite(self.amplitude_exponent) and 0.0 <= self.amplitude_exponent <= 2.0):
            raise ValueError(f"amplitude_exponent must be within 0…2, got {self.amplitude_exponent!r}")
        if self.amplitude_nm * (self.f1_hz / self.f0_hz) ** self.amplitude_exponent > 20.0:
            raise ValueError("the chirp's top amplitude amplitude_nm·(f1/f0)^amplitude_exponent exceeds 20 N·m")

    def torque(self, t_s: float) -> float:
        """The chirp's torque at t_s (s since its start), N·m: `torque_chirp` with these parameters."""
        return torque_chirp(t_s, self.amplitude_nm, self.f0_hz, self.f1_hz, self.period_s, self.ramp_s,
                            self.amplitude_exponent)

    def params(self) -> dict[str, float]:
        """The keyword parameters of the "torque_chirp" rider profile."""
        return {"amplitude_nm": self.amplitude_nm, "f0_hz": self.f0_hz, "f1_hz": self.f1_hz,
                "period_s": self.period_s, "ramp_s": self.ramp_s, "amplitude_exponent": self.amplitude_exponent}


def torque_chirp(t_s: float, amplitude_nm: float = 0.1, f0_hz: float = 0.3, f1_hz: float = 4.0,
                 period_s: float = 10.0, ramp_s: float = 1.0, amplitude_exponent: float = 1.0) -> float:
    """Rider torque of the repeated logarithmic chirp at time t_s (s since the run start), N·m.

    Phase within a sweep τ ∈ [0, T): φ(τ) = 2π·f0·T/ln(f1/f0)·((f1/f0)^(τ/T) − 1), so the
    instantaneous frequency f(τ) = f0·(f1/f0)^(τ/T) goes from f0 to f1 exponentially; the
    amplitude is amplitude_nm·(f/f0)^amplitude_exponent. Zero before t = 0.
    """
    if t_s < 0.0:
        return 0.0
    tau = t_s % period_s
    ratio = math.log(f1_hz / f0_hz)
    growth = math.exp(tau / period_s * ratio)  # f(τ)/f0
    phase = 2.0 * math.pi * f0_hz * period_s / ratio * (growth - 1.0)
    fade = min(t_s / ramp_s, 1.0) if ramp_s > 0.0 else 1.0
    return amplitude_nm * fade * growth**amplitude_exponent * math.sin(phase)


@dataclass(frozen=True)
class ConditionSpec:
    """One condition as the engine runs it.

    Attributes:
        name: "1", "2", "3", "slalom", "frf" or "custom".
        label: human-readable description.
        mass_kg: front-seat load, kg (a sim knob; a label on the real bike).
        assist_mode: "off", "proportional", "proportional_estimated" or "dob".
        omega_c_hz: Q cut-off, Hz (None = leave the running value).
        proportional_gain: K_p of the proportional laws (None = leave the running value).
        law: further law fields (TUNING_FIELDS: J_T, C_T, Q's lead, …) set for this condition;
            the others keep the running values.
        spring: spring set of controller and sim, "A"/"B" (None = leave as is).
        rider_profile, rider_params: the simulated rider (hwio.rider).
        sim_knobs: further SimBike knobs (ground={...}, dry_friction_scale, …) for this condition.
        duration_s: recorded length, s.
        settle_s: start-up part left out of the analysis, s.
        excitation: the torque chirp of an "frf" condition, else None.
        paper_range_nm: the paper's rider-torque range, N·m, where it reports one.
        sim_only: refuse on a backend without sim knobs (the frf needs an injected rider torque).
        injection: where the excitation enters: "rider" (the sim's rider torque) or "assist"
            (added to the motor torque by the runner, runner.set_excitation).
    """

    name: str
    label: str
    mass_kg: float
    assist_mode: str
    omega_c_hz: float | None = None
    proportional_gain: float | None = None
    spring: str | None = None
    rider_profile: str = "alternating_30deg"
    rider_params: Mapping[str, Any] = field(default_factory=lambda: dict(CALIBRATED_ALTERNATING))
    sim_knobs: Mapping[str, Any] = field(default_factory=dict)
    duration_s: float = DEFAULT_DURATION_S
    settle_s: float = DEFAULT_SETTLE_S
    excitation: ChirpExcitation | None = None
    paper_range_nm: tuple[float, float] | None = None
    sim_only: bool = False
    injection: str = "rider"
    law: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "law", _check_law(self.law))
        if not (math.isfinite(self.duration_s) and 0.1 <= self.duration_s <= 600.0):
            raise ValueError(f"duration_s must be within 0.1…600 s, got {self.duration_s!r}")
        if not (math.isfinite(self.settle_s) and 0.0 <= self.settle_s < self.duration_s):
            raise ValueError(f"settle_s must be within 0…duration_s, got {self.settle_s!r}")
        if not (math.isfinite(self.mass_kg) and 0.0 <= self.mass_kg <= 40.0):
            raise ValueError(f"mass_kg must be within 0…40 kg, got {self.mass_kg!r}")

    def config_changes(self) -> dict[str, Any]:
        """The changes for LoopRunner.request_config_change (fields left None are not touched)."""
        out: dict[str, Any] = {"assist_mode": self.assist_mode}
        if self.omega_c_hz is not None:
            out["omega_c_hz"] = self.omega_c_hz
        if self.proportional_gain is not None:
            out["proportional_gain"] = self.proportional_gain
        out.update(self.law)
        if self.spring is not None:
            out["spring"] = self.spring
        return out

    def sim_changes(self) -> dict[str, Any]:
        """The SimBike knobs of this condition (mass, rider, spring, extras); rider time not yet shifted."""
        out: dict[str, Any] = {"mass_kg": self.mass_kg, "rider_profile": self.rider_profile,
                               "rider_params": dict(self.rider_params)}
        if self.spring is not None:
            out["spring"] = self.spring
        out.update({k: (dict(v) if isinstance(v, Mapping) else v) for k, v in self.sim_knobs.items()})
        return out

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready description (for run metadata and the REST status)."""
        return {
            "name": self.name, "label": self.label, "mass_kg": self.mass_kg, "assist_mode": self.assist_mode,
            "omega_c_hz": self.omega_c_hz, "proportional_gain": self.proportional_gain, "law": dict(self.law),
            "spring": self.spring,
            "rider_profile": self.rider_profile, "rider_params": dict(self.rider_params),
            "sim_knobs": {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in self.sim_knobs.items()},
            "duration_s": self.duration_s, "settle_s": self.settle_s,
            "excitation": self.excitation.params() if self.excitation else None,
            "paper_range_nm": list(self.paper_range_nm) if self.paper_range_nm else None,
            "injection": self.injection if self.excitation else None,
        }


def named_condition(
    name: str,
    *,
    assist_mode: str | None = None,
    omega_c_hz: float | None = None,
    proportional_gain: float | None = None,
    duration_s: float | None = None,
    excitation: ChirpExcitation | None = None,
    law: Mapping[str, float] | None = None,
) -> ConditionSpec:
    """A named condition; the law overrides (mode, ω_c, K_p, `law`'s TUNING_FIELDS) apply to the
    assisted ones ("3", "slalom", "frf", "frf_assist") only.

    Raises ValueError for an unknown name or a law override on condition 1 or 2.
    """
    if name not in NAMED:
        raise ValueError(f"unknown condition {name!r}; known: {list(NAMED)}")
    if name not in ASSISTED and (assist_mode is not None or omega_c_hz is not None or proportional_gain is not None or law):
        raise ValueError(f"condition {name} is 'assist off' by definition; the law can be chosen for {sorted(ASSISTED)}")
    mode = assist_mode or "dob"
    tuning = dict(law or {})
    law_kw: dict[str, Any] = {"assist_mode": mode, "omega_c_hz": omega_c_hz, "proportional_gain": proportional_gain,
                              "law": tuning}
    law_text = _law_text(mode, omega_c_hz, proportional_gain, tuning)
    if name == "1":
        spec = ConditionSpec("1", "condition 1: no mass, assist off", 0.0, "off", paper_range_nm=PAPER_RANGES_NM["1"])
    elif name == "2":
        spec = ConditionSpec("2", "condition 2: 10 kg, assist off", 10.0, "off", paper_range_nm=PAPER_RANGES_NM["2"])
    elif name == "3":
        spec = ConditionSpec("3", f"condition 3: 10 kg, {law_text}", 10.0, paper_range_nm=PAPER_RANGES_NM["3"], **law_kw)
    elif name == "slalom":
        course_s = (SLALOM_FIRST_CONE_M + SLALOM_CONE_SPACING_M * SLALOM_CONES) / SLALOM_SPEED_M_S
        spec = ConditionSpec(
            "slalom", f"slalom: 10 kg, {SLALOM_SPEED_M_S:g} m/s, {SLALOM_CONES} cones {SLALOM_CONE_SPACING_M:g} m apart, {law_text}",
            10.0, rider_profile="slalom", rider_params={}, sim_knobs={"ground": {"speed_m_s": SLALOM_SPEED_M_S}},
            duration_s=round(course_s, 1), **law_kw,
        )
    elif name == "frf_assist":
        exc = excitation or ChirpExcitation()
        spec = ConditionSpec(
            "frf_assist", f"assist-path frequency response: 10 kg, torque chirp {exc.f0_hz:g}–{exc.f1_hz:g} Hz on T_M, {law_text}",
            10.0, rider_profile="torque_sine", rider_params={"amplitude_nm": 0.0},  # hands off the bar
            sim_knobs={"dry_friction_scale": 0.0, "ground": {"scrub_lever_m": 0.0}},
            duration_s=DEFAULT_SETTLE_S + 3.0 * exc.period_s, excitation=exc, injection="assist", **law_kw,
        )
    else:
        exc = excitation or ChirpExcitation()
        spec = ConditionSpec(
            "frf", f"frequency response: 10 kg, torque chirp {exc.f0_hz:g}–{exc.f1_hz:g} Hz, {law_text}",
            10.0, rider_profile="torque_chirp", rider_params=exc.params(),
            # the model is linear and has no ground torque: switch off dry friction and the tyre scrub
            sim_knobs={"dry_friction_scale": 0.0, "ground": {"scrub_lever_m": 0.0}},
            duration_s=DEFAULT_SETTLE_S + 3.0 * exc.period_s, excitation=exc, sim_only=True, **law_kw,
        )
    if duration_s is not None:
        spec = replace(spec, duration_s=duration_s, settle_s=min(spec.settle_s, 0.5 * duration_s))
    return spec


_TUNING_SYMBOLS = {"target_inertia_kgm2": "J_T", "target_damping_nms_per_rad": "C_T", "q_lead": "β",
                   "injected_damping_nms_per_rad": "B_inj", "velocity_filter_hz": "f_ω",
                   "friction_compensation_nm": "f_c", "friction_velocity_rad_s": "ω_s", "bicycle_gain": "K_b",
                   "load_share": "c_L", "seat_load_kg": "m_seat", "handover_speed_m_s": "v_on",
                   "handover_hysteresis_m_s": "Δv", "handover_time_s": "τ_h", "bicycle_damping_nms_per_rad": "B_b",
                   "bicycle_low_gain": "K_lf", "bicycle_low_hz": "f_lf"}


def _law_text(mode: str, omega_c_hz: float | None, gain: float | None, law: Mapping[str, float] | None = None) -> str:
    """'DOB ω_c 8 Hz J_T 0.1', 'proportional K_p 1', 'assist off' … for labels."""
    if mode == "off":
        return "assist off"
    if mode == "dob":
        text = f"DOB ω_c {omega_c_hz:g} Hz" if omega_c_hz is not None else "DOB (running ω_c)"
    else:
        text = f"{mode} K_p {gain:g}" if gain is not None else f"{mode} (running K_p)"
    return " ".join([text, *(f"{_TUNING_SYMBOLS[k]} {v:g}" for k, v in (law or {}).items())])


def custom_condition(
    *,
    mass_kg: float,
    assist_mode: str,
    omega_c_hz: float | None = None,
    proportional_gain: float | None = None,
    spring: str | None = None,
    rider_profile: str = "alternating_30deg",
    rider_params: Mapping[str, Any] | None = None,
    duration_s: float = DEFAULT_DURATION_S,
    settle_s: float | None = None,
    sim_knobs: Mapping[str, Any] | None = None,
    law: Mapping[str, float] | None = None,
) -> ConditionSpec:
    """A user-defined condition (validated here for ranges; the sim validates the rider and knobs)."""
    if rider_params is None:
        rider_params = dict(CALIBRATED_ALTERNATING) if rider_profile == "alternating_30deg" else {}
    settle = min(DEFAULT_SETTLE_S, 0.5 * duration_s) if settle_s is None else settle_s
    return ConditionSpec(
        "custom", f"custom: {mass_kg:g} kg, {_law_text(assist_mode, omega_c_hz, proportional_gain, law)}", mass_kg, assist_mode,
        omega_c_hz=omega_c_hz, proportional_gain=proportional_gain, spring=spring,
        rider_profile=rider_profile, rider_params=dict(rider_params), sim_knobs=dict(sim_knobs or {}),
        duration_s=duration_s, settle_s=settle, law=dict(law or {}),
    )


def within(range_nm: tuple[float, float], reference_nm: tuple[float, float], tol_nm: float) -> bool:
    """True when `range_nm` lies inside `reference_nm` widened by `tol_nm` on both sides (N·m)."""
    return range_nm[0] >= reference_nm[0] - tol_nm and range_nm[1] <= reference_nm[1] + tol_nm
