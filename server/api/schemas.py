"""Request and response bodies of the REST API (pydantic models; they are the OpenAPI schema).

Requests are strict (no string → number coercion), reject NaN/inf and unknown fields
(extra="forbid"), so every bad input is a 422 and leaves the state unchanged.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from controller.limiter import SAFE_RAMP_MAX_S, TORQUE_LIMIT_CEILING_NM
from controller.assist import (
    BicycleLawState,
    BICYCLE_DAMPING_RANGE_NMS_PER_RAD,
    BICYCLE_GAIN_RANGE,
    BICYCLE_LOW_HZ_RANGE,
    FRICTION_COMPENSATION_RANGE_NM,
    HANDOVER_HYSTERESIS_RANGE_M_S,
    HANDOVER_SPEED_RANGE_M_S,
    HANDOVER_TIME_RANGE_S,
    LOAD_SHARE_RANGE,
    SEAT_LOAD_RANGE_KG,
    FRICTION_VELOCITY_RANGE_RAD_S,
    INJECTED_DAMPING_RANGE_NMS_PER_RAD,
    TARGET_DAMPING_RANGE_NMS_PER_RAD,
    TARGET_INERTIA_RANGE_KGM2,
    VELOCITY_FILTER_RANGE_HZ,
)
from controller.conditions import TUNING_FIELDS
from controller.parameter_sets import NAME_PATTERN
from controller.qfilter import OMEGA_C_HZ_MAX, OMEGA_C_HZ_MIN, Q_DAMPING
from server.api.names import ModeName, QVariantName, SpringName, SpringOrCustom, StandstillModeName
from server.api.sim_schemas import RiderParamsIn, RiderProfileName, check_profile, knob_fields, knobs_dict, profile_rule
from server.loop.status import MissedPeriods




class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class ConfigOut(BaseModel):
    """The running controller and limiter configuration."""

    omega_c_hz: float = Field(description="Q-filter cut-off, Hz.")
    spring: SpringOrCustom = Field(description="Spring set the controller's model assumes.")
    assist_mode: ModeName = Field(description="Assist law.")
    proportional_gain: float = Field(description="K_p of the proportional laws (N·m assist per N·m rider).")
    torque_limit_nm: float = Field(description="|T_M| limit, N·m.")
    torque_slew_nm_per_s: float = Field(description="T_M slew-rate limit, N·m/s.")
    safe_ramp_s: float = Field(description="In the safe state T_M reaches 0 within this time, s.")
    sample_hz: float = Field(description="Controller rate, Hz (fixed while running).")
    q_variant: QVariantName = Field(description="Q(s) damping pair: Butterworth or the paper's printed value.")
    discretization: str = Field(description="Discretisation of the angle-fed blocks.")
    spring_stiffness_nm_per_rad: float = Field(description="k of the model, N·m/rad.")
    parameter_set: str | None = Field(description="The parameter set the controller's model is: the set last switched to "
                                      "while the model keeps its values, else the built-in set it equals (after "
                                      '"spring": "A" on table_I: table_I_spring_A), else null (e.g. a spring change on an identified set).')
    plant: dict[str, float] = Field(description="The controller's model: k, J_H, C_H, f_H, J_M, C_M, f_M by parameter name "
                                    "(units as GET /api/parameter-sets).")
    target_inertia_kgm2: float = Field(description="J_T, inertia of the handlebar the DOB renders (the felt bar), kg·m².")
    target_damping_nms_per_rad: float = Field(description="C_T, damping of that handlebar, N·m·s/rad.")
    q_lead: float = Field(description="Numerator zero of Q (0: the paper's Q).")
    injected_damping_nms_per_rad: float = Field(description="Damping added after the DOB, N·m·s/rad.")
    velocity_filter_hz: float = Field(description="Corner of the handlebar-velocity estimate, Hz.")
    friction_compensation_nm: float = Field(description="Amplitude of the friction compensation, N·m (0: off).")
    friction_velocity_rad_s: float = Field(description="Handlebar speed at half the friction compensation, rad/s.")
    standstill_mode: StandstillModeName = Field(description='With assist_mode "bicycle": the law below the hand-over speed.')  # type: ignore[valid-type]
    estimate_load: bool = Field(description="The bicycle law estimates the seat's load online (else seat_load_kg).")
    bicycle_gain: float = Field(description="K_b of the bicycle law: N·m of assist per N·m of estimated rider torque.")
    load_share: float = Field(description="c_L of the bicycle law: the share of the load's steering stiffness and damping returned.")
    seat_load_kg: float = Field(description="The front seat's load, kg (the bicycle law's model when it does not estimate it).")
    handover_speed_m_s: float = Field(description="v_on: above it the bicycle law takes over, m/s.")
    handover_hysteresis_m_s: float = Field(description="v_on − v_off: below v_off the standstill law takes over, m/s.")
    handover_time_s: float = Field(description="How long the blend from one law to the other takes, s.")
    bicycle_damping_nms_per_rad: float = Field(description="B_b: steering damping the bicycle law adds, N·m·s/rad.")
    bicycle_low_gain: float = Field(description="K_lf: the bicycle law's further gain on the estimated rider torque below bicycle_low_hz.")
    bicycle_low_hz: float = Field(description="f_lf: the corner of that first-order low-pass, Hz.")
    stable: bool | None = Field(description="The guard's verdict: stable on the free handlebar and everywhere in the bike's envelope.")
    forced_unstable: bool = Field(description="An unstable configuration was applied with force.")


class TuningFields(_Strict):
    """The law's tuning beyond mode, ω_c and K_p (controller.conditions.TUNING_FIELDS)."""

    target_inertia_kgm2: float = Field(None, ge=TARGET_INERTIA_RANGE_KGM2[0], le=TARGET_INERTIA_RANGE_KGM2[1], allow_inf_nan=False,
                                       description="J_T of the felt handlebar 1/(J_T s² + C_T s), kg·m² (the assist level: the paper's J_R = 0.022 is its full assist; the model's J_H + J_M none).")
    target_damping_nms_per_rad: float = Field(None, ge=TARGET_DAMPING_RANGE_NMS_PER_RAD[0], le=TARGET_DAMPING_RANGE_NMS_PER_RAD[1], allow_inf_nan=False,
                                              description="C_T of the felt handlebar, N·m·s/rad.")
    q_lead: float = Field(None, ge=0.0, le=max(sum(pair) for pair in Q_DAMPING.values()), allow_inf_nan=False, description="Numerator zero β of Q, dimensionless (0: the paper's Q; at most a1 + a2 of the Q variant).")
    injected_damping_nms_per_rad: float = Field(None, ge=INJECTED_DAMPING_RANGE_NMS_PER_RAD[0], le=INJECTED_DAMPING_RANGE_NMS_PER_RAD[1],
                                                allow_inf_nan=False, description="Damping added after the DOB, N·m·s/rad.")
    velocity_filter_hz: float = Field(None, ge=VELOCITY_FILTER_RANGE_HZ[0], le=VELOCITY_FILTER_RANGE_HZ[1], allow_inf_nan=False,
                                      description="Corner of the handlebar-velocity estimate, Hz (below 0.45 × sample_hz).")
    friction_compensation_nm: float = Field(None, ge=FRICTION_COMPENSATION_RANGE_NM[0], le=FRICTION_COMPENSATION_RANGE_NM[1],
                                            allow_inf_nan=False, description="Amplitude f_c of f_c·ω̂/(ω_s + |ω̂|), N·m.")
    friction_velocity_rad_s: float = Field(None, ge=FRICTION_VELOCITY_RANGE_RAD_S[0], le=FRICTION_VELOCITY_RANGE_RAD_S[1],
                                           allow_inf_nan=False, description="ω_s of the friction compensation, rad/s.")
    bicycle_gain: float = Field(None, ge=BICYCLE_GAIN_RANGE[0], le=BICYCLE_GAIN_RANGE[1], allow_inf_nan=False,
                                description="K_b of the bicycle law (N·m of assist per N·m of estimated rider torque).")
    load_share: float = Field(None, ge=LOAD_SHARE_RANGE[0], le=LOAD_SHARE_RANGE[1], allow_inf_nan=False,
                              description="c_L of the bicycle law: the share of the load's steering stiffness and damping returned.")
    seat_load_kg: float = Field(None, ge=SEAT_LOAD_RANGE_KG[0], le=SEAT_LOAD_RANGE_KG[1], allow_inf_nan=False,
                                description="The front seat's load, kg (the bicycle law's model when estimate_load is false).")
    handover_speed_m_s: float = Field(None, ge=HANDOVER_SPEED_RANGE_M_S[0], le=HANDOVER_SPEED_RANGE_M_S[1], allow_inf_nan=False,
                                      description="v_on of the bicycle law's speed schedule, m/s.")
    handover_hysteresis_m_s: float = Field(None, ge=HANDOVER_HYSTERESIS_RANGE_M_S[0], le=HANDOVER_HYSTERESIS_RANGE_M_S[1],
                                           allow_inf_nan=False, description="v_on − v_off, m/s (below v_on).")
    handover_time_s: float = Field(None, ge=HANDOVER_TIME_RANGE_S[0], le=HANDOVER_TIME_RANGE_S[1], allow_inf_nan=False,
                                   description="Duration of the blend between the laws, s.")
    bicycle_damping_nms_per_rad: float = Field(None, ge=BICYCLE_DAMPING_RANGE_NMS_PER_RAD[0], le=BICYCLE_DAMPING_RANGE_NMS_PER_RAD[1],
                                               allow_inf_nan=False, description="B_b: steering damping the bicycle law adds, N·m·s/rad.")
    bicycle_low_gain: float = Field(None, ge=BICYCLE_GAIN_RANGE[0], le=BICYCLE_GAIN_RANGE[1], allow_inf_nan=False,
                                    description="K_lf: further gain on the estimated rider torque below bicycle_low_hz.")
    bicycle_low_hz: float = Field(None, ge=BICYCLE_LOW_HZ_RANGE[0], le=BICYCLE_LOW_HZ_RANGE[1], allow_inf_nan=False,
                                  description="f_lf: corner of the first-order low-pass of K_lf, Hz.")

    def values(self) -> dict[str, float]:
        """The fields actually sent."""
        return {k: getattr(self, k) for k in self.model_fields_set if k in TUNING_FIELDS}


