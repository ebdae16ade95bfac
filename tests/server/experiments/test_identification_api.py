"""/api/identification on a real uvicorn server with its worker processes: identify the simulated
bike at a mass and spring other than the paper's, save the result as a parameter set, switch the
controller to it, and verify (issue 15's workflow, end to end)."""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from controller.parameter_sets import PARAMETER_NAMES
from server.recording.mcap import read_mcap
from tests.server.conftest import LiveServer, start_server, test_settings

TOKEN = "ident-token"
TOLERANCE = {"k_nm_per_rad": 0.03, "J_H_kgm2": 0.05, "J_M_kgm2": 0.10, "C_H_nms_per_rad": 0.25,
             "C_M_nms_per_rad": 0.25, "f_H_nm": 0.25, "f_M_nm": 0.25}
"""The issue's accuracy bars, relative to the simulated truth."""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    live, stop = start_server(test_settings(data_dir=tmp_path_factory.mktemp("data"), token=TOKEN, captures_enabled=False))
    try:
        yield live
    finally:
        stop()


def _final(live: LiveServer, location: str, timeout_s: float = 180.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while (body := live.client.get(location).json())["status"] not in ("done", "failed", "cancelled"):
        assert 0.0 <= body["progress"] <= 1.0
        assert time.monotonic() < deadline, body
        time.sleep(0.1)
    return body


def _identify(live: LiveServer, body: dict[str, Any]) -> dict[str, Any]:
    r = live.client.post("/api/identification", json=body, headers=live.auth())
    assert r.status_code == 202, r.text
    return _final(live, r.headers["Location"])


@pytest.mark.slow
def test_identify_save_switch_verify(server: LiveServer) -> None:
    live, c = server, server.client
    sim_before = c.get("/api/sim").json()
    assert c.patch("/api/sim", json={"mass_kg": 6.0, "spring": "A"}, headers=live.auth()).status_code == 200
    try:
        truth = c.get("/api/sim").json()["truth"]
        body = _identify(live, {"kind": "all", "seed": 11})
        assert body["status"] == "done", body
        assert body["engine"] == "batch" and body["truth"] == truth
        params = body["parameters"]
        covered = 0
        for name in PARAMETER_NAMES:
            est, true = params[name], truth[name]
            assert abs(est["value"] - true) <= TOLERANCE[name] * abs(true), (name, est, true)
            lo, hi = est["ci95"]
            assert lo <= est["value"] <= hi
            covered += lo <= true <= hi
        assert covered >= 6, (covered, params, truth)  # the intervals cover the truth (99 % in the fits' own study)
        assert [p["kind"] for p in body["protocols"]] == ["spring", "motor", "handlebar"]
        assert "Clamp the handlebar" in body["protocols"][0]["instructions"]
        assert set(body["fit"]) == {"spring", "motor", "handlebar"} and body["fit"]["spring"]["r_squared"] > 0.99
        # files: Fig 7, the frequency response, the recording of every test
        location = f"/api/identification/{body['id']}"
        for name in ("twist.png", "frequency-response.png"):
            png = c.get(f"{location}/{name}")
            assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n", name
        rows = list(csv.reader(io.StringIO(c.get(f"{location}/data.csv").text)))
        expected_rows = sum(round(p["duration_s"] * 1000) for p in body["protocols"])
        assert len(rows) - 1 == expected_rows
        rec = read_mcap(live.app.state.identification.run_dir(body["id"]) / "run.mcap")
        assert rec.complete and rec.rows.shape[0] == expected_rows
        assert [e["cause"] for e in rec.events if e["kind"] == "identification_test"] == ["spring", "motor", "handlebar"]
        # the same request again: the same numbers (a pure function of the simulated bike and the seed)
        again = _identify(live, {"kind": "all", "seed": 11})
        assert again["parameters"] == params
        # save, switch, verify
        saved = c.post("/api/parameter-sets", json={"name": "bike-6kg-A", "from_identification": body["id"]}, headers=live.auth())
        assert saved.status_code == 201, saved.text
        got = c.get("/api/parameter-sets/bike-6kg-A").json()
        for name in PARAMETER_NAMES:
            assert got[name] == pytest.approx(params[name]["value"], rel=1e-12), name
        switched = c.patch("/api/config", json={"parameter_set": "bike-6kg-A"}, headers=live.auth())
        assert switched.status_code == 200, switched.text  # the default (unassisted) target follows the model
        cfg = switched.json()
        assert cfg["parameter_set"] == "bike-6kg-A" and cfg["stable"] is True
        assert cfg["target_inertia_kgm2"] == pytest.approx(params["J_H_kgm2"]["value"] + params["J_M_kgm2"]["value"])
    finally:
        c.patch("/api/config", json={"parameter_set": "table_I"}, headers=live.auth())
        c.patch("/api/sim", json={k: sim_before[k] for k in ("mass_kg", "spring")}, headers=live.auth())


def test_a_single_test_identifies_only_its_parameters(server: LiveServer) -> None:
    body = _identify(server, {"kind": "spring"})
    assert body["status"] == "done", body
    params = body["parameters"]
    assert params["k_nm_per_rad"] is not None
    assert all(params[name] is None for name in PARAMETER_NAMES if name != "k_nm_per_rad")
    assert server.client.get(f"/api/identification/{body['id']}/frequency-response.png").status_code == 404  # no chirp run


@pytest.mark.parametrize("body", [{"kind": "everything"}, {"kind": "all", "mass_kg": 99.0}, {"kind": "all", "seed": -1},
                                  {"kind": "all", "bogus": 1}, {}])
def test_bad_requests_are_422(server: LiveServer, body: dict[str, Any]) -> None:
    r = server.client.post("/api/identification", json=body, headers=server.auth())
    assert r.status_code == 422, r.text


def test_writes_need_the_token_and_unknown_runs_404(server: LiveServer) -> None:
    assert server.client.post("/api/identification", json={"kind": "spring"}).status_code == 401
    assert server.client.get("/api/identification/ident-20000101-000000-abcdef").status_code == 404
    assert server.client.post("/api/parameter-sets", json={"name": "x", "from_identification": "ident-20000101-000000-abcdef"},
                              headers=server.auth()).status_code == 404


def test_the_live_run_stops_a_test_whose_spring_twists_too_far(server: LiveServer) -> None:
    """On the live loop (realtime) with the bar NOT clamped — the operator forgot: the spring test's
    travel limit stops it in the safe state, the run fails with that cause, and the configuration is put back."""
    live, c = server, server.client
    before = c.get("/api/config").json()
    r = c.post("/api/identification", json={"kind": "spring", "realtime": True}, headers=live.auth())
    assert r.status_code == 202, r.text
    assert r.json()["engine"] == "live"
    # unclamp the sim's bar once the spring test has clamped it: like a clamp that slips
    deadline = time.monotonic() + 30.0
    while c.get(r.headers["Location"]).json()["current_test"] != "spring" and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.3)
    c.patch("/api/sim", json={"handlebar_held": False}, headers=live.auth())
    body = _final(live, r.headers["Location"])
    assert body["status"] == "failed", body
    assert "injection_limit" in body["error"] and "travel" in body["error"]
    safety = c.get("/api/status").json()["safety"]
    assert safety["safe_state"] is True and safety["cause"] == "injection_limit"
    assert c.get("/api/config").json() == before
    assert c.post("/api/reset", headers=live.auth()).json()["safe_state"] is False
    assert np.isfinite(c.get("/api/state").json()["theta_h_rad"])


