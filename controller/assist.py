"""The steering-torque estimator, eqs (3)/(6), and the assist laws, stepped once per tick.

Estimator (runs in every mode, so T̂_H can always be compared with the torque sensor):

    T̂_H = Q·G_H⁻¹·(θ_H − G_M·T_M) = Q·P_H·θ_H − Q·(k/P_M)·(k·θ_H + T_M)

(since G_H⁻¹ = Δ/P_M = P_H − k²/P_M and G_H⁻¹·G_M = k/P_M); each term is a proper
cascade of scaled sections. Laws (`AssistMode`):

    off                      T_M = 0
    proportional             T_M = K_p·T_H          (torque sensor; the paper's Section III)
    proportional_estimated   T_M = K_p·T̂_H
    dob                      T_M = (1 − Q)⁻¹·(T̂_H − Q·Z_T·θ_H) − B_inj·ω̂_H + T_fc(ω̂_H)
    bicycle                  T_M = (1 − s)·T_standstill + s·T_bike   (`controller.bicycle_assist`)

The bicycle law is for the rolling bike without a torque sensor: T_bike is computed on the
bicycle model from the encoders, the IMU and the wheel speed, and s ∈ [0, 1] hands over by speed
to `standstill_mode` (one of the laws above, run by the blocks below).

The DOB is eq (7) (MODEL_NOTES 3) with the felt-handlebar target Z_T = J_T·s² + C_T·s in
place of G_R⁻¹ (J_T, C_T are configuration; the paper's target is Table I's J_R, C_R), run in
its implementable form T_M = Q·T_M + T̂_H − Q·Z_T·θ_H + …, where the Q·T_M term is fed the
torque actually applied after the limiter (so saturation cannot wind the (1 − Q)⁻¹
integrator up). Because T̂_H subtracts Q·(k/P_M)·T_M and k/P_M ≈ 1 below the spring's
resonance, the terms added after the DOB reach the motor unfiltered:

* damping injection −B_inj·ω̂_H, with ω̂_H = s/((s/ω_v)² + √2·s/ω_v + 1)·θ_H a band-limited
  derivative of the handlebar angle (`velocity_filter_hz`): a damping that, unlike C_T,
  does not fade above ω_c;
* friction compensation T_fc = f_c·ω̂_H/(ω_s + |ω̂_H|): a smooth sign(ω̂_H)·f_c (|T_fc| < f_c,
  monotone, steepest at rest with slope f_c/ω_s). It is the only nonlinear term: a per-tick
  float expression of the velocity block's output. The linear analysis
  (`controller_state_space`) replaces it by that steepest slope, a negative damping of
  f_c/ω_s, which bounds it from the destabilising side (the sector [0, f_c/ω_s]).

Blocks fed by T_M are ZOH-discretised and have no feedthrough, so a tick needs no
algebraic-loop solve and adds no delay. All six blocks run in every mode, so a mode switch
finds every state consistent; a change of ω_c, spring, Q or target retunes each section
keeping its physical state (see `sections`); B_inj and f_c are weights and change nothing but
the sum. Loop contract per tick: `compute(θ_H, T_H_sensor)` → limiter → `commit(T_M_applied)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np
from typing_extensions import TypedDict

from controller.bicycle_assist import (
    BS_BLEND,
    BS_KNOWN,
    BS_LOAD,
    BS_SPEED,
    BS_VALID,
    LOAD_MAX_KG,
    BicycleLaw,
    bicycle_commit,
    bicycle_tables,
    blend_bicycle,
    new_state as new_bicycle_state,
    pack_parameters as pack_bicycle_parameters,
)
from controller.models import motor_section
from controller.params import TABLE_I_LOADED, TABLE_I_MOTOR, PlantParams, SpringType, SPRING_STIFFNESS_NM_PER_RAD, default_params
from controller.qfilter import QFilter, QVariant
from controller.kernels import kernel
from controller.sections import (
    DiscretizationMethod,
    Matrix,
    SectionCascade,
    SectionCoefficients,
    SectionSpec,
    cascade_output,
    cascade_step,
    new_storage,
    states_finite,
)


class AssistMode(str, Enum):
    OFF = "off"
    PROPORTIONAL = "proportional"
    PROPORTIONAL_ESTIMATED = "proportional_estimated"
    DOB = "dob"
    BICYCLE = "bicycle"


SAMPLE_HZ_MIN = 100.0
SAMPLE_HZ_MAX = 10_000.0

TARGET_INERTIA_RANGE_KGM2 = (0.005, 11.0)
TARGET_DAMPING_RANGE_NMS_PER_RAD = (0.0, 21.0)
"""The felt handlebar a law may ask for: wide enough for the unassisted target (J_H + J_M, C_H + C_M)
of every set controller.parameter_sets.VALUE_RANGES admits, which `with_model` moves to (the
stability guard, not this range, decides what can run)."""
INJECTED_DAMPING_RANGE_NMS_PER_RAD = (0.0, 5.0)
VELOCITY_FILTER_RANGE_HZ = (1.0, 200.0)
FRICTION_COMPENSATION_RANGE_NM = (0.0, 1.0)
FRICTION_VELOCITY_RANGE_RAD_S = (0.01, 10.0)
BICYCLE_GAIN_RANGE = (0.0, 3.0)
LOAD_SHARE_RANGE = (0.0, 1.0)
SEAT_LOAD_RANGE_KG = (0.0, LOAD_MAX_KG)
HANDOVER_SPEED_RANGE_M_S = (0.5, 8.0)
HANDOVER_HYSTERESIS_RANGE_M_S = (0.1, 2.0)
HANDOVER_TIME_RANGE_S = (0.1, 10.0)
BICYCLE_DAMPING_RANGE_NMS_PER_RAD = (0.0, 5.0)
BICYCLE_LOW_HZ_RANGE = (0.1, 10.0)
VELOCITY_FILTER_DAMPING = math.sqrt(2.0)
"""a = 2ζ of the velocity estimate's low-pass (Butterworth: flat, no overshoot of ω̂_H)."""


