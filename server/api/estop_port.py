"""The e-stop port: POST /api/estop in a small process of its own, beside the server.

Through the server, an e-stop waits behind uvicorn's event loop and the interpreter lock it
shares with every other request, the view and the experiments: p99 22–60 ms under the benchmark
load, and a bare FastAPI request through uvicorn measured p99 1.6–4.5 ms on this VM, idle
(BENCHMARKS.md, benchmarks/http_floor.py). So `powersteer serve` also listens on a second port
(settings.estop_port, default 8001; 0 = ephemeral) served by this process, which does nothing
else: it takes the request, writes one packet on the e-stop wire (server/loop/estop_wire.py)
and answers when the loop process says which tick wrote 0 N·m. The REST endpoint stays (the
same e-stop, through the server).

The rules are the REST app's (server/api/auth.py): the Host must name this server (DNS
rebinding); a browser's Origin (or, without one, its Referer) must be the REST server's own
origin — the dashboard's page — or a configured one; the bearer token when writes need one
(the e-stop too: server/api/auth.py says why), the right token always served and a client's run
of wrong ones slowed per attempt (`FailedAttempts`: 401, then 429 answered late, while the port
goes on serving every other connection). CORS is opened to exactly those origins,
so the dashboard's page may call it (with a preflight for its Authorization header) and no
other page can. Every e-stop it passes on is an audit event "write" (route "POST /api/estop
(e-stop port)", the client, whether a token was sent, the Origin, the cause), recorded by the
loop with the e-stop: like the REST app's writes, it reaches the recording of a run in progress.

    POST /api/estop   optional JSON {"cause": "..."} (≤ 200 characters) → 200 {"estop": "applied",
                      "applied_at_tick", "applied_mono_s", "received_mono_s"} (CLOCK_MONOTONIC s);
                      503 when the loop did not answer within ANSWER_TIMEOUT_S (dead or stalled:
                      the server's supervision and the drive's command timeout act then)
    OPTIONS           a preflight from an allowed origin: 204; any other: 403
    GET /healthz      200 while the wire to the loop is open

One thread and one `select` over the listening socket, the wire and at most MAX_CLIENTS
connections (each closed after IDLE_S idle); h11 parses HTTP/1.1. Where permitted the process
runs at SCHED_FIFO just below the loop. It ends with its wire (its loop process ended: every
loop process gets a port process of its own, on the same listening socket), with its parent,
or on SIGTERM.

`EstopPort` is the server's side: it binds the port once and keeps the listening socket, so the
port's number and URL never change. `LoopClient(estop_port=...)` starts a port process for each
loop process and supervises it: one that dies while its loop lives (killed, crashed) is an event
"estop_port_died" with its cause and is replaced at once, on the same listening socket and the
same wire (the server keeps its own end of the wire open for that). Connections made meanwhile
wait in the listening socket's queue and are served by the new process; the one the dead process
held is lost (the dashboard reads the port from GET /api/status again, then falls back to REST).
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import h11

from server.api.auth import AccessPolicy, FailedAttempts, token_matches
from server.loop import estop_wire
from server.loop.scheduling import set_realtime

ANSWER_TIMEOUT_S = 0.5
"""How long the port waits for the loop's answer before 503 (a healthy loop answers within ≈ 2 ticks)."""
MAX_CLIENTS = 32
"""Connections kept at once; beyond, the oldest is closed (a flood cannot hold the port)."""
IDLE_S = 10.0
"""A connection with no complete request for this long is closed."""
MAX_BODY_BYTES = 1024
MAX_CAUSE_CHARS = 200
"""As the REST route's EstopIn.cause."""
MAX_HEADER_BYTES = 8192
PARENT_CHECK_S = 0.2
"""The select's longest sleep: how often the process checks that its parent lives."""
RT_BELOW_LOOP = 5
"""SCHED_FIFO priority below the loop's (the loop must never wait for this process)."""


