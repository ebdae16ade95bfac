"""A hardware backend loaded by "module:Class" through the real server start (uvicorn on loopback,
the loop in a process of its own): a plug-in that declares no capabilities is real hardware
(hwio.base.BackendCapabilities' default), so it gets the real bike's policies, not a name's —
started latched (cause startup), a token generated and demanded for every write, e-stop and
reset included, and every experiment run on the live loop (never batch, never free-running)."""

from __future__ import annotations

import time
from pathlib import Path

import httpx

from tests.server.conftest import start_server, test_settings
from tests.server.fake_backends import HARDWARE
from tests.server.processes import wait_for


def test_a_hardware_plugin_starts_latched_demands_the_token_and_runs_experiments_live(tmp_path: Path) -> None:
    live, stop = start_server(test_settings(backend=HARDWARE, data_dir=tmp_path, sim_workers=1))
    try:
        c = live.client
        token = live.settings.token
        assert token and live.app.state.writes_require_token  # generated at start, as for the CAN bike
        status = c.get("/api/status").json()
        assert status["backend"] == HARDWARE
        assert status["safety"]["safe_state"] is True and status["safety"]["cause"] == "startup"
        assert c.get("/api/sim").status_code == 404  # no sim knobs declared
        for path in ("/api/reset", "/api/estop", "/api/heartbeat"):
            assert c.post(path).status_code == 401, path
        assert c.patch("/api/config", json={"torque_limit_nm": 4.0}).status_code == 401
        assert httpx.get(live.url + "/view-info").json()["writes_require_token"] is True
        assert c.get("/api/status").json()["safety"]["cause"] == "startup"  # nothing got through
        ok = {"Authorization": f"Bearer {token}"}
        assert c.post("/api/reset", headers=ok).json()["safe_state"] is False
        # asked for a batch run (realtime false): on hardware it runs on the live loop, in real time
        r = c.post("/api/experiments", json={"custom": {"mass_kg": 12.5, "assist_mode": "dob", "duration_s": 1.0}, "realtime": False}, headers=ok)
        assert r.status_code == 202, r.text
        deadline = time.monotonic() + 60
        while (body := c.get(r.headers["Location"]).json())["status"] not in ("done", "failed", "cancelled"):
            assert time.monotonic() < deadline, body
            time.sleep(0.05)
        assert body["status"] == "done", body.get("error")
        assert body["realtime"] is True
        summary = body["summary"]
        assert summary["backend"] == HARDWARE and summary["mass_is_label"] is True
        assert summary["conditions"][0]["n_samples"] > 0
        assert c.post("/api/estop", headers=ok).json()["safe_state"] is True
    finally:
        stop()


def test_a_simulated_plugin_keeps_the_demos_rules() -> None:
    """The other side of the same declaration: FakeBike says it is simulated — no token on loopback,
    not latched at start."""
    live, stop = start_server(test_settings(backend="tests.server.fake_backends:FakeBike"))
    try:
        assert live.settings.token is None and not live.app.state.writes_require_token
        wait_for(lambda: live.client.get("/api/status").json()["running"], 10.0, "the loop runs")
        assert live.client.get("/api/status").json()["safety"]["safe_state"] is False
        assert live.client.post("/api/estop").json()["safe_state"] is True  # no token needed
    finally:
        stop()