DEFAULT_OMEGA_C_HZ = 3.0
DEFAULT_TARGET_INERTIA_KGM2 = TABLE_I_LOADED.inertia_kgm2 + TABLE_I_MOTOR.inertia_kgm2
DEFAULT_TARGET_DAMPING_NMS_PER_RAD = TABLE_I_LOADED.viscous_nms_per_rad + TABLE_I_MOTOR.viscous_nms_per_rad
"""The default tuning: the only DOB the default envelope (controller.robustness: 0–15 kg on the
seat, the model at Table I's 10 kg) admits. A DOB with a 10 kg model that removes any inertia or
damping renders a negative one once the seat is empty (controller.robustness.target_floor: J_T
must exceed J_H − J_R = 0.761 kg·m², C_T must exceed C_H − C_R = 0.334 N·m·s/rad), and even
J_T = J_H, C_T = C_H destabilises the empty bar through the motor-side term from ω_c ≈ 1 Hz
(spring A, a soft contact of ≈ 0.4 N·m/rad). Rendering the whole model, handlebar plus motor
(J_H + J_M, C_H + C_M), makes the law's low-frequency action vanish; at ω_c = 3 Hz the full
search finds a worst-case margin ρ = 0.86 (decay rate 0.164 1/s against 0.19 with the assist
off; 0 kg, hands off, tyre 5.5 N·m/rad, spring A, a 2.3 Hz mode); 4 Hz gives ρ = 0.65, 5 Hz
0.22, 6 Hz is unstable. So the default is robust and does (almost) nothing: the rider feels
the loaded handlebar. See the README's findings for what a lighter feel would need."""


def _require_within(name: str, value: float, bounds: tuple[float, float], unit: str) -> None:
    low, high = bounds
    if not (isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high):
        raise ValueError(f"{name} must be within {low}…{high} {unit}, got {value!r}")


