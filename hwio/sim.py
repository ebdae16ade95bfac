"""SimBike: the nonlinear steering rig in simulated time (registry name "sim"), standing or rolling.

**Standing** (`ground.speed_m_s` = 0, the paper's Section VI rig): equations (1)–(2) with the
corrected sign (MODEL_NOTES 1), plus what the linear design leaves out — Coulomb friction with
stiction, the ground torque T_ℓ and a rider:

    J_M·θ̈_M = T_M − k(θ_M − θ_H) − C_M·θ̇_M − F_M
    J_H·θ̈_H = T_H + k(θ_M − θ_H) − C_H·θ̇_H − F_H − T_ℓ

F_M, F_H are dry friction (Table I's f_M, f_H — or f_R with no load) in a Karnopp form:
inside a tiny velocity window an axis sticks while the other torques on it stay below
the static friction (`stiction_ratio`·f), otherwise it slides against the Coulomb level.
J_H, C_H, f_H come from the front-seat mass (`controller.params.handlebar_for_mass`:
0 kg = the ideal J_R, C_R, f_R; 10 kg = Table I). T_ℓ: `hwio.ground`. T_H: `hwio.rider`.

**Rolling** (`ground.speed_m_s` > 0): the Whipple–Carvallo bicycle coupled to the same spring and
motor (`hwio.rolling`, the toddler e-bike of `controller.bicycle` with the front-seat mass lumped
into its front frame), the speed held at `speed_m_s` (τ_v = 2 s), no tyre scrub (the rolling
knife-edge contact is the ground's reaction), the roll and roll rate the bike's own. The rider
who balances it is `slalom` (Sharp's preview rider, `hwio.rider_balance`, its gains designed for
the bike's load, spring and set speed); an aim or torque rider does not balance, and a bike leaning
beyond `FALLEN_ROLL_RAD` has fallen over: it lies where it fell and its samples are IMPLAUSIBLE. Changing the speed between 0
and > 0 carries the handlebar, motor and roll over from one model to the other.

Time: each `read()` after the first advances the simulation by exactly one controller
period and returns the state at the new t_k; `write(T_M)` holds T_M over [t_k, t_k+1)
(zero-order hold, like a drive's current loop). Inside a period the ODE is integrated with
`substeps` semi-implicit (symplectic) Euler steps: with 10 substeps at 1 kHz the step is
0.1 ms, ω·h ≈ 0.011 at the 17 Hz motor-on-spring resonance of spring B, well inside the
stable range. Nothing depends on the wall clock, so a paced and a free-running loop get
identical numbers.

Sensors as a real rig gives them: both encoders quantised to `encoder_counts_per_rev`,
the torque sensor with a seeded Gaussian noise (counter-based: the noise of tick k depends
only on the seed and k, `hwio.kernels.gaussian_noise`) and an offset, and optionally a
one-sample transport delay (the sample then has age_s = one period). `torque_sensor` False is a
bike without the torque sensor (rider_torque_nm None, Health.NO_TORQUE_SENSOR). The IMU (roll,
roll rate) and the wheel-speed sensor (`speed_m_s`: the rolling bike's forward speed, 0 at
standstill) are ideal.

The numerics of a period, of the sensors and of a command are the kernels of `hwio.kernels`
on the bike's state and parameter arrays (`arrays`), the same ones the batch engine
(`hwio.batch`) runs; this class configures them and builds the samples.
"""
from __future__ import annotations

import math
import threading
from dataclasses import asdict, dataclass, field, fields, replace
from functools import lru_cache
from typing import Any
from collections.abc import Mapping

import numpy as np

from controller.params import (
    SPRING_STIFFNESS_NM_PER_RAD,
    TABLE_I_IDEAL,
    TABLE_I_LOADED,
    TABLE_I_MOTOR,
    AxisParams,
    SpringType,
    handlebar_for_mass,
)
from controller.sample import Health, SensorSample
from hwio import kernels as kn
from hwio import rolling
from hwio.base import BackendCapabilities, BackendCounters, BikeIO
from hwio.ground import GroundParams
from hwio.rider import Rider, RiderImpedance, SlalomRider
from hwio.toddler import ToddlerGrab

