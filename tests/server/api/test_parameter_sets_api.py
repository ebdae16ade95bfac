"""Parameter sets as configuration (issue 15) against a real uvicorn server on loopback with the real
SimBike: the store behind /api/parameter-sets, switching the controller's model with PATCH /api/config
{"parameter_set"}, the analysis of a set not yet running, and the simulated bike's truth in /api/sim."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from controller.analysis import frequency_response
from controller.assist import DEFAULT_TARGET_DAMPING_NMS_PER_RAD, DEFAULT_TARGET_INERTIA_KGM2, AssistConfig, AssistMode
from controller.params import TABLE_I_IDEAL, AxisParams, PlantParams
from hwio.sim import SimBike
from server.api.auth import FailedAttempts
from server.parameter_store import IdentifiedParameters
from tests.server.conftest import LiveServer, start_server, test_settings

TOKEN = "parameter-sets-token"
PARAMETER_NAMES = ("k_nm_per_rad", "J_H_kgm2", "C_H_nms_per_rad", "f_H_nm", "J_M_kgm2", "C_M_nms_per_rad", "f_M_nm")

TABLE_I_PUBLISHED = {"k_nm_per_rad": 33.6805, "J_H_kgm2": 0.783815, "C_H_nms_per_rad": 0.340948, "f_H_nm": 0.269411,
                     "J_M_kgm2": 0.002975, "C_M_nms_per_rad": 0.002530, "f_M_nm": 0.095591}
"""The paper's Table I (spring B), as printed."""
SPRING_A_PUBLISHED = 16.0711
"""Spring A's identified stiffness, N·m/rad (Section II-D)."""

BIKE2 = {"k_nm_per_rad": 25, "J_H_kgm2": 0.65, "C_H_nms_per_rad": 0.3, "f_H_nm": 0.2,
         "J_M_kgm2": 0.0035, "C_M_nms_per_rad": 0.003, "f_M_nm": 0.08}
"""Another bike (k as an integer on purpose: JSON has one number type)."""
BIKE2_UNASSISTED = {"target_inertia_kgm2": BIKE2["J_H_kgm2"] + BIKE2["J_M_kgm2"],
                    "target_damping_nms_per_rad": BIKE2["C_H_nms_per_rad"] + BIKE2["C_M_nms_per_rad"]}
"""The felt handlebar = that bike's own (the shipped no-assist default, for bike 2): the guard accepts it."""
HEAVY = {**TABLE_I_PUBLISHED, "J_H_kgm2": 0.5}
"""Table I with a lighter handlebar: with Table I's no-assist target kept (sent with the switch) the DOB
would add inertia, and the envelope guard refuses it. (Without a target the unassisted one follows the model.)"""
DEFAULT_TARGET = {"target_inertia_kgm2": DEFAULT_TARGET_INERTIA_KGM2, "target_damping_nms_per_rad": DEFAULT_TARGET_DAMPING_NMS_PER_RAD}


@pytest.fixture(scope="module")
def live() -> Iterator[LiveServer]:
    server, stop = start_server(test_settings(token=TOKEN))
    server.app.state.failed_tokens = FailedAttempts(free=1_000_000)  # the token test sends wrong tokens on purpose
    try:
        yield server
    finally:
        stop()


@pytest.fixture(autouse=True)
def _table_i(live: LiveServer) -> Iterator[None]:
    """Every test starts and ends on Table I with the default target, the demo's sim knobs, no lookup."""
    def restore() -> None:
        r = live.client.patch("/api/config", json={"parameter_set": "table_I", **DEFAULT_TARGET, "force": True}, headers=live.auth())
        assert r.status_code == 200, r.text
        r = live.client.patch("/api/sim", json={"mass_kg": 10.0, "spring": "B", "spring_stiffness_nm_per_rad": None}, headers=live.auth())
        assert r.status_code == 200, r.text
        live.app.state.identification_lookup = None

    restore()
    yield
    restore()


def _sets_dir(live: LiveServer) -> Path:
    return Path(live.settings.data_dir) / "parameter_sets"


def _files(live: LiveServer) -> list[str]:
    d = _sets_dir(live)
    return sorted(p.name for p in d.iterdir()) if d.exists() else []


def _save(live: LiveServer, name: str, values: dict[str, float], **extra: Any) -> Any:
    return live.client.post("/api/parameter-sets", json={"name": name, **values, **extra}, headers=live.auth())


