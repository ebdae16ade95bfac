"""GET /api/status (loop timing, faults, backend counters, events) and GET /healthz."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from server.deps import RunnerDep
from server.schemas import HealthOut, StatusOut

router = APIRouter(tags=["status"])


@router.get("/api/status", response_model=StatusOut, summary="Loop, safety and backend status")
def get_status(runner: RunnerDep) -> dict[str, Any]:
    return runner.status_snapshot()


@router.get("/healthz", response_model=HealthOut, summary="Liveness: the loop thread is running")
def healthz(runner: RunnerDep) -> dict[str, Any]:
    safety = runner.safety_snapshot()
    return {"ok": runner.running, "running": runner.running, "safe_state": safety["safe_state"]}
