"""/api/experiments: run the paper's conditions (or custom ones), their status, downloads, FRF.

Thin: validation is in server/api/experiment_schemas.py, the engine in server/experiments/.
A download is served only once the run has ended (its files are then complete and do not change);
before that it is a 409 with Retry-After.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import APIRouter, HTTPException, Response
from fastapi.responses import FileResponse

from server.api.deps import ExperimentsDep, WriteAuth
from server.api.responses import RUN_LIMIT_503, refusals
from server.experiments.registry import MAX_UNFINISHED
from server.experiments.engine import ExperimentManager
from server.experiments.runs import FINAL, FRF_FILE, PNG_FILE
from server.api.experiment_schemas import ExperimentBrief, ExperimentFrfOut, ExperimentIn, ExperimentOut
from server.api.schemas import RefusedOut
from server.errors import Invalid

router = APIRouter(prefix="/api/experiments", tags=["experiments"])


def _known(manager: ExperimentManager, run_id: str) -> dict[str, Any]:
    body = manager.get(run_id)
    if body is None:
        raise HTTPException(404, f"no experiment {run_id!r}")
    return body


@router.post(
    "",
    status_code=202,
    response_model=ExperimentOut,
    dependencies=[WriteAuth],
    summary="Start an experiment: a named condition, a sequence of them, or a custom condition",
    description="On the simulated bike with \"realtime\": false (the default) every condition is a pure function of "
    "its spec — a fresh simulated bike at rest, the running controller configuration overlaid with the condition's "
    "law, the sensor noise of `seed` — run in worker processes beside the live demo, which it does not touch; "
    "several such runs may go at once. With \"realtime\": true, and always on the real bike, the run takes the "
    "live loop (one at a time: 409 while another runs or while the loop is in the safe state) and the "
    "configuration and sim knobs in force before are restored afterwards. Each condition's controller "
    "configuration goes through the stability guard of PATCH /api/config (409 naming the least-stable pole "
    'unless "force": true). The response\'s Location is the run\'s status URL. At most '
    f"{MAX_UNFINISHED} experiments unfinished at once (503 with Retry-After beyond).",
    responses=refusals(
        409, 422, 503,
        c409="Valid, but not now: a live run (\"realtime\": true, or the real bike) while another live run goes or the loop "
        "is in the safe state; or a condition's controller configuration the stability guard refuses (the body names "
        "the least-stable pole; \"force\": true runs it). Nothing started.",
        c422="Invalid, also where the schema cannot say it (nothing started): a condition's law against the "
        "configuration in force (q_lead at most a1 + a2 of the Q variant, velocity_filter_hz below 0.45 × sample_hz, the "
        "hand-over hysteresis below its speed, …); its simulated bike's knobs between them (the slalom rider needs "
        "speed_m_s > 0, the clamp handlebar_held speed_m_s = 0, rider_params within a profile's rules, a recorded "
        "profile's file that exists); an \"frf\" condition on a bike without simulation.",
        c503=RUN_LIMIT_503),
)
def start_experiment(body: ExperimentIn, manager: ExperimentsDep, response: Response) -> dict[str, Any]:
    try:
        specs = body.specs()
    except ValueError as exc:
        raise Invalid(str(exc)) from None
    run = manager.start(
        specs, kind=body.kind, realtime=body.realtime, force=body.force, request=body.model_dump(exclude_none=True), seed=body.seed)
    response.headers["Location"] = f"/api/experiments/{run.run_id}"
    return run.status_dict()


@router.get("", response_model=list[ExperimentBrief], summary="All runs (this server's and those found in data_dir), newest first")
def list_experiments(manager: ExperimentsDep) -> list[dict[str, Any]]:
    return manager.list()


@router.get("/{run_id}", response_model=ExperimentOut, summary="Status, progress (0…1) and, when done, the summary",
            responses={404: {"model": RefusedOut}})
def get_experiment(run_id: str, manager: ExperimentsDep) -> dict[str, Any]:
    return _known(manager, run_id)


def _cancel(run_id: str, manager: ExperimentManager) -> dict[str, Any]:
    body = manager.cancel(run_id)
    if body is None:
        raise HTTPException(404, f"no experiment {run_id!r}")
    return body


@router.delete("/{run_id}", response_model=ExperimentOut, dependencies=[WriteAuth],
               summary="Cancel a running experiment (what was recorded is kept; the configuration is restored)",
               responses={401: {"model": RefusedOut}, 404: {"model": RefusedOut}})
def delete_experiment(run_id: str, manager: ExperimentsDep) -> dict[str, Any]:
    return _cancel(run_id, manager)


@router.post("/{run_id}/cancel", response_model=ExperimentOut, dependencies=[WriteAuth],
             summary="Cancel a running experiment (same as DELETE)",
             responses={401: {"model": RefusedOut}, 404: {"model": RefusedOut}})
def cancel_experiment(run_id: str, manager: ExperimentsDep) -> dict[str, Any]:
    return _cancel(run_id, manager)


def _ended_run_dir(manager: ExperimentManager, run_id: str) -> Any:
    """The run's directory once the run has ended; 404 unknown, 409 + Retry-After while it runs."""
    run_dir = manager.run_dir(run_id)
    if run_dir is None:
        raise HTTPException(404, f"no experiment {run_id!r}")
    status = manager.status_of(run_id)
    if status not in FINAL:
        raise HTTPException(409, f"experiment {run_id} is {status}: its files are complete when it has ended",
                            headers={"Retry-After": "1"})
    return run_dir


