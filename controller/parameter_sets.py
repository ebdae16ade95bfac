"""Named parameter sets: which bike the controller's model describes, as first-class configuration.

A parameter set is the *plant*: the spring k, the handlebar as it is with its front-seat load
(J_H, C_H, f_H — `PlantParams.loaded`) and the motor side (J_M, C_M, f_M), with the mass it was
identified at. It does **not** carry the handlebar the rider should feel (`PlantParams.ideal`,
G_R: J_R, C_R): that is the assist's target, a controller setting (`target_inertia_kgm2`,
`target_damping_nms_per_rad`) that stays where it is when the plant changes. So an identified
bike is applied as `parameter_set.plant(running_config.plant.ideal)`.

Built in: the paper's Table I with spring B (`TABLE_I`, Table I as printed), the same with spring
A, and Table I's empty handlebar (J_R, C_R, f_R: the rig identified with no load). Identified
sets come from `from_identification`; every set goes to and from a JSON-ready dict with the
names of `PARAMETER_NAMES` (`as_dict`, `from_dict`, validated); an identified value is an
`Estimate` (controller/identification.py fits them).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Mapping

from controller.params import (
    SPRING_STIFFNESS_NM_PER_RAD,
    TABLE_I_IDEAL,
    TABLE_I_LOAD_MASS_KG,
    TABLE_I_LOADED,
    TABLE_I_MOTOR,
    AxisParams,
    PlantParams,
    SpringType,
)

PARAMETER_NAMES: tuple[str, ...] = (
    "k_nm_per_rad",
    "J_H_kgm2",
    "C_H_nms_per_rad",
    "f_H_nm",
    "J_M_kgm2",
    "C_M_nms_per_rad",
    "f_M_nm",
)
"""The seven identified quantities, as named in the REST result and in `SimBike.true_parameters`."""


@dataclass(frozen=True)
class Estimate:
    """One identified parameter: its value and a 95 % interval (lo, hi), in the parameter's unit."""

    value: float
    ci95: tuple[float, float]

    @property
    def half_width(self) -> float:
        return 0.5 * (self.ci95[1] - self.ci95[0])

    def covers(self, truth: float) -> bool:
        return self.ci95[0] <= truth <= self.ci95[1]

    def as_dict(self) -> dict[str, Any]:
        return {"value": self.value, "ci95": [self.ci95[0], self.ci95[1]]}


NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
"""A set's name: 1–64 characters, letters, digits, '_', '.', '-' (it appears in URLs and file names)."""

VALUE_RANGES: dict[str, tuple[float, float]] = {
    "k_nm_per_rad": (1.0, 1000.0),
    "J_H_kgm2": (0.005, 10.0),
    "C_H_nms_per_rad": (0.0, 20.0),
    "f_H_nm": (0.0, 10.0),
    "J_M_kgm2": (1e-5, 1.0),
    "C_M_nms_per_rad": (0.0, 1.0),
    "f_M_nm": (0.0, 5.0),
}
"""Physically possible ranges of a bicycle steering rig (a guard against garbage, not a design limit:
the stability guard decides whether a set can be run)."""

SOURCES = ("paper", "identified", "user")

TABLE_I = "table_I"
TABLE_I_SPRING_A = "table_I_spring_A"
TABLE_I_NO_LOAD = "table_I_no_load"


