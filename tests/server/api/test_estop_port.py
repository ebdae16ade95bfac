"""The e-stop port (server/api/estop_port.py): POST /api/estop served beside the loop, not through
the server. Against a real server on loopback: the e-stop itself, the REST app's access rules on
this port (token, Host, Origin, preflight, bad bodies: refused and nothing changed), and its
process's life (it ends with its loop process and with a killed server; a new loop gets a new one)."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import time
from collections.abc import Iterator

import httpx
import pytest

from tests.server.conftest import LiveServer, start_server, test_settings
from server.process_sessions import alive
from tests.server.processes import ServerProcess, wait_for

TOKEN = "estop-port-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def server() -> Iterator[LiveServer]:
    live, stop = start_server(test_settings(token=TOKEN))
    try:
        yield live
    finally:
        stop()


def _port_url(live: LiveServer) -> str:
    info = live.client.get("/api/status").json()["loop"]["estop_port"]
    assert info is not None and info["alive"], info
    return str(info["url"])


def _safe(live: LiveServer) -> bool:
    return bool(live.client.get("/api/state").json()["safe_state"])


def _port_audits(live: LiveServer) -> int:
    return sum(1 for e in live.client.get("/api/status").json()["events"]
               if e["kind"] == "write" and e["cause"] == "POST /api/estop (e-stop port)")


def _assisting(live: LiveServer) -> None:
    assert live.client.post("/api/reset", headers=AUTH).json()["safe_state"] is False
    status = live.client.get("/api/status").json()
    assert not status["safety"]["safe_state"], (status["safety"], status["events"][-8:])


def test_an_estop_on_the_port_latches_the_safe_state_with_its_cause(server: LiveServer) -> None:
    url = _port_url(server)
    _assisting(server)
    before = time.monotonic()
    r = httpx.post(url, json={"cause": "pedal"}, headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["estop"] == "applied"
    assert before <= body["received_mono_s"] <= body["applied_mono_s"] <= time.monotonic()
    status = server.client.get("/api/status").json()
    assert status["safety"]["safe_state"] is True and status["safety"]["cause"] == "estop"
    assert status["safety"]["detail"] == "e-stop port: pedal"
    # and an audit event, as the REST app writes for its routes: who sent it, with which cause
    audit = [e for e in status["events"] if e["kind"] == "write"][-1]
    assert audit["cause"] == "POST /api/estop (e-stop port)"
    detail = json.loads(audit["detail"])
    assert detail["client"].startswith("127.0.0.1:") and detail["token_sent"] is True
    assert detail["origin"] is None and detail["change"] == {"cause": "pedal"}
    # the tick it names is the first in the safe state, at 0 N·m (the module's first loop process:
    # its tick k is row k of the client's ring)
    assert server.client.get("/api/status").json()["loop"]["instance"] == 1
    tick = body["applied_at_tick"]
    rows = server.loop.telemetry.since(tick - 1)
    assert rows is not None and rows.first_index == tick - 1
    assert rows.data["safe_state"][0] == 0.0 and rows.data["safe_state"][1] == 1.0
    assert rows.data["assist_torque_nm"][1] == 0.0
    # an empty body is the operator's e-stop; a second e-stop while latched is answered too
    r2 = httpx.post(url, headers=AUTH)
    assert r2.status_code == 200 and r2.json()["applied_at_tick"] > body["applied_at_tick"]
    _assisting(server)


@pytest.mark.parametrize("headers, status", [
    ({}, 401),
    ({"Authorization": "Bearer wrong"}, 401),
    ({"Authorization": f"Basic {TOKEN}"}, 401),
    ({**AUTH, "Origin": "http://evil.example"}, 403),
    ({**AUTH, "Origin": "null"}, 403),
    ({**AUTH, "Referer": "http://evil.example/page.html"}, 403),
    ({**AUTH, "Host": "evil.example"}, 403),
])
def test_a_refused_estop_changes_nothing(server: LiveServer, headers: dict[str, str], status: int) -> None:
    url = _port_url(server)
    _assisting(server)
    time.sleep(0.35)  # the failure limiter forgets the previous test's attempts (one second)
    audits = _port_audits(server)
    r = httpx.post(url, json={"cause": "x"}, headers=headers)
    assert r.status_code == status, r.text
    assert "detail" in r.json()
    if status == 401:
        assert r.headers["www-authenticate"] == "Bearer"
    assert not _safe(server)
    assert _port_audits(server) == audits  # nothing passed on, nothing recorded as a write
    time.sleep(0.7)


@pytest.mark.parametrize("body", [b"not json", b"[1]", b'{"cause": 3}', b'{"cause": "x", "torque": 1}',
                                  json.dumps({"cause": "x" * 201}).encode()])
def test_a_bad_body_is_refused_and_changes_nothing(server: LiveServer, body: bytes) -> None:
    url = _port_url(server)
    _assisting(server)
    r = httpx.post(url, content=body, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 400 and "detail" in r.json()
    assert not _safe(server)


def test_oversized_bodies_other_paths_and_methods_are_refused(server: LiveServer) -> None:
    url = _port_url(server)
    base = url.rsplit("/api/", 1)[0]
    _assisting(server)
    assert httpx.post(url, content=b"{" + b" " * 5000 + b"}", headers=AUTH).status_code == 413
    assert httpx.get(url, headers=AUTH).status_code == 405
    assert httpx.post(f"{base}/api/reset", headers=AUTH).status_code == 404  # nothing but the e-stop here
    assert httpx.patch(f"{base}/api/config", json={"omega_c_hz": 9}, headers=AUTH).status_code == 404
    assert not _safe(server)
    assert httpx.get(f"{base}/healthz").status_code == 200


def test_only_the_servers_own_page_may_call_it_from_a_browser(server: LiveServer) -> None:
    """CORS for exactly the REST server's own origin (the dashboard): its preflight is allowed and
    its answer readable; any other origin's preflight is refused and its POST changes nothing."""
    url = _port_url(server)
    own = server.url
    pre = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "authorization, content-type"}
    ok = httpx.options(url, headers={"Origin": own, **pre})
    assert ok.status_code == 204
    assert ok.headers["access-control-allow-origin"] == own
    assert "authorization" in ok.headers["access-control-allow-headers"]
    port = int(own.rsplit(":", 1)[1])
    for origin in ("http://evil.example", f"http://127.0.0.1:{port + 1}", "null"):
        refused = httpx.options(url, headers={"Origin": origin, **pre})
        assert refused.status_code == 403 and "access-control-allow-origin" not in refused.headers
    _assisting(server)
    r = httpx.post(url, json={"cause": "dashboard"}, headers={**AUTH, "Origin": own})
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == own
    assert _safe(server)
    _assisting(server)


