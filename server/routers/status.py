"""GET /api/status (loop timing, faults, backend counters, events) and GET /healthz."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

from server.deps import RunnerDep, WriteAuth
from server.schemas import HealthOut, StatusOut

router = APIRouter(tags=["status"])

STALL_S = 1.0
"""/healthz reports the loop stalled when no tick finished for this long, s."""


@router.get("/api/status", response_model=StatusOut, summary="Loop, safety and backend status")
async def get_status(runner: RunnerDep) -> dict[str, Any]:
    return runner.status_snapshot()


@router.post(
    "/api/status/timing/reset",
    response_model=StatusOut,
    dependencies=[WriteAuth],
    summary="Start the loop timing statistics afresh",
    description="Clears the since-start timing (period, lateness, compute, overrun counts) at the next tick "
    "boundary, e.g. before a measurement; nothing else changes. Returns the status after it.",
)
def reset_timing(runner: RunnerDep) -> dict[str, Any]:
    return runner.reset_timing()


@router.get(
    "/healthz",
    response_model=HealthOut,
    summary="Liveness: the loop thread is running",
    description="200 while the loop thread runs and ticks (also in the safe state); 503 when it has "
    f"stopped or not ticked for {STALL_S} s.",
    responses={503: {"model": HealthOut}},
)
async def healthz(runner: RunnerDep, response: Response) -> dict[str, Any]:
    safety = runner.safety_snapshot()
    running = runner.running
    since = runner.since_last_tick_s()
    ok = running and (since is None or since < STALL_S)
    if not ok:
        response.status_code = 503
    return {"ok": ok, "running": running, "safe_state": safety["safe_state"]}
