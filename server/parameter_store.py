"""The parameter sets the server knows: the paper's built-in sets (read-only) and the sets saved
under `<data_dir>/parameter_sets/<name>.json`, entered by a user or identified on the bike.

Pure I/O; a refusal is a domain error of server/errors.py (the API alone maps it to HTTP):
`NotAvailable` for a name no set has, `Conflict` for a built-in name (never saved over, never
deleted) or a saved name when `overwrite` was not asked for, `Invalid` for a bad name or a file
that is not a set.

A file holds `ParameterSet.as_dict()`, indented, so a person can read and edit it; its name is
its file name. Writes are atomic: the set goes to a temporary file in the same directory, is
synced, and is then linked to its name (`os.link`, which fails if the name exists, so two saves
of one new name cannot both win) or, with `overwrite`, renamed over the old file (`os.replace`).
A reader sees the old file or the new one, never a part.

A change's `parameter_set` (server/loop/changes.py) is resolved here (`resolve_parameter_set`) and
applied as a `SetPlant`: the model remembers which set it came from, so GET /api/config can name
the set in force (`running_set_name`).

The identification engine hands its results over through an `IdentificationLookup` (a run's id →
`IdentifiedParameters`, None for no such run); `identified_set` turns one into a set to save.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping

from controller.assist import AssistConfig
from controller.parameter_sets import BUILTIN, NAME_PATTERN, ParameterSet, from_identification
from controller.params import PlantParams
from server.errors import Conflict, Invalid, NotAvailable

SUFFIX = ".json"


@dataclass(frozen=True)
class IdentifiedParameters:
    """What an identification run produced, as it is saved as a set.

    Attributes:
        parameters: `controller.identification.combine(fits)["parameters"]`: by parameter name
            {"value", "ci95"}, or None for a parameter the run did not identify.
        mass_kg: the front-seat mass the handlebar test ran with, kg (None: not stated).
        description: what was run, for the saved set's description.
    """

    parameters: Mapping[str, Any]
    mass_kg: float | None
    description: str = ""


IdentificationLookup = Callable[[str], IdentifiedParameters | None]
"""A run's id → its result; None when there is no such run; raises Conflict while it has no result yet."""


@dataclass(frozen=True)
class Unreadable:
    """A file in the directory that is not a valid set (hand-edited, or not written by this server)."""

    file: str
    error: str


class ParameterStore:
    """The built-in sets plus the JSON files of one directory (created on the first save)."""

    def __init__(self, directory: Path, builtin: Mapping[str, ParameterSet] = BUILTIN) -> None:
        self.directory = Path(directory)
        self.builtin = dict(builtin)

    def is_builtin(self, name: str) -> bool:
        return name in self.builtin

    def path(self, name: str) -> Path:
        """The file of a saved set (Invalid for a name that is not a set's name)."""
        if not isinstance(name, str) or not NAME_PATTERN.match(name):
            raise Invalid(f"a parameter set's name must match {NAME_PATTERN.pattern}, got {name!r}")
        return self.directory / f"{name}{SUFFIX}"

    def get(self, name: str) -> ParameterSet:
        """The set called `name`: built-in first, else its file; NotAvailable if there is none."""
        if name in self.builtin:
            return self.builtin[name]
        path = self.path(name)
        try:
            return _read(path)
        except FileNotFoundError:
            raise NotAvailable(f"no parameter set named {name!r}") from None
        except ValueError as exc:
            raise Invalid(f"the file {path.name} is not a valid parameter set: {exc}") from None

    def sets(self) -> tuple[list[ParameterSet], list[Unreadable]]:
        """Every set, the built-in ones first then the saved ones by name; and the files that are not sets."""
        saved: list[ParameterSet] = []
        unreadable: list[Unreadable] = []
        files = sorted(self.directory.glob(f"*{SUFFIX}")) if self.directory.is_dir() else []
        for path in files:
            name = path.name[: -len(SUFFIX)]
            if not NAME_PATTERN.match(name):  # temporary files start with '.', and other stray names
                continue
            if name in self.builtin:
                unreadable.append(Unreadable(path.name, "a built-in set has this name: the file is ignored"))
                continue
            try:
                saved.append(_read(path))
            except (OSError, ValueError) as exc:
                unreadable.append(Unreadable(path.name, str(exc)))
        return [*self.builtin.values(), *saved], unreadable

    def save(self, parameter_set: ParameterSet, overwrite: bool = False) -> ParameterSet:
        """Write `parameter_set` as its name's file; Conflict for a built-in name, or an existing file without `overwrite`."""
        name = parameter_set.name
        if name in self.builtin:
            raise Conflict(f"{name!r} is a built-in parameter set: save under another name")
        path = self.path(name)
        self.directory.mkdir(parents=True, exist_ok=True)
        text = json.dumps(parameter_set.as_dict(), indent=2, allow_nan=False) + "\n"
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=self.directory)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            if overwrite:
                os.replace(tmp, path)
            else:
                try:
                    os.link(tmp, path)
                except FileExistsError:
                    raise Conflict(f"a parameter set named {name!r} exists: send \"overwrite\": true to replace it") from None
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        _sync_directory(self.directory)
        return parameter_set

    def delete(self, name: str) -> None:
        """Remove a saved set; Conflict for a built-in one, NotAvailable if there is no such file."""
        if name in self.builtin:
            raise Conflict(f"{name!r} is a built-in parameter set: it cannot be deleted")
        try:
            self.path(name).unlink()
        except FileNotFoundError:
            raise NotAvailable(f"no saved parameter set named {name!r}") from None
        _sync_directory(self.directory)