TWO_PI = 2.0 * math.pi
STICK_WINDOW_RAD_S = rolling.STICK_WINDOW_RAD_S
"""Karnopp's velocity window: below this an axis is treated as at rest, rad/s."""
FALLEN_ROLL_RAD = 1.0
"""A rolling bike leaning further than this (57°) has fallen over."""
SPEED_TIME_CONSTANT_S = 2.0
"""τ_v of the rolling bike's speed towards `speed_m_s` (the rider pedals, the drive holds it), s."""


@dataclass(frozen=True)
class SensorModel:
    """How the simulated sensors corrupt the truth.

    Attributes:
        encoder_counts_per_rev: resolution of both encoders, counts per revolution.
        torque_noise_nm: standard deviation of the torque-sensor noise, N·m (Gaussian, counter-based:
            `hwio.kernels.gaussian_noise` of the seed and the tick).
        torque_offset_nm: torque-sensor zero offset, N·m (0.5: the calibration of docs/hwio.md).
        transport_delay_samples: 0, or 1 to deliver every measurement one period late.
        seed: seed of the noise generator (same seed → same noise; only seed mod 2⁶⁴ matters).
    """

    encoder_counts_per_rev: int = 10_000
    torque_noise_nm: float = 0.02
    torque_offset_nm: float = 0.5
    transport_delay_samples: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.encoder_counts_per_rev, int) and 16 <= self.encoder_counts_per_rev <= 1 << 24):
            raise ValueError(f"encoder_counts_per_rev must be an integer within 16…2^24, got {self.encoder_counts_per_rev!r}")
        if not (math.isfinite(self.torque_noise_nm) and 0.0 <= self.torque_noise_nm <= 5.0):
            raise ValueError(f"torque_noise_nm must be within 0…5 N·m, got {self.torque_noise_nm!r}")
        if not (math.isfinite(self.torque_offset_nm) and abs(self.torque_offset_nm) <= 5.0):
            raise ValueError(f"torque_offset_nm must be within ±5 N·m, got {self.torque_offset_nm!r}")
        if self.transport_delay_samples not in (0, 1):
            raise ValueError(f"transport_delay_samples must be 0 or 1, got {self.transport_delay_samples!r}")
        if not isinstance(self.seed, int):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")