class ConfigPatch(TuningFields):
    """Any subset of the configuration; `force` applies a change the stability guard refuses."""

    omega_c_hz: float = Field(None, ge=OMEGA_C_HZ_MIN, le=OMEGA_C_HZ_MAX, allow_inf_nan=False, description="Hz.")
    spring: SpringName = Field(None, description="Spring set of the model (with parameter_set: replaces that set's k).")
    parameter_set: str = Field(None, pattern=NAME_PATTERN.pattern,
                               description="Switch the controller's model to this parameter set (GET /api/parameter-sets); "
                               "the target handlebar stays. Applied before any other field of the change.")
    assist_mode: ModeName = Field(None, description="Assist law.")
    standstill_mode: StandstillModeName = Field(None, description='With assist_mode "bicycle": the law below the hand-over speed.')  # type: ignore[valid-type]
    estimate_load: bool = Field(None, description="The bicycle law estimates the seat's load online.")
    proportional_gain: float = Field(None, ge=0.0, le=20.0, allow_inf_nan=False, description="Dimensionless.")
    q_variant: QVariantName = Field(None, description="Q(s) damping pair.")
    torque_limit_nm: float = Field(None, gt=0.0, le=TORQUE_LIMIT_CEILING_NM, allow_inf_nan=False, description="N·m.")
    torque_slew_nm_per_s: float = Field(None, gt=0.0, le=1e5, allow_inf_nan=False, description="N·m/s.")
    safe_ramp_s: float = Field(None, gt=0.0, le=SAFE_RAMP_MAX_S, allow_inf_nan=False, description="s.")
    sample_hz: float = Field(None, allow_inf_nan=False, description="Must equal the running rate (fixed while running).")
    force: bool = Field(False, description="Apply even if the discrete closed loop would be unstable (recorded as an event).")

    def changes(self) -> dict[str, Any]:
        """The fields actually sent, without `force`."""
        return {k: getattr(self, k) for k in self.model_fields_set if k != "force"}


