"""server/loop/changes.py in-process: a change's fields to configurations and back, and the stability
guard's verdicts and refusals (PATCH /api/config, the experiment engine and the view all use these;
the server asks for them through server.loop.stability_guard, here without its worker process)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.assist import (
    BICYCLE_DAMPING_RANGE_NMS_PER_RAD,
    BICYCLE_GAIN_RANGE,
    BICYCLE_LOW_HZ_RANGE,
    HANDOVER_HYSTERESIS_RANGE_M_S,
    HANDOVER_SPEED_RANGE_M_S,
    HANDOVER_TIME_RANGE_S,
    LOAD_SHARE_RANGE,
    SEAT_LOAD_RANGE_KG,
    FRICTION_COMPENSATION_RANGE_NM,
    FRICTION_VELOCITY_RANGE_RAD_S,
    INJECTED_DAMPING_RANGE_NMS_PER_RAD,
    TARGET_DAMPING_RANGE_NMS_PER_RAD,
    TARGET_INERTIA_RANGE_KGM2,
    VELOCITY_FILTER_RANGE_HZ,
    AssistConfig,
    AssistMode,
)
from controller.limiter import SAFE_RAMP_MAX_S, TORQUE_LIMIT_CEILING_NM, LimiterConfig
from controller.parameter_sets import BUILTIN
from controller.params import TABLE_I_IDEAL, SpringType
from controller.qfilter import QVariant
from server.errors import Invalid, NotAvailable, Unstable
from server.api.routers.analysis import pole_report_dict
from server.loop.changes import CONFIG_FIELDS, LAW_FIELDS, PARAMETER_SET, build_config, config_dict, resolved_changes
from server.loop.stability_guard import StabilityGuard
from server.loop.verdict import judge, pole_detail
from server.parameter_store import plant_values, resolve_parameter_set, running_set_name, with_parameter_set

check_stability = StabilityGuard(workers=0, cache_size=0).check
"""The guard's check as the server runs it (server.loop.stability_guard), in this process."""

BASE, LIMITS = AssistConfig(), LimiterConfig()
LIMIT_KEYS = {"torque_limit_nm": "max_abs_nm", "torque_slew_nm_per_s": "max_slew_nm_per_s", "safe_ramp_s": "safe_ramp_s"}


def _within(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False)


FIELD_VALUES: dict[str, st.SearchStrategy[Any]] = {
    "omega_c_hz": _within(0.5, 60.0),
    "proportional_gain": _within(0.0, 20.0),
    "target_inertia_kgm2": _within(*TARGET_INERTIA_RANGE_KGM2),
    "target_damping_nms_per_rad": _within(*TARGET_DAMPING_RANGE_NMS_PER_RAD),
    "q_lead": _within(0.0, 1.5),
    "injected_damping_nms_per_rad": _within(*INJECTED_DAMPING_RANGE_NMS_PER_RAD),
    "velocity_filter_hz": _within(*VELOCITY_FILTER_RANGE_HZ),
    "friction_compensation_nm": _within(*FRICTION_COMPENSATION_RANGE_NM),
    "friction_velocity_rad_s": _within(*FRICTION_VELOCITY_RANGE_RAD_S),
    "bicycle_gain": _within(*BICYCLE_GAIN_RANGE),
    "load_share": _within(*LOAD_SHARE_RANGE),
    "seat_load_kg": _within(*SEAT_LOAD_RANGE_KG),
    "handover_speed_m_s": _within(*HANDOVER_SPEED_RANGE_M_S),
    "handover_hysteresis_m_s": _within(*HANDOVER_HYSTERESIS_RANGE_M_S),
    "handover_time_s": _within(*HANDOVER_TIME_RANGE_S),
    "bicycle_damping_nms_per_rad": _within(*BICYCLE_DAMPING_RANGE_NMS_PER_RAD),
    "bicycle_low_gain": _within(*BICYCLE_GAIN_RANGE),
    "bicycle_low_hz": _within(*BICYCLE_LOW_HZ_RANGE),
    "standstill_mode": st.sampled_from([m.value for m in AssistMode]),
    "estimate_load": st.booleans(),
    "spring": st.sampled_from([s.value for s in SpringType]),
    "assist_mode": st.sampled_from([m.value for m in AssistMode]),
    "q_variant": st.sampled_from([v.value for v in QVariant]),
    "torque_limit_nm": _within(0.01, TORQUE_LIMIT_CEILING_NM),
    "torque_slew_nm_per_s": _within(0.1, 1e5),
    "safe_ramp_s": _within(1e-3, SAFE_RAMP_MAX_S),
    "sample_hz": st.just(BASE.sample_hz),
}
assert set(FIELD_VALUES) == set(CONFIG_FIELDS)  # a new field must be added here too
CHANGES = st.dictionaries(st.sampled_from(sorted(CONFIG_FIELDS)), st.none(), max_size=len(CONFIG_FIELDS)).flatmap(
    lambda keys: st.fixed_dictionaries({k: FIELD_VALUES[k] for k in keys})
)