@dataclass(frozen=True)
class AssistConfig:
    """Everything that defines the controller.

    Attributes:
        plant: the model the estimator and the DOB use (J_H etc. of the nominal load).
        omega_c_hz: cut-off of Q(s), Hz (ω_c = 2π·f_c).
        mode: the assist law.
        proportional_gain: K_p of the proportional laws, dimensionless (N·m of assist per N·m of rider torque).
        q_variant: Butterworth damping (default) or the paper's printed 1.8748.
        sample_hz: controller rate, Hz (the paper: 1 kHz).
        discretization: method for blocks fed by sampled angles ("bilinear" = Tustin, or "zoh").
        target_inertia_kgm2: J_T, inertia of the handlebar the DOB renders for the model's
            load, kg·m² (the paper: Table I's J_R). With another load the rider feels
            J_T + J(actual) − J(model) at low frequency.
        target_damping_nms_per_rad: C_T, damping of that handlebar, N·m·s/rad (the paper: C_R).
        q_lead: β, the numerator zero of Q (see `controller.qfilter`), dimensionless,
            0 … a1 + a2 (0 = the paper's Q, a1 + a2 = a type-2 Q).
        injected_damping_nms_per_rad: B_inj, damping added after the DOB, N·m·s/rad.
        velocity_filter_hz: corner of the handlebar-velocity estimate ω̂_H used by the
            damping injection and the friction compensation, Hz.
        friction_compensation_nm: f_c, amplitude of the friction compensation, N·m (0 = off).
        friction_velocity_rad_s: ω_s, the handlebar speed at which the compensation reaches
            half of f_c, rad/s.
        standstill_mode: with mode "bicycle", the law below the hand-over speed (not "bicycle").
        bicycle_gain: K_b of the bicycle law, N·m of assist per N·m of estimated rider torque.
        bicycle_low_gain: K_lf, the bicycle law's further gain below `bicycle_low_hz`.
        bicycle_low_hz: f_lf, the corner of that first-order low-pass, Hz.
        load_share: c_L of the bicycle law, the share of the load's steering torques returned (0 … 1).
        seat_load_kg: the load on the front seat, kg: the bicycle law's model when it does not
            estimate the load.
        estimate_load: the bicycle law estimates the seat's load online (from 0 kg after each start).
        handover_speed_m_s: v_on, m/s: above it the bicycle law takes over.
        handover_hysteresis_m_s: v_on − v_off, m/s: below v_off the standstill law takes over.
        handover_time_s: how long the blend takes from one law to the other, s.
        bicycle_damping_nms_per_rad: B_b, steering damping the bicycle law adds, N·m·s/rad.
    """

    plant: PlantParams = field(default_factory=default_params)
    omega_c_hz: float = DEFAULT_OMEGA_C_HZ
    mode: AssistMode = AssistMode.DOB
    proportional_gain: float = 1.0
    q_variant: QVariant = QVariant.BUTTERWORTH
    sample_hz: float = 1000.0
    discretization: DiscretizationMethod = "bilinear"
    target_inertia_kgm2: float = DEFAULT_TARGET_INERTIA_KGM2
    target_damping_nms_per_rad: float = DEFAULT_TARGET_DAMPING_NMS_PER_RAD
    q_lead: float = 0.0
    injected_damping_nms_per_rad: float = 0.0
    velocity_filter_hz: float = 20.0
    friction_compensation_nm: float = 0.0
    friction_velocity_rad_s: float = 0.5
    standstill_mode: AssistMode = AssistMode.DOB
    bicycle_gain: float = BicycleLaw.gain
    bicycle_low_gain: float = BicycleLaw.low_gain
    bicycle_low_hz: float = BicycleLaw.low_hz
    load_share: float = BicycleLaw.load_share
    seat_load_kg: float = BicycleLaw.seat_load_kg
    estimate_load: bool = BicycleLaw.estimate_load
    handover_speed_m_s: float = BicycleLaw.handover_speed_m_s
    handover_hysteresis_m_s: float = BicycleLaw.handover_hysteresis_m_s
    handover_time_s: float = BicycleLaw.handover_time_s
    bicycle_damping_nms_per_rad: float = BicycleLaw.damping_nms_per_rad

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", AssistMode(self.mode))
        object.__setattr__(self, "standstill_mode", AssistMode(self.standstill_mode))
        if self.standstill_mode is AssistMode.BICYCLE:
            raise ValueError("standstill_mode must be a standstill law (off, proportional, proportional_estimated, dob), not 'bicycle'")
        _require_within("bicycle_gain", self.bicycle_gain, BICYCLE_GAIN_RANGE, "")
        _require_within("bicycle_low_gain", self.bicycle_low_gain, BICYCLE_GAIN_RANGE, "")
        _require_within("bicycle_low_hz", self.bicycle_low_hz, BICYCLE_LOW_HZ_RANGE, "Hz")
        _require_within("load_share", self.load_share, LOAD_SHARE_RANGE, "")
        _require_within("seat_load_kg", self.seat_load_kg, SEAT_LOAD_RANGE_KG, "kg")
        if not isinstance(self.estimate_load, bool):
            raise ValueError(f"estimate_load must be true or false, got {self.estimate_load!r}")
        _require_within("handover_speed_m_s", self.handover_speed_m_s, HANDOVER_SPEED_RANGE_M_S, "m/s")
        _require_within("handover_hysteresis_m_s", self.handover_hysteresis_m_s, HANDOVER_HYSTERESIS_RANGE_M_S, "m/s")
        if self.handover_hysteresis_m_s >= self.handover_speed_m_s:
            raise ValueError("handover_hysteresis_m_s must be below handover_speed_m_s (v_off = v_on − hysteresis > 0)")
        _require_within("handover_time_s", self.handover_time_s, HANDOVER_TIME_RANGE_S, "s")
        _require_within("bicycle_damping_nms_per_rad", self.bicycle_damping_nms_per_rad, BICYCLE_DAMPING_RANGE_NMS_PER_RAD, "N·m·s/rad")
        object.__setattr__(self, "q_variant", QVariant(self.q_variant))
        if not (math.isfinite(self.sample_hz) and SAMPLE_HZ_MIN <= self.sample_hz <= SAMPLE_HZ_MAX):
            raise ValueError(f"sample_hz must be within {SAMPLE_HZ_MIN}…{SAMPLE_HZ_MAX}, got {self.sample_hz!r}")
        QFilter(self.omega_c_hz, self.q_variant)  # validates the range
        if self.omega_c_hz > 0.45 * self.sample_hz:
            raise ValueError(
                f"omega_c_hz {self.omega_c_hz} Hz is too close to the Nyquist frequency of {self.sample_hz} Hz sampling"
            )
        if not (math.isfinite(self.proportional_gain) and 0.0 <= self.proportional_gain <= 20.0):
            raise ValueError(f"proportional_gain must be within 0…20, got {self.proportional_gain!r}")
        if self.discretization not in ("bilinear", "zoh"):
            raise ValueError(f"discretization must be 'bilinear' or 'zoh', got {self.discretization!r}")
        _require_within("target_inertia_kgm2", self.target_inertia_kgm2, TARGET_INERTIA_RANGE_KGM2, "kg·m²")
        _require_within("target_damping_nms_per_rad", self.target_damping_nms_per_rad, TARGET_DAMPING_RANGE_NMS_PER_RAD, "N·m·s/rad")
        QFilter(self.omega_c_hz, self.q_variant, self.q_lead)  # validates the lead
        _require_within("injected_damping_nms_per_rad", self.injected_damping_nms_per_rad, INJECTED_DAMPING_RANGE_NMS_PER_RAD, "N·m·s/rad")
        _require_within("velocity_filter_hz", self.velocity_filter_hz, VELOCITY_FILTER_RANGE_HZ, "Hz")
        if self.velocity_filter_hz > 0.45 * self.sample_hz:
            raise ValueError(f"velocity_filter_hz {self.velocity_filter_hz} Hz is too close to the Nyquist frequency")
        _require_within("friction_compensation_nm", self.friction_compensation_nm, FRICTION_COMPENSATION_RANGE_NM, "N·m")
        _require_within("friction_velocity_rad_s", self.friction_velocity_rad_s, FRICTION_VELOCITY_RANGE_RAD_S, "rad/s")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.sample_hz

    @property
    def standstill_law(self) -> AssistMode:
        """The law the blocks run: `standstill_mode` under the bicycle law, else the mode itself."""
        return self.standstill_mode if self.mode is AssistMode.BICYCLE else self.mode

    @property
    def bicycle_law(self) -> BicycleLaw:
        """The bicycle law's settings (used when mode is "bicycle")."""
        return BicycleLaw(self.bicycle_gain, self.bicycle_low_gain, self.bicycle_low_hz, self.load_share,
                          self.seat_load_kg, self.estimate_load, self.handover_speed_m_s, self.handover_hysteresis_m_s,
                          self.handover_time_s, self.bicycle_damping_nms_per_rad)

    @property
    def q(self) -> QFilter:
        return QFilter(self.omega_c_hz, self.q_variant, self.q_lead)

    @property
    def friction_slope_nms_per_rad(self) -> float:
        """f_c/ω_s: the steepest slope of the friction compensation (at rest), N·m·s/rad."""
        return self.friction_compensation_nm / self.friction_velocity_rad_s

    def with_paper_target(self) -> AssistConfig:
        """The paper's law: target G_R = Table I's empty handlebar (the plant's `ideal`), the
        paper's Q (no lead), nothing added after the DOB."""
        return replace(
            self,
            target_inertia_kgm2=self.plant.ideal.inertia_kgm2,
            target_damping_nms_per_rad=self.plant.ideal.viscous_nms_per_rad,
            q_lead=0.0,
            injected_damping_nms_per_rad=0.0,
            friction_compensation_nm=0.0,
        )

    @property
    def spring(self) -> str:
        """"A", "B", or "custom" when k matches neither spring set."""
        for spring, k in SPRING_STIFFNESS_NM_PER_RAD.items():
            if abs(k - self.plant.spring_stiffness_nm_per_rad) < 1e-9:
                return spring.value
        return "custom"

    def with_spring(self, spring: SpringType | str) -> AssistConfig:
        return replace(self, plant=self.plant.with_spring(spring))

    @property
    def target_is_unassisted(self) -> bool:
        """True when the target is the model's own handlebar and motor (J_T = J_H + J_M, C_T = C_H + C_M):
        the shipped default, which renders the bike as it is."""
        j, c = unassisted_target(self.plant)
        return math.isclose(self.target_inertia_kgm2, j, rel_tol=1e-12) and math.isclose(self.target_damping_nms_per_rad, c, rel_tol=1e-12)

    def with_model(self, plant: PlantParams) -> AssistConfig:
        """The same law on another model (another bike's identified parameters). An unassisted target
        moves to the new model's J_H + J_M, C_H + C_M — the default tuning stays "no assist" on any
        bike instead of becoming an assist (or its opposite) of the difference; a target the user
        chose stays what it is (the felt handlebar they asked for)."""
        moved = replace(self, plant=plant)
        if self.target_is_unassisted:
            j, c = unassisted_target(plant)
            moved = replace(moved, target_inertia_kgm2=j, target_damping_nms_per_rad=c)
        return moved