@dataclass(frozen=True)
class PortRules:
    """What the port process checks (JSON on its standard input: no secret in its argv).

    Attributes:
        hosts: the Host policy of this port (its own port number).
        origins: the Origin policy: the REST server's own origin (its port) and configured ones.
        token: the bearer token; token_required: writes need it.
        parent_pid: the server's pid (the process ends when it is gone).
        rt_priority: SCHED_FIFO priority to ask for (None: normal scheduling).
    """

    hosts: AccessPolicy
    origins: AccessPolicy
    token: str | None
    token_required: bool
    parent_pid: int
    rt_priority: int | None = None

    def to_json(self) -> str:
        def policy(p: AccessPolicy) -> dict[str, Any]:
            return {"own_hosts": sorted(p.own_hosts), "port": p.port, "any_ip_literal": p.any_ip_literal,
                    "extra_origins": sorted(p.extra_origins)}

        return json.dumps({"hosts": policy(self.hosts), "origins": policy(self.origins), "token": self.token,
                           "token_required": self.token_required, "parent_pid": self.parent_pid,
                           "rt_priority": self.rt_priority})

    @classmethod
    def from_json(cls, text: str) -> PortRules:
        doc = json.loads(text)

        def policy(d: dict[str, Any]) -> AccessPolicy:
            return AccessPolicy(frozenset(d["own_hosts"]), d["port"], bool(d["any_ip_literal"]), frozenset(d["extra_origins"]))

        return cls(policy(doc["hosts"]), policy(doc["origins"]), doc["token"], bool(doc["token_required"]),
                   int(doc["parent_pid"]), doc["rt_priority"])


@dataclass
class _Client:
    sock: socket.socket
    address: str
    """The client's IP address (failed token attempts are counted per address)."""
    peer: str
    """address:port."""
    conn: h11.Connection = field(default_factory=lambda: h11.Connection(h11.SERVER, max_incomplete_event_size=MAX_HEADER_BYTES))
    last_active: float = field(default_factory=time.monotonic)
    request: h11.Request | None = None
    body: bytearray = field(default_factory=bytearray)
    held: tuple[float, _Answer] | None = None
    """A wrong token's delayed answer and when it is due (CLOCK_MONOTONIC s): meanwhile nothing
    more is read from this connection, and every other connection is served as usual."""


@dataclass(frozen=True)
class _Answer:
    """A response decided while handling a request (status, JSON document, extra headers); a
    wrong token's is sent `delay_s` late (its client's delayed-answer slot released then)."""

    status: int
    doc: dict[str, Any]
    headers: list[tuple[str, str]] = field(default_factory=list)
    delay_s: float = 0.0