def _direct(changes: dict[str, Any]) -> tuple[AssistConfig, LimiterConfig]:
    """The same change built without build_config: the dataclasses' own constructors (ValueError if out of range)."""
    cfg = BASE.with_spring(changes["spring"]) if "spring" in changes else BASE
    law = {k: v for k, v in changes.items() if k in LAW_FIELDS}
    if "assist_mode" in changes:
        law["mode"] = AssistMode(changes["assist_mode"])
    if "q_variant" in changes:
        law["q_variant"] = QVariant(changes["q_variant"])
    if "standstill_mode" in changes:
        law["standstill_mode"] = AssistMode(changes["standstill_mode"])
    if "estimate_load" in changes:
        law["estimate_load"] = changes["estimate_load"]
    lim = {LIMIT_KEYS[k]: v for k, v in changes.items() if k in LIMIT_KEYS}
    return replace(cfg, **law), replace(LIMITS, **lim)


@given(CHANGES)
def test_a_change_builds_what_the_constructors_build_and_the_config_body_round_trips(changes: dict[str, Any]) -> None:
    try:
        expected = _direct(changes)
    except ValueError:
        with pytest.raises(Invalid):
            build_config(BASE, LIMITS, changes)
        return
    cfg, lim = build_config(BASE, LIMITS, changes)
    assert (cfg, lim) == expected
    body = config_dict(cfg, lim, stable=None, forced=False)
    for key, value in changes.items():
        assert body[key] == value, key
    # the GET body, sent back as a change from the defaults, gives the same configuration
    again = build_config(BASE, LIMITS, {k: body[k] for k in CONFIG_FIELDS})
    assert again == (cfg, lim)
    assert config_dict(*again, stable=None, forced=False) == body


def test_the_config_body_names_every_field_and_the_guards_verdict() -> None:
    body = config_dict(BASE, LIMITS, stable=True, forced=False)
    assert set(CONFIG_FIELDS) <= set(body)
    assert (body["stable"], body["forced_unstable"]) == (True, False)
    assert body["torque_limit_nm"] == LIMITS.max_abs_nm and body["torque_slew_nm_per_s"] == LIMITS.max_slew_nm_per_s
    assert body["safe_ramp_s"] == LIMITS.safe_ramp_s and body["sample_hz"] == BASE.sample_hz
    assert body["assist_mode"] == BASE.mode.value and body["q_variant"] == BASE.q_variant.value
    assert body["spring_stiffness_nm_per_rad"] == BASE.plant.spring_stiffness_nm_per_rad
    assert body["discretization"] == BASE.discretization
    assert config_dict(BASE, LIMITS, stable=False, forced=True)["forced_unstable"] is True


def test_no_change_is_the_same_configuration() -> None:
    assert build_config(BASE, LIMITS, {}) == (BASE, LIMITS)


