"""The simulated bike's knobs and rider parameters as typed request schemas (pydantic; the OpenAPI schema).

One table (`KNOBS`) of every knob `hwio.sim.apply_knobs` takes — its type and the range its
dataclass checks (`SimConfig`, `GroundParams`, `SensorModel`, `RiderImpedance`, `ToddlerGrab`) —
and one (`RIDER_PARAMS`) of every rider profile's keyword parameters with the ranges of its
factory (`hwio.rider`). From them: the models of PATCH /api/sim, of a condition's `sim` and
`rider_params`, and the value types of a sweep's grid. A knob the table lacks is not accepted
(tests/server/api/test_openapi_contract.py checks the table against hwio.sim, bound by bound).

What a schema cannot say stays a 422 of the validation (the route's cross-field 422): the slalom
rider needs speed_m_s > 0, the clamp (handlebar_held) needs speed_m_s = 0, a profile's parameters
must be that profile's, f0_hz below f1_hz, a recorded profile's file must exist, ….
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, Literal
from collections.abc import Callable, Mapping

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, WithJsonSchema, create_model

from hwio.rider import BALANCE_PROFILES, PROFILES, TORQUE_PROFILES

if TYPE_CHECKING:
    RiderProfileName = str
else:
    RiderProfileName = Literal[tuple(sorted({*PROFILES, *TORQUE_PROFILES, *BALANCE_PROFILES}))]
    """A simulated rider profile (hwio.rider)."""


def _integral(value: Any) -> Any:
    """A float with no fractional part as the integer it is (JSON Schema's "integer" includes 6918.0)."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


def _recorded_file(path: str) -> str:
    """`path` if it is a recorded profile's CSV that reads (ValueError naming why not: no such file, a name
    too long, no permission, not the columns, …): read here, so a bad file is a 422, never a 500."""
    from hwio.rider import recorded_profile

    try:
        recorded_profile(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"recorded profile {path[:200]!r}: {exc}") from None
    return path


def whole(low: int | None = None, high: int | None = None) -> Any:
    """A strict integer type within [low, high] that also takes an integral float (6918.0; not true, not "1")."""
    return Annotated[int, Field(strict=True, ge=low, le=high), BeforeValidator(_integral)]


SeedIn = Annotated[int, Field(strict=True, ge=0, le=2**32 - 1), BeforeValidator(_integral)]
"""A run's sensor-noise seed (an integral float such as 7.0 too: JSON Schema's integer)."""
ConditionNumber = Annotated[int, Field(strict=True, ge=1, le=3), BeforeValidator(_integral)]
"""The paper's conditions 1, 2, 3 by number (2.0 too; not true)."""


@dataclass(frozen=True)
class Knob:
    """A value's type and range: "float" (finite), "int", "bool", "path" (a recorded profile's file), or a tuple of the allowed values."""

    kind: Any
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    description: str = ""
    nullable: bool = False

    def annotation(self) -> Any:
        """The pydantic type of one value (strict: no strings for numbers, no booleans for numbers)."""
        if isinstance(self.kind, tuple):
            return Literal[self.kind]
        if self.kind == "bool":
            return bool
        if self.kind == "path":
            return Annotated[str, Field(min_length=1, max_length=4096), AfterValidator(_recorded_file)]
        bounds: dict[str, Any] = {"gt" if self.low_open else "ge": self.low} if self.low is not None else {}
        if self.high is not None:
            bounds["le"] = self.high
        if self.kind == "int":
            value: Any = whole(self.low, self.high)  # type: ignore[arg-type]
        else:
            value = Annotated[float, Field(strict=True, allow_inf_nan=False, **bounds)]
        return value | None if self.nullable else value

    def field(self, default: Any = None) -> Any:
        """A pydantic field of this knob (default None: not sent)."""
        return (self.annotation(), Field(default, description=self.description or None))


GROUPS: dict[str, dict[str, Knob]] = {
    "ground": {
        "front_normal_force_n": Knob("float", 0.0, 5000.0, description="N_f without the front-seat load, N."),
        "scrub_lever_m": Knob("float", 0.0, 0.1, description="r_scrub = 2/3·μ·a, m."),
        "tyre_torsional_stiffness_nm_per_rad": Knob("float", 1e-3, 1e4, description="k_t, N·m/rad."),
        "speed_m_s": Knob("float", 0.0, 15.0, description="Forward speed, m/s (0: the standstill rig; > 0: the rolling bike)."),
        "trail_m": Knob("float", -0.2, 0.3, description="Mechanical trail, m."),
        "static_roll_rad": Knob("float", -0.5, 0.5, description="Lean the standing bike is held at, rad."),
        "load_on_tyre_fraction": Knob("float", 0.0, 1.0, description="Share of the front-seat weight on the front tyre."),
        "load_lever_m": Knob("float", 0.0, 1.0, description="Front-seat load ahead of the steering axis, m."),
        "roll_time_constant_s": Knob("float", 0.01, 10.0, description="τ of the rider's balancing, s."),
    },
    "sensors": {
        "encoder_counts_per_rev": Knob("int", 16, 1 << 24, description="Encoder resolution, counts per revolution."),
        "torque_noise_nm": Knob("float", 0.0, 5.0, description="Torque-sensor noise σ, N·m."),
        "torque_offset_nm": Knob("float", -5.0, 5.0, description="Torque-sensor zero offset, N·m."),
        "transport_delay_samples": Knob("int", 0, 1, description="0, or 1: every measurement one period late."),
        "seed": Knob("int", 0, 2**64 - 1, description="Seed of the sensor noise."),
    },
    "rider": {
        "stiffness_nm_per_rad": Knob("float", 0.0, 1000.0, description="K of the rider's arms, N·m/rad."),
        "damping_nms_per_rad": Knob("float", 0.0, 100.0, description="B of the rider's arms, N·m·s/rad."),
        "max_torque_nm": Knob("float", 0.0, 200.0, description="|T_H| the rider can give, N·m."),
    },
    "toddler": {
        "grab_torque_nm": Knob("float", -20.0, 20.0, description="Peak torque of the child's grab, N·m (0: none)."),
        "grab_start_s": Knob("float", 0.0, 3600.0, description="When the grab starts, s of simulated time."),
        "grab_duration_s": Knob("float", 0.01, 60.0, description="How long it lasts, s."),
        "grab_shake_hz": Knob("float", 0.0, 20.0, description="0: a shove; else a shake at this frequency, Hz."),
    },
}
"""The nested groups of `SimConfig`, each field by its own (flat) name too."""

TOP: dict[str, Knob] = {
    "mass_kg": Knob("float", 0.0, 40.0, description="Front-seat mass, kg."),
    "spring": Knob(("A", "B"), description="Spring set fitted to the simulated bike."),
    "spring_stiffness_nm_per_rad": Knob("float", 1.0, 1000.0, nullable=True,
                                        description="A custom spring's k, N·m/rad (null: the `spring` set's)."),
    "handlebar_held": Knob("bool", description="The handlebar clamped to the frame (the spring and motor tests; needs speed_m_s = 0)."),
    "torque_sensor": Knob("bool", description="The simulated bike has a rider-torque sensor (false: rider_torque_nm is null, the "
                          "samples carry NO_TORQUE_SENSOR, experiments report the simulation's true rider torque)."),
    "stiction_ratio": Knob("float", 1.0, 3.0, description="Static over Coulomb friction."),
    "dry_friction_scale": Knob("float", 0.0, 10.0, description="Multiplies f_H and f_M (0: no dry friction)."),
    "motor_max_torque_nm": Knob("float", 0.0, 100.0, low_open=True, description="What the drive can deliver, N·m."),
    "substeps": Knob("int", 1, 200, description="Integration steps per period."),
}
"""The top-level knobs of `SimConfig` (besides rider_profile, rider_params and the groups; sample_hz is fixed)."""

KNOBS: dict[str, Knob] = {**TOP, **{name: knob for group in GROUPS.values() for name, knob in group.items()}}
"""Every flat knob (hwio.sim.KNOB_NAMES but rider_profile and rider_params)."""

OWN_FIELDS = ("mass_kg", "rider_profile", "rider_params", "spring", "seed")
"""Knobs a condition has as fields of its own (its `sim` may not set them again; the seed is the run's)."""

_ANGLE = Knob("float", 0.0, 90.0, description="deg")
RIDER_PARAMS: dict[str, dict[str, Knob]] = {
    "hold": {"angle_deg": Knob("float", -90.0, 90.0)},
    "alternating_30deg": {"amplitude_deg": _ANGLE, "ccw_stroke_s": Knob("float", 0.05, 60.0), "cw_stroke_s": Knob("float", 0.05, 60.0),
                          "dwell_s": Knob("float", 0.0, 60.0), "start_s": Knob("float", 0.0, 60.0)},
    "sine": {"amplitude_deg": _ANGLE, "freq_hz": Knob("float", 0.0, 20.0)},
    "chirp": {"amplitude_deg": _ANGLE, "f0_hz": Knob("float", 0.0, 20.0), "f1_hz": Knob("float", 0.0, 20.0),
              "duration_s": Knob("float", 0.1, 3600.0)},
    "step": {"step_deg": Knob("float", -90.0, 90.0), "at_s": Knob("float", 0.0, 3600.0)},
    "recorded": {"path": Knob("path", description="A CSV file on the server with the columns t_s, theta_deg (that exists and reads).")},
    "torque_sine": {"amplitude_nm": Knob("float", -50.0, 50.0), "freq_hz": Knob("float", 0.0, 50.0), "ramp_s": Knob("float", 0.0, 3600.0)},
    "torque_chirp": {"amplitude_nm": Knob("float", 0.0, 5.0, low_open=True), "f0_hz": Knob("float", 0.0, 100.0, low_open=True),
                     "f1_hz": Knob("float", 0.0, 100.0, low_open=True), "period_s": Knob("float", 1.0, 600.0),
                     "ramp_s": Knob("float", 0.0, 60.0), "amplitude_exponent": Knob("float", 0.0, 2.0)},
    "slalom": {"cone_spacing_m": Knob("float", 1.0, 50.0), "lateral_offset_m": Knob("float", 0.0, 5.0), "cones": Knob("int", 1, 100),
               "first_cone_x_m": Knob("float", 1.0, 1e4), "preview_s": Knob("float", 0.1, 5.0), "sample_s": Knob("float", 0.001, 0.1)},
}
"""Each profile's parameters and ranges (hwio.rider's factories; `t0_s`, the start of any profile, is the engine's own).
Rules between them stay the validation's (torque_chirp: f0 < f1, top amplitude ≤ 20 N·m; slalom: the first cone
at least a spacing out, preview_s/sample_s ≤ 250, sample_s a whole number of periods)."""
REQUIRED_PARAMS = {"recorded": ("path",)}

_STRICT = ConfigDict(extra="forbid", strict=True)


def _model(name: str, knobs: Mapping[str, Knob], doc: str, required: tuple[str, ...] = ()) -> type[BaseModel]:
    fields = {k: (knob.annotation(), Field(... if k in required else None, description=knob.description or None))
              for k, knob in knobs.items()}
    return create_model(name, __config__=_STRICT, __doc__=doc, **fields)  # type: ignore[call-overload]


PARAM_MODELS: dict[str, type[BaseModel]] = {
    profile: _model(f"RiderParams_{profile}", knobs, f"Parameters of the {profile!r} rider profile (hwio.rider).",
                    REQUIRED_PARAMS.get(profile, ()))
    for profile, knobs in RIDER_PARAMS.items()
}
_T0 = Knob("float", 0.0, 1e9)


def _inline(model: type[BaseModel]) -> dict[str, Any]:
    schema = model.model_json_schema()
    schema.pop("title", None)
    return schema


PARAM_SCHEMAS: dict[str, dict[str, Any]] = {profile: _inline(model) for profile, model in PARAM_MODELS.items()}


def params_of(profile: str, params: Mapping[str, Any]) -> dict[str, Any]:
    """`params` checked as `profile`'s (ValueError naming what is wrong); the values as validated."""
    try:
        return PARAM_MODELS[profile].model_validate(dict(params)).model_dump(exclude_unset=True)
    except ValidationError as exc:
        errors = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'rider_params'}: {e['msg']}" for e in exc.errors())
        raise ValueError(f"rider_params of the {profile!r} rider profile (it takes {sorted(RIDER_PARAMS[profile])}): {errors}") from None