def test_a_flood_of_idle_connections_cannot_hold_the_port(server: LiveServer) -> None:
    url = httpx.URL(_port_url(server))
    idle = [socket.create_connection((url.host, url.port)) for _ in range(40)]  # beyond MAX_CLIENTS, sending nothing
    try:
        _assisting(server)
        r = httpx.post(str(url), headers=AUTH, timeout=5.0)
        assert r.status_code == 200
        assert _safe(server)
    finally:
        for s in idle:
            s.close()
    _assisting(server)


def _from(address: str) -> httpx.Client:
    """Requests from `address` (127.0.0.0/8): the port counts wrong tokens per client address."""
    return httpx.Client(timeout=10.0, transport=httpx.HTTPTransport(local_address=address))


def test_after_a_run_of_wrong_tokens_the_right_ones_estop_is_applied(server: LiveServer) -> None:
    """The issue's case on the port: missing and wrong tokens from one client, then its e-stop
    with the right token — applied; a wrong token stays refused, beyond the free ones with a 429
    answered late (the port's throttle: server.api.auth.FailedAttempts, 3 free)."""
    url = _port_url(server)
    own = {"Origin": server.url}  # the dashboard's page: the refusals carry its CORS headers, so it can read them
    _assisting(server)
    audits = _port_audits(server)
    with _from("127.0.0.4") as c:
        codes = [c.post(url, json={"cause": "x"}, headers=own).status_code for _ in range(4)]  # no token: no guess
        wrong = [c.post(url, json={"cause": "x"}, headers={**own, "Authorization": "Bearer guess"}) for _ in range(5)]
        codes += [r.status_code for r in wrong]
        assert codes == [401] * 4 + [401, 401, 401, 429, 429], codes
        assert all(r.headers["access-control-allow-origin"] == server.url for r in wrong)
        assert "answered late" in wrong[-1].json()["detail"] and wrong[-1].headers["retry-after"] == "1"
        assert not _safe(server) and _port_audits(server) == audits  # nothing applied
        r = c.post(url, json={"cause": "right token after the guesses"}, headers={**own, **AUTH})
        assert r.status_code == 200 and r.json()["estop"] == "applied", r.text
        status = server.client.get("/api/status").json()["safety"]
        assert status["safe_state"] and status["detail"] == "e-stop port: right token after the guesses"
        _assisting(server)
        assert c.post(url, headers={"Authorization": "Bearer guess"}).status_code == 429  # still slowed
        assert not _safe(server)
    with _from("127.0.0.5") as other:  # per client address
        assert other.post(url, headers={"Authorization": "Bearer guess"}).status_code == 401