def unassisted_target(plant: PlantParams) -> tuple[float, float]:
    """(J_H + J_M kg·m², C_H + C_M N·m·s/rad) of a model: the target under which the DOB assists nothing."""
    return (plant.loaded.inertia_kgm2 + plant.motor.inertia_kgm2,
            plant.loaded.viscous_nms_per_rad + plant.motor.viscous_nms_per_rad)


@dataclass(frozen=True)
class AssistOutput:
    """What one tick of the controller produced.

    Attributes:
        motor_torque_cmd_nm: the law's demand T_M before the safety limiter, N·m.
        rider_torque_est_nm: T̂_H, the estimated rider torque, N·m.
    """

    motor_torque_cmd_nm: float
    rider_torque_est_nm: float


class BicycleLawState(TypedDict):
    """What the bicycle law knows at a tick (`AssistController.bicycle_state`; GET /api/status shows it)."""

    blend: float
    """0 the standstill law … 1 the bicycle law."""
    load_kg: float
    """The seat's load the law uses (estimated or configured), kg."""
    load_known: bool
    """The load estimate has converged (or the load is configured)."""
    speed_m_s: float
    observing: bool
    """The observer has the inputs it needs (speed, roll, both angles)."""


@dataclass(frozen=True)
class PreparedConfig:
    """A configuration with its filters already discretised (see `AssistController.prepare`)."""

    config: AssistConfig
    coefficients: dict[str, list[SectionCoefficients]]
    bicycle_tables: tuple[np.ndarray, np.ndarray] | None = None
    """The bicycle law's observer table and model coefficients (`bicycle_assist.bicycle_tables`), if its mode."""


