"""Assembles the app: `create_app(settings)` (routers, error handlers, lifespan). Nothing else lives here."""

from __future__ import annotations

import math
import sys
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from server.auth import resolve_token
from server.lifespan import BackendFactory, make_lifespan
from server.routers import analysis, captures, config, experiments, safety, sim, state, status
from server.runner import ChangeRefused
from server.settings import Settings


def _json_safe(value: Any) -> Any:
    """Error bodies may echo inputs such as NaN/inf, which JSON cannot carry: replace them by strings."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


async def _refused(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ChangeRefused)
    return JSONResponse(status_code=exc.status_code, content={"detail": _json_safe(exc.detail)})


async def _invalid(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return JSONResponse(status_code=422, content={"detail": _json_safe(list(exc.errors()))})


def create_app(settings: Settings | None = None, backend_factory: BackendFactory | None = None) -> FastAPI:
    """The FastAPI app for `settings` (defaults: environment / POWERSTEER_*).

    A token is generated (and printed to stderr) when the bind address is not loopback and
    none is configured. `backend_factory(settings)` replaces the registry backend (tests).
    """
    settings, generated = resolve_token(settings or Settings())
    if generated:
        print(
            f"powersteer: bound to {settings.host}; writes need the header\n"
            f"    Authorization: Bearer {settings.token}\n",
            file=sys.stderr,
            flush=True,
        )
    app = FastAPI(
        title="powersteer",
        version="0.1.0",
        description="Power-steering assist for an e-bike with a toddler seat: live configuration, "
        "safety (estop/reset) and analysis of the DOB assist loop. Angles rad, torques N·m, frequencies Hz.",
        lifespan=make_lifespan(settings, backend_factory),
    )
    app.state.settings = settings
    app.state.runner = None
    app.state.experiments = None
    app.state.captures = None
    app.add_exception_handler(ChangeRefused, _refused)
    app.add_exception_handler(RequestValidationError, _invalid)
    for module in (config, sim, state, status, analysis, safety, experiments, captures):
        app.include_router(module.router)
    from web.dashboard import router as dashboard_router  # the page at / and its static files

    app.include_router(dashboard_router)
    return app