@pytest.mark.parametrize(
    "changes, words",
    [
        ([], "must be an object"),
        ({"omega_c": 8.0}, "unknown field(s) ['omega_c']"),
        ({"omega_c_hz": "8"}, "omega_c_hz must be a number, got str"),
        ({"omega_c_hz": True}, "must be a number, got bool"),
        ({"torque_limit_nm": None}, "torque_limit_nm must be a number"),
        ({"omega_c_hz": math.nan}, "omega_c_hz must be finite"),
        ({"torque_slew_nm_per_s": math.inf}, "torque_slew_nm_per_s must be finite"),
        ({"safe_ramp_s": -math.inf}, "safe_ramp_s must be finite"),
        ({"torque_limit_nm": TORQUE_LIMIT_CEILING_NM + 0.1}, "max_abs_nm must be within"),
        ({"torque_limit_nm": 0.0}, "max_abs_nm must be within"),
        ({"safe_ramp_s": SAFE_RAMP_MAX_S * 2}, "safe_ramp_s must be within"),
        ({"torque_slew_nm_per_s": -1.0}, "max_slew_nm_per_s must be finite and > 0"),
        ({"proportional_gain": 20.5}, "proportional_gain must be within"),
        ({"assist_mode": "turbo"}, "assist_mode must be one of"),
        ({"spring": "C"}, "spring must be one of"),
        ({"q_variant": 1}, "q_variant must be one of"),
        ({"standstill_mode": "bicycle"}, "standstill_mode must be a standstill law"),
        ({"standstill_mode": "turbo"}, "standstill_mode must be one of"),
        ({"estimate_load": 1}, "estimate_load must be true or false"),
        ({"handover_speed_m_s": 1.0, "handover_hysteresis_m_s": 1.5}, "handover_hysteresis_m_s must be below"),
        ({"seat_load_kg": 16.0}, "seat_load_kg must be within"),
        ({"sample_hz": 500.0}, "sample_hz is fixed while the loop runs"),
        ({"sample_hz": "1000"}, "sample_hz must be a number"),
    ],
)
def test_bad_changes_are_invalid_with_a_clear_message(changes: Any, words: str) -> None:
    with pytest.raises(Invalid) as refused:
        build_config(BASE, LIMITS, changes)
    assert words in str(refused.value.detail)


def test_the_same_sample_rate_and_integer_values_are_accepted() -> None:
    cfg, lim = build_config(BASE, LIMITS, {"sample_hz": int(BASE.sample_hz), "torque_limit_nm": 4, "omega_c_hz": 8})
    assert (cfg.omega_c_hz, lim.max_abs_nm) == (8.0, 4.0) and cfg.sample_hz == BASE.sample_hz
    assert isinstance(lim.max_abs_nm, float)


def test_a_change_keeps_what_it_does_not_name() -> None:
    base = replace(BASE, omega_c_hz=5.0, proportional_gain=2.0)
    limits = LimiterConfig(max_abs_nm=3.0, max_slew_nm_per_s=150.0, safe_ramp_s=0.02)
    cfg, lim = build_config(base, limits, {"torque_slew_nm_per_s": 300.0, "q_lead": 0.5})
    assert cfg == replace(base, q_lead=0.5) and lim == replace(limits, max_slew_nm_per_s=300.0)


# --- the stability guard ---------------------------------------------------------------------

UNSTABLE_FREE = replace(BASE, omega_c_hz=25.0, mode=AssistMode.DOB)
"""Unstable on the free handlebar (tests/server/api/test_api.py: the 409 of ω_c 25 Hz)."""
UNSTABLE_ENVELOPE = replace(BASE, omega_c_hz=8.0, mode=AssistMode.DOB, target_inertia_kgm2=TABLE_I_IDEAL.inertia_kgm2,
                            target_damping_nms_per_rad=TABLE_I_IDEAL.viscous_nms_per_rad).with_spring("B")
"""The paper's DOB at 8 Hz: stable on the free handlebar, unstable in the bike's envelope."""


def _max_abs(report: Any) -> float:
    return max(math.hypot(r, i) for r, i in report.poles)


def test_the_default_configuration_passes_the_guard() -> None:
    verdict = check_stability(BASE, force=False)
    assert verdict.stable and verdict.free.stable and verdict.robust.stable_everywhere
    assert "free handlebar |z| = " in verdict.describe() and "envelope worst margin" in verdict.describe()


def test_unstable_on_the_free_handlebar_is_refused_with_its_pole_unless_forced() -> None:
    verdict = judge(UNSTABLE_FREE)
    assert not verdict.free.stable and not verdict.stable
    with pytest.raises(Unstable) as refused:
        check_stability(UNSTABLE_FREE, force=False, what="ω_c 25 Hz", request_id=7)
    detail = refused.value.detail
    pole = detail["least_stable_pole"]
    re, im = verdict.free.least_stable
    assert pole["pole"] == [re, im] and pole["abs"] == pytest.approx(math.hypot(re, im)) and pole["abs"] > 1.0
    assert pole["plane"] == "z" and pole["freq_hz"] == verdict.free.least_stable_freq_hz
    assert detail["envelope_point"] is None and detail["request_id"] == 7
    assert detail["message"].startswith("refused: ω_c 25 Hz would be unstable on the free handlebar")
    assert f"|z| = {math.hypot(re, im):.6f}" in detail["message"] and '"force": true' in detail["message"]
    forced = check_stability(UNSTABLE_FREE, force=True)
    assert not forced.stable


