"""What a live run leaves behind (issue 25): a recording with a hole fails the run, and the
configuration of before — an edited model without a name included — is put back exactly.

Rows are really lost: a real `powersteer serve` (its own process, a telemetry ring of 1 024 rows,
about 1 s at 1 kHz) is stopped with SIGSTOP for 2 s while a live run records, so the loop process
(not stopped) overwrites rows the server's telemetry pump has not read. The supervision is set
slower than the stall (ramp 5 s, latch 10 s), so the loop goes on assisting as before and the
hole is the only fault. The restore is checked on an in-process server (real uvicorn, loopback).
Nothing here asserts timing.
"""

from __future__ import annotations

import json
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from server.recording.mcap import read_mcap
from tests.server.conftest import LiveServer, start_server, test_settings
from tests.server.processes import ServerProcess, wait_for

RING_ROWS = 1024
STALL_S = 2.0
"""Longer than the ring holds at 1 kHz: its oldest unread rows are overwritten."""
LOSSY_ENV = {"POWERSTEER_TELEMETRY_CAPACITY": str(RING_ROWS), "POWERSTEER_SUPERVISOR_RAMP_S": "5",
             "POWERSTEER_SUPERVISOR_LATCH_S": "10", "POWERSTEER_SIM_WORKERS": "0",
             "POWERSTEER_CAPTURES_ENABLED": "false"}  # a capture window of 10 s does not fit a ring of 1 s
FINAL = ("done", "failed", "cancelled", "interrupted")

BIKE2 = {"k_nm_per_rad": 25, "J_H_kgm2": 0.65, "C_H_nms_per_rad": 0.3, "f_H_nm": 0.2,
         "J_M_kgm2": 0.0035, "C_M_nms_per_rad": 0.003, "f_M_nm": 0.08}
"""A bike of its own (as tests/server/api/test_parameter_sets_api.py)."""
SPRING_A_PUBLISHED = 16.0711