class PortServer:
    """The process's whole work (see the module docstring); `serve()` returns when it should end."""

    def __init__(self, listener: socket.socket, wire: socket.socket, rules: PortRules) -> None:
        self.listener, self.wire, self.rules = listener, wire, rules
        listener.setblocking(False)
        self.clients: dict[socket.socket, _Client] = {}
        self.failures = FailedAttempts()
        # A port process may replace one that was killed, on the same wire: start the ids
        # elsewhere, so that an answer the loop sent to the dead one is never taken for ours.
        self._next_id = int.from_bytes(os.urandom(4), "little")
        self.stop: str | None = None
        self._drain_wire()

    def serve(self) -> str:
        """Until the wire closes, the parent goes or SIGTERM; the reason."""
        while self.stop is None:
            now = time.monotonic()
            due = [c.held[0] for c in self.clients.values() if c.held is not None]
            timeout = min([PARENT_CHECK_S, *(max(0.0, t - now) for t in due)])
            reading = [sock for sock, c in self.clients.items() if c.held is None]
            ready, _, _ = select.select([self.listener, self.wire, *reading], [], [], timeout)
            if os.getppid() != self.rules.parent_pid:
                return "the server is gone"
            for sock in ready:
                if sock is self.wire:
                    self._stray_answer()
                elif sock is self.listener:
                    self._accept()
                elif sock in self.clients:
                    self._receive(self.clients[sock])
            self._send_due()
            now = time.monotonic()
            for client in [c for c in self.clients.values() if c.held is None and now - c.last_active > IDLE_S]:
                self._close(client)
        for client in list(self.clients.values()):
            self._close(client)
        return self.stop

    def _drain_wire(self) -> None:
        """Drop the answers waiting on the wire at start (to a port process this one replaces)."""
        while self.stop is None and select.select([self.wire], [], [], 0)[0]:
            self._stray_answer()

    def _send_due(self) -> None:
        """Send the delayed answers that are due, then go on with what their clients sent since."""
        now = time.monotonic()
        for client in [c for c in self.clients.values() if c.held is not None and c.held[0] <= now]:
            assert client.held is not None
            answer, client.held = client.held[1], None
            self.failures.release(client.address)
            if self._answered(client, answer):
                self._process(client)

    # --- connections -------------------------------------------------------------------------

    def _accept(self) -> None:
        try:
            sock, address = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(True)
        sock.settimeout(1.0)  # a response is a few hundred bytes: a client that does not read them is dropped
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if len(self.clients) >= MAX_CLIENTS:
            self._close(min(self.clients.values(), key=lambda c: c.last_active))
        self.clients[sock] = _Client(sock, str(address[0]), f"{address[0]}:{address[1]}")

    def _close(self, client: _Client) -> None:
        self.clients.pop(client.sock, None)
        if client.held is not None:  # its delayed answer will not be sent: the slot is free again
            client.held = None
            self.failures.release(client.address)
        try:
            client.sock.close()
        except OSError:
            pass

    def _receive(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except OSError:
            self._close(client)
            return
        client.last_active = time.monotonic()
        try:
            client.conn.receive_data(data)
        except h11.RemoteProtocolError as exc:
            self._bad_request(client, exc)
            return
        self._process(client)

    def _process(self, client: _Client) -> None:
        """Handle the requests h11 has parsed from what `client` sent, until it needs more data
        (or an answer is delayed: the rest waits, parsed or not, until it is sent)."""
        try:
            while client.sock in self.clients and client.held is None:
                event = client.conn.next_event()
                if event is h11.NEED_DATA or event is h11.PAUSED:
                    return
                if isinstance(event, h11.Request):
                    client.request, client.body = event, bytearray()
                elif isinstance(event, h11.Data):
                    client.body += event.data
                    if len(client.body) > MAX_BODY_BYTES:
                        self._respond(client, _Answer(413, {"detail": f"body over {MAX_BODY_BYTES} bytes"}), close=True)
                        return
                elif isinstance(event, h11.EndOfMessage):
                    answer = self._handle(client)
                    if answer.delay_s > 0.0:
                        client.held = (time.monotonic() + answer.delay_s, answer)
                        return
                    if not self._answered(client, answer):
                        return
                elif isinstance(event, h11.ConnectionClosed):
                    self._close(client)
                    return
        except h11.RemoteProtocolError as exc:
            self._bad_request(client, exc)

    def _answered(self, client: _Client, answer: _Answer) -> bool:
        """Send `answer` and ready the connection for its next request; False when it was closed."""
        self._respond(client, answer)
        if client.sock not in self.clients:
            return False
        if client.conn.our_state is h11.MUST_CLOSE or client.conn.their_state is h11.MUST_CLOSE:
            self._close(client)
            return False
        try:
            client.conn.start_next_cycle()
        except h11.LocalProtocolError:  # the client had not finished its request: nothing more to serve
            self._close(client)
            return False
        return True

    def _bad_request(self, client: _Client, exc: Exception) -> None:
        if client.conn.our_state in (h11.IDLE, h11.SEND_RESPONSE):
            self._respond(client, _Answer(400, {"detail": f"bad HTTP request: {exc}"}), close=True)
        self._close(client)

    def _respond(self, client: _Client, answer: _Answer, close: bool = False) -> None:
        body = json.dumps(answer.doc).encode() if answer.status != 204 else b""
        headers = [("content-type", "application/json"), ("content-length", str(len(body))), *answer.headers]
        if close:
            headers.append(("connection", "close"))
        try:
            out = client.conn.send(h11.Response(status_code=answer.status, headers=headers))
            if body:
                out += client.conn.send(h11.Data(data=body))
            out += client.conn.send(h11.EndOfMessage())
            client.sock.sendall(out)
        except (OSError, h11.LocalProtocolError):
            self._close(client)
        if close:
            self._close(client)

    # --- requests ----------------------------------------------------------------------------

    def _handle(self, client: _Client) -> _Answer:
        request = client.request
        assert request is not None
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in request.headers}
        method, path = request.method.decode("latin-1"), request.target.decode("latin-1").split("?", 1)[0]
        refusal = self.rules.hosts.host_refusal(headers.get("host"))
        if refusal is not None:
            return _Answer(403, {"detail": refusal})
        origin = headers.get("origin")
        cors = [("access-control-allow-origin", origin), ("vary", "Origin")] if origin and self.rules.origins.origin_ok(origin) else []
        if path == "/healthz":
            if method != "GET":
                return _Answer(405, {"detail": "GET only"}, [("allow", "GET")])
            return _Answer(200, {"status": "ok", "pid": os.getpid()}, cors)
        if path != "/api/estop":
            return _Answer(404, {"detail": "this port serves POST /api/estop (and GET /healthz) only"})
        if method == "OPTIONS":
            if not cors:
                return _Answer(403, {"detail": f"Origin {origin!r} may not call the e-stop port"})
            return _Answer(204, {}, [*cors, ("access-control-allow-methods", "POST"),
                                     ("access-control-allow-headers", "authorization, content-type"),
                                     ("access-control-max-age", "600")])
        if method != "POST":
            return _Answer(405, {"detail": "POST only"}, [("allow", "POST, OPTIONS")])
        refusal = self.rules.origins.browser_refusal(origin, headers.get("referer"))
        if refusal is not None:
            return _Answer(403, {"detail": refusal})
        if self.rules.token_required:
            scheme, _, token = headers.get("authorization", "").partition(" ")
            presented = token.strip() if scheme.lower() == "bearer" and token.strip() else None
            # the right token first: a client's earlier wrong ones never refuse it (auth.FailedAttempts)
            if not token_matches(self.rules.token, presented):
                token_refusal = self.failures.refusal(client.address, token_sent=presented is not None)
                return _Answer(token_refusal.status, {"detail": token_refusal.detail},
                               [(k.lower(), v) for k, v in token_refusal.headers().items()] + cors, delay_s=token_refusal.delay_s)
        try:
            cause = _cause(bytes(client.body))
        except ValueError as exc:
            return _Answer(400, {"detail": str(exc)}, cors)
        # the same detail as the REST app's audit of its writes (server/api/middleware.py WriteAudit)
        audit = json.dumps({"client": client.peer, "token_sent": "authorization" in headers, "origin": origin,
                            "change": {"cause": cause}})
        status, doc = self._estop(cause, audit)
        return _Answer(status, doc, cors)

    def _estop(self, cause: str, audit: str) -> tuple[int, dict[str, Any]]:
        """One e-stop through the wire: (200, the loop's answer) or (503, why not)."""
        request_id, self._next_id = self._next_id, (self._next_id + 1) & 0xFFFFFFFF
        received = time.monotonic()
        try:
            self.wire.send(estop_wire.encode_request(request_id, f"e-stop port: {cause}", audit))
        except OSError as exc:
            self.stop = "the loop's wire is closed"
            return 503, {"detail": f"the loop process is gone ({exc}); the server answers at /healthz"}
        deadline = received + ANSWER_TIMEOUT_S
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select([self.wire], [], [], left)
            if not ready:
                break
            packet = self.wire.recv(64)
            if not packet:
                self.stop = "the loop's wire is closed"
                return 503, {"detail": "the loop process ended before it answered"}
            answer = estop_wire.decode_answer(packet)
            if answer is not None and answer[0] == request_id:
                return 200, {"estop": "applied", "applied_at_tick": answer[1], "applied_mono_s": answer[2],
                             "received_mono_s": received}
        return 503, {"detail": f"the loop did not acknowledge the e-stop within {ANSWER_TIMEOUT_S:g} s (stalled?); "
                               "it may still apply it: check GET /api/status"}

    def _stray_answer(self) -> None:
        """An answer nobody waits for (its request timed out), or the wire's end-of-file."""
        try:
            packet = self.wire.recv(64)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            packet = b""
        if not packet:
            self.stop = "the loop's wire is closed (the loop process ended)"


