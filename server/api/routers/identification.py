"""/api/identification: identify the spring, motor side and handlebar side of the bike (issue 15).

Thin: the engine is server/experiments/identification.py. Downloads are served once the run has
ended (409 with Retry-After before).
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Response
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from server.api.deps import IdentificationDep, WriteAuth
from server.api.experiment_schemas import SeedIn
from server.api.responses import RUN_LIMIT_503, refusals
from server.experiments.registry import MAX_UNFINISHED
from server.api.schemas import RefusedOut
from server.experiments.identification import FILES, IdentificationManager
from server.experiments.runs import FINAL

router = APIRouter(prefix="/api/identification", tags=["identification"])


class IdentificationIn(BaseModel):
    """Which tests to run. On the simulated bike they identify the bike GET /api/sim describes."""

    model_config = ConfigDict(extra="forbid", strict=True)

    kind: Literal["spring", "motor", "handlebar", "all"] = Field(description="spring (Fig 7), motor, handlebar, or all three in that order.")
    mass_kg: float | None = Field(None, ge=0.0, le=40.0, allow_inf_nan=False,
                                  description="Front-seat mass of the handlebar test, kg (sim: applied to the simulated bike; "
                                  "real bike: what the operator loaded, recorded as a label). Default: the sim's current mass.")
    seed: SeedIn = Field(0, description="Sensor-noise seed (simulated bike; an integral float such as 7.0 too).")
    realtime: bool = Field(False, description="Sim: run on the live loop in real time instead of the batch engine. The real bike always runs live.")


class IdentificationOut(BaseModel):
    model_config = ConfigDict(extra="allow")

    id: str
    status: Literal["queued", "running", "done", "failed", "cancelled", "interrupted"]
    progress: float
    kind: str
    parameters: dict[str, Any] | None = Field(None, description='{"k_nm_per_rad": {"value", "ci95"}, "J_H_kgm2": …, '
                                              '"C_H_nms_per_rad", "f_H_nm", "J_M_kgm2", "C_M_nms_per_rad", "f_M_nm"} (null: not identified by this run)')
    fit: dict[str, Any] = Field(default_factory=dict, description="Per test: residuals, R², coherence, the data used.")
    protocols: list[dict[str, Any]] = Field(default_factory=list, description="Each test's excitation, limits and the operator's instructions.")


def _known(manager: IdentificationManager, run_id: str) -> dict[str, Any]:
    body = manager.get(run_id)
    if body is None:
        raise HTTPException(404, f"no identification run {run_id!r}")
    return body


@router.post("", status_code=202, response_model=IdentificationOut, dependencies=[WriteAuth],
             summary="Start identification tests",
             description="Simulated bike (default): each test is a pure function of the simulated bike put in the "
             "test's state, run by the batch engine in the worker processes. Real bike: on the live loop; put the bike "
             "in the state each protocol's `instructions` say first (clamp the bar for spring and motor; wheel lifted, "
             "hands off for the handlebar test). The loop ends a test in the safe state if the spring twists or the "
             "bar moves beyond the protocol's limits. 409 while the live loop is busy or in the safe state. At most "
             f"{MAX_UNFINISHED} identification runs unfinished at once (503 with Retry-After beyond).",
             responses=refusals(409, 422, 503,
                                c409="Valid, but not now: a live run (\"realtime\": true, or the real bike) while another "
                                "live run goes (an experiment or an identification) or the loop is in the safe state. Nothing started.",
                                c503=RUN_LIMIT_503))
def start_identification(body: IdentificationIn, manager: IdentificationDep, response: Response) -> dict[str, Any]:
    run = manager.start(body.kind, mass_kg=body.mass_kg, seed=body.seed, realtime=body.realtime)
    response.headers["Location"] = f"/api/identification/{run.run_id}"
    return run.status_dict()


@router.get("", summary="All identification runs, newest first (without results)")
def list_identifications(manager: IdentificationDep) -> list[dict[str, Any]]:
    return manager.list()


@router.get("/{run_id}", response_model=IdentificationOut, summary="Status, progress, and the identified parameters with 95 % intervals",
            responses={404: {"model": RefusedOut}})
def get_identification(run_id: str, manager: IdentificationDep) -> dict[str, Any]:
    return _known(manager, run_id)


@router.post("/{run_id}/cancel", response_model=IdentificationOut, dependencies=[WriteAuth], summary="Cancel a run",
             responses={401: {"model": RefusedOut}, 404: {"model": RefusedOut}})
def cancel_identification(run_id: str, manager: IdentificationDep) -> dict[str, Any]:
    body = manager.cancel(run_id)
    if body is None:
        raise HTTPException(404, f"no identification run {run_id!r}")
    return body


_MEDIA = {"twist.png": "image/png", "frequency-response.png": "image/png", "data.mcap": "application/octet-stream", "data.csv": "text/csv"}


def _file(run_id: str, name: str, manager: IdentificationManager) -> FileResponse:
    body = _known(manager, run_id)
    if body["status"] not in FINAL:
        raise HTTPException(409, f"identification {run_id} is {body['status']}: its files are complete when it has ended",
                            headers={"Retry-After": "1"})
    run_dir = manager.run_dir(run_id)
    path = run_dir / FILES[name] if run_dir is not None else None
    if path is None or not path.is_file():
        raise HTTPException(404, f"{name} of {run_id} does not exist (the test that makes it was not run or was stopped)")
    return FileResponse(path, media_type=_MEDIA[name], filename=f"{run_id}-{name}")


def _file_route(name: str, summary: str) -> None:
    """GET /{run_id}/<name>: one route per file (a `/{run_id}/{name}` route would also answer
    GET /{run_id}/cancel, with a 422, where the method is the mistake: 405)."""

    def get_file(run_id: str, manager: IdentificationDep) -> FileResponse:
        return _file(run_id, name, manager)

    get_file.__name__ = f"get_{name.replace('.', '_').replace('-', '_')}"
    router.add_api_route(f"/{{run_id}}/{name}", get_file, methods=["GET"], summary=summary, response_class=FileResponse,
                         responses=refusals(404, 409, c409="The run has not ended yet (Retry-After)."))


for _name, _summary in (("twist.png", "The spring test's twist plot (Fig 7)"),
                        ("frequency-response.png", "The measured frequency responses and the fits"),
                        ("data.mcap", "The MCAP recording of the run"),
                        ("data.csv", "Every tick of the run (CSV)")):
    _file_route(_name, _summary)
