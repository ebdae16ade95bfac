"""FastAPI dependencies (Annotated aliases): the runner, the settings, and the write guard."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.auth import token_ok
from server.runner import LoopRunner
from server.settings import Settings

_bearer = HTTPBearer(
    auto_error=False,
    description="Writes (PATCH, POST) need `Authorization: Bearer <token>` when a token is configured "
    "or the server is bound off loopback.",
)


def get_runner(request: Request) -> LoopRunner:
    runner: LoopRunner | None = getattr(request.app.state, "runner", None)
    if runner is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the control loop is not running")
    return runner


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


RunnerDep = Annotated[LoopRunner, Depends(get_runner)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


def require_write_token(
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
