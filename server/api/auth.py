"""Who may do what: the token policy and the Host/Origin policy, shared by the REST app and the live view.

Threat model (README, "Access"): the server runs on the engineer's laptop; any web page that
laptop's browser opens can send requests to 127.0.0.1.

* **Tokens.** Reads are open. Writes (POST, PATCH, PUT, DELETE) need `Authorization: Bearer
  <token>` when a token is configured, when the server is bound to anything but loopback, and
  always on real hardware (a backend whose class declares `real_hardware`, the default of
  `hwio.base.BackendCapabilities`: the CAN bike, and any backend that does not say it is
  simulated); `resolve_token` then generates one to be printed at start, as Jupyter does.
  Compared in constant time; never logged, never put in a URL.
* **Failed attempts** (`FailedAttempts`) are slowed per attempt, never by locking the client
  out: the right token is checked first and always passes, whatever the client sent before (the
  operator's e-stop must not wait out a mistyped token). A request without a token is no guess
  and is answered 401 at once, uncounted (a page opened before the token was pasted in). A wrong
  token is counted for its client (IP address): the first `FREE_FAILURES` within
  `FAILURE_WINDOW_S` are answered 401 at once; each further one 429 after a delay that doubles
  from `BASE_DELAY_S` to `MAX_DELAY_S`; with `MAX_DELAYED` such answers pending for the client, 429
  at once (a flood cannot hold connections). This slows a guesser that waits for its answers;
  one that sends many guesses at once learns a right one at once — inherent when the right token
  must always pass, so the real defence is the token's length: the generated one has 192 bits,
  and a configured one shorter than `MIN_TOKEN_CHARS` is warned about at start.
* **The e-stop needs the token too** wherever writes do (POST /api/estop, the e-stop port, the
  view's button): a decision, with its reasons. (1) On the real bike an e-stop is not "only
  safer": it drops the assist to 0 N·m within safe_ramp_s (≤ 50 ms), mid-manoeuvre with a child
  on the front seat — the sudden loss of assist car power steering is designed against — so a
  stranger must not be able to trigger it at will. (2) A token-less e-stop would let in exactly
  the senders the token is for (scripts on the network when bound off loopback, other users of
  the machine): the threat model's web pages and DNS-rebinding pages are refused by the
  Host/Origin rules before any token is read, e-stops included. (3) The operator's e-stop carries
  the token and is never refused for anything else (no throttle, no busy guard, no queue: the
  failure throttle above never stands in the right token's way). (4) The rider does not depend on
  it: brakes, the limiter, the oscillation monitor, supervision and the drive's command timeout
  act without any request. (5) One rule for both backends: the simulated demo rehearses the
  bike's. On the loopback demo without a token anyone local may e-stop, as for every write.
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
import math
import secrets
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

from hwio.registry import backend_capabilities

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
    or it drives real hardware (a child may be on it: no token-free writes even on loopback) —
    as the backend's class declares it (BackendCapabilities.real_hardware; read before it opens)."""
    return bool(settings.token) or not is_loopback(settings.host) or backend_capabilities(settings.backend).real_hardware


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


FREE_FAILURES = 3
"""Wrong tokens a client may present within FAILURE_WINDOW_S that are answered (401) at once."""
FAILURE_WINDOW_S = 60.0
"""How long a wrong token counts against its client, s."""
BASE_DELAY_S = 0.25
"""The delay of the first wrong token beyond the free ones, s; it doubles with each further one."""
MAX_DELAY_S = 4.0
"""The longest delay of a wrong token's answer, s."""
MAX_DELAYED = 8
"""Delayed answers a client may have pending at once; beyond, 429 at once (no connection held)."""
MIN_TOKEN_CHARS = 16
"""A configured token shorter than this is warned about at start (guessing is slowed, not stopped)."""
TOKEN_REQUIRED_DETAIL = "a valid bearer token is required for writes"


