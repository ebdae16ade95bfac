"""/api/sweeps against a real uvicorn server (loopback) and its real worker processes.

Short conditions (2 s) keep the module fast; nothing here asserts timing.
"""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Iterator
from typing import Any

import pytest

from controller.conditions import named_condition
from server.experiments.offline import point_metrics, resolve, run_condition
from tests.server.conftest import LiveServer, start_server, test_settings

TOKEN = "sweep-token"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    live, stop = start_server(test_settings(data_dir=tmp_path_factory.mktemp("data"), token=TOKEN, captures_enabled=False))
    try:
        yield live
    finally:
        stop()


def _post(live: LiveServer, body: dict[str, Any]) -> Any:
    return live.client.post("/api/sweeps", json=body, headers=live.auth())


def _final(live: LiveServer, location: str, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while (body := live.client.get(location).json())["status"] not in ("done", "failed", "cancelled"):
        assert 0.0 <= body["progress"] <= 1.0 and len(body["rows"]) == body["points_done"]
        assert time.monotonic() < deadline, body
        time.sleep(0.05)
    return body


def test_two_knob_sweep_rows_table_and_heatmap(server: LiveServer) -> None:
    live = server
    grid = {"omega_c_hz": [2.0, 6.0], "mass_kg": [5.0, 10.0]}
    r = _post(live, {"base": {"condition": "3", "duration_s": 4.0}, "grid": grid})
    assert r.status_code == 202, r.text
    location = r.headers["Location"]
    assert location == f"/api/sweeps/{r.json()['id']}"
    body = _final(live, location)
    assert body["status"] == "done", body
    rows = body["rows"]
    assert [(row["omega_c_hz"], row["mass_kg"]) for row in rows] == [(2.0, 5.0), (2.0, 10.0), (6.0, 5.0), (6.0, 10.0)]
    base, limits = live.app.state.loop.current_configs()
    for row in rows:
        verdict = live.app.state.loop.stability.verdict(resolve(named_condition("3", duration_s=4.0, omega_c_hz=row["omega_c_hz"]),
                                                                base, limits).config)
        assert row["stable"] is verdict.stable  # the guard of PATCH /api/config, point by point
        assert row["guard_margin"] == verdict.robust.worst.margin  # its worst-case margin, ran or not
        assert (row["guard_margin"] > 0.0) is verdict.robust.stable_everywhere
        if not row["stable"]:  # refused: a row, no run, not an error
            assert row["ran"] is False and row["rider_torque_rms_nm"] is None and "envelope" in row["guard"]
            continue
        # the point is the pure function of its spec: the same numbers when run here, in the test process
        spec = named_condition("3", duration_s=4.0, omega_c_hz=row["omega_c_hz"])
        from dataclasses import replace

        spec = replace(spec, mass_kg=row["mass_kg"])
        expected = point_metrics(run_condition(resolve(spec, base, limits, seed=0), keep_rows=False).summary)
        assert row["ran"] is True
        for key, value in expected.items():
            assert row[key] == value, key
    assert [row["stable"] for row in rows] == [True, True, False, False]  # 6 Hz: unstable on the empty seat
    assert rows[1]["rider_torque_rms_nm"] > rows[0]["rider_torque_rms_nm"]  # the heavier load needs more torque
    table = list(csv.DictReader(io.StringIO(live.client.get(f"{location}/table.csv").text)))
    assert [float(t["omega_c_hz"]) for t in table] == [row["omega_c_hz"] for row in rows]
    assert [t["stable"] for t in table] == ["True", "True", "False", "False"]
    assert float(table[0]["rider_torque_rms_nm"]) == rows[0]["rider_torque_rms_nm"] and table[2]["rider_torque_rms_nm"] == ""
    png = live.client.get(f"{location}/heatmap.png", params={"metric": "assist_torque_rms_nm"})
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert live.client.get(f"{location}/heatmap.png", params={"metric": "nope"}).status_code == 422
    assert any(s["id"] == body["id"] and "rows" not in s for s in live.client.get("/api/sweeps").json())


def test_knobs_of_every_kind_reach_the_run(server: LiveServer) -> None:
    """A rider parameter, a tyre knob and the seed: each changes what the point measures."""
    grid = {"rider_params.amplitude_deg": [10.0, 30.0], "tyre_torsional_stiffness_nm_per_rad": [5.0, 40.0], "seed": [0, 3]}
    r = _post(server, {"base": {"condition": "2", "duration_s": 6.0}, "grid": grid})
    assert r.status_code == 202, r.text
    body = _final(server, r.headers["Location"])
    assert body["status"] == "done" and len(body["rows"]) == 8
    rms = {(row["rider_params.amplitude_deg"], row["tyre_torsional_stiffness_nm_per_rad"], row["seed"]): row["rider_torque_rms_nm"]
           for row in body["rows"]}
    assert rms[(30.0, 40.0, 0)] > rms[(10.0, 40.0, 0)]  # a wider stroke takes more torque
    assert rms[(30.0, 40.0, 0)] != rms[(30.0, 5.0, 0)]  # the tyre contact matters
    assert rms[(30.0, 40.0, 0)] != rms[(30.0, 40.0, 3)]  # the noise is the seed's


@pytest.mark.parametrize("body", [
    {"base": {"condition": "3"}, "grid": {}},
    {"base": {"condition": "3"}, "grid": {"warp_drive": [1.0]}},
    {"base": {"condition": "3"}, "grid": {"omega_c_hz": []}},
    {"base": {"condition": "3"}, "grid": {"mass_kg": [5.0, 99.0]}},
    {"base": {"condition": "3"}, "grid": {"omega_c_hz": [0.01]}},
    {"base": {"condition": "3"}, "grid": {"rider_params.amplitude_deg": [1000.0]}},
    {"base": {"condition": "3"}, "grid": {"omega_c_hz": list(range(1, 51)), "mass_kg": list(range(41)), "seed": [0, 1]}},
    {"base": {"condition": "3", "sequence": ["1"]}, "grid": {"omega_c_hz": [2.0]}},
    {"base": {"condition": "3"}, "grid": {"omega_c_hz": ["2"]}},
    {"grid": {"omega_c_hz": [2.0]}},
])
def test_bad_sweeps_are_422_and_start_nothing(server: LiveServer, body: dict[str, Any]) -> None:
    before = len(server.client.get("/api/sweeps").json())
    r = _post(server, body)
    assert r.status_code == 422, (body, r.text)
    assert len(server.client.get("/api/sweeps").json()) == before


def test_writes_need_the_token(server: LiveServer) -> None:
    assert server.client.post("/api/sweeps", json={"base": {"condition": "3"}, "grid": {"omega_c_hz": [2.0]}}).status_code == 401
    assert server.client.get("/api/sweeps/sweep-20000101-000000-abcdef").status_code == 404
    assert server.client.get("/api/sweeps/..%2F..%2Fetc").status_code == 404


def test_cancel_keeps_the_rows_so_far_and_downloads_wait_for_the_end(server: LiveServer) -> None:
    live = server
    r = _post(live, {"base": {"condition": "3", "duration_s": 30.0}, "grid": {"seed": list(range(40))}})
    assert r.status_code == 202, r.text
    location = r.headers["Location"]
    early = live.client.get(f"{location}/table.csv")
    assert early.status_code == 409 and early.headers.get("retry-after") == "1"
    while live.client.get(location).json()["points_done"] < 1:
        time.sleep(0.02)
    cancelled = live.client.post(f"{location}/cancel", headers=live.auth())
    assert cancelled.status_code == 200
    body = _final(live, location)
    assert body["status"] == "cancelled"
    assert 1 <= body["points_done"] < body["points"] == 40
    table = list(csv.DictReader(io.StringIO(live.client.get(f"{location}/table.csv").text)))
    assert len(table) == body["points_done"]
    # the workers are free again: a new sweep runs to the end
    again = _post(live, {"base": {"condition": "1", "duration_s": 1.0}, "grid": {"seed": [0, 1]}})
    assert _final(live, again.headers["Location"])["status"] == "done"


def test_the_grid_is_typed_knob_by_knob(server: LiveServer) -> None:
    """Was: any knob name of the pattern with any of float/int/str/bool values in the schema
    (e.g. estimate_load: ["yes"] schema-valid, refused by the engine); now each knob's values
    have its type and range, and an integral float is an integer (seed 3.0 was refused)."""
    spec = server.client.get("/openapi.json").json()["components"]["schemas"]["SweepIn"]["properties"]["grid"]
    assert spec["additionalProperties"] is False
    assert spec["properties"]["estimate_load"]["items"]["type"] == "boolean"
    assert spec["properties"]["omega_c_hz"]["items"]["minimum"] == 0.5
    assert spec["properties"]["rider_params.cones"]["items"]["type"] == "integer"
    assert _post(server, {"base": {"condition": "3"}, "grid": {"estimate_load": ["yes"]}}).status_code == 422
    r = _post(server, {"base": {"condition": "1", "duration_s": 0.5}, "grid": {"seed": [3.0]}, "seed": 2.0})
    assert r.status_code == 202, r.text
    assert _final(server, r.headers["Location"])["status"] == "done"
