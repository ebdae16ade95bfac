"""FastAPI dependencies (Annotated aliases): the runner, the settings, the experiment engine, the
capture service, and the write guard.

All are `async def`: they only read app.state and compare a token, never block, and FastAPI runs a
plain `def` dependency in its thread pool — one thread hand-off (and GIL hand-over) per dependency
per request, which the 1 kHz loop thread would otherwise have to compete with.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.auth import token_ok
from server.experiments import ExperimentManager
from server.experiments_capture import CaptureService
from server.runner import LoopRunner
from server.settings import Settings

_bearer = HTTPBearer(
    auto_error=False,
    description="Writes (PATCH, POST) need `Authorization: Bearer <token>` when a token is configured "
    "or the server is bound off loopback.",
)


def _app_service(request: Request, name: str, status_code: int, missing: str) -> Any:
    """The service the lifespan put on app.state under `name`, or `status_code` with `missing`."""
    service = getattr(request.app.state, name, None)
    if service is None:
        raise HTTPException(status_code, missing)
    return service


async def get_runner(request: Request) -> LoopRunner:
    runner: LoopRunner = _app_service(request, "runner", status.HTTP_503_SERVICE_UNAVAILABLE, "the control loop is not running")
    return runner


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


async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


RunnerDep = Annotated[LoopRunner, Depends(get_runner)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
ExperimentsDep = Annotated[ExperimentManager, Depends(get_experiments)]
CapturesDep = Annotated[CaptureService, Depends(get_captures)]


async def require_write_token(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """401 unless the request may write (see server.auth)."""
    token = credentials.credentials if credentials is not None else None
    if not token_ok(settings, token):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "a valid bearer token is required for writes",
            headers={"WWW-Authenticate": "Bearer"},
        )


WriteAuth = Depends(require_write_token)