def _raw_estop(url: str, token: str, source: str = "127.0.0.1") -> socket.socket:
    """A connection from `source` with one e-stop request sent on it (its answer not read yet)."""
    u = httpx.URL(url)
    sock = socket.create_connection((u.host, u.port), timeout=10.0, source_address=(source, 0))
    sock.sendall(f"POST /api/estop HTTP/1.1\r\nHost: {u.netloc.decode()}\r\n"
                 f"Authorization: Bearer {token}\r\nContent-Length: 0\r\n\r\n".encode())
    return sock


def test_a_slowed_wrong_token_holds_neither_the_port_nor_the_right_tokens_estop(server: LiveServer) -> None:
    """A client's wrong tokens answered late (the 8th of a run: MAX_DELAY_S) while the same client's
    e-stop with the right token, on another connection, is applied and answered first."""
    url = _port_url(server)
    _assisting(server)
    guesses = [_raw_estop(url, "guess", "127.0.0.6") for _ in range(8)]
    try:
        deadline = time.monotonic() + 10.0  # the first three are refused at once
        answered = 0
        while answered < 3 and time.monotonic() < deadline:
            ready, _, _ = select.select(guesses, [], [], 0.1)
            answered = len(ready)
        assert answered >= 3
        with _from("127.0.0.6") as c:
            r = c.post(url, headers=AUTH)
        assert r.status_code == 200 and _safe(server)
        # the longest-held wrong answer (4 s) is still pending when the e-stop's came back
        pending = [g for g in guesses if not select.select([g], [], [], 0)[0]]
        assert pending, "every wrong token was answered before the e-stop"
        for g in pending:
            g.settimeout(10.0)
            assert g.recv(4096).startswith(b"HTTP/1.1 429")  # then answered: refused
    finally:
        for g in guesses:
            g.close()
    _assisting(server)


