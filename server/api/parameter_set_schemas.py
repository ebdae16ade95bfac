"""Request and response bodies of /api/parameter-sets (pydantic models; they are the OpenAPI schema).

A set is the controller's model of one bike (controller.parameter_sets.ParameterSet): the spring k,
the handlebar with its front-seat load (J_H, C_H, f_H) and the motor side (J_M, C_M, f_M). The
bounds are `VALUE_RANGES` (physically possible, not a design limit: the stability guard decides
whether a set can run). Requests are strict, reject NaN/inf and unknown fields: a bad set is a
422 and nothing is written.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from controller.parameter_sets import PARAMETER_NAMES
from controller.parameter_sets import NAME_PATTERN, VALUE_RANGES

NAME_FIELD = Field(pattern=NAME_PATTERN.pattern, description="1–64 characters: letters, digits, '_', '.', '-' (it is the file name).")


POSITIVE = frozenset({"C_M_nms_per_rad"})
"""Values the controller's model needs above their range's low end: its motor section must be
damped (controller.models.motor_section), so C_M = 0 is refused here, not at the first analysis."""


def _value(name: str, unit: str, what: str) -> Any:
    low, high = VALUE_RANGES[name]
    if name in POSITIVE:
        return Field(None, gt=low, le=high, allow_inf_nan=False, description=f"{what}, {unit} (above {low}, at most {high}).")
    return Field(None, ge=low, le=high, allow_inf_nan=False, description=f"{what}, {unit} ({low}…{high}).")


def _one_source_schema(schema: dict[str, Any]) -> None:
    """The rule of `ParameterSetIn._one_source` in the schema: the seven values, or
    `from_identification` without any of them (nor mass_kg, ci95)."""
    schema["anyOf"] = [
        {"required": list(PARAMETER_NAMES), "properties": {"from_identification": {"type": "null"}}},
        {"required": ["from_identification"],
         "properties": {"from_identification": {"type": "string"},
                        **dict.fromkeys((*PARAMETER_NAMES, "mass_kg", "ci95"), False)}},
    ]


class ParameterSetValues(BaseModel):
    """The seven values of a set (names as controller.identification reports them)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    k_nm_per_rad: float = _value("k_nm_per_rad", "N·m/rad", "Spring stiffness k")
    J_H_kgm2: float = _value("J_H_kgm2", "kg·m²", "Handlebar inertia with its load J_H")
    C_H_nms_per_rad: float = _value("C_H_nms_per_rad", "N·m·s/rad", "Handlebar viscous damping C_H")
    f_H_nm: float = _value("f_H_nm", "N·m", "Handlebar Coulomb friction f_H")
    J_M_kgm2: float = _value("J_M_kgm2", "kg·m²", "Motor-side inertia J_M")
    C_M_nms_per_rad: float = _value("C_M_nms_per_rad", "N·m·s/rad", "Motor-side viscous damping C_M")
    f_M_nm: float = _value("f_M_nm", "N·m", "Motor-side Coulomb friction f_M")


class ParameterSetIn(ParameterSetValues):
    """POST /api/parameter-sets: a set given by its values, or `from_identification` (a run's id:
    what it identified, the rest from the running model). An existing saved name is a 409 unless
    `overwrite`; a built-in name is always a 409."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=_one_source_schema)

    name: str = NAME_FIELD
    from_identification: str | None = Field(None, min_length=1, max_length=100,
                                            description="Id of an identification run (POST /api/identification) to save.")
    mass_kg: float | None = Field(None, ge=0.0, le=40.0, allow_inf_nan=False,
                                  description="Front-seat mass the handlebar values belong to, kg (null: not stated).")
    description: str = Field("", max_length=500, description="Free text.")
    ci95: dict[str, list[float]] | None = Field(None, description="95 % intervals [lo, hi] of the values, by parameter name.")
    overwrite: bool = Field(False, description="Replace a saved set of this name (never a built-in one).")

    @model_validator(mode="after")
    def _one_source(self) -> ParameterSetIn:
        given = [name for name in PARAMETER_NAMES if getattr(self, name) is not None]
        if self.from_identification is not None:
            extra = given + [k for k in ("mass_kg", "ci95") if getattr(self, k) is not None]
            if extra:
                raise ValueError(f"a set from an identification takes its values from the run: do not send {extra}")
        elif len(given) != len(PARAMETER_NAMES):
            missing = [name for name in PARAMETER_NAMES if name not in given]
            raise ValueError(f"a set needs all seven values (or from_identification); missing {missing}")
        return self

    def set_dict(self) -> dict[str, Any]:
        """The set as `ParameterSet.from_dict` takes it (a user's set)."""
        body = {name: getattr(self, name) for name in PARAMETER_NAMES}
        body.update(name=self.name, mass_kg=self.mass_kg, description=self.description, source="user", ci95=self.ci95 or {})
        return body


class ParameterSetOut(BaseModel):
    """One set (ParameterSet.as_dict) and whether it is built in."""

    name: str
    k_nm_per_rad: float = Field(description="N·m/rad.")
    J_H_kgm2: float = Field(description="kg·m².")
    C_H_nms_per_rad: float = Field(description="N·m·s/rad.")
    f_H_nm: float = Field(description="N·m.")
    J_M_kgm2: float = Field(description="kg·m².")
    C_M_nms_per_rad: float = Field(description="N·m·s/rad.")
    f_M_nm: float = Field(description="N·m.")
    mass_kg: float | None = Field(description="Front-seat mass the handlebar values belong to, kg.")
    description: str
    source: str = Field(description="paper, identified or user.")
    identification_id: str | None = Field(description="The identification run it came from.")
    ci95: dict[str, list[float]] = Field(description="95 % intervals [lo, hi] of identified values.")
    builtin: bool = Field(description="One of the paper's sets: read-only.")


class UnreadableOut(BaseModel):
    file: str = Field(description="A file in the sets' directory that is not a valid set (it is ignored).")
    error: str


class RunningModelOut(BaseModel):
    name: str | None = Field(description="The set the controller's model is (GET /api/config parameter_set); null: none of them.")
    values: dict[str, float] = Field(description="The model's seven values by parameter name.")


class ParameterSetListOut(BaseModel):
    running: RunningModelOut
    sets: list[ParameterSetOut] = Field(description="The built-in sets first, then the saved ones by name.")
    unreadable: list[UnreadableOut]


class DeletedOut(BaseModel):
    deleted: str
