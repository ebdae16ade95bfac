"""GET/PATCH /api/config: the controller and limiter configuration."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from server.api.deps import LoopDep, WriteAuth
from server.api.routers.parameter_sets import OptionalStoreDep
from server.api.responses import CROSS_FIELD_422, refusals
from server.api.schemas import ConfigOut, ConfigPatch
from server.loop.changes import resolved_changes

router = APIRouter(prefix="/api/config", tags=["config"])


@router.get("", response_model=ConfigOut, summary="Current configuration")
async def get_config(loop: LoopDep) -> dict[str, Any]:
    return loop.config_snapshot()


@router.patch(
    "",
    response_model=ConfigOut,
    dependencies=[WriteAuth],
    summary="Change any subset of the configuration (bumpless, at a tick boundary)",
    description="A change of ω_c, spring, mode, gain or Q variant is refused with 409 when the discrete "
    "closed loop of the new configuration is unstable (the body names the least-stable pole) unless "
    '`"force": true` (then applied and recorded as an event). Invalid values: 422, nothing changed. '
    '`"parameter_set": name` switches the controller\'s model to that set (GET /api/parameter-sets), judged the same '
    'way; a `spring` sent with it replaces the set\'s k.',
    responses=refusals(409, 422, c422=CROSS_FIELD_422),
)
def patch_config(body: ConfigPatch, loop: LoopDep, store: OptionalStoreDep) -> dict[str, Any]:
    # The set is looked up here: the loop client builds the change without the store.
    changes = resolved_changes(body.changes(), store.get if store is not None else None)
    return loop.request_config_change(changes, force=body.force)
