"""Request and response bodies of /api/experiments and /api/captures (pydantic; the OpenAPI schema).

Strict like server/schemas.py: unknown fields, strings for numbers and NaN/inf are 422s.
`ExperimentIn.specs()` turns a request into `controller.conditions.ConditionSpec`s.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from controller.conditions import ChirpExcitation, ConditionSpec, custom_condition, named_condition
from controller.qfilter import OMEGA_C_HZ_MAX, OMEGA_C_HZ_MIN
from server.api.names import ModeName, SpringName
from server.api.schemas import TuningFields
from server.api.sim_schemas import (
    ConditionNumber,
    RiderParamsIn,
    RiderProfileName,
    SeedIn,
    SimKnobsIn,
    check_profile,
    knobs_dict,
    profile_rule,
)

ConditionName = Literal["1", "2", "3", "slalom", "frf", "frf_assist"] | ConditionNumber
"""A named condition; the paper's three also as numbers (a script's `{"condition": 1}`; not true or 1.0)."""
ASSIST_OFF: tuple[Any, ...] = ("1", "2", 1, 2)
"""The named conditions that are 'assist off' by definition: no law fields (alone)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class ChirpIn(_Strict):
    """The rider-torque chirp of an "frf" condition (logarithmic, repeated every period_s): f0_hz below
    f1_hz, and its top amplitude amplitude_nm·(f1_hz/f0_hz)^amplitude_exponent at most 20 N·m."""

    amplitude_nm: float = Field(0.1, gt=0.0, le=5.0, allow_inf_nan=False, description="Peak torque, N·m.")
    f0_hz: float = Field(0.3, gt=0.0, le=100.0, allow_inf_nan=False, description="Start frequency, Hz.")
    f1_hz: float = Field(4.0, gt=0.0, le=100.0, allow_inf_nan=False, description="End frequency, Hz.")
    period_s: float = Field(10.0, ge=1.0, le=600.0, allow_inf_nan=False, description="One sweep, s.")
    ramp_s: float = Field(1.0, ge=0.0, le=60.0, allow_inf_nan=False, description="Fade-in, s.")
    amplitude_exponent: float = Field(1.0, ge=0.0, le=2.0, allow_inf_nan=False, description="Amplitude grows as (f/f0)^p over the sweep.")

    @model_validator(mode="after")
    def _rules(self) -> ChirpIn:
        """What ChirpExcitation checks beyond the ranges: f0 < f1, the top amplitude at most 20 N·m."""
        if not self.f0_hz < self.f1_hz:
            raise ValueError("excitation.f0_hz must be below f1_hz")
        if self.amplitude_nm * (self.f1_hz / self.f0_hz) ** self.amplitude_exponent > 20.0:
            raise ValueError("the chirp's top amplitude amplitude_nm·(f1_hz/f0_hz)^amplitude_exponent exceeds 20 N·m")
        return self