def _delete(live: LiveServer, name: str) -> Any:
    return live.client.delete(f"/api/parameter-sets/{name}", headers=live.auth())


def _patch(live: LiveServer, body: dict[str, Any]) -> Any:
    return live.client.patch("/api/config", json=body, headers=live.auth())


def _direct_config(values: dict[str, float], running: dict[str, Any]) -> AssistConfig:
    """The configuration GET /api/config describes, with the model built from `values` by the
    dataclasses' own constructors (not through build_config or a stored set)."""
    plant = PlantParams(
        loaded=AxisParams(values["J_H_kgm2"], values["C_H_nms_per_rad"], values["f_H_nm"]),
        ideal=TABLE_I_IDEAL,
        motor=AxisParams(values["J_M_kgm2"], values["C_M_nms_per_rad"], values["f_M_nm"]),
        spring_stiffness_nm_per_rad=float(values["k_nm_per_rad"]),
    )
    law = ("omega_c_hz", "proportional_gain", "sample_hz", "discretization", "target_inertia_kgm2", "target_damping_nms_per_rad",
           "q_lead", "injected_damping_nms_per_rad", "velocity_filter_hz", "friction_compensation_nm", "friction_velocity_rad_s")
    return AssistConfig(plant=plant, mode=AssistMode(running["assist_mode"]), q_variant=running["q_variant"],
                        **{k: running[k] for k in law})


CURVES = ("ideal", "target", "with_mass", "closed_loop", "closed_loop_discrete")
F_QUERY = {"f_min_hz": 0.05, "f_max_hz": 200.0, "n": 60}


def _assert_same_response(body: dict[str, Any], cfg: AssistConfig) -> None:
    f = np.logspace(math.log10(F_QUERY["f_min_hz"]), math.log10(F_QUERY["f_max_hz"]), F_QUERY["n"])
    direct = frequency_response(cfg, f)
    assert body["f_hz"] == pytest.approx(direct["f_hz"], rel=1e-12)
    for curve in CURVES:
        for field in ("mag_db", "phase_deg"):
            got = np.array([np.nan if v is None else v for v in body[curve][field]])
            want = np.asarray(direct[curve][field], dtype=float)  # type: ignore[index]
            assert np.array_equal(np.isnan(got), np.isnan(want)), (curve, field)
            ok = ~np.isnan(want)
            np.testing.assert_allclose(got[ok], want[ok], rtol=1e-9, atol=1e-9, err_msg=f"{curve}.{field}")


def _largest_gain_difference_db(a: dict[str, Any], b: dict[str, Any], curve: str = "closed_loop_discrete") -> float:
    pairs = [(x, y) for x, y in zip(a[curve]["mag_db"], b[curve]["mag_db"]) if x is not None and y is not None]
    return max(abs(x - y) for x, y in pairs)


# --- the store -------------------------------------------------------------------------------------------


def test_the_list_has_table_i_as_published_and_names_the_running_set(live: LiveServer) -> None:
    body = live.client.get("/api/parameter-sets").json()
    sets = {s["name"]: s for s in body["sets"]}
    assert {"table_I", "table_I_spring_A", "table_I_no_load"} <= set(sets)
    table_i = sets["table_I"]
    assert table_i["builtin"] is True and table_i["source"] == "paper" and table_i["mass_kg"] == 10.0
    assert {k: table_i[k] for k in PARAMETER_NAMES} == TABLE_I_PUBLISHED
    assert sets["table_I_spring_A"]["k_nm_per_rad"] == SPRING_A_PUBLISHED
    assert {k: sets["table_I_spring_A"][k] for k in PARAMETER_NAMES if k != "k_nm_per_rad"} == \
        {k: v for k, v in TABLE_I_PUBLISHED.items() if k != "k_nm_per_rad"}
    assert body["running"] == {"name": "table_I", "values": TABLE_I_PUBLISHED}
    cfg = live.client.get("/api/config").json()
    assert cfg["parameter_set"] == "table_I" and cfg["plant"] == TABLE_I_PUBLISHED