@dataclass(frozen=True)
class TokenRefusal:
    """How to refuse a request whose token is missing or wrong (`FailedAttempts.refusal`).

    Attributes:
        status: 401 (missing, or a wrong token within the free ones) or 429 (a wrong token beyond).
        detail: the answer's text.
        delay_s: hold the answer this long before sending it, s (0: at once).
        held: a delayed-answer slot of the client was taken: `FailedAttempts.release` it once answered.
        recent: the client's wrong tokens within the window, this one included (0: no token sent).
    """

    status: int
    detail: str
    delay_s: float = 0.0
    held: bool = False
    recent: int = 0

    def headers(self) -> dict[str, str]:
        """The answer's extra headers: the Bearer challenge, and Retry-After on a 429."""
        out = {"WWW-Authenticate": "Bearer"}
        if self.status == 429:
            out["Retry-After"] = str(max(1, math.ceil(self.delay_s or BASE_DELAY_S)))
        return out


class FailedAttempts:
    """Wrong tokens per client, slowed per attempt (module docstring, "Failed attempts"); any thread.

    Args:
        free: wrong tokens within `window_s` answered at once.
        window_s: how long a wrong token counts, s.
        base_delay_s, max_delay_s: the delay of the first wrong token beyond `free`, doubling up to the cap, s.
        max_delayed: delayed answers pending per client before further ones are refused at once.
    """

    def __init__(self, free: int = FREE_FAILURES, window_s: float = FAILURE_WINDOW_S, base_delay_s: float = BASE_DELAY_S,
                 max_delay_s: float = MAX_DELAY_S, max_delayed: int = MAX_DELAYED) -> None:
        self.free, self.window_s = free, window_s
        self.base_delay_s, self.max_delay_s, self.max_delayed = base_delay_s, max_delay_s, max_delayed
        self._seen: dict[str, deque[float]] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def recent(self, client: str) -> int:
        """The client's wrong tokens within the window."""
        with self._lock:
            return self._recent(client, time.monotonic())

    def _recent(self, client: str, now: float) -> int:
        seen = self._seen.get(client)
        while seen and now - seen[0] > self.window_s:
            seen.popleft()
        return len(seen) if seen else 0

    def failed(self, client: str) -> tuple[int, float]:
        """Count a wrong token of `client`: (its wrong tokens within the window, this one included;
        the delay its answer gets, s — 0 within the free ones)."""
        now = time.monotonic()
        with self._lock:
            self._seen.setdefault(client, deque(maxlen=64)).append(now)
            if len(self._seen) > 4096:  # a bound on memory, whatever the clients do
                self._seen.pop(next(iter(self._seen)))
            recent = self._recent(client, now)
        beyond = recent - self.free
        return recent, 0.0 if beyond <= 0 else min(self.max_delay_s, self.base_delay_s * 2.0 ** min(beyond - 1, 32))

    def hold(self, client: str) -> bool:
        """Take one of the client's `max_delayed` delayed-answer slots; False when none is free."""
        with self._lock:
            held = self._held.get(client, 0)
            if held >= self.max_delayed:
                return False
            self._held[client] = held + 1
            return True

    def release(self, client: str) -> None:
        """Give back a slot taken by `hold` (the delayed answer was sent, or its connection closed)."""
        with self._lock:
            held = self._held.get(client, 0) - 1
            if held > 0:
                self._held[client] = held
            else:
                self._held.pop(client, None)

    def refusal(self, client: str, token_sent: bool, may_delay: bool = True) -> TokenRefusal:
        """How to refuse `client`'s write whose token did not match (call only then: the right token
        is never counted nor delayed). No token: 401 at once, not counted. A wrong one: counted;
        401 at once within the free ones, else 429 after the delay (`may_delay` False: 429 at once)."""
        if not token_sent:
            return TokenRefusal(401, TOKEN_REQUIRED_DETAIL)
        recent, delay = self.failed(client)
        if delay <= 0.0:
            return TokenRefusal(401, TOKEN_REQUIRED_DETAIL, recent=recent)
        text = (f"too many wrong tokens from this client ({recent} in the last {self.window_s:g} s): each further one "
                "is answered late; a write with the right token is never delayed")
        if may_delay and self.hold(client):
            return TokenRefusal(429, f"{text} (this one after {delay:g} s)", delay_s=delay, held=True, recent=recent)
        return TokenRefusal(429, f"{text} (this one at once: {self.max_delayed} delayed answers are pending)", recent=recent)


def weak_token(token: str | None) -> bool:
    """True for a configured token short enough to be guessed (see "Failed attempts")."""
    return bool(token) and len(token or "") < MIN_TOKEN_CHARS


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
    def for_server(cls, settings: Settings, port: int | None) -> AccessPolicy:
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