def test_unstable_in_the_envelope_only_is_refused_naming_the_point() -> None:
    verdict = judge(UNSTABLE_ENVELOPE)
    assert verdict.free.stable and not verdict.robust.stable_everywhere and not verdict.stable
    with pytest.raises(Unstable) as refused:
        check_stability(UNSTABLE_ENVELOPE, force=False)
    detail = refused.value.detail
    assert "on the bike's envelope at" in detail["message"]
    assert detail["envelope_point"] == verdict.robust.worst.as_dict()["point"] == detail["robust"]["worst_case"]["point"]
    assert detail["least_stable_pole"] == dict(verdict.robust.worst.as_dict()["pole"])
    assert detail["envelope_point"]["mass_kg"] < 10.0
    assert detail["robust"]["stable_everywhere"] is False and detail["robust"]["grid"] is None
    assert check_stability(UNSTABLE_ENVELOPE, force=True) is not None


def test_pole_bodies_are_the_reports_numbers() -> None:
    report = judge(UNSTABLE_FREE).free
    body = pole_report_dict(report, sample_hz=1000.0)
    assert body["poles"] == [[r, i] for r, i in report.poles] and body["stable"] is False
    assert body["max_abs"] == pytest.approx(_max_abs(report)) and body["max_abs"] > 1.0
    assert body["sample_hz"] == 1000.0 and body["least_stable"]["plane"] == "z"
    assert body["stability_margin"] == report.stability_margin and body["rigid_body_poles"] == report.rigid_body_poles
    continuous = pole_report_dict(report)
    assert "sample_hz" not in continuous and "max_abs" not in continuous and continuous["least_stable"]["plane"] == "s"
    detail = pole_detail(report, None)
    assert detail["damping"] == report.least_stable_damping and detail["stability_margin"] == report.stability_margin


# --- parameter sets in a change ------------------------------------------------------------------

NO_LOAD = BUILTIN["table_I_no_load"]


def _store(name: str) -> Any:
    if name in BUILTIN:
        return BUILTIN[name]
    raise NotAvailable(f"no parameter set {name!r}")


def test_a_parameter_set_is_resolved_by_name_or_taken_as_is() -> None:
    assert resolve_parameter_set(NO_LOAD, None) is NO_LOAD
    assert resolve_parameter_set("table_I_no_load", _store) is NO_LOAD
    for value, words in ((3, "must be the name of a parameter set, got int"), (None, "got NoneType")):
        with pytest.raises(Invalid, match=words):
            resolve_parameter_set(value, _store)
    with pytest.raises(Invalid, match="needs the parameter-set store"):
        resolve_parameter_set("table_I", None)
    with pytest.raises(Invalid, match="no parameter set 'nope'"):
        resolve_parameter_set("nope", _store)


def test_resolved_changes_replace_only_the_name() -> None:
    plain = {"omega_c_hz": 4.0}
    assert resolved_changes(plain, None) is plain
    out = resolved_changes({"omega_c_hz": 4.0, PARAMETER_SET: "table_I_no_load"}, _store)
    assert out == {"omega_c_hz": 4.0, PARAMETER_SET: NO_LOAD}
    with pytest.raises(Invalid):
        resolved_changes({PARAMETER_SET: "nope"}, _store)