_DOWNLOAD_RESPONSES: dict[int | str, dict[str, Any]] = {
    404: {"model": RefusedOut}, 409: {"model": RefusedOut, "description": "The run has not ended yet (Retry-After)."}}


def _file(manager: ExperimentManager, run_id: str, name: str, media_type: str, download: str) -> FileResponse:
    path = _ended_run_dir(manager, run_id) / name
    if not path.is_file():
        raise HTTPException(404, f"{download} of {run_id} does not exist")
    return FileResponse(path, media_type=media_type, filename=f"{run_id}-{download}")


@router.get("/{run_id}/data.csv", summary="Every tick of the run (header = telemetry FIELDS)",
            response_class=FileResponse, responses=_DOWNLOAD_RESPONSES)
def get_csv(run_id: str, manager: ExperimentsDep) -> FileResponse:
    return _file(manager, run_id, "ticks.csv", "text/csv", "data.csv")


@router.get("/{run_id}/data.mcap", summary="The MCAP recording: ticks, events, configs, metadata (Foxglove / PlotJuggler)",
            response_class=FileResponse, responses=_DOWNLOAD_RESPONSES)
def get_mcap(run_id: str, manager: ExperimentsDep) -> FileResponse:
    return _file(manager, run_id, "run.mcap", "application/octet-stream", "data.mcap")


@router.get("/{run_id}/comparison.png", summary="Angle and rider torque of the run's conditions overlaid (cf. Fig 21)",
            response_class=FileResponse, responses=_DOWNLOAD_RESPONSES)
def get_png(run_id: str, manager: ExperimentsDep) -> FileResponse:
    return _file(manager, run_id, PNG_FILE, "image/png", "comparison.png")


@router.get("/{run_id}/frequency-response", response_model=ExperimentFrfOut,
            summary="Measured closed-loop θ_H/T_H of an frf run beside the model's discrete loop",
            responses=_DOWNLOAD_RESPONSES)
def get_frf(run_id: str, manager: ExperimentsDep) -> dict[str, Any]:
    path = _ended_run_dir(manager, run_id) / FRF_FILE
    if not path.is_file():
        raise HTTPException(404, f"{run_id} has no frequency response (only a finished run with an \"frf\" condition has one)")
    body: dict[str, Any] = json.loads(path.read_text())
    return body
