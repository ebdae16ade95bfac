"""/api/experiments and /api/captures against a real uvicorn server (loopback) with the real SimBike.

Most runs are batch runs (the default "realtime": false: worker processes, the live demo untouched)
with short durations so the module stays fast; nothing here asserts timing.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.assist import AssistConfig
from controller.conditions import named_condition
from server.experiments.offline import resolve, run_condition
from server.recording.csv_file import read_csv_rows
from server.recording.mcap import read_mcap
from tests.server.conftest import LiveServer, start_server, test_settings

TOKEN = "exp-token"
ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def exp_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data_dir = tmp_path_factory.mktemp("data")
    live, stop = start_server(test_settings(data_dir=data_dir, token=TOKEN, capture_seconds=2.0, capture_post_s=0.2))
    try:
        yield live
    finally:
        stop()


def _post(live: LiveServer, body: dict[str, Any]) -> Any:
    return live.client.post("/api/experiments", json=body, headers=live.auth())


def _wait_final(live: LiveServer, location: str, timeout_s: float = 90.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    progress = []
    while True:
        body = live.client.get(location).json()
        progress.append(body["progress"])
        if body["status"] in ("done", "failed", "cancelled", "interrupted"):
            assert all(0.0 <= p <= 1.0 for p in progress)
            return body
        assert time.monotonic() < deadline, f"experiment did not finish: {body}"
        time.sleep(0.05)


def _rows_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def _csv(live: LiveServer, location: str) -> np.ndarray:
    r = live.client.get(f"{location}/data.csv")
    assert r.status_code == 200, r.text
    return np.array([[float(v) for v in line.split(",")] for line in r.text.splitlines()[1:]])


def test_sequence_end_to_end_recording_beside_the_live_demo(exp_server: LiveServer) -> None:
    """A batch run: each condition a pure function of its spec in a worker process; the live demo untouched."""
    live, c = exp_server, exp_server.client
    before_cfg = c.get("/api/config").json()
    before_sim = c.get("/api/sim").json()
    ticks_before = c.get("/api/status").json()["ticks"]
    # condition 3 with the torque-sensor law: it assists and the envelope guard accepts it
    seq = {"sequence": ["1", "2", "3"], "duration_s": 4.0, "assist_mode": "proportional", "proportional_gain": 1.0}
    r = _post(live, seq)
    assert r.status_code == 202, r.text
    location = r.headers["Location"]
    run_id = r.json()["id"]
    assert location == f"/api/experiments/{run_id}"
    assert r.json()["engine"] == "batch" and r.json()["realtime"] is False
    body = _wait_final(live, location)
    assert body["status"] == "done", body
    summary = body["summary"]
    names = [cnd["name"] for cnd in summary["conditions"]]
    assert names == ["1", "2", "3"]
    for cond in summary["conditions"]:
        assert cond["n_samples"] >= 1900  # 4 s − 2 s settle at 1 kHz
        lo, hi = cond["rider_torque_range_nm"]
        assert math.isfinite(lo) and math.isfinite(hi) and lo < hi
        assert cond["tracking_error_deg"] is not None  # the sim's aim is known
        assert cond["estimate_error_nm"] is not None
    assert summary["conditions"][0]["assist_torque_nm"]["peak"] == 0.0  # assist off
    assert summary["conditions"][2]["assist_torque_nm"]["peak"] > 0.1  # assist on
    assert [v["name"] for v in summary["verdicts"]] == ["1", "2", "3"]
    assert summary["recording"]["overflow_count"] == 0
    assert body["files"] == {"data.csv": True, "data.mcap": True, "comparison.png": True, "frequency-response": False}
    # the live demo ran on meanwhile, untouched: its configuration, its bike, its pacing
    assert c.get("/api/config").json() == before_cfg
    after_sim = c.get("/api/sim").json()
    assert {k: after_sim[k] for k in ("mass_kg", "spring", "rider_profile", "rider_params")} == \
        {k: before_sim[k] for k in ("mass_kg", "spring", "rider_profile", "rider_params")}
    status = c.get("/api/status").json()
    assert status["free_run"] is False and status["ticks"] > ticks_before
    assert not any(e["kind"] in ("config_changed", "sim_changed") and "experiment" in str(e["cause"]) for e in status["events"])
    # downloads
    png = c.get(f"{location}/comparison.png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    mcap = c.get(f"{location}/data.mcap")
    assert mcap.status_code == 200 and mcap.content[:5] == b"\x89MCAP"
    csv_rows = _csv(live, location)
    # recording round trip: the MCAP's rows are the CSV's, and each condition's rows are what the pure
    # function gives when run here, in the test process, from the same spec and configuration
    run_dir = live.app.state.experiments.run_dir(run_id)
    rec = read_mcap(run_dir / "run.mcap")
    assert rec.complete
    assert _rows_equal(rec.rows, csv_rows) and _rows_equal(read_csv_rows(run_dir / "ticks.csv"), csv_rows)
    base, limits = live.app.state.loop.current_configs()
    offset = 0
    for _i, name in enumerate(["1", "2", "3"]):
        law = {"assist_mode": "proportional", "proportional_gain": 1.0} if name == "3" else {}
        expected = run_condition(resolve(named_condition(name, duration_s=4.0, **law), base, limits, seed=0)).rows
        got = csv_rows[offset:offset + expected.shape[0]].copy()
        got[:, 0] -= got[0, 0]
        assert _rows_equal(got[:, 1:], expected[:, 1:]), f"condition {name}"
        assert np.allclose(got[:, 0], expected[:, 0], atol=1e-9)
        offset += expected.shape[0]
    assert offset == csv_rows.shape[0]
    kinds = [e["kind"] for e in rec.events]
    assert kinds.count("condition_start") == 3 and "recorder_closed" in kinds
    meta = rec.metadata["powersteer.run"]
    assert meta["run_id"] == run_id and meta["software"]["version"] and meta["start_time_utc"]
    assert meta["engine"] == "batch" and meta["seed"] == 0
    assert [cnd["name"] for cnd in meta["conditions"]] == ["1", "2", "3"]
    assert meta["conditions"][2]["assist_mode"] == "proportional" and meta["conditions"][0]["assist_mode"] == "off"
    assert [r["condition"]["name"] for r in meta["resolved"]] == ["1", "2", "3"]
    assert meta["resolved"][2]["config"]["assist_mode"] == "proportional"
    assert rec.configs, "the configuration in force is recorded"
    # listed
    listed = c.get("/api/experiments").json()
    assert any(e["id"] == run_id and e["status"] == "done" for e in listed)


def test_same_spec_same_rows_whatever_the_demo_does_and_in_parallel(exp_server: LiveServer) -> None:
    """Determinism (issue 12): condition 3 twice, with the live demo's mass and rider changed in
    between, and twice more started at once: four identical recordings; another seed differs."""
    live, c = exp_server, exp_server.client
    body = {"condition": 3, "duration_s": 3.0}  # a number, as a script sends it
    first = _post(live, body)
    assert first.status_code == 202, first.text
    assert _wait_final(live, first.headers["Location"])["status"] == "done"
    sim_before = c.get("/api/sim").json()
    try:
        assert c.patch("/api/sim", json={"mass_kg": 3.0, "rider_profile": "sine"}, headers=live.auth()).status_code == 200
        second = _post(live, body)
        both = [_post(live, body), _post(live, body)]  # two at once
        other_seed = _post(live, {**body, "seed": 7})
        for r in (second, *both, other_seed):
            assert r.status_code == 202, r.text
            assert _wait_final(live, r.headers["Location"])["status"] == "done"
    finally:
        c.patch("/api/sim", json={k: sim_before[k] for k in ("mass_kg", "rider_profile", "rider_params")}, headers=live.auth())
    reference = _csv(live, first.headers["Location"])
    for r in (second, *both):
        assert _rows_equal(_csv(live, r.headers["Location"]), reference)
    assert not _rows_equal(_csv(live, other_seed.headers["Location"]), reference)  # the noise is the seed's


def test_downloads_wait_for_the_end_of_the_run(exp_server: LiveServer) -> None:
    """A download while the run is going is a 409 with Retry-After, never a partial file."""
    live, c = exp_server, exp_server.client
    r = _post(live, {"condition": "3", "duration_s": 60.0})
    assert r.status_code == 202, r.text
    location = r.headers["Location"]
    seen_409 = False
    while True:
        status = c.get(location).json()["status"]
        got = c.get(f"{location}/data.csv")
        if status in ("queued", "running", "analysing") and got.status_code == 409:
            seen_409 = True
            assert got.headers.get("retry-after") == "1" and "complete when it has ended" in got.text
        if got.status_code == 200:
            break
        assert got.status_code == 409, got.text
        time.sleep(0.02)
    assert seen_409, "the run ended before a download could be tried"
    assert c.get(location).json()["status"] == "done"
    assert int(got.headers["content-length"]) == len(got.content)
    rows = np.array([line.split(",") for line in got.text.splitlines()[1:]], dtype=float)
    assert rows.shape[0] == int(round((1.5 + 60.0) * 1000))  # hold + the condition, every tick


def test_forced_paper_dob_trips_the_oscillation_monitor_in_the_batch_run(exp_server: LiveServer) -> None:
    """The paper's law (target = the empty handlebar, ω_c 8 Hz) limit-cycles against the sticking
    tyre: the envelope guard refuses it; forced, the run's own loop ends it in the safe state with
    cause "oscillation" and the recording keeps it — while the live loop, not involved, assists on."""
    live, c = exp_server, exp_server.client
    before_cfg = c.get("/api/config").json()
    paper = AssistConfig().with_paper_target()
    law = {"target_inertia_kgm2": paper.target_inertia_kgm2, "target_damping_nms_per_rad": paper.target_damping_nms_per_rad}
    body = {"condition": "3", "duration_s": 6.0, "omega_c_hz": 8.0, "law": law}
    refused = _post(live, body)
    assert refused.status_code == 409, refused.text
    r = _post(live, {**body, "force": True})
    assert r.status_code == 202, r.text
    final = _wait_final(live, r.headers["Location"])
    assert final["status"] == "done", final
    assert final["conditions"][0]["law"] == law
    cond = final["summary"]["conditions"][0]
    assert cond["safe_state_entered"] is True and cond["safe_state_cause"] == "oscillation"
    rec = read_mcap(live.app.state.experiments.run_dir(final["id"]) / "run.mcap")
    entered = [e for e in rec.events if e["kind"] == "safe_state_entered"]
    assert entered and entered[0]["cause"] == "oscillation"
    assert c.get("/api/status").json()["safety"]["safe_state"] is False  # the live loop was never involved
    assert c.get("/api/config").json() == before_cfg


def test_slalom_with_the_torque_sensor_assist_needs_less_rider_torque(exp_server: LiveServer) -> None:
    """The rolling bike through the cones (issue 14), without assist and with K_p = 1: the rider's
    torque RMS falls; both rides lean into the turns (roll RMS) and stay up."""
    body = {"condition": "slalom", "duration_s": 10.0}
    off = _post(exp_server, {**body, "assist_mode": "off"})
    on = _post(exp_server, {**body, "assist_mode": "proportional", "proportional_gain": 1.0})
    rides = []
    for r in (off, on):
        assert r.status_code == 202, r.text
        final = _wait_final(exp_server, r.headers["Location"])
        assert final["status"] == "done", final
        rides.append(final["summary"]["conditions"][0])
    for ride in rides:
        assert ride["roll_rms_deg"] is not None and ride["roll_rms_deg"] > 0.5  # leaning through the slalom
        assert ride["safe_state_entered"] is False  # no fall (a fallen bike's samples are implausible)
    assert rides[1]["rider_torque_nm"]["rms"] < 0.9 * rides[0]["rider_torque_nm"]["rms"]


def test_frf_through_rest_matches_model(exp_server: LiveServer) -> None:
    """Measured closed-loop θ_H/T_H vs the model's discrete loop where the chirp has energy.

    Small-signal care: the frf condition switches the sim's dry friction and tyre scrub off (the
    model is linear and has no ground torque) and uses an open-loop torque rider.
    Tolerance: 1.5 dB and 15° at every point of 0.3…4 Hz with coherence > 0.9.
    """
    r = _post(exp_server, {"condition": "frf", "realtime": False})
    assert r.status_code == 202, r.text
    body = _wait_final(exp_server, r.headers["Location"], timeout_s=120.0)
    assert body["status"] == "done", body
    fr = exp_server.client.get(f"{r.headers['Location']}/frequency-response")
    assert fr.status_code == 200, fr.text
    d = fr.json()
    f = np.array(d["f_hz"])
    coh = np.array(d["measured"]["coherence"], dtype=float)
    band = (f >= 0.3) & (f <= 4.0) & (coh > 0.9)
    assert band.sum() >= 20, "the excitation must give a usable band"
    mag_err = np.array(d["measured"]["mag_db"], dtype=float)[band] - np.array(d["model"]["mag_db"], dtype=float)[band]
    ph_err = np.array(d["measured"]["phase_deg"], dtype=float)[band] - np.array(d["model"]["phase_deg"], dtype=float)[band]
    assert np.max(np.abs(mag_err)) < 1.5, mag_err
    assert np.max(np.abs(ph_err)) < 15.0, ph_err
    assert d["band"]["max_abs_mag_error_db"] < 1.5


@pytest.mark.parametrize(
    "body",
    [
        {},
        {"condition": "1", "sequence": ["1"]},
        {"condition": "4"},
        {"condition": "1", "assist_mode": "dob"},  # condition 1 is assist off by definition
        {"condition": "3", "duration_s": "5"},
        {"condition": "3", "duration_s": -1.0},
        {"condition": "3", "omega_c_hz": 1000.0},
        {"condition": "3", "bogus": 1},
        {"sequence": []},
        {"custom": {"mass_kg": 10.0, "assist_mode": "dob", "rider_profile": "moonwalk"}},
        {"custom": {"mass_kg": 10.0, "assist_mode": "dob", "sim": {"warp_drive": 1}}},
        {"custom": {"mass_kg": 99.0, "assist_mode": "off"}},
        {"condition": "frf", "excitation": {"f0_hz": 5.0, "f1_hz": 1.0}},
    ],
)
def test_bad_requests_are_422(exp_server: LiveServer, body: dict[str, Any]) -> None:
    r = _post(exp_server, body)
    assert r.status_code == 422, (body, r.text)


def test_writes_need_the_token_and_unknown_ids_404(exp_server: LiveServer) -> None:
    c = exp_server.client
    assert c.post("/api/experiments", json={"condition": "1"}).status_code == 401
    assert c.post("/api/capture").status_code == 401
    assert c.get("/api/experiments/20000101-000000-abcdef").status_code == 404
    assert c.get("/api/experiments/..%2F..%2Fetc").status_code == 404
    assert c.get("/api/experiments/20000101-000000-abcdef/data.csv").status_code == 404
    assert c.delete("/api/experiments/20000101-000000-abcdef", headers=exp_server.auth()).status_code == 404


def test_unstable_is_409_unless_forced_busy_is_409_and_cancel_restores(exp_server: LiveServer) -> None:
    live, c = exp_server, exp_server.client
    before = c.get("/api/config").json()
    r = _post(live, {"condition": "3", "omega_c_hz": 25.0, "duration_s": 1.0})
    assert r.status_code == 409, r.text
    assert "least_stable_pole" in r.json()["detail"]
    # a long run on the live loop: the loop is busy while it runs (a batch run still goes), cancel stops it early
    r = _post(live, {"condition": "3", "omega_c_hz": 25.0, "force": True, "duration_s": 60.0, "realtime": True})
    assert r.status_code == 202, r.text
    assert r.json()["engine"] == "live"
    location = r.headers["Location"]
    busy = _post(live, {"condition": "1", "duration_s": 1.0, "realtime": True})
    assert busy.status_code == 409 and busy.json()["detail"]["running"] == r.json()["id"]
    beside = _post(live, {"condition": "1", "duration_s": 1.0})
    assert beside.status_code == 202 and _wait_final(live, beside.headers["Location"])["status"] == "done"
    time.sleep(0.3)
    cancelled = c.post(f"{location}/cancel", headers=live.auth())
    assert cancelled.status_code == 200
    body = _wait_final(live, location)
    assert body["status"] == "cancelled"
    assert c.get("/api/config").json() == before
    assert c.get("/api/status").json()["free_run"] is False
    assert c.get(f"{location}/data.mcap").status_code == 200


def test_captures_user_trigger_and_safe_state(exp_server: LiveServer) -> None:
    live, c = exp_server, exp_server.client
    # from assisting: an earlier test of this module may have left the loop latched (e.g. a forced
    # unstable run tripping the oscillation monitor), and an e-stop on a latched loop enters nothing
    deadline = time.monotonic() + 10.0
    while c.post("/api/reset", headers=live.auth()).json()["safe_state"]:
        assert time.monotonic() < deadline, c.get("/api/status").json()["safety"]
        time.sleep(0.05)
    r = c.post("/api/capture", json={"note": "bump", "post_s": 0.1}, headers=live.auth())
    assert r.status_code == 202 and r.json()["accepted"]
    assert c.post("/api/estop", json={"cause": "test"}, headers=live.auth()).status_code == 200
    try:
        # while latched in the safe state a run on the live loop is refused; a batch run does not need the loop
        assert _post(live, {"condition": "1", "duration_s": 1.0, "realtime": True}).status_code == 409
        assert _post(live, {"condition": "1", "duration_s": 1.0}).status_code == 202
        deadline = time.monotonic() + 20.0
        while True:
            caps = c.get("/api/captures").json()
            causes = {cap["cause"] for cap in caps}
            if {"user-bump", "safe_state_entered-estop"} <= causes:
                break
            assert time.monotonic() < deadline, caps
            time.sleep(0.1)
    finally:
        c.post("/api/reset", headers=live.auth())
    name = next(cap["name"] for cap in caps if cap["cause"] == "user-bump")
    got = c.get(f"/api/captures/{name}")
    assert got.status_code == 200 and got.content[:5] == b"\x89MCAP"
    assert c.get("/api/captures/../../etc/passwd").status_code == 404


def test_campaign_example_runs_against_the_live_server(exp_server: LiveServer) -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "campaign.py"), "--url", exp_server.url, "--token", TOKEN,
         "--omega-c", "4", "25", "--duration-s", "2.5"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 3
    assert lines[1].split()[:2] == ["4.0", "done"]
    assert lines[2].split()[:2] == ["25.0", "refused"]  # the guard refuses 25 Hz; the campaign does not force


# --- the request schema is the validation (issue 25 item 5) ---------------------------------------


def _cancel(live: LiveServer, r: Any) -> dict[str, Any]:
    assert r.status_code == 202, r.text
    answer = live.client.post(r.headers["Location"] + "/cancel", headers=live.auth())
    assert answer.status_code == 200
    return answer.json()


@pytest.mark.parametrize("body", [
    {"sequence": ["1"], "assist_mode": "dob"},  # was 422: a sequence of one assist-off condition with a law (schema-valid)
    {"condition": 2.0},  # JSON Schema's integer: was 422 ("not a valid integer" of strict mode)
    {"condition": "1", "seed": 7.0},  # the same for the seed
    {"custom": {"mass_kg": 0.0, "assist_mode": "off", "rider_profile": "sine", "rider_params": {"freq_hz": 20.0},
                "sim": {"ground": {"trail_m": -0.2, "tyre_torsional_stiffness_nm_per_rad": 1e4}, "torque_noise_nm": 5.0,
                        "encoder_counts_per_rev": 16.0, "transport_delay_samples": 1, "stiffness_nm_per_rad": 1000.0,
                        "toddler": {"grab_torque_nm": -20.0}, "spring_stiffness_nm_per_rad": None},
                "duration_s": 0.1}},  # the typed sim knobs at their bounds: accepted
])
def test_schema_valid_starts_are_accepted(exp_server: LiveServer, body: dict[str, Any]) -> None:
    assert _cancel(exp_server, _post(exp_server, body))["status"] in ("cancelled", "done")


def test_the_conditions_sim_knobs_and_rider_params_are_typed(exp_server: LiveServer) -> None:
    """Were free dicts in the schema (any key, any value), refused or mis-run by the engine."""
    spec = exp_server.client.get("/openapi.json").json()["components"]["schemas"]
    custom = spec["CustomConditionIn"]
    sim = spec[custom["properties"]["sim"]["anyOf"][0]["$ref"].rsplit("/", 1)[1]]
    assert sim["additionalProperties"] is False
    assert sim["properties"]["torque_noise_nm"]["maximum"] == 5.0
    assert "mass_kg" not in sim["properties"] and "seed" not in sim["properties"]  # the condition's own fields
    assert set(custom["properties"]["rider_profile"]["enum"]) >= {"hold", "slalom", "torque_chirp"}
    variants = custom["allOf"][0]["anyOf"]  # the profile's parameters
    assert any(v.get("properties", {}).get("rider_profile", {}).get("const") == "sine" for v in variants)
    for body in ({"custom": {"mass_kg": 1.0, "assist_mode": "off", "sim": {"mass_kg": 20.0}}},  # was: overrode mass_kg
                 {"custom": {"mass_kg": 1.0, "assist_mode": "off", "sim": {"ground": 5}}},
                 {"custom": {"mass_kg": 1.0, "assist_mode": "off", "rider_profile": "sine", "rider_params": {"f0_hz": 1.0}}},
                 {"custom": {"mass_kg": 1.0, "assist_mode": "off", "rider_profile": "recorded", "rider_params": {"path": "x" * 300}}},
                 {"custom": {"mass_kg": 1.0, "assist_mode": "off", "settle_s": 12.0}},
                 {"condition": True}, {"condition": "frf", "excitation": {"period_s": 300.0}}):
        r = _post(exp_server, body)
        assert r.status_code == 422, (body, r.text)  # the recorded path: was a 500 (OSError: file name too long)


def test_a_full_server_answers_503_with_retry_after(exp_server: LiveServer) -> None:
    """At most registry.MAX_UNFINISHED unfinished experiments: the next start is a documented 503 (nothing started)."""
    from server.experiments.registry import MAX_UNFINISHED as MAX_ACTIVE

    spec = exp_server.client.get("/openapi.json").json()
    assert "503" in spec["paths"]["/api/experiments"]["post"]["responses"]
    long = {"custom": {"mass_kg": 0.0, "assist_mode": "off", "duration_s": 600.0}}
    started = [_post(exp_server, long) for _ in range(MAX_ACTIVE)]
    try:
        assert all(r.status_code == 202 for r in started), [r.text for r in started]
        before = len(exp_server.client.get("/api/experiments").json())
        r = _post(exp_server, long)
        assert r.status_code == 503 and r.headers["Retry-After"] == "1", r.text
        assert len(r.json()["detail"]["unfinished"]) == MAX_ACTIVE
        assert len(exp_server.client.get("/api/experiments").json()) == before
    finally:
        for r in started:
            if r.status_code == 202:
                _cancel(exp_server, r)
    _cancel(exp_server, _post(exp_server, long))  # a slot again once they ended
