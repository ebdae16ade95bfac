"""Who may steer the assist (issue 16), against a real server on loopback with a real HTTP client:
Host and Origin checks, scripts without an Origin, the audit of every accepted write, and the
real bike's token even on loopback. (The browser side is tests/web/test_cross_origin.py.)"""

from __future__ import annotations

import json
from collections.abc import Iterator

import httpx
import pytest

from server.api.auth import AccessPolicy, writes_require_token
from tests.server.conftest import LiveServer, start_server, test_settings
from tests.server.processes import EmulatorProcess, wait_for


@pytest.fixture(scope="module")
def open_server() -> Iterator[LiveServer]:
    """The demo's access rule: loopback, simulated bike, no token."""
    live, stop = start_server(test_settings())
    try:
        yield live
    finally:
        stop()


def _port(live: LiveServer) -> int:
    return int(live.url.rsplit(":", 1)[1])


def test_a_foreign_host_is_refused_for_reads_and_writes(open_server: LiveServer) -> None:
    c, port = open_server.client, _port(open_server)
    for host in (f"evil.example:{port}", "evil.example", f"127.0.0.1.nip.io:{port}", f"localhost:{port + 1}"):
        r = c.get("/api/config", headers={"Host": host})
        assert r.status_code == 403 and "not this server" in r.json()["detail"] or "another port" in r.json()["detail"], host
        assert c.post("/api/estop", headers={"Host": host}).status_code == 403
    assert c.get("/api/state").json()["safe_state"] is False  # the refused e-stops changed nothing
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", "localhost"):
        assert c.get("/api/config", headers={"Host": host}).status_code == 200, host


@pytest.mark.parametrize("header", [
    {"Origin": "http://evil.example"},
    {"Origin": "null"},
    {"Origin": "http://127.0.0.1:1"},  # this machine, another port: another origin
    {"Referer": "http://evil.example/attack.html"},  # a browser that sent no Origin
])
def test_a_write_from_a_foreign_origin_is_refused_and_changes_nothing(open_server: LiveServer, header: dict[str, str]) -> None:
    c = open_server.client
    before = c.get("/api/config").json()
    assert c.patch("/api/config", json={"proportional_gain": 3.0}, headers=header).status_code == 403
    assert c.post("/api/estop", headers=header).status_code == 403
    assert c.get("/api/state").json()["safe_state"] is False
    c.post("/api/estop")  # the operator's own e-stop, from a script…
    assert c.post("/api/reset", headers=header).status_code == 403  # …a foreign page cannot clear it
    assert c.get("/api/state").json()["safe_state"] is True
    assert c.post("/api/reset").json()["safe_state"] is False
    assert c.get("/api/config").json() == before
    assert c.get("/api/config", headers=header).status_code == 200  # reads carry no state change: allowed


def test_the_servers_own_origin_and_scripts_without_one_may_write(open_server: LiveServer) -> None:
    c, port = open_server.client, _port(open_server)
    for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", None):
        headers = {"Origin": origin} if origin else {}
        assert c.post("/api/heartbeat", headers=headers).status_code == 204, origin
    assert c.post("/api/heartbeat", headers={"Referer": f"http://127.0.0.1:{port}/"}).status_code == 204


def test_every_accepted_write_is_an_event_with_who_and_what(open_server: LiveServer) -> None:
    c = open_server.client
    r = c.patch("/api/config", json={"torque_limit_nm": 4.5, "torque_slew_nm_per_s": 150.0})
    assert r.status_code == 200, r.text
    assert c.patch("/api/config", json={"omega_c_hz": "nope"}).status_code == 422  # refused: not an accepted write
    events = c.get("/api/status").json()["events"]
    writes = [e for e in events if e["kind"] == "write"]
    last = writes[-1]
    assert last["cause"] == "PATCH /api/config"
    detail = json.loads(last["detail"])
    assert detail["change"] == {"torque_limit_nm": 4.5, "torque_slew_nm_per_s": 150.0}
    assert detail["client"].startswith("127.0.0.1:") and detail["token_sent"] is False and detail["status"] == 200
    assert not any(json.loads(e["detail"])["change"] == {"omega_c_hz": "nope"} for e in writes)


def test_the_policy_for_a_server_on_every_address() -> None:
    policy = AccessPolicy.for_server(test_settings(host="0.0.0.0", allowed_hosts=["bike-laptop.lan"],
                                                   allowed_origins=["https://lab.example"]), 8000)
    assert policy.host_refusal("192.168.1.10:8000") is None  # a tablet pointed at the laptop's address
    assert policy.host_refusal("bike-laptop.lan:8000") is None
    assert policy.host_refusal("evil.example:8000") is not None
    assert policy.origin_ok("https://lab.example")
    assert not policy.origin_ok("http://192.168.1.99:8000")  # an IP literal as Host is fine; as an Origin it is a page elsewhere
    assert policy.browser_refusal(None, None) is None


def test_the_can_backend_needs_a_token_even_on_loopback() -> None:
    assert writes_require_token(test_settings(backend="can"))
    emulator = EmulatorProcess(pacing="clock")
    try:  # a server that fails to start must not leave the emulator running
        live, stop = start_server(test_settings(backend="can", can_interface="socketcand", can_channel="can0",
                                                backend_options=emulator.backend_options()))
    except BaseException:
        emulator.stop()
        raise
    try:
        token = live.settings.token
        assert token and live.app.state.writes_require_token  # generated and printed at start
        c = live.client
        for path in ("/api/reset", "/api/estop", "/api/heartbeat"):
            assert c.post(path).status_code == 401, path  # no token: no guess, never throttled (test_auth)
        assert c.patch("/api/config", json={"torque_limit_nm": 4.0}).status_code == 401
        ok = {"Authorization": f"Bearer {token}"}
        wait_for(lambda: c.post("/api/reset", headers=ok).json()["safe_state"] is False, 10.0, "reset with the token", 0.05)
        assert httpx.get(live.url + "/view-info").json()["writes_require_token"] is True
    finally:
        stop()
        emulator.stop()