def test_save_get_delete_round_trip_with_a_file_a_person_can_read(live: LiveServer) -> None:
    r = _save(live, "bike2", BIKE2, mass_kg=7.5, description="the blue bike",
              ci95={"k_nm_per_rad": [24.5, 25.5]})
    assert r.status_code == 201, r.text
    saved = r.json()
    assert saved["builtin"] is False and saved["source"] == "user" and saved["identification_id"] is None
    assert {k: saved[k] for k in PARAMETER_NAMES} == BIKE2 and saved["ci95"] == {"k_nm_per_rad": [24.5, 25.5]}
    # the file: plain indented JSON, named after the set, holding what was sent
    path = _sets_dir(live) / "bike2.json"
    text = path.read_text(encoding="utf-8")
    assert "\n  " in text  # indented for a person
    on_disk = json.loads(text)
    assert on_disk["name"] == "bike2" and on_disk["mass_kg"] == 7.5 and on_disk["description"] == "the blue bike"
    assert {k: on_disk[k] for k in PARAMETER_NAMES} == BIKE2
    assert _files(live) == ["bike2.json"]  # no temporary file left behind
    assert live.client.get("/api/parameter-sets/bike2").json() == saved
    listed = [s["name"] for s in live.client.get("/api/parameter-sets").json()["sets"]]
    assert listed[-1] == "bike2" and listed.index("table_I") < listed.index("bike2")
    # an existing name: 409 without overwrite, the file untouched; replaced with it
    r = _save(live, "bike2", {**BIKE2, "k_nm_per_rad": 26.0})
    assert r.status_code == 409 and "overwrite" in r.json()["detail"]
    assert path.read_text(encoding="utf-8") == text
    r = _save(live, "bike2", {**BIKE2, "k_nm_per_rad": 26.0}, overwrite=True)
    assert r.status_code == 201, r.text
    assert json.loads(path.read_text(encoding="utf-8"))["k_nm_per_rad"] == 26.0 and _files(live) == ["bike2.json"]
    # a file a person edited is read as edited
    edited = {**json.loads(path.read_text(encoding="utf-8")), "description": "edited by hand"}
    path.write_text(json.dumps(edited), encoding="utf-8")
    assert live.client.get("/api/parameter-sets/bike2").json()["description"] == "edited by hand"
    assert _delete(live, "bike2").json() == {"deleted": "bike2"}
    assert not path.exists()
    assert live.client.get("/api/parameter-sets/bike2").status_code == 404
    assert _delete(live, "bike2").status_code == 404


def test_concurrent_saves_of_one_new_name_leave_one_winner_and_a_whole_file(live: LiveServer) -> None:
    n = 8
    barrier = threading.Barrier(n)

    def save(i: int) -> tuple[int, float]:
        with httpx.Client(base_url=live.url, timeout=10.0) as client:
            barrier.wait()
            body = {"name": "raced", **BIKE2, "k_nm_per_rad": 20.0 + i}
            return client.post("/api/parameter-sets", json=body, headers=live.auth()).status_code, body["k_nm_per_rad"]

    with ThreadPoolExecutor(n) as pool:
        results = list(pool.map(save, range(n)))
    try:
        winners = [k for code, k in results if code == 201]
        assert len(winners) == 1 and sorted(code for code, _ in results) == [201] + [409] * (n - 1)
        assert json.loads((_sets_dir(live) / "raced.json").read_text())["k_nm_per_rad"] == winners[0]
        assert _files(live) == ["raced.json"]
    finally:
        _delete(live, "raced")


def test_a_file_that_is_not_a_set_is_listed_as_unreadable_and_refused(live: LiveServer) -> None:
    d = _sets_dir(live)
    d.mkdir(parents=True, exist_ok=True)
    (d / "broken.json").write_text('{"name": "broken", "k_nm_per_rad": 25', encoding="utf-8")
    (d / "renamed.json").write_text(json.dumps({"name": "other", **BIKE2}), encoding="utf-8")
    try:
        body = live.client.get("/api/parameter-sets").json()
        assert {u["file"] for u in body["unreadable"]} == {"broken.json", "renamed.json"}
        assert not {"broken", "renamed", "other"} & {s["name"] for s in body["sets"]}
        r = live.client.get("/api/parameter-sets/renamed")
        assert r.status_code == 422 and "other" in r.json()["detail"]
        assert _patch(live, {"parameter_set": "broken"}).status_code == 422
        assert _save(live, "broken", BIKE2).status_code == 409  # not overwritten silently
    finally:
        for name in ("broken.json", "renamed.json"):
            (d / name).unlink()


