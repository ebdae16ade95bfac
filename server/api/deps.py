"""FastAPI dependencies (Annotated aliases): the loop client, the settings, the experiment engine,
the sweeps, the capture service, and the write guard.

All are `async def`: they only read app.state and compare a token, never block, and FastAPI runs a
plain `def` dependency in its thread pool (one thread hand-off per dependency per request).
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.api.auth import FailedAttempts, token_ok
from server.api.settings import Settings
from server.experiments.capture import CaptureService
from server.experiments.engine import ExperimentManager
from server.experiments.identification import IdentificationManager
from server.experiments.sweeps import SweepManager
from server.loop.client import LoopClient

_bearer = HTTPBearer(
    auto_error=False,
    description="Writes (PATCH, POST, DELETE) need `Authorization: Bearer <token>` when a token is configured "
    "or the server is bound off loopback.",
)


def _app_service(request: Request, name: str, status_code: int, missing: str) -> Any:
    """The service the lifespan put on app.state under `name`, or `status_code` with `missing`."""
    service = getattr(request.app.state, name, None)
    if service is None:
        raise HTTPException(status_code, missing)
    return service


async def get_loop(request: Request) -> LoopClient:
    loop: LoopClient = _app_service(request, "loop", status.HTTP_503_SERVICE_UNAVAILABLE, "the control loop is not running")
    return loop


async def get_experiments(request: Request) -> ExperimentManager:
    manager: ExperimentManager = _app_service(
        request, "experiments", status.HTTP_503_SERVICE_UNAVAILABLE, "the experiment engine is not running"
    )
    return manager


async def get_captures(request: Request) -> CaptureService:
    service: CaptureService = _app_service(
        request, "captures", status.HTTP_404_NOT_FOUND, "the capture buffer is disabled (setting captures_enabled)"
    )
    return service


async def get_sweeps(request: Request) -> SweepManager:
    manager: SweepManager = _app_service(
        request, "sweeps", status.HTTP_503_SERVICE_UNAVAILABLE, "sweeps need the simulation workers (setting sim_workers > 0)"
    )
    return manager


async def get_identification(request: Request) -> IdentificationManager:
    manager: IdentificationManager = _app_service(
        request, "identification", status.HTTP_503_SERVICE_UNAVAILABLE, "the identification engine is not running"
    )
    return manager


async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


LoopDep = Annotated[LoopClient, Depends(get_loop)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
ExperimentsDep = Annotated[ExperimentManager, Depends(get_experiments)]
CapturesDep = Annotated[CaptureService, Depends(get_captures)]
SweepsDep = Annotated[SweepManager, Depends(get_sweeps)]
IdentificationDep = Annotated[IdentificationManager, Depends(get_identification)]


async def require_write_token(
    request: Request,
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Pass a request that may write (see server.api.auth): the right token always, at once. Else
    401 — or, for a client's run of wrong tokens, 429 after a delay (`FailedAttempts.refusal`):
    guessing is slowed per attempt, and the right token is never locked out by earlier failures."""
    token = credentials.credentials if credentials is not None else None
    if token_ok(settings, token):  # first: nothing a client did before can refuse the right token
        return
    client = request.client.host if request.client else "?"
    failures: FailedAttempts = request.app.state.failed_tokens
    refusal = failures.refusal(client, token_sent=token is not None)
    if refusal.held:
        try:
            await asyncio.sleep(refusal.delay_s)  # only this request waits: the event loop serves the others
        finally:
            failures.release(client)
    raise HTTPException(refusal.status, refusal.detail, headers=refusal.headers())


WriteAuth = Depends(require_write_token)
