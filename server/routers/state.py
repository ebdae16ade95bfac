"""GET /api/state: the newest loop sample."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from server.deps import RunnerDep
from server.schemas import StateOut

router = APIRouter(prefix="/api/state", tags=["state"])


@router.get("", response_model=StateOut, summary="Latest sample (angles rad, torques N·m)")
async def get_state(runner: RunnerDep) -> dict[str, Any]:
    return runner.state_snapshot()