def test_built_in_sets_cannot_be_saved_over_or_deleted(live: LiveServer) -> None:
    for overwrite in (False, True):
        r = _save(live, "table_I", BIKE2, overwrite=overwrite)
        assert r.status_code == 409 and "built-in" in r.json()["detail"]
    r = _delete(live, "table_I")
    assert r.status_code == 409 and "built-in" in r.json()["detail"]
    assert _files(live) == []
    assert {k: live.client.get("/api/parameter-sets/table_I").json()[k] for k in PARAMETER_NAMES} == TABLE_I_PUBLISHED


BAD_BODIES = {
    "a path in the name": {"name": "../escape", **BIKE2},
    "a hidden name": {"name": ".hidden", **BIKE2},
    "a space": {"name": "my bike", **BIKE2},
    "too long": {"name": "x" * 65, **BIKE2},
    "k below range": {"name": "soft", **BIKE2, "k_nm_per_rad": 0.5},
    "negative J_H": {"name": "neg", **BIKE2, "J_H_kgm2": -0.1},
    "a number as text": {"name": "text", **BIKE2, "J_M_kgm2": "0.003"},
    "a value missing": {"name": "partial", **{k: v for k, v in BIKE2.items() if k != "f_M_nm"}},
    "an unknown field": {"name": "extra", **BIKE2, "colour": "blue"},
    "values and an identification": {"name": "both", **BIKE2, "from_identification": "run-1"},
    "an interval upside down": {"name": "ci", **BIKE2, "ci95": {"k_nm_per_rad": [26.0, 24.0]}},
    "an interval of an unknown parameter": {"name": "ci2", **BIKE2, "ci95": {"k": [24.0, 26.0]}},
    "a mass out of range": {"name": "mass", **BIKE2, "mass_kg": 80.0},
}


@pytest.mark.parametrize("body", list(BAD_BODIES.values()), ids=list(BAD_BODIES))
def test_a_bad_set_is_a_422_and_nothing_is_written(live: LiveServer, body: dict[str, Any]) -> None:
    r = live.client.post("/api/parameter-sets", json=body, headers=live.auth())
    assert r.status_code == 422, r.text
    assert _files(live) == []


def test_a_non_finite_value_is_a_422(live: LiveServer) -> None:
    text = json.dumps({"name": "nan", **BIKE2}).replace('"J_H_kgm2": 0.65', '"J_H_kgm2": NaN')
    assert "NaN" in text
    r = live.client.post("/api/parameter-sets", content=text, headers={**live.auth(), "Content-Type": "application/json"})
    assert r.status_code == 422 and _files(live) == []


def test_names_in_the_path_are_validated(live: LiveServer) -> None:
    assert live.client.get("/api/parameter-sets/no_such_set").status_code == 404
    assert live.client.get("/api/parameter-sets/.hidden").status_code == 422
    assert live.client.get("/api/parameter-sets/" + "x" * 65).status_code == 422


def test_writes_need_the_token(live: LiveServer) -> None:
    assert live.client.post("/api/parameter-sets", json={"name": "bike2", **BIKE2}).status_code == 401
    assert _files(live) == []
    assert _save(live, "bike2", BIKE2).status_code == 201
    try:
        assert live.client.delete("/api/parameter-sets/bike2").status_code == 401
        assert (_sets_dir(live) / "bike2.json").exists()
        assert live.client.patch("/api/config", json={"parameter_set": "bike2"}).status_code == 401
        assert live.client.get("/api/config").json()["parameter_set"] == "table_I"
        assert live.client.patch("/api/sim", json={"spring_stiffness_nm_per_rad": 20.0}).status_code == 401
    finally:
        _delete(live, "bike2")