# The calibrated experiment of docs/hwio.md: the paper's Section VI rider.
CALIBRATED_ALTERNATING = {"amplitude_deg": 30.0, "ccw_stroke_s": 1.2, "cw_stroke_s": 2.5, "dwell_s": 0.5}


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulated run; `SimBike.configure` changes it between ticks.

    Attributes:
        mass_kg: front-seat load, kg (0…40).
        spring: "A" or "B" (stiffness from `controller.params`).
        rider_profile: name in `hwio.rider.PROFILES` (an aim), `TORQUE_PROFILES` (open-loop torque)
            or `BALANCE_PROFILES` ("slalom": the rider of a rolling bike, needs speed_m_s > 0).
        rider_params: keyword parameters of that profile.
        rider: the rider's impedance (gains, torque limit).
        ground: T_ℓ parameters.
        sensors: sensor corruption.
        toddler: the child's torque on the handlebar (`hwio.toddler`; none by default).
        spring_stiffness_nm_per_rad: a custom spring's k, N·m/rad (1…1000), or None for the
            `spring` set's identified value.
        handlebar_held: the handlebar clamped to the frame (θ_H and ω_H frozen where they are),
            as for the spring and motor identification (controller.identification).
        torque_sensor: the bike has a rider-torque sensor; False: the samples carry
            rider_torque_nm None and Health.NO_TORQUE_SENSOR (usable: the loop runs on), the
            kernels' measured torque is NaN, and `truth.rider_torque_nm` still holds T_H.
        stiction_ratio: static over Coulomb friction (1 = no extra breakaway torque).
        dry_friction_scale: multiplies f_H and f_M (0 = no dry friction, for linear checks).
        motor_max_torque_nm: what the drive can deliver, N·m (commands beyond are clipped).
        sample_hz: controller period's inverse, Hz (fixed for a bike's life).
        substeps: integration steps per period.
    """

    mass_kg: float = 0.0
    spring: str = "B"
    rider_profile: str = "alternating_30deg"
    rider_params: Mapping[str, Any] = field(default_factory=lambda: dict(CALIBRATED_ALTERNATING))
    rider: RiderImpedance = field(default_factory=RiderImpedance)
    ground: GroundParams = field(default_factory=GroundParams)
    sensors: SensorModel = field(default_factory=SensorModel)
    toddler: ToddlerGrab = field(default_factory=ToddlerGrab)
    spring_stiffness_nm_per_rad: float | None = None
    handlebar_held: bool = False
    torque_sensor: bool = True
    stiction_ratio: float = 1.0
    dry_friction_scale: float = 1.0
    motor_max_torque_nm: float = 20.0
    sample_hz: float = 1000.0
    substeps: int = 10

    def __post_init__(self) -> None:
        handlebar_for_mass(self.mass_kg)  # validates 0…40 kg
        try:
            object.__setattr__(self, "spring", SpringType(self.spring).value)
        except ValueError:
            raise ValueError(f"spring must be 'A' or 'B', got {self.spring!r}") from None
        object.__setattr__(self, "rider_params", dict(self.rider_params))
        rider = Rider(self.rider_profile, self.rider_params, self.rider)  # validates name and parameters
        k = self.spring_stiffness_nm_per_rad
        if k is not None and (isinstance(k, bool) or not isinstance(k, (int, float)) or not (math.isfinite(k) and 1.0 <= k <= 1000.0)):
            raise ValueError(f"spring_stiffness_nm_per_rad must be None or within 1…1000 N·m/rad, got {k!r}")
        if not isinstance(self.handlebar_held, bool):
            raise ValueError(f"handlebar_held must be true or false, got {self.handlebar_held!r}")
        if not isinstance(self.torque_sensor, bool):
            raise ValueError(f"torque_sensor must be true or false, got {self.torque_sensor!r}")
        if self.rolling and self.handlebar_held:
            raise ValueError("handlebar_held is a standstill rig's clamp: it needs speed_m_s = 0")
        if self.rider_profile == "slalom" and not self.rolling:
            raise ValueError("the slalom rider rides a rolling bike: it needs speed_m_s > 0")
        if not (math.isfinite(self.stiction_ratio) and 1.0 <= self.stiction_ratio <= 3.0):
            raise ValueError(f"stiction_ratio must be within 1…3, got {self.stiction_ratio!r}")
        if not (math.isfinite(self.dry_friction_scale) and 0.0 <= self.dry_friction_scale <= 10.0):
            raise ValueError(f"dry_friction_scale must be within 0…10, got {self.dry_friction_scale!r}")
        if not (math.isfinite(self.motor_max_torque_nm) and 0.0 < self.motor_max_torque_nm <= 100.0):
            raise ValueError(f"motor_max_torque_nm must be within 0…100 N·m, got {self.motor_max_torque_nm!r}")
        if not (math.isfinite(self.sample_hz) and 100.0 <= self.sample_hz <= 10_000.0):
            raise ValueError(f"sample_hz must be within 100…10000 Hz, got {self.sample_hz!r}")
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= 200):
            raise ValueError(f"substeps must be an integer within 1…200, got {self.substeps!r}")
        if rider.slalom is not None:
            rider.slalom.check_period(self.dt_s)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.sample_hz

    @property
    def rolling(self) -> bool:
        """True for the rolling bike (speed_m_s > 0), False for the standstill rig."""
        return self.ground.speed_m_s > 0.0

    @property
    def stiffness_nm_per_rad(self) -> float:
        """The k the simulated spring has: the custom value, else the spring set's, N·m/rad."""
        if self.spring_stiffness_nm_per_rad is not None:
            return float(self.spring_stiffness_nm_per_rad)
        return SPRING_STIFFNESS_NM_PER_RAD[SpringType(self.spring)]

    @property
    def handlebar(self) -> AxisParams:
        return handlebar_for_mass(self.mass_kg, TABLE_I_IDEAL, TABLE_I_LOADED)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready view (nested dataclasses as dicts)."""
        return asdict(self)


_NESTED = {"rider": RiderImpedance, "ground": GroundParams, "sensors": SensorModel, "toddler": ToddlerGrab}
_TOP_LEVEL = {f.name for f in fields(SimConfig)}
_NESTED_FIELDS = {name: group for group, cls in _NESTED.items() for name in (f.name for f in fields(cls))}
KNOB_NAMES: tuple[str, ...] = tuple(sorted((_TOP_LEVEL - set(_NESTED) - {"sample_hz"}) | set(_NESTED_FIELDS)))
"""Every knob `apply_knobs` takes by its own (flat) name, one value each (the groups' fields included)."""


def apply_knobs(config: SimConfig, knobs: Mapping[str, Any]) -> SimConfig:
    """A new config with `knobs` applied; ValueError for an unknown knob or a bad value.

    Top-level fields by name (mass_kg, spring, rider_profile, rider_params, …), nested ones
    either as a dict under their group (ground={...}) or flat by their own name
    (torque_noise_nm=0.05, speed_m_s=1.0, stiffness_nm_per_rad=40, …). Changing
    rider_profile without rider_params resets the parameters to that profile's defaults.
    """
    top: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {group: {} for group in _NESTED}
    for name, value in knobs.items():
        if name in _NESTED and isinstance(value, Mapping):
            for sub, sub_value in value.items():
                if _NESTED_FIELDS.get(sub) != name:
                    raise ValueError(f"unknown {name} knob {sub!r}")
                nested[name][sub] = sub_value
        elif name in _TOP_LEVEL:
            top[name] = value
        elif name in _NESTED_FIELDS:
            nested[_NESTED_FIELDS[name]][name] = value
        else:
            known = sorted(_TOP_LEVEL | set(_NESTED_FIELDS))
            raise ValueError(f"unknown simulation knob {name!r}; known: {known}")
    if "rider_profile" in top and "rider_params" not in top and top["rider_profile"] != config.rider_profile:
        top["rider_params"] = dict(CALIBRATED_ALTERNATING) if top["rider_profile"] == "alternating_30deg" else {}
    for group, values in nested.items():
        if values:
            try:
                top[group] = replace(getattr(config, group), **values)
            except TypeError as exc:
                raise ValueError(f"bad {group} knob: {exc}") from None
    return replace(config, **top)


@dataclass(frozen=True)
class SimTruth:
    """The simulation's true state at t_k (for tests and analysis, never for the controller).

    Attributes:
        t_s: simulated time, s.
        theta_h_rad, omega_h_rad_s: handlebar angle (rad) and rate (rad/s).
        theta_m_rad, omega_m_rad_s: motor-side angle (rad) and rate (rad/s).
        rider_torque_nm: T_H the rider applies at t_k, N·m.
        ground_torque_nm: T_ℓ at t_k, N·m (0 on the rolling bike: no scrub).
        motor_torque_nm: T_M being applied (after the drive's own clip), N·m.
        theta_ref_rad: the rider's aim, rad (None for an open-loop torque rider or the slalom rider).
        tyre_twist_rad: the contact-patch twist δ, rad (0 on the rolling bike).
        roll_rad, roll_rate_rad_s: bike lean (left positive), rad and rad/s.
    """

    t_s: float
    theta_h_rad: float
    omega_h_rad_s: float
    theta_m_rad: float
    omega_m_rad_s: float
    rider_torque_nm: float
    ground_torque_nm: float
    motor_torque_nm: float
    theta_ref_rad: float | None
    tyre_twist_rad: float
    roll_rad: float
    roll_rate_rad_s: float


@lru_cache(maxsize=16)
def _rolling_model(mass_kg: float) -> tuple[Any, Any]:
    """(bicycle, canonical matrices) of the toddler e-bike with `mass_kg` on the front seat (slow: once per mass)."""
    from controller.bicycle import canonical, loaded_bicycle, parameter_set

    bicycle = loaded_bicycle(parameter_set("toddler_ebike"), mass_kg)
    return bicycle, canonical(bicycle)


def _steer_drive(mass_kg: float, stiffness_nm_per_rad: float) -> Any:
    """The paper's spring and motor on the rolling bike (`controller.bicycle.SteerDrive`), with the
    steering bearing's C and f of the load (as `controller.bicycle.steer_drive`, any k)."""
    from controller.bicycle import SteerDrive

    bearing = handlebar_for_mass(mass_kg)
    return SteerDrive(stiffness_nm_per_rad, TABLE_I_MOTOR, bearing.viscous_nms_per_rad, bearing.coulomb_nm)


@lru_cache(maxsize=16)
def _preview_array(mass_kg: float, stiffness_nm_per_rad: float, speed_m_s: float, rider: SlalomRider,
                   dt_s: float) -> np.ndarray:
    """The slalom rider's preview parameters (`hwio.rider_balance.pack_preview_rider`) for this bike
    (slow: a Riccati solve; once per load, spring, speed and course)."""
    from hwio.rider_balance import pack_preview_rider, preview_rider

    bicycle, can = _rolling_model(mass_kg)
    drive = _steer_drive(mass_kg, stiffness_nm_per_rad)
    gains = preview_rider(can, drive, bicycle, speed_m_s, preview_s=rider.preview_s, sample_s=rider.sample_s)
    packed = pack_preview_rider(gains, rider.course(), dt_s)
    packed.flags.writeable = False  # shared between bikes through the cache
    return packed


class SimBike(BikeIO):
    """The simulated bike behind the seam; see the module docstring.

    Construct with a `SimConfig` or with knobs (`SimBike(mass_kg=10, spring="A")`), the
    same names `configure` accepts.
    """

    name = "sim"
    capabilities = BackendCapabilities(real_hardware=False, sim_knobs=True)
    """Simulated time (the loop may free-run), with sim knobs (`configure`, `sim_config`)."""

    def __init__(self, config: SimConfig | None = None, **knobs: Any) -> None:
        self._lock = threading.Lock()
        self._config = apply_knobs(config or SimConfig(), knobs)
        self._state = np.zeros(kn.S_SIZE)
        self._params = np.zeros(kn.P_SIZE)
        self._rider_array = np.zeros(0)
        self._table = np.zeros(0)
        self._counters = BackendCounters(extra={"ticks": 0, "writes": 0, "nonfinite_commands": 0})
        self._state[kn.S_ROLL] = self._config.ground.static_roll_rad  # the bike starts balanced at its static lean
        self._apply(self._config, previous=None)

    # --- configuration -------------------------------------------------------------------

    def _apply(self, config: SimConfig, previous: SimConfig | None) -> None:
        """Pack `config` into the parameter and rider arrays; carry the state over a change of model.

        What can fail (the rolling bike's model, the slalom rider's design) is built first, so a
        failure changes nothing."""
        rider = Rider(config.rider_profile, config.rider_params, config.rider)
        rolling_params = None
        if config.rolling:
            bicycle, can = _rolling_model(config.mass_kg)
            rolling_params = rolling.pack_params(can, _steer_drive(config.mass_kg, config.stiffness_nm_per_rad), bicycle.w,
                                                 bicycle.c, bicycle.lam, config.stiction_ratio, config.dry_friction_scale,
                                                 SPEED_TIME_CONSTANT_S)
        preview = None
        if rider.slalom is not None:
            preview = _preview_array(config.mass_kg, config.stiffness_nm_per_rad, config.ground.speed_m_s, rider.slalom,
                                     config.dt_s)
        st, p = self._state, self._params
        bar = config.handlebar
        self._bar: AxisParams = bar
        self._motor: AxisParams = TABLE_I_MOTOR
        self._k = config.stiffness_nm_per_rad
        was_rolling = previous is not None and previous.rolling
        if config.rolling and not was_rolling:
            self._start_rolling(config)
        elif was_rolling and not config.rolling:
            self._stop_rolling()
        if config.handlebar_held:
            st[kn.S_OMEGA_H] = 0.0  # the clamp stops the bar where it is
        p[kn.P_DT], p[kn.P_SUBSTEPS], p[kn.P_ROLLING_BIKE] = config.dt_s, config.substeps, float(config.rolling)
        scale, stiction = config.dry_friction_scale, config.stiction_ratio
        motor = self._motor
        fh, fm = bar.coulomb_nm * scale, motor.coulomb_nm * scale
        p[kn.P_K] = self._k
        p[kn.P_JH], p[kn.P_CH], p[kn.P_FH], p[kn.P_FH_STATIC] = bar.inertia_kgm2, bar.viscous_nms_per_rad, fh, fh * stiction
        p[kn.P_JM], p[kn.P_CM], p[kn.P_FM], p[kn.P_FM_STATIC] = motor.inertia_kgm2, motor.viscous_nms_per_rad, fm, fm * stiction
        p[kn.P_HELD] = float(config.handlebar_held)
        ground = config.ground
        kt = ground.tyre_torsional_stiffness_nm_per_rad
        max_twist = ground.scrub_limit_nm(config.mass_kg) / kt
        p[kn.P_KT], p[kn.P_MAX_TWIST] = kt, max_twist
        st[kn.S_TWIST] = min(max(st[kn.S_TWIST], -max_twist), max_twist)  # an over-twisted patch slips back to the limit
        p[kn.P_LEAN_PER_SIN] = ground.lean_torque_nm(config.mass_kg, math.pi / 2)
        p[kn.P_STATIC_ROLL], p[kn.P_TAU_ROLL] = ground.static_roll_rad, ground.roll_time_constant_s
        p[kn.P_MOTOR_MAX] = config.motor_max_torque_nm
        sensors = config.sensors
        p[kn.P_PER_COUNT] = TWO_PI / sensors.encoder_counts_per_rev
        p[kn.P_NOISE], p[kn.P_OFFSET] = sensors.torque_noise_nm, sensors.torque_offset_nm
        p[kn.P_DELAY] = sensors.transport_delay_samples
        p[kn.P_SEED_LO], p[kn.P_SEED_HI] = kn.seed_words(sensors.seed)
        p[kn.P_TORQUE_SENSOR] = float(config.torque_sensor)
        self._pack_toddler(config.toddler)
        p[kn.P_SPEED_SET], p[kn.P_FALLEN_ROLL] = ground.speed_m_s, FALLEN_ROLL_RAD
        if rolling_params is not None:
            p[kn.P_ROLLING:] = rolling_params
        new_ride = previous is None or (previous.rider_profile, previous.rider_params) != (config.rider_profile, config.rider_params)
        self._rider = rider
        self._rider_array, self._table = self._pack_rider(rider, preview, new_ride), rider.table
        self._config = config

    def _start_rolling(self, config: SimConfig) -> None:
        """The rig's handlebar, motor and lean become the rolling bike's, at the set speed."""
        st = self._state
        bike = st[kn.S_ROLLING:kn.S_ROLLING + rolling.STATE_SIZE]
        bike[:] = 0.0
        bike[rolling.ROLL], bike[rolling.ROLL_RATE] = st[kn.S_ROLL], st[kn.S_ROLL_RATE]
        bike[rolling.STEER], bike[rolling.STEER_RATE] = st[kn.S_THETA_H], st[kn.S_OMEGA_H]
        bike[rolling.MOTOR], bike[rolling.MOTOR_RATE] = st[kn.S_THETA_M], st[kn.S_OMEGA_M]
        bike[rolling.SPEED] = config.ground.speed_m_s

    def _stop_rolling(self) -> None:
        """The rolling bike's handlebar, motor and lean become the rig's (the patch untwisted)."""
        st = self._state
        bike = st[kn.S_ROLLING:kn.S_ROLLING + rolling.STATE_SIZE]
        st[kn.S_ROLL], st[kn.S_ROLL_RATE] = bike[rolling.ROLL], bike[rolling.ROLL_RATE]
        st[kn.S_THETA_H], st[kn.S_OMEGA_H] = bike[rolling.STEER], bike[rolling.STEER_RATE]
        st[kn.S_THETA_M], st[kn.S_OMEGA_M] = bike[rolling.MOTOR], bike[rolling.MOTOR_RATE]
        st[kn.S_TWIST] = 0.0

    def _pack_toddler(self, grab: ToddlerGrab) -> None:
        p = self._params
        p[kn.P_TODDLER] = kn.TODDLER_NONE if not grab.active else (kn.TODDLER_SHAKE if grab.grab_shake_hz else kn.TODDLER_SHOVE)
        p[kn.P_TODDLER_AMPLITUDE], p[kn.P_TODDLER_START] = grab.grab_torque_nm, grab.grab_start_s
        p[kn.P_TODDLER_END] = grab.grab_start_s + grab.grab_duration_s
        p[kn.P_TODDLER_WINDOW_RATE] = TWO_PI / grab.grab_duration_s
        p[kn.P_TODDLER_SHAKE_RATE] = TWO_PI * grab.grab_shake_hz

    def _pack_rider(self, rider: Rider, preview: np.ndarray | None, new_ride: bool) -> np.ndarray:
        """The rider array the kernels take; the slalom rider's with its preview gains for this bike,
        its course starting where the bike is (a new ride also starts the rider's own state afresh)."""
        if preview is None:
            return rider.array
        st = self._state
        if new_ride:
            st[kn.S_PREVIEW:kn.S_PREVIEW + 4] = 0.0
            x0, y0 = st[kn.S_ROLLING + rolling.X], st[kn.S_ROLLING + rolling.Y]
        else:
            x0, y0 = self._rider_array[kn.SLALOM_X0], self._rider_array[kn.SLALOM_Y0]
        return np.concatenate([rider.array, [x0, y0], preview])

    def configure(self, **knobs: Any) -> SimConfig:
        """Change the simulation between ticks; returns the new config.

        Raises ValueError (with the knob and the allowed range) and changes nothing when any
        knob is bad. The state (angles, rates, tyre twist) is kept: a mass change is a
        parameter jump, as if the toddler climbed in. `sample_hz` cannot change.
        """
        with self._lock:
            new = apply_knobs(self._config, knobs)
            if new.sample_hz != self._config.sample_hz:
                raise ValueError("sample_hz cannot change while the bike runs")
            self._apply(new, previous=self._config)
            return new

    @property
    def sim_config(self) -> SimConfig:
        return self._config

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(state, parameters, rider, table) as `hwio.kernels.sim_read`/`sim_write` take them (for a
        compiled loop: `hwio.batch`). `configure` may replace the rider array and the table."""
        return self._state, self._params, self._rider_array, self._table

    # --- the seam ------------------------------------------------------------------------

    @property
    def counters(self) -> BackendCounters:
        st, extra = self._state, self._counters.extra
        extra["ticks"] = int(st[kn.S_TICK])
        extra["writes"] = int(st[kn.S_WRITES])
        extra["nonfinite_commands"] = int(st[kn.S_NONFINITE_COMMANDS])
        return self._counters

    def read(self) -> SensorSample:
        """The sample at t_k; every call after the first first advances one period."""
        with self._lock:
            return self._sample(kn.sim_read(self._state, self._params, self._rider_array, self._table))

    def write(self, motor_torque_nm: float) -> None:
        """Hold T_M (N·m) over the coming period; a non-finite command is taken as zero."""
        with self._lock:
            kn.sim_write(self._state, self._params, float(motor_torque_nm))

    def close(self) -> None:
        self._state[kn.S_MOTOR_CMD] = 0.0

    def last_sample(self) -> SensorSample:
        """The sample the last `read()` returned (rebuilt from the state; nothing advances)."""
        return self._sample(kn.sample_values(self._state, self._params))

    def _sample(self, values: tuple[float, ...]) -> SensorSample:
        t_s, theta_h, theta_m, torque, roll, roll_rate, speed, age, health_code = values
        health, detail = Health.OK, ""
        if health_code == kn.HEALTH_NOT_FINITE:
            health, detail = Health.IMPLAUSIBLE, "simulation state is not finite"
        elif health_code == kn.HEALTH_FALLEN:
            health, detail = Health.IMPLAUSIBLE, f"the bike fell over (roll beyond {math.degrees(FALLEN_ROLL_RAD):.0f}°)"
        rider_torque: float | None = torque
        if self._params[kn.P_TORQUE_SENSOR] == 0.0:
            # a flag, not a fault (not in UNUSABLE): the loop runs on, with 0 N·m for the absent reading
            rider_torque, health = None, health | Health.NO_TORQUE_SENSOR
        return SensorSample(t_s=t_s, theta_h_rad=theta_h, theta_m_rad=theta_m, rider_torque_nm=rider_torque,
                            roll_rad=roll,  # the bike's lean (exact: an ideal IMU)
                            roll_rate_rad_s=roll_rate, speed_m_s=speed,  # ideal wheel-speed sensor: 0 at standstill
                            age_s=age, health=health, detail=detail)

    # --- truth ---------------------------------------------------------------------------

    def _roll(self) -> tuple[float, float]:
        roll, roll_rate = kn.roll_now(self._state, self._params)
        return float(roll), float(roll_rate)

    def _rig(self) -> tuple[float, float, float, float]:
        """(θ_H, ω_H, θ_M, ω_M) of whichever model runs."""
        st = self._state
        if self._config.rolling:
            b = kn.S_ROLLING
            return (float(st[b + rolling.STEER]), float(st[b + rolling.STEER_RATE]), float(st[b + rolling.MOTOR]),
                    float(st[b + rolling.MOTOR_RATE]))
        return float(st[kn.S_THETA_H]), float(st[kn.S_OMEGA_H]), float(st[kn.S_THETA_M]), float(st[kn.S_OMEGA_M])

    @property
    def truth(self) -> SimTruth:
        st, p = self._state, self._params
        t_s = float(st[kn.S_T])
        theta_h, omega_h, theta_m, omega_m = self._rig()
        roll, roll_rate = self._roll()
        rolling_bike = self._config.rolling
        twist = 0.0 if rolling_bike else float(st[kn.S_TWIST])
        ground = 0.0 if rolling_bike else p[kn.P_KT] * twist - p[kn.P_LEAN_PER_SIN] * math.sin(roll)
        return SimTruth(
            t_s=t_s,
            theta_h_rad=theta_h,
            omega_h_rad_s=omega_h,
            theta_m_rad=theta_m,
            omega_m_rad_s=omega_m,
            rider_torque_nm=float(kn.rider_torque_now(st, p, self._rider_array, self._table)),
            ground_torque_nm=float(ground),
            motor_torque_nm=float(st[kn.S_MOTOR_CMD]),
            theta_ref_rad=self._rider.aim_rad(t_s),
            tyre_twist_rad=twist,
            roll_rad=roll,
            roll_rate_rad_s=roll_rate,
        )

    @property
    def position(self) -> tuple[float, float, float]:
        """The rolling bike's rear contact point x, y (m) and heading ψ (rad); zeros at standstill."""
        b = kn.S_ROLLING
        if not self._config.rolling:
            return 0.0, 0.0, 0.0
        return float(self._state[b + rolling.X]), float(self._state[b + rolling.Y]), float(self._state[b + rolling.HEADING])

    def true_parameters(self) -> dict[str, float]:
        """The simulated bike's physical parameters at its current mass and spring (sim only: what
        an identification should find), keyed as `controller.identification` reports them.

        k (N·m/rad); J (kg·m²), C (N·m·s/rad) and the Coulomb (sliding) friction f (N·m, with
        `dry_friction_scale` applied) of the handlebar with its load (H) and of the motor side (M).
        """
        with self._lock:
            bar, motor, scale = self._bar, self._motor, self._config.dry_friction_scale
            return {
                "k_nm_per_rad": self._k,
                "J_H_kgm2": bar.inertia_kgm2,
                "C_H_nms_per_rad": bar.viscous_nms_per_rad,
                "f_H_nm": bar.coulomb_nm * scale,
                "J_M_kgm2": motor.inertia_kgm2,
                "C_M_nms_per_rad": motor.viscous_nms_per_rad,
                "f_M_nm": motor.coulomb_nm * scale,
            }

    def set_state(
        self, theta_h_rad: float = 0.0, omega_h_rad_s: float = 0.0, theta_m_rad: float = 0.0, omega_m_rad_s: float = 0.0
    ) -> None:
        """Place the rig in a state (for tests: a released handlebar, a plucked motor)."""
        with self._lock:
            st = self._state
            if self._config.rolling:
                b = kn.S_ROLLING
                st[b + rolling.STEER], st[b + rolling.STEER_RATE] = theta_h_rad, omega_h_rad_s
                st[b + rolling.MOTOR], st[b + rolling.MOTOR_RATE] = theta_m_rad, omega_m_rad_s
            else:
                st[kn.S_THETA_H], st[kn.S_OMEGA_H] = theta_h_rad, omega_h_rad_s
                st[kn.S_THETA_M], st[kn.S_OMEGA_M] = theta_m_rad, omega_m_rad_s

    def rest(self) -> None:
        """Put the bike at rest where it stands, as a fresh bike starts: the handlebar and the motor
        at 0 rad and still, the tyre patch untwisted, the lean at the rig's static lean (the rolling
        bike upright, still, heading 0, at its configured speed, where it is on the ground), no motor
        torque, no measurement held back by the transport delay; the slalom rider starts afresh (its
        preview state cleared, its course from where the bike is). Time, the configuration and the
        rider's profile (a function of time) are kept: a rider whose aim moves moves the bar again."""
        with self._lock:
            st, config = self._state, self._config
            st[kn.S_THETA_H] = st[kn.S_OMEGA_H] = st[kn.S_THETA_M] = st[kn.S_OMEGA_M] = st[kn.S_TWIST] = 0.0
            st[kn.S_ROLL], st[kn.S_ROLL_RATE] = config.ground.static_roll_rad, 0.0
            st[kn.S_MOTOR_CMD] = st[kn.S_PREV_VALID] = st[kn.S_RIDER_HELD] = 0.0
            bike = st[kn.S_ROLLING:kn.S_ROLLING + rolling.STATE_SIZE]
            x, y = bike[rolling.X], bike[rolling.Y]
            bike[:] = 0.0
            if config.rolling:
                bike[rolling.X], bike[rolling.Y], bike[rolling.SPEED] = x, y, config.ground.speed_m_s
            st[kn.S_PREVIEW:kn.S_PREVIEW + 4] = 0.0
            if self._rider.slalom is not None:
                self._rider_array[kn.SLALOM_X0], self._rider_array[kn.SLALOM_Y0] = x, y
