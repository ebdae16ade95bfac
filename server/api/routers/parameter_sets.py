"""/api/parameter-sets: the controller's possible models of the bike (server.parameter_store).

GET lists them (the paper's Table I sets first) with the one running; POST saves a set given by
its values or an identification run's result; DELETE removes a saved set. Switching the running
model is PATCH /api/config {"parameter_set": name} (the stability guard judges it there).

The running set cannot be overwritten or deleted (409): GET /api/config names it, and the name must
keep meaning the values that run. `ParameterStoreDep`/`OptionalStoreDep` are the store for other
routers (PATCH /api/config, the analysis' `parameter_set` query).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Path, Request, status

from controller.parameter_sets import NAME_PATTERN, ParameterSet, from_plant
from server.api.deps import LoopDep, WriteAuth
from server.api.parameter_set_schemas import DeletedOut, ParameterSetIn, ParameterSetListOut, ParameterSetOut
from server.api.schemas import RefusedOut
from server.errors import Conflict, Invalid
from server.loop.client import LoopClient
from server.parameter_store import ParameterStore, identified_set, plant_values

router = APIRouter(prefix="/api/parameter-sets", tags=["parameter sets"])


async def get_parameter_store(request: Request) -> ParameterStore:
    store: ParameterStore | None = getattr(request.app.state, "parameter_sets", None)
    if store is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the parameter-set store is not running")
    return store


async def optional_parameter_store(request: Request) -> ParameterStore | None:
    store: ParameterStore | None = getattr(request.app.state, "parameter_sets", None)
    return store


ParameterStoreDep = Annotated[ParameterStore, Depends(get_parameter_store)]
OptionalStoreDep = Annotated[ParameterStore | None, Depends(optional_parameter_store)]
NamePath = Annotated[str, Path(pattern=NAME_PATTERN.pattern, description="The set's name.")]


def _out(store: ParameterStore, parameter_set: ParameterSet) -> dict[str, Any]:
    return {**parameter_set.as_dict(), "builtin": store.is_builtin(parameter_set.name)}


def _refuse_if_running(loop: LoopClient, name: str, what: str) -> None:
    if loop.config_snapshot().get("parameter_set") == name:
        raise Conflict(f"{name!r} is the running parameter set: switch to another one (PATCH /api/config) before you {what} it")


@router.get("", response_model=ParameterSetListOut, summary="Every parameter set, and the one the controller's model is")
def list_parameter_sets(store: ParameterStoreDep, loop: LoopDep) -> dict[str, Any]:
    sets, unreadable = store.sets()
    cfg, _ = loop.current_configs()
    return {
        "running": {"name": loop.config_snapshot().get("parameter_set"), "values": plant_values(cfg.plant)},
        "sets": [_out(store, s) for s in sets],
        "unreadable": [{"file": u.file, "error": u.error} for u in unreadable],
    }


@router.get("/{name}", response_model=ParameterSetOut, summary="One parameter set",
            responses={404: {"model": RefusedOut}, 422: {"model": RefusedOut}})
def get_parameter_set(name: NamePath, store: ParameterStoreDep) -> dict[str, Any]:
    return _out(store, store.get(name))


@router.post(
    "",
    response_model=ParameterSetOut,
    status_code=status.HTTP_201_CREATED,
    dependencies=[WriteAuth],
    summary="Save a parameter set: its values, or an identification run's result",
    description='Body: the seven values and a name, or `{"name", "from_identification": <run id>}` (what the run '
    "identified; the values it did not identify are the running model's). A built-in name is a 409; an existing "
    'saved name is a 409 unless `"overwrite": true` (never the running set). Bad values: 422, nothing written.',
    responses={401: {"model": RefusedOut}, 404: {"model": RefusedOut}, 409: {"model": RefusedOut}, 422: {"model": RefusedOut}},
)
def save_parameter_set(body: ParameterSetIn, store: ParameterStoreDep, loop: LoopDep, request: Request) -> dict[str, Any]:
    if body.from_identification is not None:
        cfg, _ = loop.current_configs()
        base = from_plant(body.name, cfg.plant)
        parameter_set = identified_set(body.name, body.from_identification,
                                       getattr(request.app.state, "identification_lookup", None), base, body.description)
    else:
        try:
            parameter_set = ParameterSet.from_dict(body.set_dict())
        except ValueError as exc:
            raise Invalid(str(exc)) from None
    if body.overwrite and not store.is_builtin(body.name):
        _refuse_if_running(loop, body.name, "overwrite")
    return _out(store, store.save(parameter_set, overwrite=body.overwrite))


@router.delete(
    "/{name}",
    response_model=DeletedOut,
    dependencies=[WriteAuth],
    summary="Delete a saved parameter set (not a built-in one, not the running one: 409)",
    responses={401: {"model": RefusedOut}, 404: {"model": RefusedOut}, 409: {"model": RefusedOut}},
)
def delete_parameter_set(name: NamePath, store: ParameterStoreDep, loop: LoopDep) -> dict[str, Any]:
    if not store.is_builtin(name):
        _refuse_if_running(loop, name, "delete")
    store.delete(name)
    return {"deleted": name}
