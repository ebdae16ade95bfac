"""The token rule on every write route of the app, derived from the app's own routes (a new route
without `WriteAuth` fails here), and the audit of accepted writes — in-process, no loop.

`create_app(settings)` is served by Starlette's TestClient without its lifespan: no loop process,
so a request that gets past the token check is answered 503 ("the control loop is not running")
or 404/422 by the route; one that does not is answered 401. The Host is 127.0.0.1 (the access
guard's own name) and no Origin is sent (a script), so only the token rule decides.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from typing import Any

import fastapi.routing
import pytest
from fastapi import Request
from fastapi.testclient import TestClient

from server.api import auth
from server.api.app import create_app
from server.api.auth import FailedAttempts
from server.api.middleware import MAX_BODY_BYTES
from tests.server.conftest import test_settings

STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
"""The methods that are not safe (RFC 9110 §9.2.1): every one of them needs the token."""
KNOWN_METHODS = STATE_CHANGING | {"GET", "HEAD"}


def _app(**settings: Any) -> Any:
    app = create_app(test_settings(**settings))
    app.state.failed_tokens = FailedAttempts(free=1_000_000)  # the sweep makes many failures on purpose
    return app


def _routes(app: Any) -> list[tuple[str, str]]:
    """(method, concrete path) of every HTTP route the app serves, path parameters filled in.

    FastAPI ≥ 0.16x keeps included routers as branches of `app.routes`; `iter_route_contexts`
    flattens them (older versions list the routes themselves). Mounts and websockets have no methods.
    """
    flatten = getattr(fastapi.routing, "iter_route_contexts", None)
    routes = list(flatten(app.routes)) if flatten is not None else list(app.routes)
    out = []
    for route in routes:
        methods, path = getattr(route, "methods", None), getattr(route, "path", None)
        if not methods or path is None:
            continue
        assert set(methods) <= KNOWN_METHODS, (path, methods)  # a method this file does not judge
        concrete = re.sub(r"\{[^}]+\}", "no-such-id", path)
        out += [(method, concrete) for method in sorted(methods)]
    # the flattening must see at least what the OpenAPI schema documents
    documented = {(m.upper(), re.sub(r"\{[^}]+\}", "no-such-id", p))
                  for p, ops in app.openapi()["paths"].items() for m in ops if m.upper() in KNOWN_METHODS}
    assert documented and documented <= set(out), documented - set(out)
    return out


def _writes(app: Any) -> list[tuple[str, str]]:
    return [(m, p) for m, p in _routes(app) if m in STATE_CHANGING]


def _reads(app: Any) -> list[tuple[str, str]]:
    return [(m, p) for m, p in _routes(app) if m not in STATE_CHANGING]


def _client(app: Any) -> TestClient:
    return TestClient(app, base_url="http://127.0.0.1", raise_server_exceptions=False)


TOKEN_REQUIRED = {
    "a configured token on loopback": {"token": "tok-123"},
    "bound off loopback (token generated)": {"host": "0.0.0.0"},
    "the real bike on loopback (token generated)": {"backend": "can"},
    "a hardware plug-in on loopback (token generated)": {"backend": "tests.server.fake_backends:HardwareBike"},
}


@pytest.fixture(scope="module", params=list(TOKEN_REQUIRED), ids=list(TOKEN_REQUIRED))
def guarded(request: pytest.FixtureRequest) -> Iterator[tuple[Any, TestClient]]:
    app = _app(**TOKEN_REQUIRED[request.param])
    assert app.state.settings.token  # configured or generated
    yield app, _client(app)


def test_the_app_has_the_write_routes_the_issue_names() -> None:
    """The sweep below is only as good as the route list: it must contain the known writes."""
    writes = set(_writes(_app()))
    for expected in [("PATCH", "/api/config"), ("PATCH", "/api/sim"), ("POST", "/api/estop"), ("POST", "/api/reset"),
                     ("POST", "/api/heartbeat"), ("POST", "/api/status/timing/reset"), ("POST", "/api/experiments"),
                     ("DELETE", "/api/experiments/no-such-id"), ("POST", "/api/experiments/no-such-id/cancel"),
                     ("POST", "/api/capture")]:
        assert expected in writes, expected


@pytest.mark.parametrize("credentials", [None, "Bearer wrong-token", "Bearer ", "Basic {token}", "bearer-{token}", "Bearer {token}x"])
def test_every_write_route_refuses_a_missing_or_wrong_token(guarded: tuple[Any, TestClient], credentials: str | None) -> None:
    app, client = guarded
    token = app.state.settings.token
    headers = {"Authorization": credentials.format(token=token)} if credentials is not None else {}
    for method, path in _writes(app):
        r = client.request(method, path, headers=headers)
        assert r.status_code == 401, (method, path, r.status_code, r.text)
        assert r.headers.get("www-authenticate") == "Bearer"
        assert r.json()["detail"] == "a valid bearer token is required for writes"


def test_every_write_route_lets_the_right_token_through(guarded: tuple[Any, TestClient]) -> None:
    app, client = guarded
    ok = {"Authorization": f"Bearer {app.state.settings.token}"}
    for method, path in _writes(app):
        r = client.request(method, path, headers=ok)
        assert r.status_code not in (401, 403, 429), (method, path, r.status_code, r.text)


def test_reads_stay_open_without_a_token(guarded: tuple[Any, TestClient]) -> None:
    app, client = guarded
    reads = _reads(app)
    assert ("GET", "/api/config") in reads and ("GET", "/api/state") in reads
    for method, path in reads:
        r = client.request(method, path)
        assert r.status_code not in (401, 403, 429), (method, path, r.status_code)


def test_the_demo_on_loopback_needs_no_token_for_any_write() -> None:
    """Loopback, simulated bike, no token configured: the token rule lets every write through."""
    app = _app()
    assert app.state.settings.token is None and not app.state.writes_require_token
    client = _client(app)
    for method, path in _writes(app):
        assert client.request(method, path).status_code not in (401, 403, 429), (method, path)


def test_after_a_run_of_wrong_tokens_the_right_one_still_passes_at_once() -> None:
    """The throttle slows each wrong token of a client (401 within the free ones, then 429 answered
    late), never the client: the right token, the e-stop's and the reset's too, is served at once."""
    app, loop = _audited_app()
    failures = app.state.failed_tokens = FailedAttempts(free=3, base_delay_s=0.001, max_delay_s=0.002)
    client = _client(app)
    wrong, ok = {"Authorization": "Bearer guess"}, {"Authorization": "Bearer tok-123"}
    answers = [client.post("/api/heartbeat", headers=wrong) for _ in range(6)]
    assert [r.status_code for r in answers] == [401, 401, 401, 429, 429, 429]
    assert all(r.headers["www-authenticate"] == "Bearer" for r in answers)
    late = answers[-1]
    assert late.headers["retry-after"] == "1" and "answered late" in late.json()["detail"]
    assert "this one after 0.002 s" in late.json()["detail"]  # the delay doubled to its cap
    assert failures.recent("testclient") == 6
    # no token at all is no guess: 401 at once, not counted (a page opened before the token was pasted)
    for _ in range(5):
        r = client.post("/api/reset")
        assert r.status_code == 401 and r.json()["detail"] == "a valid bearer token is required for writes"
    assert failures.recent("testclient") == 6
    r = client.post("/api/estop", headers=ok, json={"cause": "after the guesses"})
    assert r.status_code == 200 and loop.stops == ["after the guesses"]
    r = client.post("/api/reset", headers=ok)
    assert r.status_code == 200 and loop.resets == ["POST /api/reset"]
    assert client.post("/api/heartbeat", headers=ok).status_code == 204
    assert failures.recent("testclient") == 6  # the right token is never counted
    assert client.post("/api/heartbeat", headers=wrong).status_code == 429  # and wrong ones stay slowed
    assert loop.beats == 1


def test_a_client_may_have_only_so_many_slowed_answers_pending() -> None:
    failures = FailedAttempts(free=0, max_delayed=2)
    first, second, third = (failures.refusal("a", token_sent=True) for _ in range(3))
    assert (first.status, first.held, first.delay_s > 0) == (429, True, True)
    assert second.held and not third.held and third.delay_s == 0.0  # no slot left: refused at once
    assert "at once" in third.detail and third.status == 429
    assert failures.refusal("b", token_sent=True).held  # another client's slots are its own
    failures.release("a")
    assert failures.refusal("a", token_sent=True).held
    assert not failures.refusal("a", token_sent=False).held  # no token: never delayed


def test_the_live_views_unlock_counts_wrong_tokens_and_never_locks_out_the_right_one() -> None:
    from server.api.lifespan import view_token_check

    failures = FailedAttempts(free=2)
    check = view_token_check(test_settings(token="tok-123"), failures)
    who = "live view client 1"
    assert check(None, who) == "locked: enter the token and press Unlock"
    assert [check("guess", who) for _ in range(4)] == ["wrong token: writes stay locked"] * 2 + [
        "too many wrong tokens: writes stay locked; wait"] * 2
    assert failures.recent(who) == 4
    assert check("tok-123", who) is None  # after the run of wrong ones: unlocked at once
    assert not failures._held  # the view never holds a delayed answer (viser's shared callback threads)


class FakeMonotonic:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_wrong_tokens_count_per_client_within_the_window_and_the_delay_doubles_to_a_cap(
        monkeypatch: pytest.MonkeyPatch) -> None:
    clock = FakeMonotonic()
    monkeypatch.setattr(auth.time, "monotonic", clock)
    failures = FailedAttempts(free=3, window_s=60.0, base_delay_s=0.25, max_delay_s=4.0)
    assert [failures.failed("a") for _ in range(3)] == [(1, 0.0), (2, 0.0), (3, 0.0)]  # the free ones
    assert [failures.failed("a")[1] for _ in range(7)] == [0.25, 0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert failures.failed("b") == (1, 0.0) and failures.recent("a") == 10  # per client
    clock.t += 60.0
    assert failures.recent("a") == 10  # exactly a window old still counts
    clock.t += 1e-6
    assert failures.recent("a") == 0  # older: forgotten
    assert failures.failed("a") == (1, 0.0)
    refused = failures.refusal("a", token_sent=True)
    assert (refused.status, refused.delay_s, refused.recent) == (401, 0.0, 2)


def test_failed_attempts_keep_bounded_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(auth.time, "monotonic", FakeMonotonic())
    failures = FailedAttempts(free=0)
    for k in range(4097):
        failures.failed(f"client-{k}")
    assert len(failures._seen) == 4096 and "client-0" not in failures._seen and failures.recent("client-4096") == 1
    for _ in range(100):
        failures.failed("x")
    assert len(failures._seen["x"]) == 64


# --- the audit of accepted writes --------------------------------------------------------------


class _Events:
    def __init__(self) -> None:
        self.added: list[tuple[str, str, dict[str, Any]]] = []

    def add(self, kind: str, cause: str, detail: str, sample_t_s: float | None = None) -> None:
        self.added.append((kind, cause, json.loads(detail)))


class _Loop:
    """Just enough of LoopClient for POST /api/heartbeat, /api/estop, /api/reset and the audit."""

    def __init__(self) -> None:
        self.events = _Events()
        self.beats = 0
        self.stops: list[str] = []
        self.resets: list[str] = []

    def heartbeat(self) -> None:
        self.beats += 1

    def reset(self, who: str) -> dict[str, Any]:
        self.resets.append(who)
        return {"safe_state": False, "cause": None, "detail": "", "since": None, "entries": {}}

    async def estop_async(self, cause: str) -> dict[str, Any]:
        self.stops.append(cause)
        return {"safe_state": True, "cause": "estop", "detail": cause, "since": 1.0, "entries": {"estop": 1}}


def _audited_app() -> tuple[Any, _Loop]:
    app = create_app(test_settings(token="tok-123"))
    app.state.failed_tokens = FailedAttempts(free=1_000_000)
    loop = _Loop()
    app.state.loop = loop

    async def raw(request: Request) -> dict[str, int]:  # a write that takes any body (none of the app's does)
        return {"bytes": len(await request.body())}

    app.add_api_route("/api/test-raw", raw, methods=["POST"])
    return app, loop


def test_every_accepted_write_is_audited_and_refused_ones_are_not() -> None:
    app, loop = _audited_app()
    client = _client(app)
    ok = {"Authorization": "Bearer tok-123"}
    assert client.post("/api/estop", headers={"Authorization": "Bearer no"}, json={"cause": "x"}).status_code == 401
    assert client.post("/api/estop", headers=ok, json={"cause": 5}).status_code == 422  # refused by validation
    assert client.get("/api/state").status_code == 500  # a read: never audited (the stub cannot answer it)
    assert loop.events.added == [] and loop.stops == []
    r = client.post("/api/estop", headers={**ok, "Origin": "http://127.0.0.1"}, json={"cause": "kid reached out"})
    assert r.status_code == 200 and loop.stops == ["kid reached out"]
    assert client.post("/api/heartbeat", headers=ok).status_code == 204
    (kind, cause, detail), (kind2, cause2, detail2) = loop.events.added
    assert (kind, cause, kind2, cause2) == ("write", "POST /api/estop", "write", "POST /api/heartbeat")
    assert detail["change"] == {"cause": "kid reached out"} and detail["token_sent"] is True
    assert detail["origin"] == "http://127.0.0.1" and detail["status"] == 200 and detail["client"].startswith("testclient:")
    assert detail2["change"] is None and detail2["status"] == 204 and detail2["origin"] is None


def test_the_audit_keeps_a_bounded_body_and_text_that_is_not_json() -> None:
    app, loop = _audited_app()
    client = _client(app)
    ok = {"Authorization": "Bearer tok-123"}
    assert MAX_BODY_BYTES == 4096  # 4 KiB of each write's body in its audit event: a bound on the log's memory
    big = b"x" * (2 * 4096 + 7)
    whole = b'"' + b"y" * 4094 + b'"'  # exactly 4096 bytes: kept whole, still JSON
    for body in (b"not json", big, b'{"a": 1}', "é".encode() + b"\xff", whole, whole + b" "):
        assert client.post("/api/test-raw", headers=ok, content=body).json() == {"bytes": len(body)}
    changes = [detail["change"] for _, _, detail in loop.events.added]
    assert changes == ["not json", "x" * 4096, {"a": 1}, "é\ufffd", "y" * 4094, "y" * 4094]
    assert all(detail["token_sent"] for _, _, detail in loop.events.added)


def test_refusals_by_the_access_guard_are_403_before_any_route_runs() -> None:
    app = create_app(test_settings())
    loop = _Loop()
    app.state.loop = loop
    client = _client(app)
    r = client.post("/api/heartbeat", headers={"Host": "evil.example"})
    assert r.status_code == 403 and "not this server" in r.json()["detail"]
    r = client.post("/api/heartbeat", headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and r.json()["detail"] == "Origin 'http://evil.example' is not this server"
    r = client.post("/api/heartbeat", headers={"Referer": "http://evil.example/page"})
    assert r.status_code == 403 and "Referer" in r.json()["detail"]
    assert r.headers["content-type"] == "application/json" and int(r.headers["content-length"]) == len(r.content)
    assert loop.beats == 0 and loop.events.added == []
    assert client.get("/healthz", headers={"Origin": "http://evil.example"}).status_code != 403  # reads: Host only
    assert client.get("/healthz", headers={"Host": "evil.example"}).status_code == 403
    assert client.post("/api/heartbeat", headers={"Origin": "http://127.0.0.1"}).status_code == 204
    assert loop.beats == 1


def test_a_websocket_from_a_foreign_origin_or_host_is_closed_with_policy_violation() -> None:
    from starlette.websockets import WebSocketDisconnect

    client = _client(create_app(test_settings()))
    for headers in ({"Origin": "http://evil.example"}, {"Host": "evil.example"}):
        with pytest.raises(WebSocketDisconnect) as closed, client.websocket_connect("/ws", headers=headers):
            pass
        assert closed.value.code == 1008
