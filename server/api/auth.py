"""Who may do what: the token policy and the Host/Origin policy, shared by the REST app and the live view.

Threat model (README, "Access"): the server runs on the engineer's laptop; any web page that
laptop's browser opens can send requests to 127.0.0.1.

* **Tokens.** Reads are open. Writes (POST, PATCH, PUT, DELETE) need `Authorization: Bearer
  <token>` when a token is configured, when the server is bound to anything but loopback, and
  always with the real bike (backend "can"); `resolve_token` then generates one to be printed
  at start, as Jupyter does. Compared in constant time; a client's run of failures is refused
  with 429 beyond `FailedAttempts.per_s` a second; never logged, never put in a URL.
* **Host.** A request whose Host names anything but this server is refused: that defeats DNS
  rebinding (an attacker's name resolved to 127.0.0.1 is not one of ours). IP literals are
  accepted when the server listens on every address (a browser only sends one it was pointed at).
* **Origin.** A write, and every websocket handshake of the live view, whose Origin — or, when a
  browser sends no Origin, whose Referer — is not this server's own origin (or a configured
  one) is refused: a page from elsewhere cannot send the bodiless cross-site POST that browsers
  send without a preflight. Requests with neither header (scripts, curl, httpx) are not
  browser-driven and keep working, under the token rule. CORS is never opened by the REST app
  (the e-stop port, server/api/estop_port.py, opens it to the server's own origin only).
"""

from __future__ import annotations

import ipaddress
import secrets
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

if TYPE_CHECKING:  # type hints only: the e-stop port process imports this module without the settings (and scipy)
    from server.api.settings import Settings

LOOPBACK_NAMES = frozenset({"localhost", "localhost.localdomain", "ip6-localhost", "127.0.0.1", "::1"})
WILDCARDS = frozenset({"0.0.0.0", "::", ""})
UNSAFE_METHODS = frozenset({"POST", "PATCH", "PUT", "DELETE"})


def is_loopback(host: str) -> bool:
    """True when `host` is a loopback address or name (127.0.0.0/8, ::1, localhost)."""
    h = host.strip().strip("[]").lower()
    if h in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def writes_require_token(settings: Settings) -> bool:
    """True when a write must carry the token: a token is set, the server is bound off loopback,
    or it drives the real bike (a child may be on it: no token-free writes even on loopback)."""
    return bool(settings.token) or not is_loopback(settings.host) or settings.backend == "can"


def token_ok(settings: Settings, token: str | None) -> bool:
    """May a client presenting `token` (None = no token) write? Constant-time comparison."""
    return not writes_require_token(settings) or token_matches(settings.token, token)


def token_matches(expected: str | None, token: str | None) -> bool:
    """`token` is the configured one (constant time); False when either is missing."""
    if not expected or token is None:
        return False
    return secrets.compare_digest(token.encode(), expected.encode())


def resolve_token(settings: Settings) -> tuple[Settings, bool]:
    """Settings with a token generated if one is mandatory and missing; (settings, generated)."""
    if writes_require_token(settings) and not settings.token:
        return settings.model_copy(update={"token": secrets.token_urlsafe(24)}), True
    return settings, False


class FailedAttempts:
    """Failed token attempts per client: more than `per_s` in the last second are refused outright."""

    def __init__(self, per_s: int = 3) -> None:
        self.per_s = per_s
        self._seen: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def blocked(self, client: str) -> bool:
        """True while `client` has used up its failures for this second."""
        now = time.monotonic()
        with self._lock:
            recent = self._seen.get(client)
            while recent and now - recent[0] > 1.0:
                recent.popleft()
            return bool(recent) and len(recent) >= self.per_s  # type: ignore[arg-type]

    def failed(self, client: str) -> None:
        with self._lock:
            self._seen.setdefault(client, deque(maxlen=64)).append(time.monotonic())
            if len(self._seen) > 4096:  # a bound on memory, whatever the clients do
                self._seen.pop(next(iter(self._seen)))


def _split_host(value: str) -> tuple[str, int | None]:
    """("example", 8000) from "example:8000", ("::1", 8080) from "[::1]:8080"; port None when absent."""
    value = value.strip()
    if value.startswith("["):
        host, _, rest = value[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else ""
    elif value.count(":") == 1:
        host, _, port = value.partition(":")
    else:
        host, port = value, ""
    return host.lower().rstrip("."), (int(port) if port.isdigit() else None)


@dataclass(frozen=True)
class AccessPolicy:
    """The Host and Origin rules of one listening server (the REST app, or the live view).

    Attributes:
        own_hosts: names and addresses that are this server (lower case, no brackets).
        port: the port it listens on (None: not known in advance, any port is accepted).
        any_ip_literal: accept any IP literal as Host (the server listens on every address).
        extra_origins: further allowed origins, "scheme://host[:port]" (settings.allowed_origins).
    """

    own_hosts: frozenset[str]
    port: int | None
    any_ip_literal: bool = False
    extra_origins: frozenset[str] = frozenset()

    @classmethod
    def for_server(cls, settings: Settings, port: int | None) -> "AccessPolicy":
        """The policy of a server bound to settings.host on `port` (0 or None: an ephemeral port)."""
        bind = settings.host.strip().strip("[]").lower()
        hosts = set(LOOPBACK_NAMES) | {h.lower() for h in settings.allowed_hosts}
        wildcard = bind in WILDCARDS
        if not wildcard:
            hosts.add(bind)
        if wildcard or not is_loopback(bind):
            name = socket.gethostname().lower()
            hosts |= {name, socket.getfqdn().lower()}
            try:
                hosts |= {a.lower() for a in socket.gethostbyname_ex(name)[2]}
            except OSError:
                pass
        origins = frozenset(o.rstrip("/").lower() for o in settings.allowed_origins)
        return cls(frozenset(hosts), port or None, any_ip_literal=wildcard, extra_origins=origins)

    def host_refusal(self, host_header: str | None) -> str | None:
        """Why a request with this Host header is refused (None: it is for this server)."""
        if not host_header:
            return "no Host header"
        host, port = _split_host(host_header)
        if port is not None and self.port is not None and port != self.port:
            return f"Host {host_header!r} names another port"
        if host in self.own_hosts or (self.any_ip_literal and _is_ip(host)):
            return None
        return f"Host {host_header!r} is not this server (DNS rebinding?)"

    def origin_ok(self, origin: str) -> bool:
        """True when `origin` ("scheme://host[:port]") is this server's own, or configured."""
        origin = origin.strip().rstrip("/").lower()
        if origin in self.extra_origins:
            return True
        parts = urlsplit(origin)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            return False  # "null" (sandboxed frames, file:) and anything else odd
        try:
            port = parts.port or (443 if parts.scheme == "https" else 80)
        except ValueError:
            return False
        return parts.hostname.strip("[]") in self.own_hosts and (self.port is None or port == self.port)

    def browser_refusal(self, origin: str | None, referer: str | None) -> str | None:
        """Why a state-changing request (or a websocket handshake) from a browser is refused:
        its Origin, or its Referer when it sends no Origin, is not this server. None: allowed
        (neither header: not a browser-driven request)."""
        if origin is not None:
            return None if self.origin_ok(origin) else f"Origin {origin!r} is not this server"
        if referer:
            parts = urlsplit(referer)
            source = f"{parts.scheme}://{parts.netloc}"
            return None if self.origin_ok(source) else f"Referer {source!r} is not this server"
        return None