def test_saving_an_identification_run(live: LiveServer) -> None:
    """Without an identification engine there is no run (404); with one plugged in (the lookup the
    lifespan provides), what it identified is saved and the rest is the running model's."""
    r = live.client.post("/api/parameter-sets", json={"name": "ident", "from_identification": "run-1"}, headers=live.auth())
    assert r.status_code == 404 and "no such identification run" in r.json()["detail"]
    identified = {"k_nm_per_rad": {"value": 27.0, "ci95": [26.5, 27.5]}, "J_H_kgm2": {"value": 0.7, "ci95": [0.68, 0.72]},
                  "C_H_nms_per_rad": None, "f_H_nm": None, "J_M_kgm2": None, "C_M_nms_per_rad": None, "f_M_nm": None}
    runs = {"run-1": IdentifiedParameters(parameters=identified, mass_kg=6.0, description="spring and handlebar")}
    live.app.state.identification_lookup = runs.get
    r = live.client.post("/api/parameter-sets", json={"name": "ident", "from_identification": "run-1"}, headers=live.auth())
    assert r.status_code == 201, r.text
    try:
        saved = r.json()
        assert saved["source"] == "identified" and saved["identification_id"] == "run-1" and saved["mass_kg"] == 6.0
        assert saved["k_nm_per_rad"] == 27.0 and saved["J_H_kgm2"] == 0.7
        assert saved["ci95"] == {"k_nm_per_rad": [26.5, 27.5], "J_H_kgm2": [0.68, 0.72]}
        for name in ("C_H_nms_per_rad", "f_H_nm", "J_M_kgm2", "C_M_nms_per_rad", "f_M_nm"):
            assert saved[name] == TABLE_I_PUBLISHED[name], name  # the running model's
        assert live.client.post("/api/parameter-sets", json={"name": "ident2", "from_identification": "run-2"},
                                headers=live.auth()).status_code == 404
    finally:
        _delete(live, "ident")


# --- switching the controller's model ------------------------------------------------------------------


def test_switching_to_a_set_changes_the_model_the_loop_runs(live: LiveServer) -> None:
    assert _save(live, "bike2", BIKE2).status_code == 201
    try:
        table_i_response = live.client.get("/api/analysis/frequency-response", params=F_QUERY).json()
        r = _patch(live, {"parameter_set": "bike2", **BIKE2_UNASSISTED})
        assert r.status_code == 200, r.text
        cfg = r.json()
        assert cfg["parameter_set"] == "bike2" and cfg["plant"] == BIKE2
        assert cfg["spring"] == "custom" and cfg["spring_stiffness_nm_per_rad"] == 25.0 and cfg["stable"] is True
        assert live.client.get("/api/config").json() == cfg
        assert live.client.get("/api/parameter-sets").json()["running"] == {"name": "bike2", "values": BIKE2}
        # the analysis of the running configuration is the loop built directly from bike 2's values
        running_response = live.client.get("/api/analysis/frequency-response", params=F_QUERY).json()
        _assert_same_response(running_response, _direct_config(BIKE2, cfg))
        assert _largest_gain_difference_db(running_response, table_i_response) > 1.0  # the comparison can tell them apart
        # a set not running, analysed: Table I's model under the running law, whose unassisted
        # target follows the model as it would on a switch (Table I's own J_H + J_M, C_H + C_M)
        preview = live.client.get("/api/analysis/frequency-response", params={**F_QUERY, "parameter_set": "table_I"}).json()
        _assert_same_response(preview, _direct_config(TABLE_I_PUBLISHED, {**cfg, **DEFAULT_TARGET}))
        assert live.client.get("/api/analysis/frequency-response", params={"parameter_set": "nope"}).status_code == 422
        # the loop process itself runs it (its status snapshot is rewritten at least every 50 ticks)
        deadline = time.monotonic() + 10.0
        while (live.client.get("/api/status").json()["loop_config"] or {}).get("parameter_set") != "bike2":
            assert time.monotonic() < deadline, "the loop process does not report bike2"
            time.sleep(0.05)
        assert live.client.get("/api/status").json()["loop_config"]["plant"] == BIKE2
        # the running set can be neither overwritten nor deleted
        r = _save(live, "bike2", {**BIKE2, "J_H_kgm2": 0.7}, overwrite=True)
        assert r.status_code == 409 and "running" in r.json()["detail"]
        assert _delete(live, "bike2").status_code == 409
        assert json.loads((_sets_dir(live) / "bike2.json").read_text())["J_H_kgm2"] == 0.65
    finally:
        _patch(live, {"parameter_set": "table_I", **DEFAULT_TARGET, "force": True})
        assert _delete(live, "bike2").status_code == 200


def test_an_unstable_set_is_refused_with_nothing_changed_unless_forced(live: LiveServer) -> None:
    assert _save(live, "heavy", HEAVY).status_code == 201
    try:
        before = live.client.get("/api/config").json()
        r = _patch(live, {"parameter_set": "heavy", **DEFAULT_TARGET})
        assert r.status_code == 409, r.text
        assert r.json()["detail"]["message"].startswith("refused:") and '"force": true' in r.json()["detail"]["message"]
        assert live.client.get("/api/config").json() == before
        # the guard's verdict the analysis gives beforehand agrees
        robust = live.client.get("/api/analysis/robustness", params={"parameter_set": "heavy", **DEFAULT_TARGET, "search": "guard", "grid": False}).json()
        assert robust["stable_everywhere"] is False
        r = _patch(live, {"parameter_set": "heavy", **DEFAULT_TARGET, "force": True})
        assert r.status_code == 200, r.text
        assert r.json()["parameter_set"] == "heavy" and r.json()["forced_unstable"] is True
    finally:
        _patch(live, {"parameter_set": "table_I", **DEFAULT_TARGET, "force": True})
        _delete(live, "heavy")


