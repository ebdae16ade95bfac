"""Access control: writes need the bearer token when configured or when bound off loopback.

The off-loopback case is built with host=0.0.0.0 settings but served on 127.0.0.1: no traffic
ever goes to a non-loopback address.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest

from server.api.auth import FailedAttempts, is_loopback, resolve_token, token_ok, writes_require_token
from server.api.settings import Settings
from tests.server.conftest import LiveServer, start_server, test_settings


def test_policy_helpers() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost") and is_loopback("127.5.0.1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5") and not is_loopback("example.org")
    open_local = Settings(viser_port=None)
    assert not writes_require_token(open_local) and token_ok(open_local, None)
    with_token = Settings(viser_port=None, token="s3cret")
    assert writes_require_token(with_token)
    assert token_ok(with_token, "s3cret") and not token_ok(with_token, "nope") and not token_ok(with_token, None)
    public = Settings(viser_port=None, host="0.0.0.0")
    assert writes_require_token(public) and not token_ok(public, None)
    resolved, generated = resolve_token(public)
    assert generated and resolved.token and len(resolved.token) >= 16
    assert token_ok(resolved, resolved.token)
    assert resolve_token(with_token) == (with_token, False)


@pytest.fixture(scope="module")
def public_server() -> Iterator[LiveServer]:
    live, stop = start_server(test_settings(host="0.0.0.0"))
    try:
        yield live
    finally:
        stop()


def _fresh_throttle(live: LiveServer, **limits: float) -> FailedAttempts:
    """A new failure throttle for the app (the module's server outlives each test's failures);
    short delays keep a run of wrong tokens quick (no test reads a clock: only the answers)."""
    failures = FailedAttempts(**{"base_delay_s": 0.01, "max_delay_s": 0.02, **limits})  # type: ignore[arg-type]
    live.app.state.failed_tokens = failures
    return failures


def test_off_loopback_generates_a_token_and_requires_it(public_server: LiveServer, capsys: pytest.CaptureFixture[str]) -> None:
    _fresh_throttle(public_server)
    c = public_server.client
    token = public_server.settings.token
    assert token
    # reads stay open
    assert c.get("/api/config").status_code == 200
    assert c.get("/api/state").status_code == 200
    # writes without / with a wrong token: 401 and nothing changes
    before = c.get("/api/config").json()
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {token}"}):
        r = c.patch("/api/config", json={"omega_c_hz": 9.0}, headers=headers)
        assert r.status_code == 401, headers
        assert r.headers.get("www-authenticate") == "Bearer"
        assert c.post("/api/estop", headers=headers).status_code == 401
        assert c.post("/api/reset", headers=headers).status_code == 401
    # the fourth wrong token (the other two kinds sent none): answered late, 429
    assert c.post("/api/heartbeat", headers={"Authorization": "Bearer wrong"}).status_code == 429
    assert c.get("/api/config").json() == before
    assert c.get("/api/state").json()["safe_state"] is False
    ok = {"Authorization": f"Bearer {token}"}
    r = c.patch("/api/config", json={"torque_limit_nm": 4.0}, headers=ok)
    assert r.status_code == 200 and r.json()["torque_limit_nm"] == 4.0
    assert c.post("/api/heartbeat", headers=ok).status_code == 204


def _client_at(live: LiveServer, address: str) -> httpx.Client:
    """An httpx client whose requests come from `address` (127.0.0.0/8: another client to the throttle)."""
    return httpx.Client(base_url=live.url, timeout=10.0, transport=httpx.HTTPTransport(local_address=address))


def test_a_run_of_wrong_tokens_never_refuses_the_right_ones_estop_or_reset(public_server: LiveServer) -> None:
    """The issue's case: a client's missing and mistyped tokens, then the operator's e-stop and
    reset with the right token from the same client — both served; wrong tokens stay refused,
    each one beyond the free ones answered late with a 429 of its own."""
    failures = _fresh_throttle(public_server, free=3)
    token = public_server.settings.token
    ok, wrong = {"Authorization": f"Bearer {token}"}, {"Authorization": "Bearer guess"}
    public_server.client.post("/api/reset", headers=ok)
    with _client_at(public_server, "127.0.0.2") as c:
        codes = [c.post("/api/heartbeat").status_code for _ in range(4)]  # a page before the token was pasted
        codes += [c.post(path, headers=wrong).status_code for path in ("/api/estop", "/api/reset", "/api/heartbeat") * 3]
        assert codes == [401] * 4 + [401, 401, 401] + [429] * 6
        assert failures.recent("127.0.0.2") == 9  # the wrong tokens; no token is no guess
        assert public_server.client.get("/api/state").json()["safe_state"] is False  # nothing applied
        r = c.post("/api/estop", headers=ok, json={"cause": "the right token after the guesses"})
        assert r.status_code == 200, r.text
        assert r.json()["safe_state"] is True and r.json()["detail"] == "the right token after the guesses"
        r = c.post("/api/reset", headers=ok)
        assert r.status_code == 200 and r.json()["safe_state"] is False, r.text
        assert c.post("/api/heartbeat", headers=ok).status_code == 204
        late = c.post("/api/estop", headers=wrong)  # still refused, and still slowed
        assert late.status_code == 429 and late.headers["retry-after"] == "1" and "answered late" in late.json()["detail"]
        assert failures.recent("127.0.0.2") == 10
    with _client_at(public_server, "127.0.0.3") as other:  # per client: another address starts afresh
        assert other.post("/api/heartbeat", headers=wrong).status_code == 401
    assert public_server.client.get("/api/state").json()["safe_state"] is False


def test_configured_token_on_loopback_is_required() -> None:
    live, stop = start_server(test_settings(token="tok-123"))
    try:
        c = live.client
        assert c.patch("/api/config", json={"torque_limit_nm": 4.0}).status_code == 401
        r = c.patch("/api/config", json={"torque_limit_nm": 4.0}, headers={"Authorization": "Bearer tok-123"})
        assert r.status_code == 200
    finally:
        stop()