def identified_set(name: str, run_id: str, lookup: IdentificationLookup | None, base: ParameterSet,
                   description: str = "") -> ParameterSet:
    """The set to save from identification run `run_id`: what it identified, the rest from `base`
    (the running model), described by `description` or else the run's; NotAvailable when there is
    no such run (or no identification here)."""
    result = lookup(run_id) if lookup is not None else None
    if result is None:
        raise NotAvailable(f"no such identification run: {run_id!r}")
    try:
        return from_identification(name, result.parameters, base, mass_kg=result.mass_kg,
                                   identification_id=run_id, description=description or result.description)
    except ValueError as exc:
        raise Invalid(f"identification run {run_id!r} cannot be saved as a set: {exc}") from None


def _read(path: Path) -> ParameterSet:
    """The set in `path` (ValueError if it is not one, or names another set than its file does)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc}") from None
    parameter_set = ParameterSet.from_dict(data)
    if parameter_set.name != path.name[: -len(SUFFIX)]:
        raise ValueError(f"it names the set {parameter_set.name!r}, its file {path.name!r}")
    return parameter_set


def _sync_directory(directory: Path) -> None:
    """Make a link, rename or unlink in `directory` durable (the file's own fsync does not)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# --- a set as the controller's model ---------------------------------------------------------

SetResolver = Callable[[str], ParameterSet]
"""A set's name → the set; raises NotAvailable for an unknown name (server.parameter_store)."""


@dataclass(frozen=True)
class SetPlant(PlantParams):
    """The controller's model as taken from a named parameter set: a `PlantParams` that remembers
    the set's name and its seven values (`plant_values`) as applied. `running_set_name` claims the
    name only while the model still has those values (`with_spring` keeps the class, not the values)."""

    parameter_set: str
    set_values: tuple[tuple[str, float], ...]


def plant_values(plant: PlantParams) -> dict[str, float]:
    """The model's seven values by `controller.parameter_sets.PARAMETER_NAMES` name (k in N·m/rad,
    J in kg·m², C in N·m·s/rad, f in N·m; the handlebar with its load, and the motor side)."""
    return {
        "k_nm_per_rad": plant.spring_stiffness_nm_per_rad,
        "J_H_kgm2": plant.loaded.inertia_kgm2,
        "C_H_nms_per_rad": plant.loaded.viscous_nms_per_rad,
        "f_H_nm": plant.loaded.coulomb_nm,
        "J_M_kgm2": plant.motor.inertia_kgm2,
        "C_M_nms_per_rad": plant.motor.viscous_nms_per_rad,
        "f_M_nm": plant.motor.coulomb_nm,
    }


def running_set_name(plant: PlantParams) -> str | None:
    """The set the model is (GET /api/config `parameter_set`): the set last switched to while the
    model still has its values, else the built-in set it equals (Table I with spring A after a
    PATCH of "spring": "A" on Table I), else None (e.g. a spring change on an identified set)."""
    values = plant_values(plant)
    if isinstance(plant, SetPlant) and dict(plant.set_values) == values:
        return plant.parameter_set
    return next((name for name, builtin in BUILTIN.items() if builtin.values() == values), None)


def with_parameter_set(cfg: AssistConfig, parameter_set: ParameterSet) -> AssistConfig:
    """`cfg` with the model of `parameter_set` (`AssistConfig.with_model`: an unassisted target
    follows the model, a chosen one stays)."""
    plant = parameter_set.plant(cfg.plant.ideal)
    return cfg.with_model(SetPlant(plant.loaded, plant.ideal, plant.motor, plant.spring_stiffness_nm_per_rad,
                                   parameter_set.name, tuple(plant_values(plant).items())))


def resolve_parameter_set(value: Any, resolve_set: SetResolver | None) -> ParameterSet:
    """The set a change's `parameter_set` names; Invalid for an unknown name or no `resolve_set`."""
    if isinstance(value, ParameterSet):
        return value
    if not isinstance(value, str):
        raise Invalid(f"parameter_set must be the name of a parameter set, got {type(value).__name__}")
    if resolve_set is None:
        raise Invalid("parameter_set by name needs the parameter-set store, which this caller does not have")
    try:
        return resolve_set(value)
    except NotAvailable as exc:  # an unknown name is a bad value of this field
        raise Invalid(exc.detail) from None
