"""server/api/auth.py as pure functions: who must send the token, the token comparison, and the
Host/Origin policy case by case (the live-server side is tests/server/api/test_access.py)."""

from __future__ import annotations

import socket

import pytest

from server.api.auth import (
    AccessPolicy,
    _split_host,
    is_loopback,
    resolve_token,
    token_ok,
    writes_require_token,
)
from tests.server.conftest import test_settings


@pytest.mark.parametrize("host", ["127.0.0.1", "127.255.0.9", "::1", "[::1]", "localhost", "LOCALHOST", " localhost ",
                                  "localhost.localdomain", "ip6-localhost"])
def test_loopback_names_and_addresses(host: str) -> None:
    assert is_loopback(host)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "", "10.0.0.1", "192.168.1.5", "example.org", "localhost.example", "128.0.0.1"])
def test_anything_else_is_not_loopback(host: str) -> None:
    assert not is_loopback(host)


@pytest.mark.parametrize(
    "settings, required",
    [
        ({}, False),
        ({"token": "t"}, True),
        ({"token": ""}, False),  # an empty token is no token
        ({"host": "0.0.0.0"}, True),
        ({"host": "192.168.1.5"}, True),
        ({"host": "localhost"}, False),
        ({"backend": "can"}, True),
        ({"backend": "can", "host": "127.0.0.1", "token": None}, True),
        ({"backend": "tests.server.fake_backends:HardwareBike"}, True),  # declares nothing: real hardware
        ({"backend": "tests.server.fake_backends:FakeBike"}, False),  # declares itself simulated
        ({"backend": "no_such_module:Bike"}, True),  # cannot be read here: the safe assumption
    ],
)
def test_who_must_send_the_token(settings: dict, required: bool) -> None:
    s = test_settings(**settings)
    assert writes_require_token(s) is required
    assert token_ok(s, None) is (not required)
    resolved, generated = resolve_token(s)
    assert generated is (required and not s.token)
    if required:
        assert resolved.token and token_ok(resolved, resolved.token)
        assert generated is False or len(resolved.token) >= 24  # secrets.token_urlsafe(24): 32 characters
        assert not token_ok(resolved, None) and not token_ok(resolved, resolved.token + "x") and not token_ok(resolved, "")
    else:
        assert resolved is s


def test_a_generated_token_is_new_every_time() -> None:
    s = test_settings(host="0.0.0.0")
    assert resolve_token(s)[0].token != resolve_token(s)[0].token


def test_the_token_must_match_exactly() -> None:
    s = test_settings(token="s3cret")
    assert token_ok(s, "s3cret")
    for wrong in ("S3cret", "s3cre", "s3cret ", " s3cret", "", "s3cretx"):
        assert not token_ok(s, wrong), wrong


@pytest.mark.parametrize(
    "value, expected",
    [
        ("example:8000", ("example", 8000)),
        ("Example.ORG.:80", ("example.org", 80)),
        ("example", ("example", None)),
        ("[::1]:8080", ("::1", 8080)),
        ("[::1]", ("::1", None)),
        ("::1", ("::1", None)),
        ("host:notaport", ("host", None)),
        (" 127.0.0.1:9 ", ("127.0.0.1", 9)),
    ],
)
def test_host_headers_are_split_into_name_and_port(value: str, expected: tuple[str, int | None]) -> None:
    assert _split_host(value) == expected


def _loopback_policy(port: int | None = 8000, **settings: object) -> AccessPolicy:
    return AccessPolicy.for_server(test_settings(**settings), port)


def test_a_loopback_server_answers_to_its_own_names_on_its_port_only() -> None:
    policy = _loopback_policy()
    for host in ("127.0.0.1:8000", "localhost:8000", "[::1]:8000", "localhost", "LOCALHOST:8000"):
        assert policy.host_refusal(host) is None, host
    assert "another port" in policy.host_refusal("127.0.0.1:8001")
    assert "not this server" in policy.host_refusal("evil.example:8000")
    assert "not this server" in policy.host_refusal("192.168.1.5:8000")  # not listening there
    assert policy.host_refusal(None) == "no Host header" and policy.host_refusal("") == "no Host header"
    assert socket.gethostname().lower() not in policy.own_hosts  # bound to loopback: the machine's name is not ours