class SimPatchBase(BaseModel):
    """Simulated-bike knobs, forwarded to SimBike.configure() at a tick boundary.

    Every knob SimBike takes is typed here with its range (server/api/sim_schemas.py): the flat
    names (torque_noise_nm, speed_m_s, …) or the groups (ground={...}, sensors, rider, toddler);
    rider_params are the parameters of `rider_profile` (without it: of the profile in force).
    """

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=profile_rule(None))

    rider_profile: RiderProfileName = Field(None, description="Simulated rider profile: an aim (hold, alternating_30deg, sine, "
                                            "chirp, step, recorded), an open-loop torque (torque_sine, torque_chirp), or slalom "
                                            "(the rider of the rolling bike: needs speed_m_s > 0).")
    rider_params: RiderParamsIn = Field(None, description="Keyword parameters of the rider profile (without rider_profile: "
                                        "of the profile in force; a new profile without them: its defaults).")

    @model_validator(mode="after")
    def _params_of_profile(self) -> SimPatchBase:
        check_profile(self.rider_profile, self.rider_params)
        return self

    def changes(self) -> dict[str, Any]:
        return knobs_dict(self)


SimPatch = create_model("SimPatch", __base__=SimPatchBase, **knob_fields())
"""PATCH /api/sim's body: SimPatchBase with every knob as a typed field (built from sim_schemas' table)."""