def _bicycle_tables(config: AssistConfig) -> tuple[np.ndarray, np.ndarray]:
    """The bicycle law's tables for the drive and rate of `config` (scipy, cached)."""
    motor = config.plant.motor
    return bicycle_tables(config.plant.spring_stiffness_nm_per_rad, motor.inertia_kgm2, motor.viscous_nms_per_rad,
                          config.dt_s)


@dataclass(frozen=True)
class BicycleArrays:
    """What the bicycle law's kernels step: the observer table, the parameters and the state."""

    table: np.ndarray
    parameters: np.ndarray
    state: np.ndarray


# Block names, the input each takes, and its sign in T̂_H.
_THETA, _TORQUE = 0, 1


def velocity_section(config: AssistConfig) -> SectionSpec:
    """ω̂_H/θ_H = s/((s/ω_v)² + √2·s/ω_v + 1): the band-limited derivative, rad/s per rad."""
    w = 2.0 * math.pi * config.velocity_filter_hz
    return SectionSpec(w, VELOCITY_FILTER_DAMPING, b1=w, b0=0.0)


def block_specs(config: AssistConfig) -> dict[str, list[SectionSpec]]:
    """The continuous sections of the six blocks for one configuration."""
    p, q = config.plant, config.q
    k = p.spring_stiffness_nm_per_rad
    bar = p.loaded
    return {
        # Q·P_H·θ_H
        "q_ph_theta": q.sections((bar.inertia_kgm2, bar.viscous_nms_per_rad, k)),
        # Q·(k/P_M)·k·θ_H
        "q_motor_theta": [*q.sections(), motor_section(p, gain=k)],
        # Q·(k/P_M)·T_M
        "q_motor_torque": [*q.sections(), motor_section(p)],
        # Q·Z_T·θ_H (the paper: Q·G_R⁻¹·θ_H)
        "q_target_theta": q.sections((config.target_inertia_kgm2, config.target_damping_nms_per_rad, 0.0)),
        # ω̂_H
        "velocity_theta": [velocity_section(config)],
        # Q·T_M
        "q_torque": q.sections(),
    }


BLOCK_INPUT: dict[str, int] = {
    "q_ph_theta": _THETA,
    "q_motor_theta": _THETA,
    "q_motor_torque": _TORQUE,
    "q_target_theta": _THETA,
    "velocity_theta": _THETA,
    "q_torque": _TORQUE,
}
VELOCITY_BLOCK = "velocity_theta"
ESTIMATE_WEIGHTS: dict[str, float] = {"q_ph_theta": 1.0, "q_motor_theta": -1.0, "q_motor_torque": -1.0}


def law_weights(config: AssistConfig) -> tuple[dict[str, float], float, float]:
    """The linear part of the law, T_M = Σ w_b·block_b + w_est·T̂_H + w_sensor·T_H_sensor:
    (w_b, w_est, w_sensor). The DOB's friction compensation is not in it (see module docstring).
    Under the bicycle law these are its standstill law's (the bicycle part is `bicycle_compute`)."""
    mode, gain = config.standstill_law, config.proportional_gain
    if mode is AssistMode.OFF:
        return {}, 0.0, 0.0
    if mode is AssistMode.PROPORTIONAL:
        return {}, 0.0, gain
    if mode is AssistMode.PROPORTIONAL_ESTIMATED:
        return {}, gain, 0.0
    weights = {"q_torque": 1.0, "q_target_theta": -1.0}
    if config.injected_damping_nms_per_rad:
        weights[VELOCITY_BLOCK] = -config.injected_damping_nms_per_rad
    return weights, 1.0, 0.0


@kernel("float64(float64, float64, float64)")
def friction_compensation_torque_nm(velocity_rad_s, amplitude_nm, velocity_scale_rad_s):
    """T_fc = f_c·ω̂/(ω_s + |ω̂|), N·m: a smooth f_c·sign(ω̂), |T_fc| < f_c, slope f_c/ω_s at rest.

    A rational function rather than tanh so a compiled tick needs no library call.
    """
    return amplitude_nm * velocity_rad_s / (velocity_scale_rad_s + abs(velocity_rad_s))


# The law's plan (`AssistController._plan_law`), a float64 array: T̂_H = Σ w·y over the estimate's
# (slot, weight) pairs, T_M = Σ w·y over the law's pairs + w_est·T̂_H + w_sensor·T_H_sensor (+ T_fc).
MAX_TERMS = 3
PLAN_EST = 0
"""Number of estimate terms; the (slot, weight) pairs follow."""
PLAN_LAW = PLAN_EST + 1 + 2 * MAX_TERMS
"""Number of law terms; the (slot, weight) pairs follow."""
PLAN_W_EST = PLAN_LAW + 1 + 2 * MAX_TERMS
PLAN_W_SENSOR = PLAN_W_EST + 1
PLAN_FRICTION_NM = PLAN_W_SENSOR + 1
PLAN_FRICTION_VELOCITY = PLAN_FRICTION_NM + 1
PLAN_VELOCITY_SLOT = PLAN_FRICTION_VELOCITY + 1
PLAN_SIZE = PLAN_VELOCITY_SLOT + 1


