"""Request and response bodies of /api/sweeps (pydantic; the OpenAPI schema)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, WithJsonSchema

from server.api.experiment_schemas import ConditionIn, SeedIn
from server.api.schemas import ConfigPatch
from server.api.sim_schemas import KNOBS, RIDER_PARAMS, Knob, RiderProfileName
from server.experiments.sweeps import CONDITION_KNOBS, CONFIG_KNOBS, MAX_POINTS, METRICS, RIDER_PARAM_PREFIX, SIM_KNOBS

MetricName = Literal[METRICS]  # type: ignore[valid-type]
MAX_KNOBS, MAX_VALUES = 6, 200


def _loosest(knobs: list[Knob]) -> Knob:
    """One knob taking every value any of `knobs` takes (a rider parameter over the profiles that have it)."""
    kinds = {k.kind for k in knobs}
    assert len(kinds) == 1, kinds
    lows = [k.low for k in knobs]
    highs = [k.high for k in knobs]
    low = None if None in lows else min(lows)  # type: ignore[type-var]
    high = None if None in highs else max(highs)  # type: ignore[type-var]
    return Knob(knobs[0].kind, low, high, low_open=all(k.low_open for k in knobs if k.low == low))


def _config_type(name: str) -> Any:
    """A controller field's type and range as PATCH /api/config takes it."""
    info = ConfigPatch.model_fields[name]
    return Annotated[(info.annotation, *info.metadata)] if info.metadata else info.annotation


_CONDITION_TYPES: dict[str, Any] = {
    "mass_kg": KNOBS["mass_kg"].annotation(),
    "duration_s": Annotated[float, Field(strict=True, ge=0.1, le=600.0, allow_inf_nan=False)],
    "rider_profile": RiderProfileName,
    "spring": KNOBS["spring"].annotation(),
    "seed": SeedIn,
}
_RIDER_NAMES = sorted({name for params in RIDER_PARAMS.values() for name in params})
KNOB_TYPES: dict[str, Any] = {
    **{name: _config_type(name) for name in CONFIG_KNOBS},
    **{name: _CONDITION_TYPES[name] for name in CONDITION_KNOBS},
    **{name: KNOBS[name].annotation() for name in SIM_KNOBS},
    **{RIDER_PARAM_PREFIX + name: _loosest([p[name] for p in RIDER_PARAMS.values() if name in p]).annotation()
       for name in _RIDER_NAMES},
}
"""Each knob a grid may vary, and the type of its values (a rider parameter: the loosest over the profiles)."""
_ADAPTERS = {name: TypeAdapter(list[tp], config=ConfigDict(strict=True)) for name, tp in KNOB_TYPES.items()}  # type: ignore[valid-type]


def _grid_schema() -> dict[str, Any]:
    properties = {}
    for name, adapter in _ADAPTERS.items():
        schema = adapter.json_schema()
        schema.update(minItems=1, maxItems=MAX_VALUES)
        properties[name] = schema
    return {"type": "object", "properties": properties, "additionalProperties": False,
            "minProperties": 1, "maxProperties": MAX_KNOBS}


def _check_grid(grid: dict[str, list[Any]]) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    for name, values in grid.items():
        adapter = _ADAPTERS.get(name)
        if adapter is None:
            raise ValueError(f"unknown sweep knob {name!r}; known: {sorted(_ADAPTERS)}")
        if not 1 <= len(values) <= MAX_VALUES:
            raise ValueError(f"grid knob {name!r} needs 1…{MAX_VALUES} values, got {len(values)}")
        try:
            out[name] = adapter.validate_python(values)
        except ValidationError as exc:
            errors = "; ".join(f"[{']['.join(str(p) for p in e['loc'])}]: {e['msg']}" for e in exc.errors())
            raise ValueError(f"grid knob {name!r}: {errors}") from None
    return out


Grid = Annotated[dict[str, list[Any]], Field(min_length=1, max_length=MAX_KNOBS), AfterValidator(_check_grid),
                 WithJsonSchema(_grid_schema())]


class SweepIn(BaseModel):
    """A condition and a grid: every combination of the grid's values is one batch run."""

    model_config = ConfigDict(extra="forbid", strict=True)

    base: ConditionIn = Field(description="The condition every point runs (a named or custom one, with its law).")
    grid: Grid = Field(
        description="Knob → values (the cartesian product is the sweep, at most "
        f"{MAX_POINTS} points): a controller field ({', '.join(CONFIG_KNOBS)}), {', '.join(CONDITION_KNOBS)}, "
        "rider_params.<name> (a parameter of the base's rider profile), or a simulated-bike knob by its flat name "
        "(tyre_torsional_stiffness_nm_per_rad, speed_m_s, dry_friction_scale, …); each value of its type and range.")
    seed: SeedIn = Field(0, description="Sensor-noise seed of every point (unless the grid varies `seed`).")
    record: bool = Field(False, description="Also write each point's recording (MCAP + CSV) under the sweep's directory.")
    force: bool = Field(False, description="Run the points the stability guard refuses too (their rows say stable: false).")


class SweepOut(BaseModel):
    """A sweep: status, progress 0…1 and the rows so far (one per finished point, in grid order)."""

    model_config = ConfigDict(extra="allow")

    id: str
    status: Literal["queued", "running", "done", "failed", "cancelled", "interrupted"]
    progress: float
    points: int
    points_done: int
    grid: dict[str, list[Any]]
    rows: list[dict[str, Any]] = Field(default_factory=list, description="{<the point's knobs>, stable, ran, " + ", ".join(METRICS) + ", safe_state_entered, safe_state_cause, guard?}")