def test_a_set_replaces_the_model_moves_an_unassisted_target_keeps_a_chosen_one_and_is_named_while_unchanged() -> None:
    assert BASE.target_is_unassisted  # the shipped default: the DOB renders the model itself
    cfg = with_parameter_set(BASE, NO_LOAD)
    assert plant_values(cfg.plant) == NO_LOAD.values()
    assert cfg.plant.ideal == BASE.plant.ideal
    # the unassisted target follows the new model (still no assist on that bike) ...
    assert cfg.target_is_unassisted and cfg.target_inertia_kgm2 == pytest.approx(
        NO_LOAD.loaded.inertia_kgm2 + NO_LOAD.motor.inertia_kgm2, rel=1e-12)
    assert cfg.target_inertia_kgm2 < BASE.target_inertia_kgm2
    # ... and a target the user chose stays
    chosen = replace(BASE, target_inertia_kgm2=0.3, target_damping_nms_per_rad=0.1)
    kept = with_parameter_set(chosen, NO_LOAD)
    assert (kept.target_inertia_kgm2, kept.target_damping_nms_per_rad) == (0.3, 0.1) and not kept.target_is_unassisted
    assert running_set_name(cfg.plant) == "table_I_no_load"
    values = plant_values(cfg.plant)
    assert set(values) == {"k_nm_per_rad", "J_H_kgm2", "C_H_nms_per_rad", "f_H_nm", "J_M_kgm2", "C_M_nms_per_rad", "f_M_nm"}
    assert values["k_nm_per_rad"] == cfg.plant.spring_stiffness_nm_per_rad and values["J_M_kgm2"] == cfg.plant.motor.inertia_kgm2
    assert values["J_H_kgm2"] == cfg.plant.loaded.inertia_kgm2 and values["f_M_nm"] == cfg.plant.motor.coulomb_nm
    assert values["C_H_nms_per_rad"] == cfg.plant.loaded.viscous_nms_per_rad and values["f_H_nm"] == cfg.plant.loaded.coulomb_nm
    assert values["C_M_nms_per_rad"] == cfg.plant.motor.viscous_nms_per_rad


def test_the_set_is_applied_first_and_a_spring_sent_with_it_wins() -> None:
    cfg, _ = build_config(BASE, LIMITS, {"spring": "A", PARAMETER_SET: "table_I_no_load"}, resolve_set=_store)
    assert cfg.plant.spring_stiffness_nm_per_rad == BASE.with_spring("A").plant.spring_stiffness_nm_per_rad
    assert cfg.plant.loaded == NO_LOAD.loaded
    body = config_dict(cfg, LIMITS, stable=None, forced=False)
    assert body["parameter_set"] == running_set_name(cfg.plant)
    only_set, _ = build_config(BASE, LIMITS, {PARAMETER_SET: NO_LOAD})
    assert config_dict(only_set, LIMITS, stable=None, forced=False)["parameter_set"] == "table_I_no_load"
    with pytest.raises(Invalid, match="unknown field"):
        build_config(BASE, LIMITS, {"parameter_sets": "table_I"})


def test_a_model_equal_to_a_builtin_set_is_named_after_it_and_an_edited_one_is_not() -> None:
    assert running_set_name(BASE.plant) == "table_I"
    assert running_set_name(BASE.with_spring("A").plant) == "table_I_spring_A"
    edited = replace(BASE.plant, spring_stiffness_nm_per_rad=BASE.plant.spring_stiffness_nm_per_rad * 1.01)
    assert running_set_name(edited) is None
    renamed = with_parameter_set(BASE, replace(NO_LOAD, name="mine"))
    assert running_set_name(renamed.plant) == "mine"
    assert running_set_name(renamed.with_spring("A").plant) is None or running_set_name(renamed.with_spring("A").plant) != "mine"


def test_set_plants_are_immutable() -> None:
    import dataclasses

    plant = with_parameter_set(BASE, NO_LOAD).plant
    with pytest.raises(dataclasses.FrozenInstanceError):
        plant.parameter_set = "x"  # type: ignore[misc]


def test_guard_verdicts_are_immutable() -> None:
    """The server caches verdicts and hands the same one to every caller (server.loop.stability_guard)."""
    import dataclasses

    verdict = judge(BASE)
    with pytest.raises(dataclasses.FrozenInstanceError):
        verdict.free = verdict.free  # type: ignore[misc]


def test_the_bicycle_law_is_judged_on_the_rolling_bike_too() -> None:
    accepted = check_stability(replace(BASE, mode=AssistMode.BICYCLE), force=False)
    assert accepted.rolling is not None and accepted.rolling.stable_everywhere and accepted.stable
    assert "rolling envelope" in accepted.describe()
    assert judge(BASE).rolling is None  # the standstill laws: the standstill guard as before
    feeding_the_load_back = replace(BASE, mode=AssistMode.BICYCLE, load_share=0.4)
    with pytest.raises(Unstable) as refused:
        check_stability(feeding_the_load_back, force=False)
    detail = refused.value.detail
    assert "on the rolling bike at" in detail["message"] and detail["rolling"]["stable_everywhere"] is False
    assert detail["envelope_point"]["margin_per_s"] > 0
    assert not check_stability(feeding_the_load_back, force=True).stable  # forced: applied, still unstable