def _final(http: httpx.Client, location: str, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while (body := http.get(location).json())["status"] not in FINAL:
        assert time.monotonic() < deadline, f"run did not finish: {body}"
        time.sleep(0.1)
    return body


def _edit_an_identified_model(http: httpx.Client, headers: dict[str, str] | None = None) -> dict[str, Any]:
    """A parameter set of its own, then its spring changed: a model no set names (GET /api/config)."""
    headers = headers or {}
    r = http.post("/api/parameter-sets", json={"name": "bike2", **BIKE2, "overwrite": True}, headers=headers)
    assert r.status_code in (200, 201), r.text
    r = http.patch("/api/config", json={"parameter_set": "bike2", "force": True}, headers=headers)
    assert r.status_code == 200, r.text
    r = http.patch("/api/config", json={"spring": "A", "force": True}, headers=headers)
    assert r.status_code == 200, r.text
    cfg = http.get("/api/config").json()
    assert cfg["parameter_set"] is None and cfg["plant"] == {**BIKE2, "k_nm_per_rad": SPRING_A_PUBLISHED}, cfg
    return dict(cfg)


def _stall(server: ServerProcess) -> None:
    """The whole server stops (a swapped-out or hung process); the loop process ticks on."""
    server.signal(signal.SIGSTOP)
    try:
        time.sleep(STALL_S)
    finally:
        server.signal(signal.SIGCONT)


def _lost_events(mcap: Path) -> tuple[list[int], dict[str, Any]]:
    """The ticks each telemetry_lost event of a recording reports, and its recorder_closed totals."""
    rec = read_mcap(mcap)
    assert rec.complete
    lost = [int(re.match(r"(\d+) ticks", e["detail"]).group(1))  # type: ignore[union-attr]
            for e in rec.events if e["kind"] == "telemetry_lost"]
    closed = [json.loads(e["detail"]) for e in rec.events if e["kind"] == "recorder_closed"]
    assert len(closed) == 1
    return lost, closed[0]


def _download(http: httpx.Client, url: str, path: Path) -> Path:
    r = http.get(url)
    assert r.status_code == 200, r.text
    path.write_bytes(r.content)
    return path


@pytest.fixture(scope="module")
def lossy() -> Iterator[ServerProcess]:
    server = ServerProcess(env=LOSSY_ENV)
    try:
        yield server
    finally:
        server.stop()


def test_a_live_experiment_that_lost_telemetry_rows_fails_and_its_recording_says_so(lossy: ServerProcess, tmp_path: Path) -> None:
    http = lossy.http
    before = http.get("/api/config").json()
    r = http.post("/api/experiments", json={"condition": "1", "duration_s": 6.0, "realtime": True})
    assert r.status_code == 202, r.text
    location = r.headers["Location"]
    # progress > 0: the run waits for its condition to end (no request to the loop in flight)
    wait_for(lambda: http.get(location).json()["progress"] > 0.0, 60.0, "the condition recording", 0.02)
    _stall(lossy)
    body = _final(http, location)
    assert body["status"] == "failed", body
    lost = body["recording"]["rows_lost"]
    assert lost > 0 and body["recording"]["overflow_count"] == 0 and body["recording"]["error"] is None
    assert f"{lost} ticks lost" in body["error"] and "telemetry ring" in body["error"], body["error"]
    assert body["summary"]["recording"]["rows_lost"] == lost  # the analysis ran; the status says why it failed
    # the recording says so: where (telemetry_lost events) and how many (its closing totals)
    events, closed = _lost_events(_download(http, f"{location}/data.mcap", tmp_path / "run.mcap"))
    assert sum(events) == lost and closed["rows_lost"] == lost
    t = np.array([float(line.split(",")[0]) for line in http.get(f"{location}/data.csv").text.splitlines()[1:]])
    missing = round((t[-1] - t[0]) / 1e-3) + 1 - len(t)
    assert missing >= lost  # the hole is in the file's time axis too (not joined over)
    assert http.get("/api/config").json() == before  # and the configuration is back


@pytest.mark.slow
def test_a_live_identification_that_lost_telemetry_rows_fails_says_so_and_restores_an_edited_model(
        lossy: ServerProcess, tmp_path: Path) -> None:
    http = lossy.http
    before = _edit_an_identified_model(http)
    r = http.post("/api/identification", json={"kind": "spring", "realtime": True})
    assert r.status_code == 202, r.text
    location = r.headers["Location"]

    def ramping() -> bool:  # the test's torque ramp is on: the run waits for the test to end
        return (http.get(location).json()["current_test"] == "spring"
                and abs(http.get("/api/state").json()["assist_torque_nm"] or 0.0) > 0.0)

    wait_for(ramping, 60.0, "the spring test's ramp", 0.02)
    _stall(lossy)
    body = _final(http, location)
    assert body["status"] == "failed", body
    found = re.search(r"the spring test lost (\d+) ticks: the loop's telemetry ring overwrote them", body["error"] or "")
    assert found, body["error"]
    lost = int(found.group(1))
    assert lost > 0
    assert body["parameters"] is None  # a test with a hole is not fitted
    assert body["files"]["data.mcap"]
    events, closed = _lost_events(_download(http, f"{location}/data.mcap", tmp_path / "ident.mcap"))
    assert sum(events) == lost and closed["rows_lost"] == lost
    assert http.get("/api/config").json() == before  # the edited model, field for field


# --- the restore, on an in-process server ----------------------------------------------------------


@pytest.fixture(scope="module")
def live() -> Iterator[LiveServer]:
    server, stop = start_server(test_settings(token="integrity-token"))
    try:
        yield server
    finally:
        stop()


def test_an_edited_model_without_a_name_is_restored_exactly_after_a_live_run(live: LiveServer, tmp_path: Path) -> None:
    c, auth = live.client, live.auth()
    before = _edit_an_identified_model(c, auth)
    configs_before = live.loop.current_configs()
    # a run that changes the model's spring, the law, the target and the mode for its duration
    custom = {"mass_kg": 5.0, "assist_mode": "off", "spring": "B", "omega_c_hz": 5.0, "duration_s": 0.5,
              "law": {"target_inertia_kgm2": 0.7, "target_damping_nms_per_rad": 0.4}}
    r = c.post("/api/experiments", json={"custom": custom, "realtime": True, "force": True}, headers=auth)
    assert r.status_code == 202, r.text
    location = r.headers["Location"]
    body = _final(c, location)
    assert body["status"] == "done", body
    configs = read_mcap(_download(c, f"{location}/data.mcap", tmp_path / "run.mcap")).configs
    during = [m["config"] for m in configs if m["config"]["spring"] == "B"]  # the run's own configuration
    assert during and during[-1]["omega_c_hz"] == 5.0 and during[-1]["target_inertia_kgm2"] == 0.7
    assert during[-1]["plant"] == {**BIKE2, "k_nm_per_rad": during[-1]["spring_stiffness_nm_per_rad"]}
    after = c.get("/api/config").json()
    assert after == before, {k: (before[k], after.get(k)) for k in before if before[k] != after.get(k)}
    assert live.loop.current_configs() == configs_before  # the model object too: no set's name given to it


def test_the_ground_knobs_that_did_nothing_are_refused(live: LiveServer) -> None:
    c, auth = live.client, live.auth()
    before = c.get("/api/sim").json()
    assert not {"wheelbase_m", "steering_axis_tilt_deg", "scrub_speed_ref_m_s"} & set(before["ground"])
    for body in ({"ground": {"wheelbase_m": 1.2}}, {"steering_axis_tilt_deg": 10.0}, {"ground": {"scrub_speed_ref_m_s": 1.0}}):
        r = c.patch("/api/sim", json=body, headers=auth)
        assert r.status_code == 422, (body, r.text)
        knob = next(iter(body["ground"])) if "ground" in body else "steering_axis_tilt_deg"
        assert knob in r.text and ("unknown" in r.text or "extra_forbidden" in r.text), r.text  # the schema's refusal names it
    assert c.get("/api/sim").json() == before