class SimOut(BaseModel):
    """The simulated bike's configuration (SimBike.sim_config); extra keys as the backend reports them."""

    model_config = ConfigDict(extra="allow")

    mass_kg: float | None = Field(None, description="Front-seat mass, kg.")
    spring: str | None = Field(None, description="Spring set fitted to the simulated bike.")
    rider_profile: str | None = Field(None, description="Simulated rider profile.")
    rider_params: dict[str, Any] | None = Field(None, description="Parameters of the rider profile.")
    spring_stiffness_nm_per_rad: float | None = Field(None, description="A custom spring's k, N·m/rad (null: the `spring` set's).")
    torque_sensor: bool | None = Field(None, description="The simulated bike has a rider-torque sensor.")
    truth: dict[str, float] | None = Field(None, description="The simulated bike's true parameters at its current mass and "
                                           "spring (k_nm_per_rad, J_H_kgm2, C_H_nms_per_rad, f_H_nm, J_M_kgm2, C_M_nms_per_rad, "
                                           "f_M_nm: what an identification should find; sim only).")


class StateOut(BaseModel):
    """The newest loop sample (null where the backend has no such sensor or before the first tick)."""

    t_s: float | None = Field(description="Backend time of the sample, s (simulated time for sim).")
    theta_h_rad: float | None = Field(description="Handlebar angle θ_H, rad.")
    theta_m_rad: float | None = Field(description="Motor-side angle θ_M, rad.")
    rider_torque_nm: float | None = Field(description="Torque-sensor rider torque T_H, N·m.")
    rider_torque_est_nm: float | None = Field(description="Estimated rider torque T̂_H, N·m.")
    assist_cmd_nm: float | None = Field(None, description="The law's demand before the limiter, N·m.")
    assist_torque_nm: float | None = Field(description="Motor torque T_M applied (after the limiter), N·m.")
    roll_rad: float | None = Field(description="Bike roll angle, rad.")
    roll_rate_rad_s: float | None = Field(description="Roll rate, rad/s.")
    speed_m_s: float | None = Field(description="Forward speed from the wheel-speed sensor, m/s (the simulated bike: "
                                    "its speed, 0 at standstill).")
    safe_state: bool = Field(description="The loop is in the safe state (torque ramped to 0).")
    tick: int = Field(0, description="Ticks since start.")


class SafetyOut(BaseModel):
    """Safe-state machine."""

    safe_state: bool = Field(description="Latched in the safe state.")
    cause: str | None = Field(description="First cause of the current latch (controller.loop.SafeCause: stale, implausible, hw_fault, bus_error, backend_error, watchdog, nonfinite, estop, heartbeat, supervisor, startup, shutdown).")
    detail: str = Field(description="Human-readable detail of the cause.")
    since: float | None = Field(description="Wall-clock time of entry, s since the epoch.")
    entries: dict[str, int] = Field(description="Entries per cause since start.")
    applied_at_tick: int | None = Field(None, description="E-stop only: the loop tick that took it (its command is the safe state's).")
    applied_mono_s: float | None = Field(None, description="E-stop only: when that tick had written its command to the drive, on the machine's monotonic clock, s (time.monotonic()); the answer is sent after it.")
    sent_mono_s: float | None = Field(None, description="E-stop only: when the server sent it to the loop process, on the same clock, s.")


