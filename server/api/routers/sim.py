"""GET/PATCH /api/sim: knobs of the simulated bike (404 with any other backend), and its true
parameters (`truth`: what an identification on it should find); POST /api/sim/rest: the bike at rest,
latched in the safe state."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from controller.params import TABLE_I_MOTOR
from hwio.sim import SimConfig
from server.api.deps import LoopDep, WriteAuth
from server.api.responses import refusals
from server.api.schemas import RefusedOut, SimOut, SimPatch, SimRestOut

router = APIRouter(prefix="/api/sim", tags=["sim"])


def simulated_truth(config: Any) -> dict[str, float] | None:
    """The simulated bike's physical parameters at its mass and spring, from its configuration
    alone (what `SimBike.true_parameters` reports, without asking the loop process); None for a
    backend whose configuration is not a `SimConfig`. The sim's motor side is Table I's; its dry
    friction is scaled by `dry_friction_scale`."""
    if not isinstance(config, SimConfig):
        return None
    bar, scale = config.handlebar, config.dry_friction_scale
    return {
        "k_nm_per_rad": config.stiffness_nm_per_rad,
        "J_H_kgm2": bar.inertia_kgm2,
        "C_H_nms_per_rad": bar.viscous_nms_per_rad,
        "f_H_nm": bar.coulomb_nm * scale,
        "J_M_kgm2": TABLE_I_MOTOR.inertia_kgm2,
        "C_M_nms_per_rad": TABLE_I_MOTOR.viscous_nms_per_rad,
        "f_M_nm": TABLE_I_MOTOR.coulomb_nm * scale,
    }


@router.get("", response_model=SimOut, summary="Simulated bike configuration", responses={404: {"model": RefusedOut}})
def get_sim(loop: LoopDep) -> dict[str, Any]:
    snap = loop.sim_snapshot()
    if snap is None:
        raise HTTPException(404, f"backend {loop.backend_name!r} has no simulation knobs")
    return {**snap, "truth": simulated_truth(loop.sim_config)}


@router.patch(
    "",
    response_model=SimOut,
    dependencies=[WriteAuth],
    summary="Change simulated-bike knobs at a tick boundary",
    description="Forwarded to SimBike.configure(); a value it rejects is a 422 and nothing changes.",
    responses=refusals(404, 422, c422="A knob or value the simulated bike refuses, also between knobs (slalom needs "
                       "speed_m_s > 0, rider_params the profile does not take, …): nothing changed."),
)
def patch_sim(body: SimPatch, loop: LoopDep) -> dict[str, Any]:
    snap = loop.request_sim_change(body.changes())
    return {**snap, "truth": simulated_truth(loop.sim_config)}


@router.post(
    "/rest",
    response_model=SimRestOut,
    dependencies=[WriteAuth],
    summary="Put the simulated bike at rest, latched in the safe state",
    description="At a tick boundary, in this order: the safe state latched with the assist torque cut to 0 N·m at once "
    "(cause sim_rest — triggers no capture —, detail \"the simulated bike put at rest by POST /api/sim/rest\"); the bike at rest — handlebar and "
    "motor at 0 rad and still, tyre untwisted, the rolling bike upright and heading 0 at its configured speed, the slalom "
    "rider's own state afresh; the controller's filters settled there and the oscillation monitor reset. Time, the sim "
    "knobs and the rider's profile are kept: a rider who does not hold 0 rad (every profile but `hold` at 0°) steers "
    "the bar again at once, in the safe state too (the rider is not the assist). Leave it with POST /api/reset. "
    "503: not taken before its deadline (or other changes ahead of it), nothing changed.",
    responses={401: {"model": RefusedOut}, 404: {"model": RefusedOut}, 503: {"model": RefusedOut}},
)
def rest_sim(loop: LoopDep) -> dict[str, Any]:
    return loop.rest_sim("POST /api/sim/rest")
