"""Two ASGI middlewares of the REST app: the Host/Origin check, and the audit of every accepted write.

`HostOriginCheck` applies `server.api.auth.AccessPolicy` before any route runs: a Host that is not
this server → 403 (also for websockets); a state-changing method whose Origin/Referer is not
this server → 403. Nothing else is touched, so GET requests of the dashboard and scripts
without an Origin pass as before.

`WriteAudit` records, for every write the app answered with 2xx, an event "write" in the
loop client's log: the route, the client address, whether a token was sent, the Origin, and
the body (the change itself, cut at `MAX_BODY_BYTES`). The log's listeners put it in the
recording of a running experiment, so a run's file shows every change made during it.
"""

from __future__ import annotations

import json
from typing import Any
from collections.abc import Awaitable, Callable

from server.api.auth import UNSAFE_METHODS, AccessPolicy

Scope = dict[str, Any]
Message = dict[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

MAX_BODY_BYTES = 4096
"""How much of a write's body goes into its audit event."""


def _headers(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}


async def _refuse(send: Send, scope: Scope, reason: str) -> None:
    if scope["type"] == "websocket":
        await send({"type": "websocket.close", "code": 1008, "reason": reason[:120]})
        return
    body = json.dumps({"detail": reason}).encode()
    await send({"type": "http.response.start", "status": 403,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


class HostOriginCheck:
    """Refuses foreign Hosts, and writes (or websockets) from foreign origins (see the module docstring)."""

    def __init__(self, app: ASGIApp, policy: AccessPolicy) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket"):
            headers = _headers(scope)
            reason = self.policy.host_refusal(headers.get("host"))
            if reason is None and (scope["type"] == "websocket" or scope.get("method") in UNSAFE_METHODS):
                reason = self.policy.browser_refusal(headers.get("origin"), headers.get("referer"))
            if reason is not None:
                await _refuse(send, scope, reason)
                return
        await self.app(scope, receive, send)


class WriteAudit:
    """An event for every accepted write (see the module docstring)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") not in UNSAFE_METHODS:
            await self.app(scope, receive, send)
            return
        body = bytearray()
        status = [0]

        async def receive_and_keep() -> Message:
            message = await receive()
            if message["type"] == "http.request" and len(body) < MAX_BODY_BYTES:
                body.extend(message.get("body", b"")[: MAX_BODY_BYTES - len(body)])
            return message

        async def send_and_note(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = int(message["status"])
            await send(message)

        await self.app(scope, receive_and_keep, send_and_note)
        loop = getattr(scope["app"].state, "loop", None)
        if loop is None or not 200 <= status[0] < 300:
            return
        headers = _headers(scope)
        client = scope.get("client")
        try:
            change: Any = json.loads(body) if body else None
        except ValueError:
            change = body.decode("utf-8", errors="replace")
        detail = {
            "client": f"{client[0]}:{client[1]}" if client else None,
            "token_sent": "authorization" in headers,
            "origin": headers.get("origin"),
            "status": status[0],
            "change": change,
        }
        loop.events.add("write", f"{scope['method']} {scope.get('path', '')}", json.dumps(detail, default=str))