class SimRestOut(BaseModel):
    """The safe state after POST /api/sim/rest: latched (cause estop, unless an earlier cause of this latch comes first)."""

    safe_state: bool = Field(description="Latched in the safe state (true: only POST /api/reset leaves it).")
    cause: str | None = Field(description="First cause of the current latch: estop, with the detail below, unless the loop was latched already.")
    detail: str = Field(description='Human-readable detail of the cause ("the simulated bike put at rest by POST /api/sim/rest").')
    since: float | None = Field(description="Wall-clock time of entry, s since the epoch.")
    entries: dict[str, int] = Field(description="Entries per cause since start.")
    applied_at_tick: int = Field(description="The loop tick it took effect at: applied just before it, so that tick's "
                                 "telemetry row is the first of the bike at rest.")


class EventOut(BaseModel):
    t: float = Field(description="Wall-clock time, s since the epoch.")
    kind: str = Field(description="safe_state_entered, safe_state_cause, safe_state_reset, sensor_gap, config_changed, config_forced, sim_changed, sim_rest, loop_started, loop_died, loop_restarted, estop_port_started, estop_port_died, guard_worker_died, write (an accepted write: the audit), …")
    cause: str
    detail: str
    sample_t_s: float | None = Field(None, description="Backend time of the sample, s.")


class HeartbeatOut(BaseModel):
    required: bool
    timeout_s: float | None = Field(description="s.")
    age_s: float = Field(description="Time since the last heartbeat, s.")


class EstopPortOut(BaseModel):
    """The e-stop port: POST /api/estop served by a process of its own beside the loop (not through this server)."""

    url: str = Field(description="Where to POST an e-stop (same rules as this server: Host, Origin, token).")
    port: int
    pid: int | None = Field(description="The port process of the current loop process.")
    alive: bool
    restarts: int = Field(0, description="Port processes started to replace one that died while its loop process ran "
                          "(same port and URL: the server keeps the listening socket).")
    last_exit: dict[str, Any] | None = Field(None, description="How the last port process that died ended: exit_code, "
                                             "how (e.g. \"killed by signal SIGKILL\"), pid, t (s since the epoch).")


class LoopProcessOut(BaseModel):
    """The loop process."""

    model_config = ConfigDict(extra="allow")

    pid: int | None = Field(description="Its process id.")
    alive: bool = Field(description="It runs (in the safe state too).")
    restarts: int = Field(description="New loop processes started by POST /api/reset after one ended.")
    rt_priority: int | None = Field(description="SCHED_FIFO priority in force (None: normal scheduling, or refused by the OS).")
    cpu: int | None = Field(description="The CPU it is pinned to (None: any).")
    estop_port: EstopPortOut | None = Field(None, description="The e-stop port beside this loop process (None: e-stops through this server only).")


class StatusOut(BaseModel):
    """Loop, safety and backend status."""

    model_config = ConfigDict(extra="allow")

    backend: str
    running: bool
    free_run: bool
    sample_hz: float = Field(description="Hz.")
    uptime_s: float = Field(description="s.")
    ticks: int
    since_last_tick_s: float | None = Field(description="s.")
    overruns: int = Field(description="Cycles skipped since start.")
    timing: dict[str, Any] = Field(description="Loop timing (s): period, lateness, compute time and sensor→command latency mean/p50/p99/p99.9/max, since start and over the last 10 s; overrun counts.")
    safety: SafetyOut
    fault_counts: dict[str, int] = Field(description="Safe-state entries per cause since start.")
    nonfinite_resets: int
    saturated_ticks: int = Field(description="Ticks where the limiter changed the law's command.")
    sim_missed_periods: MissedPeriods | None = Field(None, description="Simulated bike: periods the loop missed (overruns) and caught up, its ticks run late back to back (caught_up), and those of stalls beyond 4 periods (SensorGapPolicy.hold_s) that were skipped, lost to the bike's time (dropped).")
    bicycle_law: BicycleLawState | None = Field(None, description='With assist_mode "bicycle": blend (0 the standstill law … '
                                               "1 the bicycle law), load_kg (the seat's load it uses: estimated or "
                                               "configured), speed_m_s, observing (its observer has the inputs it needs); "
                                               "null with another law.")
    backend_counters: dict[str, Any]
    last_unusable_detail: str
    heartbeat: HeartbeatOut
    loop_error: str | None
    loop: LoopProcessOut
    loop_config: dict[str, Any] | None = Field(None, description="The configuration the loop process itself reports running (controller and limiter), to compare with GET /api/config.")
    sensor_gaps: dict[str, Any] | None = Field(None, description="Sensor gaps since start: episodes (gaps), of which ramped, latched; stale ticks; the longest, s.")
    events: list[EventOut] = Field(description="Recent events, oldest first.")