def test_one_live_run_at_a_time_whatever_its_kind(server: LiveServer) -> None:
    """A live identification and a live experiment would fight over the bike (and restore each
    other's settings): while one drives the live loop the other is refused 409, naming it."""
    live, c = server, server.client
    r = c.post("/api/identification", json={"kind": "spring", "realtime": True}, headers=live.auth())
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    try:
        refused = c.post("/api/experiments", json={"condition": "1", "realtime": True, "duration_s": 1.0}, headers=live.auth())
        assert refused.status_code == 409, refused.text
        assert run_id in refused.text and "identification" in refused.text
        # a batch experiment does not touch the live loop: it runs
        batch = c.post("/api/experiments", json={"condition": "1", "duration_s": 1.0}, headers=live.auth())
        assert batch.status_code == 202, batch.text
    finally:
        c.post(f"/api/identification/{run_id}/cancel", headers=live.auth())
    assert _final(live, r.headers["Location"])["status"] == "cancelled"


def test_an_integral_float_seed_is_accepted_and_starts_are_documented(server: LiveServer) -> None:
    """Was: {"seed": 6918.0} (an integer for JSON Schema) answered 422 (schemathesis: schema-valid request rejected)."""
    r = server.client.post("/api/identification", json={"kind": "spring", "seed": 6918.0}, headers=server.auth())
    assert r.status_code == 202, r.text
    assert r.json()["kind"] == "spring"
    assert server.client.post(r.headers["Location"] + "/cancel", headers=server.auth()).status_code == 200
    responses = server.client.get("/openapi.json").json()["paths"]["/api/identification"]["post"]["responses"]
    assert {"202", "400", "401", "403", "409", "422", "429", "503"} <= set(responses)