class CustomConditionIn(_Strict):
    """A user-defined condition. On the CAN bike mass_kg is a label (the real load is what it is).

    rider_params are the parameters of rider_profile (the calibrated Section VI rider by default);
    settle_s must be below duration_s."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=profile_rule("alternating_30deg"))

    mass_kg: float = Field(ge=0.0, le=40.0, allow_inf_nan=False, description="Front-seat mass, kg.")
    assist_mode: ModeName = Field(description="Assist law.")
    omega_c_hz: float | None = Field(None, ge=OMEGA_C_HZ_MIN, le=OMEGA_C_HZ_MAX, allow_inf_nan=False, description="Q cut-off, Hz (default: current).")
    proportional_gain: float | None = Field(None, ge=0.0, le=20.0, allow_inf_nan=False, description="K_p (default: current).")
    law: TuningFields | None = Field(None, description="Further law fields (J_T, C_T, Q's lead, …; default: current).")
    spring: SpringName | None = Field(None, description="Spring set of model and sim (default: current).")
    rider_profile: RiderProfileName = Field("alternating_30deg", description="Simulated rider (hwio.rider: an aim — hold, alternating_30deg, sine, chirp, step, recorded —, an open-loop torque — torque_sine, torque_chirp —, or slalom, the rider of the rolling bike: needs speed_m_s > 0 in `sim`).")
    rider_params: RiderParamsIn | None = Field(None, description="Parameters of the rider profile (default: the calibrated rider for alternating_30deg, the profile's defaults otherwise).")
    sim: SimKnobsIn | None = Field(None, description="Further SimBike knobs for this condition (ground={...}, dry_friction_scale, …).")
    duration_s: float = Field(12.0, ge=0.1, le=600.0, allow_inf_nan=False, description="Recorded length, s.")
    settle_s: float | None = Field(None, ge=0.0, le=600.0, allow_inf_nan=False, description="Left out of the analysis, s (below duration_s; default min(2, duration/2)).")

    @model_validator(mode="after")
    def _rules(self) -> CustomConditionIn:
        check_profile(self.rider_profile, self.rider_params)
        if self.settle_s is not None and not self.settle_s < self.duration_s:
            raise ValueError(f"settle_s ({self.settle_s}) must be below duration_s ({self.duration_s})")
        return self

    def sim_knobs(self) -> dict[str, Any] | None:
        return knobs_dict(self.sim) if self.sim is not None else None


_LAW_KEYS = ("assist_mode", "omega_c_hz", "proportional_gain", "law", "duration_s", "excitation")
_LAW_FIELDS = ("assist_mode", "omega_c_hz", "proportional_gain", "law")
FRF_NAMES = ("frf", "frf_assist")
FRF_SETTLE_S = 2.0
"""An frf condition without duration_s lasts FRF_SETTLE_S + 3 periods of its chirp (controller.conditions)."""
MAX_DURATION_S = 600.0


def kinds_rule(kinds: tuple[str, ...]) -> Any:
    """`json_schema_extra`: the rules of `ConditionIn._rules` a schema can say — exactly one of `kinds`;
    a custom condition without the top-level law/duration fields; condition 1 or 2 alone without law fields."""

    def extra(schema: dict[str, Any]) -> None:
        null = {"type": "null"}
        variants: list[dict[str, Any]] = []
        for kind in kinds:
            others = {k: null for k in kinds if k != kind}
            if kind == "condition":
                variants.append({"required": ["condition"], "properties": {
                    "condition": {"enum": list(ASSIST_OFF)}, **others, **dict.fromkeys(_LAW_FIELDS, null)}})
                variants.append({"required": ["condition"], "properties": {
                    "condition": {"enum": ["3", "slalom", "frf", "frf_assist", 3]}, **others}})
            elif kind == "custom":
                variants.append({"required": ["custom"], "properties": {"custom": {"type": "object"}, **others,
                                                                        **dict.fromkeys(_LAW_KEYS, null)}})
            else:
                variants.append({"required": [kind], "properties": {kind: {"type": "array"}, **others}})
        schema["anyOf"] = variants

    return extra


class ConditionIn(_Strict):
    """One condition: exactly one of `condition` (named) and `custom`.

    The law fields (assist_mode, omega_c_hz, proportional_gain, law) choose the assist of the assisted
    named conditions ("3", "slalom", "frf", "frf_assist"; default the DOB with the running tuning);
    1 and 2 are 'assist off' by definition (no law fields with them). A custom condition carries its
    own law and duration. An frf condition without duration_s lasts 2 s + 3 × excitation.period_s:
    at most 600 s.
    """

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=kinds_rule(("condition", "custom")))

    condition: ConditionName | None = Field(None, description='A named condition: "1", "2", "3", "slalom", "frf", "frf_assist" (1, 2, 3 also as numbers).')
    custom: CustomConditionIn | None = Field(None, description="A user-defined condition.")
    assist_mode: ModeName | None = Field(None, description="Law of the assisted named conditions (default dob).")
    omega_c_hz: float | None = Field(None, ge=OMEGA_C_HZ_MIN, le=OMEGA_C_HZ_MAX, allow_inf_nan=False, description="Hz (default: current).")
    proportional_gain: float | None = Field(None, ge=0.0, le=20.0, allow_inf_nan=False, description="K_p (default: current).")
    law: TuningFields | None = Field(None, description="Further law fields of the assisted named conditions (J_T, C_T, Q's lead, …; default: current).")
    duration_s: float | None = Field(None, ge=0.1, le=600.0, allow_inf_nan=False, description="Length of each named condition, s (default 12; frf: 2 + 3 sweeps).")
    excitation: ChirpIn | None = Field(None, description='Chirp of an "frf" / "frf_assist" condition.')

    KINDS: ClassVar[tuple[str, ...]] = ("condition", "custom")
    """The fields of which exactly one is given."""

    @model_validator(mode="after")
    def _rules(self) -> ConditionIn:
        given = [k for k in self.KINDS if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of {', '.join(self.KINDS)} (got {given or 'none'})")
        if self.custom is not None and any(getattr(self, k) is not None for k in _LAW_KEYS):
            raise ValueError("a custom condition carries its own law and duration; top-level law/duration fields are for named conditions")
        if self.condition in ASSIST_OFF and any(getattr(self, k) is not None for k in _LAW_FIELDS):
            raise ValueError(f"condition {self.condition} is 'assist off' by definition; the law can be chosen for 3, slalom, frf, frf_assist")
        if self.duration_s is None and any(n in FRF_NAMES for n in self._names()):
            period = self.excitation.period_s if self.excitation is not None else ChirpExcitation().period_s
            if FRF_SETTLE_S + 3.0 * period > MAX_DURATION_S:
                raise ValueError(f"without duration_s an frf condition lasts {FRF_SETTLE_S:g} s + 3 × excitation.period_s = "
                                 f"{FRF_SETTLE_S + 3.0 * period:g} s, more than {MAX_DURATION_S:g} s: give duration_s or a shorter period_s")
        return self

    def _names(self) -> list[str]:
        return [str(self.condition)] if self.condition is not None else []

    def _is_sequence(self) -> bool:
        return False

    def specs(self) -> list[ConditionSpec]:
        """The conditions to run; ValueError (→ 422) for a law override on condition 1/2 etc."""
        if self.custom is not None:
            c = self.custom
            return [custom_condition(mass_kg=c.mass_kg, assist_mode=c.assist_mode, omega_c_hz=c.omega_c_hz,
                                     proportional_gain=c.proportional_gain, spring=c.spring, rider_profile=c.rider_profile,
                                     rider_params=c.rider_params, duration_s=c.duration_s, settle_s=c.settle_s, sim_knobs=c.sim_knobs(),
                                     law=c.law.values() if c.law is not None else None)]
        excitation = ChirpExcitation(**self.excitation.model_dump()) if self.excitation is not None else None
        names = self._names()
        out = []
        for name in names:
            law: dict[str, Any] = {"assist_mode": self.assist_mode, "omega_c_hz": self.omega_c_hz, "proportional_gain": self.proportional_gain,
                   "law": self.law.values() if self.law is not None else None}
            if name in ("1", "2") and self._is_sequence():
                law = {}  # the law fields of a sequence apply to its assisted conditions only (a sequence of one too)
            out.append(named_condition(name, duration_s=self.duration_s, excitation=excitation, **law))
        return out


class ExperimentIn(ConditionIn):
    """Exactly one of `condition`, `sequence`, `custom` (see ConditionIn for the law fields)."""

    sequence: list[ConditionName] | None = Field(None, min_length=1, max_length=10, description='Named conditions run back to back, e.g. ["1","2","3"]; the law fields apply to its assisted ones.')
    realtime: bool = Field(False, description="Sim: false (default) runs each condition as a pure function of its spec in worker processes, "
                           "beside the live demo; true runs it on the live loop in real time (the live view follows). The real bike is always real time.")
    seed: SeedIn = Field(0, description="Sensor-noise seed of the simulated conditions (batch runs).")
    force: bool = Field(False, description="Run a condition whose discrete closed loop is unstable (like PATCH /api/config).")

    KINDS: ClassVar[tuple[str, ...]] = ("condition", "sequence", "custom")
    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=kinds_rule(("condition", "sequence", "custom")))

    @property
    def kind(self) -> str:
        return "custom" if self.custom is not None else ("sequence" if self.sequence is not None else "condition")

    def _names(self) -> list[str]:
        return [str(n) for n in self.sequence] if self.sequence is not None else super()._names()

    def _is_sequence(self) -> bool:
        return self.sequence is not None


class ExperimentOut(BaseModel):
    """A run: status, progress 0…1, the conditions, recording counters, and the summary when done."""

    model_config = ConfigDict(extra="allow")

    id: str
    status: Literal["queued", "running", "analysing", "done", "failed", "cancelled", "interrupted"]
    progress: float | None = Field(None, description="0…1.")
    kind: str | None = None
    conditions: list[dict[str, Any]] = Field(default_factory=list)
    current_condition: str | None = None
    realtime: bool | None = None
    started: str | None = None
    ended: str | None = None
    error: str | None = None
    recording: dict[str, Any] | None = Field(None, description="rows_offered, rows_written, overflow_count (rows dropped by the recorder queue), rows_lost (rows the loop's telemetry ring overwrote before the server read them), events_written, events_dropped, bytes, error; any drop or loss fails the run.")
    summary: dict[str, Any] | None = Field(None, description="conditions (controller.run_analysis.summarize_run + ranges), verdicts, table, recording totals.")
    files: dict[str, bool] = Field(default_factory=dict, description="Which downloads exist.")


class ExperimentBrief(BaseModel):
    model_config = ConfigDict(extra="allow")

    id: str
    status: str
    progress: float | None = None
    kind: str | None = None
    conditions: list[str | None] = Field(default_factory=list)
    started: str | None = None
    ended: str | None = None
    error: str | None = None
    table: list[dict[str, Any]] | None = None


class BodeMeasuredOut(BaseModel):
    mag_db: list[float | None]
    phase_deg: list[float | None]
    coherence: list[float | None]


class BodeModelOut(BaseModel):
    model_config = ConfigDict(extra="allow")

    mag_db: list[float | None]
    phase_deg: list[float | None]


class ExperimentFrfOut(BaseModel):
    """Measured closed-loop θ_H/T_H (H1, Welch) beside the model's discrete loop as run."""

    model_config = ConfigDict(extra="allow")

    f_hz: list[float]
    measured: BodeMeasuredOut
    model: BodeModelOut
    band: dict[str, Any] = Field(description="Frequencies in [f0, f1] with coherence > 0.9 and the largest errors there.")


class CaptureIn(_Strict):
    note: str = Field("user", max_length=60, description="Cause recorded with the capture (file name slug).")
    post_s: float | None = Field(None, ge=0.0, le=5.0, allow_inf_nan=False, description="Seconds after the trigger (default setting capture_post_s).")


class CaptureOut(BaseModel):
    name: str = Field(description="Path below data_dir/captures/ (GET /api/captures/{name} downloads it).")
    bytes: int
    modified: str
    cause: str | None = None


class CaptureTriggerOut(BaseModel):
    accepted: bool
    trigger_t_s: float | None
    post_s: float
    directory: str
