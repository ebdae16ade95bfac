"""The one place where domain errors (server/errors.py) become HTTP status codes."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import Scope

from server.api.responses import api_routes
from server.errors import Busy, Conflict, Invalid, LoopUnavailable, NotAvailable, Refused, Unstable
from server.plain import plain

STATUS: dict[type[Refused], int] = {
    Invalid: 422,
    Unstable: 409,
    Conflict: 409,
    NotAvailable: 404,
    LoopUnavailable: 503,
    Busy: 503,
}
"""HTTP status of each refusal."""


def status_of(exc: Refused) -> int:
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return 500


async def _refused(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, Refused)
    headers = {"Retry-After": "1"} if isinstance(exc, Busy) else None
    return JSONResponse(status_code=status_of(exc), content={"detail": plain(exc.detail)}, headers=headers)


async def _invalid(_: Request, exc: Exception) -> JSONResponse:
    # A body may echo inputs such as NaN/inf, which JSON cannot carry: `plain` makes them null.
    assert isinstance(exc, RequestValidationError)
    return JSONResponse(status_code=422, content={"detail": plain(list(exc.errors()))})


def allow_header(app: Any, scope: Scope) -> str | None:
    """The methods of every route whose path matches `scope`'s, for a 405's `Allow`: Starlette
    lists only those of the first route that matched the path, and FastAPI has a route per method."""
    methods: set[str] = set()
    for route in api_routes(app.router.routes):
        route_methods = getattr(route, "methods", None)
        if not route_methods:
            continue
        match, _ = route.matches({**scope, "method": next(iter(route_methods))})
        if match is Match.FULL:
            methods |= set(route_methods)
    return ", ".join(sorted(methods)) if methods else None


async def _http(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == 405:
        allow = allow_header(request.app, request.scope)
        if allow is not None:
            exc.headers = {**(exc.headers or {}), "Allow": allow}
    return await http_exception_handler(request, exc)


def install(app: FastAPI) -> None:
    """Register the handlers on `app`."""
    app.add_exception_handler(Refused, _refused)
    app.add_exception_handler(RequestValidationError, _invalid)
    app.add_exception_handler(StarletteHTTPException, _http)
