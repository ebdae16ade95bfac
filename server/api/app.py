"""Assembles the app: `create_app(settings)` (routers, error handlers, lifespan). Nothing else lives here."""

from __future__ import annotations

import sys

from fastapi import FastAPI

from server.api import errors
from server.api.responses import document_refusals
from server.api.auth import MIN_TOKEN_CHARS, AccessPolicy, FailedAttempts, resolve_token, weak_token, writes_require_token
from server.api.middleware import HostOriginCheck, WriteAudit
from server.api.lifespan import make_lifespan
from server.api.routers import (
    analysis, captures, config, experiments, identification, parameter_sets, safety, sim, state, status, sweeps,
)
from server.api.settings import Settings
from web.dashboard import router as dashboard_router


def create_app(settings: Settings | None = None) -> FastAPI:
    """The FastAPI app for `settings` (defaults: environment / POWERSTEER_*).

    A token is generated (and printed to stderr) when one is mandatory (off loopback, or real
    hardware: `hwio.base.BackendCapabilities.real_hardware`) and none is configured.
    """
    settings, generated = resolve_token(settings or Settings())
    if generated:
        print(
            f"powersteer: {settings.backend} backend on {settings.host}; writes need the header\n"
            f"    Authorization: Bearer {settings.token}\n",
            file=sys.stderr,
            flush=True,
        )
    elif weak_token(settings.token):
        # guessing is slowed per attempt, not stopped (server/api/auth.py, "Failed attempts")
        print(f"powersteer: warning: the configured token has fewer than {MIN_TOKEN_CHARS} characters; "
              "a short token can be guessed", file=sys.stderr, flush=True)
    app = FastAPI(
        title="powersteer",
        version="0.1.0",
        description="Power-steering assist for an e-bike with a toddler seat: live configuration, "
        "safety (estop/reset) and analysis of the DOB assist loop. Angles rad, torques N·m, frequencies Hz.",
        lifespan=make_lifespan(settings),
    )
    app.state.settings = settings
    app.state.loop = app.state.experiments = app.state.sweeps = app.state.identification = app.state.captures = app.state.view = None
    app.state.writes_require_token = writes_require_token(settings)
    app.state.failed_tokens = FailedAttempts()
    errors.install(app)
    # Starlette runs the middleware added last first: the guard refuses before anything is audited.
    app.add_middleware(WriteAudit)
    app.add_middleware(HostOriginCheck, policy=AccessPolicy.for_server(settings, settings.port))
    for module in (config, sim, state, status, analysis, safety, experiments, sweeps, identification, captures, parameter_sets):
        app.include_router(module.router)
    app.include_router(dashboard_router)  # the page at / and its static files
    document_refusals(app)  # every refusal a route can give, in its OpenAPI responses
    return app