class EstopIn(_Strict):
    cause: str = Field("operator", max_length=200, description="Why (recorded in the event).")


class BodeOut(BaseModel):
    mag_db: list[float | None] = Field(description="Magnitude, dB (null where undefined).")
    phase_deg: list[float | None] = Field(description="Unwrapped phase, degrees.")


class FrequencyResponseOut(BaseModel):
    """θ_H/T_H responses: the paper's G_R, the felt target G_T, with mass G_H, the closed loop, and the discrete loop as run."""

    f_hz: list[float]
    ideal: BodeOut = Field(description="The paper's G_R (Table I's empty handlebar).")
    target: BodeOut = Field(description="G_T = 1/(J_T s² + C_T s), the felt handlebar the configuration asks for.")
    with_mass: BodeOut
    closed_loop: BodeOut = Field(description="Continuous design loop (eq 8 with the target).")
    closed_loop_discrete: BodeOut = Field(description="Loop as run (null at/above Nyquist).")
    target_match: dict[str, Any] = Field(description="Largest gain (dB) and phase (°) error of the loop against G_T over "
                                         "0.05–2 Hz, continuous and discrete, and the felt inertia at 0.5 Hz (kg·m²).")
    omega_c_hz: float
    spring: str
    assist_mode: str
    target_inertia_kgm2: float
    target_damping_nms_per_rad: float


class RobustnessOut(BaseModel):
    """The loop over the bike's envelope (controller.robustness)."""

    model_config = ConfigDict(extra="allow")

    stable_everywhere: bool
    worst_case: dict[str, Any] = Field(description="margin ρ, decay rates (1/s), the envelope point and its pole.")
    free_handlebar: dict[str, Any]
    grid: list[dict[str, Any]] | None
    envelope: dict[str, Any]
    search: Literal["full", "guard"]
    rolling: dict[str, Any] = Field(description="The law over the rolling envelope (controller.rolling_robustness: speed, load, "
                                    "arms, the load estimate's error, delay): stable_everywhere, the worst point and its margin "
                                    "(1/s, ≤ 0 passes), the grid. Part of the guard's verdict for the bicycle law; reported for the others.")


class PoleOut(BaseModel):
    pole: list[float] = Field(description="[re, im] in the z-plane (discrete) or rad/s (continuous).")
    abs: float
    freq_hz: float = Field(description="Frequency of the pole as a mode, Hz.")
    damping: float = Field(description="Damping ratio ζ of the pole as a mode.")
    stability_margin: float
    plane: Literal["s", "z"]


class PoleReportOut(BaseModel):
    model_config = ConfigDict(extra="allow")

    poles: list[list[float]] = Field(description="Every closed-loop pole, [re, im].")
    stable: bool
    least_stable: PoleOut
    stability_margin: float
    rigid_body_poles: int
    sample_hz: float | None = None
    max_abs: float | None = None


class StabilityOut(BaseModel):
    continuous: PoleReportOut
    discrete: PoleReportOut
    against_contact: PoleReportOut = Field(
        description="The discrete loop with a spring–damper on the handlebar (rider's arms plus a stuck tyre patch, "
        "contact_stiffness_nm_per_rad / contact_damping_nms_per_rad): informative, not part of the guard."
    )
    contact_stiffness_nm_per_rad: float
    contact_damping_nms_per_rad: float
    omega_c_hz: float
    spring: str
    assist_mode: str


class RefusedOut(BaseModel):
    """A 409/422/404/503 from a refused change."""

    detail: Any


class HealthOut(BaseModel):
    ok: bool
    running: bool
    safe_state: bool
