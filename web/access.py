"""The live view's Host/Origin gate: the server's access rule applied to viser's HTTP and websocket.

viser serves its page and its websocket from one `websockets` server and offers no hook for
the handshake, so `gated_viser` wraps `websockets.asyncio.server.serve` while a ViserServer is
being built (the only `serve` call then) and puts a `process_request` in front of viser's own:
every request — the page, its files and the websocket upgrade — is first passed to
`check(headers, is_websocket, port)`, and refused with 403 when it returns a reason. The check
itself is the server's (`server.api.auth.AccessPolicy`): the view only receives it.
tests/web/test_cross_origin.py proves the gate is in place (a foreign Origin or Host is refused),
so a viser that changed how it serves would fail there, not silently open.
"""

from __future__ import annotations

import contextlib
import http
from typing import Any
from collections.abc import Callable, Iterator, Mapping

import websockets.asyncio.server

AccessCheck = Callable[[Mapping[str, str], bool, int], "str | None"]
"""(request headers, is a websocket upgrade, the port served) → why it is refused, or None."""


@contextlib.contextmanager
def gated_viser(check: AccessCheck) -> Iterator[None]:
    """While active, `websockets.asyncio.server.serve` puts `check` before the given process_request."""
    original_serve = websockets.asyncio.server.serve

    def serve(handler: Any, host: Any = None, port: Any = None, **kwargs: Any) -> Any:
        inner = kwargs.get("process_request")
        bound: list[int] = []

        def process_request(connection: Any, request: Any) -> Any:
            if not bound:
                bound.append(int(connection.local_address[1]))
            headers = {k.lower(): v for k, v in request.headers.raw_items()}
            upgrade = headers.get("upgrade", "").lower() == "websocket"
            reason = check(headers, upgrade, bound[0])
            if reason is not None:
                return connection.respond(http.HTTPStatus.FORBIDDEN, f"refused: {reason}\n")
            return inner(connection, request) if inner is not None else None

        kwargs["process_request"] = process_request
        return original_serve(handler, host, port, **kwargs)

    # a monkeypatch: `serve` is a class in websockets' types, stood in for here by a function
    websockets.asyncio.server.serve = serve  # type: ignore[misc, assignment]
    try:
        yield
    finally:
        websockets.asyncio.server.serve = original_serve  # type: ignore[misc]
