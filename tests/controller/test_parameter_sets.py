"""Named parameter sets: Table I built in, JSON round trip, validation, identified sets."""

from __future__ import annotations

import json
from typing import Any

import pytest

from controller.parameter_sets import PARAMETER_NAMES, Estimate
from controller.parameter_sets import (
    BUILTIN,
    TABLE_I,
    TABLE_I_NO_LOAD,
    TABLE_I_SPRING_A,
    ParameterSet,
    from_identification,
    from_plant,
)
from controller.params import TABLE_I_IDEAL, AxisParams, default_params


def test_table_i_is_built_in_with_both_springs_and_the_empty_bar() -> None:
    """Against the printed Table I and Section II-D (the paper's numbers, not the code's)."""
    table = BUILTIN[TABLE_I].values()
    assert table == {"k_nm_per_rad": 33.6805, "J_H_kgm2": 0.783815, "C_H_nms_per_rad": 0.340948, "f_H_nm": 0.269411,
                     "J_M_kgm2": 0.002975, "C_M_nms_per_rad": 0.002530, "f_M_nm": 0.095591}
    assert BUILTIN[TABLE_I].mass_kg == 10.0 and BUILTIN[TABLE_I].source == "paper"
    assert BUILTIN[TABLE_I_SPRING_A].values()["k_nm_per_rad"] == 16.0711
    empty = BUILTIN[TABLE_I_NO_LOAD].values()
    assert (empty["J_H_kgm2"], empty["C_H_nms_per_rad"], empty["f_H_nm"]) == (0.022394, 0.006992, 0.009039)


def test_the_plant_keeps_the_target_handlebar_it_is_given() -> None:
    target = AxisParams(0.2, 0.05, 0.0)
    plant = BUILTIN[TABLE_I].plant(target)
    assert plant.ideal == target and plant.loaded == default_params().loaded
    assert BUILTIN[TABLE_I].plant(TABLE_I_IDEAL) == default_params("B")
    assert BUILTIN[TABLE_I_SPRING_A].plant(TABLE_I_IDEAL) == default_params("A")


def test_json_round_trip() -> None:
    original = from_plant("bike-7.a", default_params("A").with_load_mass(14.0), mass_kg=14.0, description="lab bike",
                          ci95={"J_H_kgm2": (1.08, 1.09)})
    text = json.dumps(original.as_dict())
    assert ParameterSet.from_dict(json.loads(text)) == original


def _valid() -> dict[str, Any]:
    return BUILTIN[TABLE_I].as_dict() | {"name": "mine", "source": "user"}


@pytest.mark.parametrize("change", [
    {"name": "has space"}, {"name": ""}, {"name": "x" * 65}, {"name": 5},
    {"k_nm_per_rad": 0.0}, {"k_nm_per_rad": float("nan")}, {"k_nm_per_rad": "33"}, {"J_H_kgm2": True},
    {"C_M_nms_per_rad": -0.001}, {"f_H_nm": 50.0}, {"J_M_kgm2": 2.0},
    {"mass_kg": 41.0}, {"source": "guess"}, {"colour": "red"},
    {"ci95": {"J_H_kgm2": [2.0, 1.0]}}, {"ci95": {"nope": [1.0, 2.0]}}, {"ci95": {"J_H_kgm2": [1.0]}},
])
def test_invalid_sets_are_refused(change: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        ParameterSet.from_dict(_valid() | change)


def test_a_missing_value_is_refused() -> None:
    data = _valid()
    del data["f_M_nm"]
    with pytest.raises(ValueError, match="f_M_nm"):
        ParameterSet.from_dict(data)


def test_an_identified_set_takes_what_was_identified_and_the_rest_from_its_base() -> None:
    """A spring-only identification changes k and keeps the base's handlebar and motor."""
    spring_only = {"k_nm_per_rad": {"value": 25.0, "ci95": [24.9, 25.1]}, "J_H_kgm2": None}
    made = from_identification("new-spring", spring_only, BUILTIN[TABLE_I], mass_kg=None, identification_id="id42")
    assert made.values() == BUILTIN[TABLE_I].values() | {"k_nm_per_rad": 25.0}
    assert made.ci95 == {"k_nm_per_rad": (24.9, 25.1)} and made.source == "identified" and made.identification_id == "id42"
    full = {name: Estimate(v * 1.1, (v, v * 1.2)) for name, v in BUILTIN[TABLE_I].values().items()}
    made = from_identification("all", full, BUILTIN[TABLE_I_SPRING_A], mass_kg=6.0)
    assert made.values() == pytest.approx({name: v * 1.1 for name, v in BUILTIN[TABLE_I].values().items()})
    assert set(made.ci95) == set(PARAMETER_NAMES) and made.mass_kg == 6.0
    with pytest.raises(ValueError):
        from_identification("bad", {"J_R_kgm2": {"value": 1.0, "ci95": [1, 1]}}, BUILTIN[TABLE_I], mass_kg=None)