def _any_profile(value: Any) -> Any:
    if value is None:
        return None
    for profile in PARAM_MODELS:
        try:
            return params_of(profile, value)
        except ValueError:
            continue
    raise ValueError(f"not the parameters of any rider profile: {', '.join(f'{p} {sorted(k)}' for p, k in RIDER_PARAMS.items())}")


RiderParamsIn = Annotated[dict[str, Any], AfterValidator(_any_profile), WithJsonSchema({"anyOf": list(PARAM_SCHEMAS.values())})]
"""Parameters of some rider profile (which one: the object's `rider_profile`, see `profile_rule`)."""


def profile_rule(default_profile: str | None) -> Callable[[dict[str, Any]], None]:
    """`json_schema_extra` of a model with `rider_profile` and `rider_params`: the parameters are
    the profile's (one variant per profile; without `rider_profile`: `default_profile`'s, or, when
    None, any: the profile in force)."""

    def extra(schema: dict[str, Any]) -> None:
        variants: list[dict[str, Any]] = []
        for profile, params in PARAM_SCHEMAS.items():
            if profile in REQUIRED_PARAMS:  # no defaults: the parameters must come with the profile
                variants.append({"required": ["rider_profile", "rider_params"], "properties": {
                    "rider_profile": {"const": profile}, "rider_params": params}})
            else:
                variants.append({"required": ["rider_profile"], "properties": {
                    "rider_profile": {"const": profile}, "rider_params": {"anyOf": [params, {"type": "null"}]}}})
        absent: dict[str, Any] = {"properties": {"rider_profile": False}}
        if default_profile is not None:
            absent["properties"]["rider_params"] = {"anyOf": [PARAM_SCHEMAS[default_profile], {"type": "null"}]}
        variants.append(absent)
        schema.setdefault("allOf", []).append({"anyOf": variants})

    return extra