@kernel("UniTuple(float64, 2)(float64[:, ::1], float64[:, ::1], int64[:, ::1], int64, float64[::1], float64[::1], float64, float64)")
def controller_compute(coef, state, bounds, n_theta, plan, outputs, theta_h_rad, rider_torque_sensor_nm):
    """One tick of `AssistController.compute`: (T_M of the law, T̂_H), N·m.

    `bounds[slot]` are the rows of each block, the `n_theta` angle-fed blocks first: those are
    stepped with θ_H, the torque-fed ones only read (no feedthrough: their input is irrelevant
    here, and `controller_commit` advances them). The block outputs go to `outputs` by slot.
    """
    for slot in range(bounds.shape[0]):
        if slot < n_theta:
            outputs[slot] = cascade_step(coef, state, bounds[slot, 0], bounds[slot, 1], theta_h_rad)
        else:
            outputs[slot] = cascade_output(coef, state, bounds[slot, 0], bounds[slot, 1], 0.0)
    # Σ w·y from 0.0, left to right, in the plan's term order (the order of the sums it replaced)
    estimate = 0.0
    for j in range(int(plan[PLAN_EST])):
        estimate = estimate + plan[PLAN_EST + 2 + 2 * j] * outputs[int(plan[PLAN_EST + 1 + 2 * j])]
    command = 0.0
    for j in range(int(plan[PLAN_LAW])):
        command = command + plan[PLAN_LAW + 2 + 2 * j] * outputs[int(plan[PLAN_LAW + 1 + 2 * j])]
    command = command + plan[PLAN_W_EST] * estimate + plan[PLAN_W_SENSOR] * rider_torque_sensor_nm
    if plan[PLAN_FRICTION_NM] != 0.0:
        velocity = outputs[int(plan[PLAN_VELOCITY_SLOT])]
        command = command + friction_compensation_torque_nm(velocity, plan[PLAN_FRICTION_NM], plan[PLAN_FRICTION_VELOCITY])
    return command, estimate


@kernel("void(float64[:, ::1], float64[:, ::1], int64[:, ::1], int64, float64)")
def controller_commit(coef, state, bounds, n_theta, motor_torque_applied_nm):
    """One tick of `AssistController.commit`: advance the torque-fed blocks with the applied T_M (N·m)."""
    for slot in range(n_theta, bounds.shape[0]):
        cascade_step(coef, state, bounds[slot, 0], bounds[slot, 1], motor_torque_applied_nm)


@dataclass(frozen=True)
class ControllerArrays:
    """What the controller's kernels step (see `controller_compute`): the section arrays of all six
    blocks, their rows by slot (`n_theta` angle-fed blocks first), the law's plan and the block
    outputs of the last compute. The arrays are fixed for the controller's life and changed in place."""

    coef: Matrix
    state: Matrix
    bounds: np.ndarray
    n_theta: int
    plan: np.ndarray
    outputs: np.ndarray