def _cause(body: bytes) -> str:
    """The cause in an optional JSON body {"cause": str}; ValueError with the reason otherwise."""
    if not body.strip():
        return "operator"
    try:
        doc = json.loads(body)
    except ValueError:
        raise ValueError("the body must be JSON: {\"cause\": \"...\"} (or empty)") from None
    if not isinstance(doc, dict) or set(doc) - {"cause"}:
        raise ValueError("the body may only have the field \"cause\"")
    cause = doc.get("cause", "operator")
    if not isinstance(cause, str) or len(cause) > MAX_CAUSE_CHARS:
        raise ValueError(f"cause must be a string of at most {MAX_CAUSE_CHARS} characters")
    return cause or "operator"


class EstopPort:
    """The server's side: the listening socket (bound once) and a port process per loop process.

    Args:
        host, port: where to listen (port 0: an ephemeral port; see `port`).
        rules_for: the rules, given the port actually bound.
    """

    def __init__(self, host: str, port: int, rules_for: Any) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.listener = socket.socket(family, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((host, port))
            self.listener.listen(64)
        except OSError:
            self.listener.close()
            raise
        self.host, self.port = host, int(self.listener.getsockname()[1])
        self.rules: PortRules = rules_for(self.port)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/api/estop"

    def command(self, wire_fd: int) -> tuple[list[str], list[int], bytes]:
        """How to start a port process on the listening socket and a loop process's wire end
        `wire_fd`: (argv, descriptors to pass, standard input). `LoopClient` starts it beside
        each loop process, as it starts the loop process."""
        listen_fd = self.listener.fileno()
        argv = [sys.executable, "-m", "server.api.estop_port", "--listen-fd", str(listen_fd), "--wire-fd", str(wire_fd)]
        return argv, [listen_fd, wire_fd], self.rules.to_json().encode()

    def refuse_waiting(self) -> int:
        """Answer 503 to every connection made while no port process ran (before the first loop
        process, or between a loop process's end and the next): there was no loop to stop, and
        an e-stop applied now would come after whatever the operator did since (a reset, say).
        Called before the port process of each new loop process starts — not when one replaces a
        port process that died while its loop ran: those requests are served, the loop never
        stopped; returns how many were refused."""
        refused = 0
        while select.select([self.listener], [], [], 0)[0]:
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                break
            with sock:
                sock.settimeout(0.1)
                try:
                    sock.sendall(_REFUSED_WHILE_DOWN)
                except OSError:
                    pass
            refused += 1
        return refused

    def close(self) -> None:
        self.listener.close()


_REFUSED_BODY = json.dumps({"detail": "no loop process was running when this e-stop came in; nothing was applied"}).encode()
_REFUSED_WHILE_DOWN = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\n"
                       b"content-length: " + str(len(_REFUSED_BODY)).encode() + b"\r\nconnection: close\r\n\r\n" + _REFUSED_BODY)


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m server.api.estop_port")
    parser.add_argument("--listen-fd", type=int, required=True)
    parser.add_argument("--wire-fd", type=int, required=True)
    args = parser.parse_args(argv)
    rules = PortRules.from_json(sys.stdin.read())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C in the terminal is the server's to handle
    server = PortServer(socket.socket(fileno=args.listen_fd), socket.socket(fileno=args.wire_fd), rules)
    signal.signal(signal.SIGTERM, lambda *_: setattr(server, "stop", "SIGTERM"))
    if rules.rt_priority is not None:
        set_realtime(max(1, rules.rt_priority - RT_BELOW_LOOP))
    server.serve()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