def test_a_killed_port_process_is_replaced_on_the_same_port_and_its_death_recorded(server: LiveServer) -> None:
    """SIGKILL the port process while its loop lives: a new one serves the same URL (the server
    keeps the listening socket and its end of the wire), an e-stop made meanwhile is applied, not
    lost, and the death is an event with its cause."""
    status = server.client.get("/api/status").json()
    before, loop_pid = status["loop"]["estop_port"], status["loop"]["pid"]
    assert before["alive"]
    _assisting(server)
    os.kill(before["pid"], signal.SIGKILL)
    during = _raw_estop(before["url"], TOKEN)  # queued on the listening socket if no process serves it yet

    def replaced() -> bool:
        info = server.client.get("/api/status").json()["loop"]["estop_port"]
        return bool(info["alive"]) and info["pid"] != before["pid"]

    wait_for(replaced, 10.0, "a new e-stop port process")  # a hang detector, not a timing bar
    try:
        assert during.recv(4096).startswith(b"HTTP/1.1 200")  # served by the new process
    finally:
        during.close()
    assert _safe(server)
    status = server.client.get("/api/status").json()
    after = status["loop"]["estop_port"]
    assert after["url"] == before["url"] and after["port"] == before["port"]
    assert after["restarts"] == before["restarts"] + 1
    assert after["last_exit"]["pid"] == before["pid"] and after["last_exit"]["how"] == "killed by signal SIGKILL"
    assert status["loop"]["pid"] == loop_pid and status["loop"]["alive"]  # the loop was not touched
    died = [e for e in status["events"] if e["kind"] == "estop_port_died"]
    assert died and died[-1]["cause"] == "estop_port_process"
    assert f"e-stop port process {before['pid']} ended (killed by signal SIGKILL)" in died[-1]["detail"]
    started = [e for e in status["events"] if e["kind"] == "estop_port_started"][-1]
    assert f"e-stop port process {after['pid']} on {after['url']}" in started["detail"] and f"replacing {before['pid']}" in started["detail"]
    assert not alive(before["pid"])
    _assisting(server)
    r = httpx.post(after["url"], json={"cause": "after the replacement"}, headers=AUTH, timeout=5.0)
    assert r.status_code == 200 and r.json()["estop"] == "applied"
    assert server.client.get("/api/status").json()["safety"]["detail"] == "e-stop port: after the replacement"
    _assisting(server)


def test_the_port_process_ends_with_its_loop_and_a_new_loop_gets_a_new_one(server: LiveServer) -> None:
    url = _port_url(server)
    first = server.client.get("/api/status").json()["loop"]
    port_pid, loop_pid = first["estop_port"]["pid"], first["pid"]
    os.kill(loop_pid, signal.SIGKILL)
    wait_for(lambda: not alive(port_pid), 10.0, "the port process to end with its loop")
    # nobody serves the port now: the request waits in the listen queue (the client gives up)…
    waiting = socket.create_connection((httpx.URL(url).host, httpx.URL(url).port))
    waiting.sendall(f"POST /api/estop HTTP/1.1\r\nHost: {httpx.URL(url).netloc.decode()}\r\n"
                    f"Authorization: Bearer {TOKEN}\r\nContent-Length: 0\r\n\r\n".encode())
    with pytest.raises(httpx.HTTPError):
        httpx.post(url, headers=AUTH, timeout=1.0)
    assert server.client.get("/healthz").status_code == 503
    assert server.client.post("/api/reset", headers=AUTH).status_code == 200  # a new loop, latched
    wait_for(lambda: server.client.get("/healthz").status_code == 200, 30.0, "the new loop")
    # …and is answered 503 when the new loop's port starts, not applied after the operator's reset
    waiting.settimeout(5.0)
    assert waiting.recv(4096).startswith(b"HTTP/1.1 503")
    waiting.close()
    events = server.client.get("/api/status").json()["events"]
    assert any(e["kind"] == "estop_port_refused" and e["detail"].startswith("2 ") for e in events), events[-6:]
    second = server.client.get("/api/status").json()["loop"]
    assert second["estop_port"]["alive"] and second["estop_port"]["pid"] != port_pid
    assert second["estop_port"]["url"] == url  # the same port
    _assisting(server)
    assert httpx.post(url, headers=AUTH, timeout=5.0).status_code == 200
    assert _safe(server)
    _assisting(server)


def test_the_port_process_does_not_outlive_a_killed_server() -> None:
    proc = ServerProcess()
    try:
        info = proc.http.get("/api/status").json()["loop"]
        port_pid = info["estop_port"]["pid"]
        assert alive(port_pid)
        proc.signal(signal.SIGKILL)
        proc.proc.wait(10)
        wait_for(lambda: not alive(port_pid), 10.0, "the port process to end with the killed server")
        wait_for(lambda: not alive(info["pid"]), 10.0, "the loop process to end with the killed server")
    finally:
        proc.stop()
