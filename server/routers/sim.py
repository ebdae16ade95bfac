"""GET/PATCH /api/sim: knobs of the simulated bike (404 with any other backend)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from server.deps import RunnerDep, WriteAuth
from server.schemas import RefusedOut, SimOut, SimPatch

router = APIRouter(prefix="/api/sim", tags=["sim"])


@router.get("", response_model=SimOut, summary="Simulated bike configuration", responses={404: {"model": RefusedOut}})
def get_sim(runner: RunnerDep) -> dict[str, Any]:
    snap = runner.sim_snapshot()
    if snap is None:
        raise HTTPException(404, f"backend {runner.backend_name!r} has no simulation knobs")
    return snap


@router.patch(
    "",
    response_model=SimOut,
    dependencies=[WriteAuth],
    summary="Change simulated-bike knobs at a tick boundary",
    description="Forwarded to SimBike.configure(); a value it rejects is a 422 and nothing changes.",
    responses={401: {"model": RefusedOut}, 404: {"model": RefusedOut}, 422: {"model": RefusedOut}},
)
def patch_sim(body: SimPatch, runner: RunnerDep) -> dict[str, Any]:
    return runner.request_sim_change(body.changes())