def test_an_ephemeral_port_accepts_any_port() -> None:
    policy = _loopback_policy(port=0)
    assert policy.port is None and policy.host_refusal("127.0.0.1:54321") is None
    assert policy.origin_ok("http://127.0.0.1:1234")


def test_a_server_on_every_address_accepts_ip_literals_and_its_names() -> None:
    policy = _loopback_policy(host="0.0.0.0", allowed_hosts=["Bike-Laptop.lan"])
    assert policy.any_ip_literal
    assert policy.host_refusal("192.168.1.10:8000") is None and policy.host_refusal("[fe80::1]:8000") is None
    assert policy.host_refusal("bike-laptop.lan:8000") is None
    assert policy.host_refusal(f"{socket.gethostname()}:8000") is None
    assert policy.host_refusal("evil.example:8000") is not None
    assert not _loopback_policy().any_ip_literal


def test_a_server_on_one_address_answers_to_it() -> None:
    policy = _loopback_policy(host="192.168.7.7")
    assert not policy.any_ip_literal and "192.168.7.7" in policy.own_hosts
    assert policy.host_refusal("192.168.7.7:8000") is None
    assert policy.host_refusal("192.168.7.8:8000") is not None
    assert socket.gethostname().lower() in policy.own_hosts


@pytest.mark.parametrize(
    "origin, ok",
    [
        ("http://127.0.0.1:8000", True),
        ("http://localhost:8000/", True),
        ("HTTP://LOCALHOST:8000", True),
        ("http://[::1]:8000", True),
        ("http://127.0.0.1:8001", False),
        ("http://127.0.0.1", False),  # port 80
        ("https://127.0.0.1:8000", True),
        ("http://evil.example:8000", False),
        ("null", False),
        ("file://", False),
        ("ftp://127.0.0.1:8000", False),
        ("http://127.0.0.1:99999", False),  # not a port
        ("http://:8000", False),
        ("https://lab.example", True),  # configured
        ("https://lab.example/", True),
        ("http://lab.example", False),
    ],
)
def test_origins(origin: str, ok: bool) -> None:
    policy = _loopback_policy(allowed_origins=["https://LAB.example/"])
    assert policy.origin_ok(origin) is ok


def test_default_ports_of_the_origin_schemes() -> None:
    assert _loopback_policy(port=80).origin_ok("http://127.0.0.1")
    assert not _loopback_policy(port=80).origin_ok("https://127.0.0.1")
    assert _loopback_policy(port=443).origin_ok("https://localhost")


def test_browser_refusal_judges_the_origin_else_the_referer_else_nothing() -> None:
    policy = _loopback_policy()
    assert policy.browser_refusal(None, None) is None and policy.browser_refusal(None, "") is None
    assert policy.browser_refusal("http://127.0.0.1:8000", "http://evil.example/") is None  # the Origin decides
    assert policy.browser_refusal("http://evil.example", None) == "Origin 'http://evil.example' is not this server"
    assert policy.browser_refusal(None, "http://localhost:8000/index.html?x=1") is None
    assert policy.browser_refusal(None, "http://evil.example/page") == "Referer 'http://evil.example' is not this server"
    assert policy.browser_refusal("null", None) is not None


def test_a_policy_is_immutable_and_by_default_takes_no_ip_literal() -> None:
    import dataclasses

    policy = AccessPolicy(frozenset({"bike.lan"}), 8000)
    assert policy.any_ip_literal is False and policy.extra_origins == frozenset()
    assert policy.host_refusal("10.1.2.3:8000") is not None and policy.host_refusal("bike.lan:8000") is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        policy.port = 1  # type: ignore[misc]


def test_a_name_that_does_not_resolve_leaves_the_policy_with_the_names_it_has(monkeypatch: pytest.MonkeyPatch) -> None:
    def unresolvable(name: str) -> object:
        raise socket.gaierror("no such host")

    monkeypatch.setattr(socket, "gethostbyname_ex", unresolvable)
    policy = _loopback_policy(host="0.0.0.0")
    assert socket.gethostname().lower() in policy.own_hosts and "127.0.0.1" in policy.own_hosts