@dataclass(frozen=True)
class ParameterSet:
    """One bike as the model sees it.

    Attributes:
        name: see `NAME_PATTERN`.
        spring_stiffness_nm_per_rad: k, N·m/rad.
        loaded: J_H (kg·m²), C_H (N·m·s/rad), f_H (N·m) of the handlebar with its load.
        motor: J_M, C_M, f_M of the motor side.
        mass_kg: the front-seat mass the handlebar values belong to, kg (None: not stated).
        description: free text.
        source: "paper", "identified" or "user".
        identification_id: the identification run it came from, if any.
        ci95: the 95 % intervals of the identified values by parameter name (may be partial).
    """

    name: str
    spring_stiffness_nm_per_rad: float
    loaded: AxisParams
    motor: AxisParams
    mass_kg: float | None = None
    description: str = ""
    source: str = "user"
    identification_id: str | None = None
    ci95: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not NAME_PATTERN.match(self.name):
            raise ValueError(f"name must match {NAME_PATTERN.pattern}, got {self.name!r}")
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {list(SOURCES)}, got {self.source!r}")
        if self.mass_kg is not None and not (_is_number(self.mass_kg) and 0.0 <= self.mass_kg <= 40.0):
            raise ValueError(f"mass_kg must be null or within 0…40 kg, got {self.mass_kg!r}")
        if not isinstance(self.description, str) or len(self.description) > 500:
            raise ValueError("description must be a string of at most 500 characters")
        for name, value in self.values().items():
            low, high = VALUE_RANGES[name]
            if not (_is_number(value) and low <= value <= high):
                raise ValueError(f"{name} must be within {low}…{high}, got {value!r}")
        intervals = {}
        for name, interval in dict(self.ci95).items():
            if name not in VALUE_RANGES:
                raise ValueError(f"ci95 has an unknown parameter {name!r}")
            lo, hi = (float(v) for v in interval)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"ci95 of {name} must be two finite numbers lo ≤ hi, got {interval!r}")
            intervals[name] = (lo, hi)
        object.__setattr__(self, "ci95", intervals)

    def values(self) -> dict[str, float]:
        """The seven values by `PARAMETER_NAMES` name."""
        return {
            "k_nm_per_rad": self.spring_stiffness_nm_per_rad,
            "J_H_kgm2": self.loaded.inertia_kgm2,
            "C_H_nms_per_rad": self.loaded.viscous_nms_per_rad,
            "f_H_nm": self.loaded.coulomb_nm,
            "J_M_kgm2": self.motor.inertia_kgm2,
            "C_M_nms_per_rad": self.motor.viscous_nms_per_rad,
            "f_M_nm": self.motor.coulomb_nm,
        }

    def plant(self, ideal: AxisParams) -> PlantParams:
        """The controller's model for this bike with the target handlebar `ideal` (G_R)."""
        return PlantParams(loaded=self.loaded, ideal=ideal, motor=self.motor, spring_stiffness_nm_per_rad=self.spring_stiffness_nm_per_rad)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: name, the seven values, mass_kg, description, source, identification_id, ci95."""
        return {
            "name": self.name,
            **self.values(),
            "mass_kg": self.mass_kg,
            "description": self.description,
            "source": self.source,
            "identification_id": self.identification_id,
            "ci95": {name: [lo, hi] for name, (lo, hi) in self.ci95.items()},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ParameterSet:
        """The inverse of `as_dict`; ValueError for a missing, unknown or invalid field."""
        if not isinstance(data, Mapping):
            raise ValueError("a parameter set must be a JSON object")
        optional = {"mass_kg", "description", "source", "identification_id", "ci95"}
        unknown = sorted(set(data) - set(PARAMETER_NAMES) - optional - {"name"})
        if unknown:
            raise ValueError(f"unknown field(s) {unknown}")
        missing = sorted((set(PARAMETER_NAMES) | {"name"}) - set(data))
        if missing:
            raise ValueError(f"missing field(s) {missing}")
        for name in PARAMETER_NAMES:
            if not _is_number(data[name]):
                raise ValueError(f"{name} must be a number, got {data[name]!r}")
        ci95 = data.get("ci95") or {}
        if not isinstance(ci95, Mapping) or not all(isinstance(v, (list, tuple)) and len(v) == 2 and all(_is_number(x) for x in v)
                                                    for v in ci95.values()):
            raise ValueError("ci95 must map parameter names to [lo, hi]")
        try:
            return cls(
                name=data["name"],
                spring_stiffness_nm_per_rad=float(data["k_nm_per_rad"]),
                loaded=AxisParams(float(data["J_H_kgm2"]), float(data["C_H_nms_per_rad"]), float(data["f_H_nm"])),
                motor=AxisParams(float(data["J_M_kgm2"]), float(data["C_M_nms_per_rad"]), float(data["f_M_nm"])),
                mass_kg=None if data.get("mass_kg") is None else data["mass_kg"],
                description=data.get("description", ""),
                source=data.get("source", "user"),
                identification_id=data.get("identification_id"),
                ci95={name: (interval[0], interval[1]) for name, interval in ci95.items()},
            )
        except TypeError as exc:
            raise ValueError(str(exc)) from None


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def from_plant(name: str, plant: PlantParams, **kwargs: Any) -> ParameterSet:
    """The plant part of a `PlantParams` (its `ideal` is left out) as a named set."""
    return ParameterSet(name=name, spring_stiffness_nm_per_rad=plant.spring_stiffness_nm_per_rad,
                        loaded=plant.loaded, motor=plant.motor, **kwargs)


def from_identification(
    name: str,
    parameters: Mapping[str, Estimate | Mapping[str, Any] | None],
    base: ParameterSet,
    *,
    mass_kg: float | None,
    identification_id: str | None = None,
    description: str = "",
) -> ParameterSet:
    """A set from an identification result (`combine(...)["parameters"]` or Estimates by name).

    Parameters the identification did not produce (None or absent: a spring-only or motor-only
    run) are taken from `base`, typically the running set; the intervals are kept for those
    identified. `mass_kg` is the front-seat mass the handlebar test ran with (on the CAN bike:
    what the operator stated).
    """
    values = base.values()
    ci95: dict[str, tuple[float, float]] = {}
    for key, entry in parameters.items():
        if key not in VALUE_RANGES:
            raise ValueError(f"unknown parameter {key!r}")
        if entry is None:
            continue
        if isinstance(entry, Estimate):
            value, interval = entry.value, entry.ci95
        else:
            value, interval = entry["value"], tuple(entry["ci95"])
        values[key] = float(value)
        ci95[key] = (float(interval[0]), float(interval[1]))
    return ParameterSet(
        name=name,
        spring_stiffness_nm_per_rad=values["k_nm_per_rad"],
        loaded=AxisParams(values["J_H_kgm2"], values["C_H_nms_per_rad"], values["f_H_nm"]),
        motor=AxisParams(values["J_M_kgm2"], values["C_M_nms_per_rad"], values["f_M_nm"]),
        mass_kg=mass_kg,
        description=description,
        source="identified",
        identification_id=identification_id,
        ci95=ci95,
    )


def _table_i(name: str, spring: SpringType, loaded: AxisParams, mass_kg: float, description: str) -> ParameterSet:
    return ParameterSet(name=name, spring_stiffness_nm_per_rad=SPRING_STIFFNESS_NM_PER_RAD[spring], loaded=loaded,
                        motor=TABLE_I_MOTOR, mass_kg=mass_kg, description=description, source="paper")


BUILTIN: dict[str, ParameterSet] = {
    s.name: s
    for s in (
        _table_i(TABLE_I, SpringType.B, TABLE_I_LOADED, TABLE_I_LOAD_MASS_KG, "the paper's Table I: 10 kg on the front seat, spring B"),
        _table_i(TABLE_I_SPRING_A, SpringType.A, TABLE_I_LOADED, TABLE_I_LOAD_MASS_KG, "Table I with spring A (k = 16.0711 N·m/rad, Section II-D)"),
        _table_i(TABLE_I_NO_LOAD, SpringType.B, TABLE_I_IDEAL, 0.0, "Table I's empty handlebar (J_R, C_R, f_R), spring B"),
    )
}
"""The paper's sets; they cannot be overwritten or deleted."""