def test_an_unknown_set_is_a_422_with_nothing_changed(live: LiveServer) -> None:
    before = live.client.get("/api/config").json()
    r = _patch(live, {"parameter_set": "no_such_set"})
    assert r.status_code == 422 and "no_such_set" in r.text
    assert _patch(live, {"parameter_set": "../x"}).status_code == 422
    assert live.client.get("/api/config").json() == before


def test_a_spring_sent_with_a_set_replaces_its_k_in_either_order(live: LiveServer) -> None:
    assert _save(live, "bike2", BIKE2).status_code == 201
    try:
        expected = {**BIKE2, "k_nm_per_rad": SPRING_A_PUBLISHED}
        for body in ({"parameter_set": "bike2", "spring": "A", **BIKE2_UNASSISTED},
                     {"spring": "A", **BIKE2_UNASSISTED, "parameter_set": "bike2"}):
            r = _patch(live, {**body, "force": True})
            assert r.status_code == 200, r.text
            cfg = r.json()
            assert cfg["plant"] == expected and cfg["spring"] == "A"
            assert cfg["parameter_set"] is None  # no set has these values
            _patch(live, {"parameter_set": "table_I", **DEFAULT_TARGET, "force": True})
    finally:
        _delete(live, "bike2")


def test_a_spring_change_names_the_built_in_set_the_model_then_is(live: LiveServer) -> None:
    r = _patch(live, {"spring": "A"})
    assert r.status_code == 200, r.text
    assert r.json()["parameter_set"] == "table_I_spring_A"
    assert r.json()["plant"] == {**TABLE_I_PUBLISHED, "k_nm_per_rad": SPRING_A_PUBLISHED}
    r = _patch(live, {"spring": "B"})
    assert r.json()["parameter_set"] == "table_I" and r.json()["plant"] == TABLE_I_PUBLISHED


# --- the simulated bike's truth --------------------------------------------------------------------------


def test_the_sim_reports_its_truth_and_it_follows_mass_and_spring(live: LiveServer) -> None:
    sim = live.client.get("/api/sim").json()
    assert sim["truth"] == SimBike(live.loop.sim_config).true_parameters()
    assert sim["truth"] == SimBike(mass_kg=10.0, spring="B").true_parameters()
    assert sim["truth"]["k_nm_per_rad"] == TABLE_I_PUBLISHED["k_nm_per_rad"]
    assert sim["truth"]["J_H_kgm2"] == pytest.approx(TABLE_I_PUBLISHED["J_H_kgm2"], rel=1e-12)  # the demo's 10 kg is Table I's
    r = live.client.patch("/api/sim", json={"mass_kg": 4.5, "spring_stiffness_nm_per_rad": 27.5}, headers=live.auth())
    assert r.status_code == 200, r.text
    truth = SimBike(mass_kg=4.5, spring="B", spring_stiffness_nm_per_rad=27.5).true_parameters()
    assert r.json()["truth"] == truth and r.json()["spring_stiffness_nm_per_rad"] == 27.5
    assert live.client.get("/api/sim").json()["truth"] == truth
    assert truth["J_H_kgm2"] < TABLE_I_PUBLISHED["J_H_kgm2"]  # less load, lighter bar
    for bad in ({"spring_stiffness_nm_per_rad": 0.5}, {"spring_stiffness_nm_per_rad": "27"}, {"spring_stiffness_nm_per_rad": 5000.0}):
        assert live.client.patch("/api/sim", json=bad, headers=live.auth()).status_code == 422, bad
    assert live.client.get("/api/sim").json()["truth"] == truth  # nothing changed
    r = live.client.patch("/api/sim", json={"spring_stiffness_nm_per_rad": None, "spring": "A"}, headers=live.auth())
    assert r.status_code == 200, r.text
    assert r.json()["truth"]["k_nm_per_rad"] == SPRING_A_PUBLISHED and r.json()["spring_stiffness_nm_per_rad"] is None