def check_profile(profile: str | None, params: Mapping[str, Any] | None) -> None:
    """The model-level rule of `profile_rule`: ValueError unless `params` are `profile`'s (None: not sent / not known)."""
    if profile is not None and params is None and profile in REQUIRED_PARAMS:
        raise ValueError(f"the {profile!r} rider profile needs its rider_params {list(REQUIRED_PARAMS[profile])}")
    if profile is not None and params is not None:
        params_of(profile, params)


def knob_fields(exclude: tuple[str, ...] = (), suffix: str = "") -> dict[str, Any]:
    """Fields of every flat knob and group (`KNOBS`, `GROUPS`) but `exclude`, for `create_model`
    (the groups' models named Sim<group><suffix>)."""
    fields: dict[str, Any] = {name: knob.field() for name, knob in KNOBS.items() if name not in exclude}
    for group, knobs in GROUPS.items():
        model = _model(f"Sim{group.capitalize()}{suffix if set(exclude) & set(knobs) else ''}",
                       {k: v for k, v in knobs.items() if k not in exclude},
                       f"The simulated bike's {group} knobs (the same as their flat names).")
        fields[group] = (model | None, Field(None, description=f"{group} knobs as a group (the same as by their flat names)."))
    return fields


def knobs_dict(model: BaseModel) -> dict[str, Any]:
    """The knobs actually sent, as `apply_knobs` takes them (groups as dicts of their fields sent)."""
    out: dict[str, Any] = {}
    for name in model.model_fields_set:
        value = getattr(model, name)
        out[name] = value.model_dump(exclude_unset=True) if isinstance(value, BaseModel) else value
    return out


SimKnobsIn = create_model(
    "SimKnobsIn", __config__=_STRICT,
    __doc__="Further knobs of a condition's simulated bike (every knob of PATCH /api/sim but the condition's own "
    "fields: mass_kg, spring, rider_profile, rider_params; and seed, the run's).",
    **knob_fields(OWN_FIELDS, "OfCondition"))
