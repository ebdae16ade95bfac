"""POST /api/sim/rest against a real uvicorn server on loopback with the real SimBike in its loop
process: after a motion the bike is at rest (θ_H, θ_M at 0 rad and still), latched in the safe state
with its cause and 0 N·m at once; POST /api/reset leaves it with the bike still at rest while the
rider holds 0°, and a rider whose aim moves steers the bar again (expected: the rider is not the
assist). The token and Origin rules of every write, the audit, and the OpenAPI document. (404 on the
CAN bike: tests/server/loop/test_can_stale.py; the loop's side: tests/server/loop/test_loop_engine.py.)"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from server.api.auth import FailedAttempts
from tests.server.conftest import LiveServer, start_server, test_settings

TOKEN = "sim-rest-token"
HOLD_ZERO = {"rider_profile": "hold", "rider_params": {"angle_deg": 0.0}}
SINE = {"rider_profile": "sine", "rider_params": {"amplitude_deg": 30.0, "freq_hz": 1.0}}


@pytest.fixture(scope="module")
def live() -> Iterator[LiveServer]:
    server, stop = start_server(test_settings(token=TOKEN))
    server.app.state.failed_tokens = FailedAttempts(free=1_000_000)  # wrong tokens are sent on purpose
    try:
        yield server
    finally:
        stop()


@pytest.fixture(autouse=True)
def _demo_rider(live: LiveServer) -> Iterator[None]:
    yield
    r = live.client.patch("/api/sim", json={"rider_profile": "alternating_30deg"}, headers=live.auth())
    assert r.status_code == 200, r.text


def _wait_rows(live: LiveServer, index: int, timeout_s: float = 10.0) -> None:
    """Until the loop has written telemetry row `index`."""
    deadline = time.monotonic() + timeout_s
    while live.loop.telemetry.count <= index:
        assert time.monotonic() < deadline, "loop did not progress"
        time.sleep(0.01)


def _rows(live: LiveServer, start: int, n: int) -> dict[str, np.ndarray]:
    _wait_rows(live, start + n - 1)
    window = live.loop.telemetry.since(start, max_rows=n)
    assert window is not None and window.first_index == start and len(window) == n
    return window.data


def _moving(live: LiveServer, rider: dict[str, Any]) -> None:
    """The bar swinging under an assisting loop (the sine rider), then `rider` on the bike."""
    c = live.client
    assert c.post("/api/reset", headers=live.auth()).json()["safe_state"] is False
    assert c.patch("/api/sim", json=SINE, headers=live.auth()).status_code == 200
    start = live.loop.telemetry.count
    moved = _rows(live, start + 300, 300)
    assert np.ptp(moved["theta_h_rad"]) > 0.05  # it moves
    if rider != SINE:
        assert c.patch("/api/sim", json=rider, headers=live.auth()).status_code == 200


def _rest(live: LiveServer) -> dict[str, Any]:
    r = live.client.post("/api/sim/rest", headers=live.auth())
    assert r.status_code == 200, r.text
    return r.json()


def test_after_a_motion_the_bike_is_at_rest_latched_and_stays_at_rest_after_the_reset(live: LiveServer) -> None:
    c = live.client
    _moving(live, HOLD_ZERO)  # the rider now pulls the swinging bar back to 0°: it still moves
    body = _rest(live)
    assert body["safe_state"] is True and body["cause"] == "sim_rest"
    assert body["detail"] == "the simulated bike put at rest by POST /api/sim/rest"
    tick = body["applied_at_tick"]
    assert isinstance(tick, int) and tick > 0
    # from the tick it took effect at: the bar and the motor at 0 rad and still, 0 N·m at once, latched
    rest = _rows(live, tick, 200)
    assert np.all(rest["theta_h_rad"] == 0.0) and np.all(rest["theta_m_rad"] == 0.0)
    assert np.all(rest["assist_torque_nm"] == 0.0) and np.all(rest["safe_state"] == 1.0)
    before = live.loop.telemetry.since(tick - 5, max_rows=5)
    assert before is not None and np.any(before.data["theta_h_rad"] != 0.0)  # it was moving up to then
    state = c.get("/api/state").json()
    assert state["theta_h_rad"] == 0.0 and state["theta_m_rad"] == 0.0 and state["safe_state"] is True
    assert state["assist_torque_nm"] == 0.0 and state["tick"] >= tick + 1
    status = c.get("/api/status").json()
    assert status["safety"]["safe_state"] is True and status["safety"]["cause"] == "sim_rest"
    events = status["events"]
    entered = [e for e in events if e["kind"] == "safe_state_entered"]
    assert entered and entered[-1]["cause"] == "sim_rest" and entered[-1]["detail"] == body["detail"]
    rested = [e for e in events if e["kind"] == "sim_rest"]
    assert rested and rested[-1]["cause"] == "POST /api/sim/rest" and f"at tick {tick}" in rested[-1]["detail"]
    audit = [e for e in events if e["kind"] == "write" and e["cause"] == "POST /api/sim/rest"]
    assert audit and json.loads(audit[-1]["detail"])["token_sent"] is True
    # reset: assisting again, and the bike stays at rest while the rider holds 0°
    r = c.post("/api/reset", headers=live.auth())
    assert r.status_code == 200 and r.json()["safe_state"] is False, r.text
    after = _rows(live, live.loop.telemetry.count, 300)
    assert np.all(after["safe_state"] == 0.0)
    assert np.max(np.abs(after["theta_h_rad"])) < 1e-3 and np.max(np.abs(after["theta_m_rad"])) < 1e-3
    assert np.max(np.abs(after["assist_torque_nm"])) < 0.05


def test_a_rider_whose_aim_moves_steers_the_bar_again_after_the_rest(live: LiveServer) -> None:
    """The rest keeps the rider's profile (a function of time): the sine rider steers on at once,
    in the safe state too (the rider is not the assist), and after the reset as before."""
    _moving(live, SINE)
    body = _rest(live)
    tick = body["applied_at_tick"]
    rows = _rows(live, tick, 600)
    assert rows["theta_h_rad"][0] == 0.0 and rows["theta_m_rad"][0] == 0.0  # at rest at that tick
    assert np.all(rows["assist_torque_nm"] == 0.0) and np.all(rows["safe_state"] == 1.0)
    assert np.ptp(rows["theta_h_rad"]) > 0.02  # then steered again by the rider, the assist off
    assert live.client.post("/api/reset", headers=live.auth()).json()["safe_state"] is False


def test_a_rest_on_a_latched_loop_keeps_the_first_cause_and_still_rests_the_bike(live: LiveServer) -> None:
    c = live.client
    _moving(live, HOLD_ZERO)
    assert c.post("/api/estop", json={"cause": "first"}, headers=live.auth()).status_code == 200
    body = _rest(live)
    assert body["safe_state"] is True and body["cause"] == "estop" and body["detail"] == "first"
    rows = _rows(live, body["applied_at_tick"], 50)
    assert np.all(rows["theta_h_rad"] == 0.0) and np.all(rows["assist_torque_nm"] == 0.0)
    assert c.post("/api/reset", headers=live.auth()).json()["safe_state"] is False


def test_without_the_token_or_from_a_foreign_origin_it_is_refused_and_nothing_changes(live: LiveServer) -> None:
    c = live.client
    assert c.post("/api/reset", headers=live.auth()).json()["safe_state"] is False
    count = lambda: sum(e["kind"] == "sim_rest" for e in c.get("/api/status").json()["events"])  # noqa: E731
    rests = count()
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"}):
        r = c.post("/api/sim/rest", headers=headers)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", (headers, r.text)
    r = c.post("/api/sim/rest", headers={**live.auth(), "Origin": "http://evil.example"})
    assert r.status_code == 403
    assert c.get("/api/state").json()["safe_state"] is False and count() == rests


def test_the_openapi_document_lists_the_route_and_its_answers(live: LiveServer) -> None:
    spec = live.client.get("/openapi.json").json()
    op = spec["paths"]["/api/sim/rest"]["post"]
    assert set(op["responses"]) >= {"200", "401", "404", "503"}
    assert op["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith("/SimRestOut")
    assert "safe state" in op["summary"] and "POST /api/reset" in op["description"]
    assert {"applied_at_tick", "safe_state", "cause", "detail"} <= set(spec["components"]["schemas"]["SimRestOut"]["properties"])
    assert op.get("security")  # a write: the bearer token, as every write