class AssistController:
    """Discrete estimator and assist law; see the module docstring for the tick contract.

    The six blocks' sections live in one pair of arrays (`arrays`), so a tick is one kernel call
    (`controller_compute`) and a commit another (`controller_commit`).
    """

    def __init__(self, config: AssistConfig | PreparedConfig) -> None:
        """From a `PreparedConfig` (`prepare`'s result) the controller discretises nothing and builds
        no table: the loop process starts its controller so, without scipy."""
        prepared = config if isinstance(config, PreparedConfig) else None
        config = prepared.config if prepared is not None else config
        assert isinstance(config, AssistConfig)
        self._config = config
        specs: dict[str, list[SectionSpec]] | dict[str, list[SectionCoefficients]] = (
            prepared.coefficients if prepared is not None else block_specs(config))
        names = [n for n in specs if BLOCK_INPUT[n] == _THETA] + [n for n in specs if BLOCK_INPUT[n] == _TORQUE]
        if [BLOCK_INPUT[n] for n in names].count(_THETA) != 4 or len(names) != 6:  # the plan's slots assume these
            raise AssertionError(f"expected 4 angle-fed and 2 torque-fed blocks, got {list(specs)}")
        coef, state = new_storage(sum(len(specs[n]) for n in names))
        bounds = np.zeros((len(names), 2), dtype=np.int64)
        blocks: dict[str, SectionCascade] = {}
        row = 0
        for slot, name in enumerate(names):
            blocks[name] = SectionCascade(
                specs[name],
                config.dt_s,
                method=config.discretization,
                first_method="zoh" if BLOCK_INPUT[name] == _TORQUE else None,
                storage=(coef, state, row),
            )
            bounds[slot] = blocks[name].rows
            row = int(bounds[slot, 1])
        self._blocks = {name: blocks[name] for name in specs}  # in block_specs order, as before
        self._slot = {n: i for i, n in enumerate(names)}
        self._arrays = ControllerArrays(coef, state, bounds, 4, np.zeros(PLAN_SIZE), np.zeros(len(names)))
        self._plan_law(config)
        self._bicycle: BicycleArrays | None = None
        self._bicycle_state = new_bicycle_state()
        self._plan_bicycle(config, prepared.bicycle_tables if prepared is not None else None)
        self._pending = False

    @property
    def config(self) -> AssistConfig:
        return self._config

    @property
    def blocks(self) -> dict[str, SectionCascade]:
        return self._blocks

    @property
    def arrays(self) -> ControllerArrays:
        """The arrays the kernels step (for a compiled loop: `hwio.batch`)."""
        return self._arrays

    @property
    def bicycle_arrays(self) -> BicycleArrays | None:
        """The bicycle law's arrays when the mode is "bicycle", else None (its kernels are then not stepped)."""
        return self._bicycle

    @property
    def bicycle_state(self) -> BicycleLawState:
        """What the bicycle law knows now: blend (0 the standstill law … 1 the bicycle law), the load it
        uses (kg) and whether it is known yet, the speed (m/s), whether its observer has its inputs."""
        st = self._bicycle_state
        return {"blend": float(st[BS_BLEND]), "load_kg": float(st[BS_LOAD]), "load_known": bool(st[BS_KNOWN]),
                "speed_m_s": float(st[BS_SPEED]), "observing": bool(st[BS_VALID])}

    def _plan_bicycle(self, config: AssistConfig, tables: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Point the bicycle law at `config`'s tables and settings; its state (observer, load, blend) carries on."""
        if config.mode is not AssistMode.BICYCLE:
            self._bicycle = None
            self._bicycle_state[:] = new_bicycle_state()  # a later switch starts at blend 0, observer restarted
            return
        table, coefficients = tables if tables is not None else _bicycle_tables(config)
        self._bicycle = BicycleArrays(table, pack_bicycle_parameters(config.bicycle_law, config.dt_s, coefficients),
                                      self._bicycle_state)

    def _plan_law(self, config: AssistConfig) -> None:
        """Write the law's terms for `config` into the plan, so a tick looks up nothing by name."""
        weights, w_est, w_sensor = law_weights(config)
        plan = self._arrays.plan
        plan[:] = 0.0
        for base, terms in ((PLAN_EST, ESTIMATE_WEIGHTS), (PLAN_LAW, weights)):
            if len(terms) > MAX_TERMS:
                raise AssertionError(f"the plan holds {MAX_TERMS} terms, got {terms}")
            plan[base] = len(terms)
            for j, (name, weight) in enumerate(terms.items()):
                plan[base + 1 + 2 * j], plan[base + 2 + 2 * j] = self._slot[name], weight
        plan[PLAN_W_EST], plan[PLAN_W_SENSOR] = w_est, w_sensor
        plan[PLAN_FRICTION_NM] = config.friction_compensation_nm if config.standstill_law is AssistMode.DOB else 0.0
        plan[PLAN_FRICTION_VELOCITY] = config.friction_velocity_rad_s
        plan[PLAN_VELOCITY_SLOT] = self._slot[VELOCITY_BLOCK]

    def compute(self, theta_h_rad: float, rider_torque_sensor_nm: float = 0.0, theta_m_rad: float = math.nan,
                roll_rad: float = math.nan, roll_rate_rad_s: float = math.nan, speed_m_s: float = math.nan) -> AssistOutput:
        """One tick: T̂_H and the law's T_M from θ_H(k) (rad) and the torque sensor (N·m); the bicycle
        law also reads θ_M (rad), roll (rad), roll rate (rad/s) and speed (m/s), NaN where absent.

        Advances the angle-fed blocks; `commit` must follow with the torque applied.
        """
        if self._pending:
            raise RuntimeError("compute() called twice without commit()")
        a = self._arrays
        command, estimate = controller_compute(a.coef, a.state, a.bounds, a.n_theta, a.plan, a.outputs,
                                               theta_h_rad, rider_torque_sensor_nm)
        b = self._bicycle
        if b is not None:
            command, estimate = blend_bicycle(b.table, b.parameters, b.state, command, estimate, theta_h_rad,
                                              theta_m_rad, roll_rad, roll_rate_rad_s, speed_m_s)
        self._pending = True
        return AssistOutput(motor_torque_cmd_nm=command, rider_torque_est_nm=estimate)

    def commit(self, motor_torque_applied_nm: float) -> None:
        """Finish the tick with the torque the drive was actually given (after the limiter), N·m."""
        a = self._arrays
        controller_commit(a.coef, a.state, a.bounds, a.n_theta, motor_torque_applied_nm)
        b = self._bicycle
        if b is not None:
            bicycle_commit(b.table, b.parameters, b.state, motor_torque_applied_nm)
        self._pending = False

    def prepare(self, config: AssistConfig) -> PreparedConfig:
        """Discretise the filters for `config` (≈10 ms of scipy): call off the control loop,
        then hand the result to `reconfigure` at a tick boundary, where it costs only floats."""
        if (config.sample_hz, config.discretization) != (self._config.sample_hz, self._config.discretization):
            raise ValueError("sample_hz and discretization cannot change while running")
        specs = block_specs(config)
        tables = _bicycle_tables(config) if config.mode is AssistMode.BICYCLE else None
        return PreparedConfig(config, {name: block.prepare(specs[name]) for name, block in self._blocks.items()}, tables)

    def reconfigure(self, config: AssistConfig | PreparedConfig) -> None:
        """Apply a new configuration at a tick boundary, bumplessly.

        Mode and gain changes need nothing more; ω_c, Q variant and plant changes re-place every
        section's state (see `SectionCascade.retune`). The sample rate and discretisation are
        fixed for the controller's life. Pass a `PreparedConfig` from `prepare` to keep the
        tick cheap.
        """
        if self._pending:
            raise RuntimeError("reconfigure() between compute() and commit()")
        prepared = config if isinstance(config, PreparedConfig) else None
        new_config = prepared.config if prepared else config
        assert isinstance(new_config, AssistConfig)
        if (new_config.sample_hz, new_config.discretization) != (self._config.sample_hz, self._config.discretization):
            raise ValueError("sample_hz and discretization cannot change while running")
        if _filter_key(new_config) != _filter_key(self._config):
            if prepared is None:
                prepared = self.prepare(new_config)
            for name, block in self._blocks.items():
                block.retune(prepared.coefficients[name])
        self._config = new_config
        self._plan_law(new_config)
        self._plan_bicycle(new_config, prepared.bicycle_tables if prepared is not None else None)

    def settle(self, theta_h_rad: float, motor_torque_nm: float = 0.0) -> None:
        """Put every block at rest for a handlebar held at θ_H (rad) under a constant T_M (N·m).

        Call at start and after `reset`: from zero states a handlebar that is not at 0 rad
        would look like a step of θ_H and kick T̂_H by about k·θ_H.
        """
        if self._pending:
            raise RuntimeError("settle() between compute() and commit()")
        for name, block in self._blocks.items():
            block.steady_state(theta_h_rad if BLOCK_INPUT[name] == _THETA else motor_torque_nm)
        self._bicycle_state[:] = new_bicycle_state()  # the observer restarts from the next sample, blend 0

    def reset(self) -> None:
        """Zero every state (after a non-finite value, before a new run)."""
        for block in self._blocks.values():
            block.reset()
        self._bicycle_state[:] = new_bicycle_state()
        self._pending = False

    def state_is_finite(self) -> bool:
        return bool(states_finite(self._arrays.state))


def _filter_key(config: AssistConfig) -> tuple[object, ...]:
    """What the filters' coefficients depend on (a change needs `SectionCascade.retune`)."""
    return (
        config.plant,
        config.omega_c_hz,
        config.q_variant,
        config.q_lead,
        config.target_inertia_kgm2,
        config.target_damping_nms_per_rad,
        config.velocity_filter_hz,
    )


def controller_state_space(
    config: AssistConfig, discrete: bool = True
) -> tuple[Matrix, Matrix, Matrix, Matrix]:
    """(A, B, C, D) of the controller as one LTI system, built from the same sections it runs.

    Inputs [θ_H, T_M applied, T_H sensor]; outputs [T_M law, T̂_H]. With `discrete` the
    matrices are those stepped in the loop (sample period config.dt_s); otherwise the
    continuous design they approximate. The DOB's friction compensation enters as its steepest
    slope f_c/ω_s on ω̂_H (the worst case for stability, see module docstring).
    """
    controller = AssistController(config)
    per_block = {
        name: (block.discrete_ss() if discrete else block.continuous_ss()) for name, block in controller.blocks.items()
    }
    n_total = sum(A.shape[0] for A, _, _, _ in per_block.values())
    A = np.zeros((n_total, n_total))
    B = np.zeros((n_total, 3))
    C_blocks: dict[str, np.ndarray] = {}
    D_blocks: dict[str, np.ndarray] = {}
    offset = 0
    for name, (Ab, Bb, Cb, Db) in per_block.items():
        n = Ab.shape[0]
        A[offset : offset + n, offset : offset + n] = Ab
        B[offset : offset + n, BLOCK_INPUT[name]] = Bb[:, 0]
        row = np.zeros(n_total)
        row[offset : offset + n] = Cb[0]
        d = np.zeros(3)
        d[BLOCK_INPUT[name]] = Db[0, 0]
        C_blocks[name], D_blocks[name] = row, d
        offset += n
    est_C = sum(w * C_blocks[n] for n, w in ESTIMATE_WEIGHTS.items())
    est_D = sum(w * D_blocks[n] for n, w in ESTIMATE_WEIGHTS.items())
    weights, w_est, w_sensor = law_weights(config)
    if config.standstill_law is AssistMode.DOB and config.friction_compensation_nm:
        weights = {**weights, VELOCITY_BLOCK: weights.get(VELOCITY_BLOCK, 0.0) + config.friction_slope_nms_per_rad}
    law_C = w_est * est_C + sum((w * C_blocks[n] for n, w in weights.items()), np.zeros(n_total))
    law_D = w_est * est_D + sum((w * D_blocks[n] for n, w in weights.items()), np.zeros(3))
    law_D = law_D + np.array([0.0, 0.0, w_sensor])
    C = np.vstack([law_C, est_C])
    D = np.vstack([law_D, est_D])
    return A, B, C, D
