"""/api/sweeps: a condition over a grid of knobs in the batch engine; the table, a heat map, cancel.

Downloads (table.csv, heatmap.png) are served once the sweep has ended (409 with Retry-After before);
the rows so far are in GET /api/sweeps/{id} while it runs.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Response

from server.api.deps import SweepsDep, WriteAuth
from server.api.responses import RUN_LIMIT_503, refusals
from server.experiments.registry import MAX_UNFINISHED
from server.api.schemas import RefusedOut
from server.api.sweep_schemas import MetricName, SweepIn, SweepOut
from server.errors import Invalid
from server.experiments.runs import FINAL
from server.experiments.sweep_plots import heatmap_png
from server.experiments.sweeps import MAX_POINTS, SweepManager, table_csv

router = APIRouter(prefix="/api/sweeps", tags=["sweeps"])


def _known(manager: SweepManager, sweep_id: str) -> dict[str, Any]:
    body = manager.get(sweep_id)
    if body is None:
        raise HTTPException(404, f"no sweep {sweep_id!r}")
    return body


def _ended(manager: SweepManager, sweep_id: str) -> dict[str, Any]:
    body = _known(manager, sweep_id)
    if body["status"] not in FINAL:
        raise HTTPException(409, f"sweep {sweep_id} is {body['status']} ({body['points_done']}/{body['points']} points); "
                            "its table is complete when it has ended", headers={"Retry-After": "1"})
    return body


@router.post("", status_code=202, response_model=SweepOut, dependencies=[WriteAuth],
             summary="Start a sweep: one condition over every combination of the grid's values",
             description="Each point is a batch run (a fresh simulated bike, the running controller configuration "
             "overlaid with the condition's law and the point's knobs, the seed's noise) in the worker processes, "
             "beside the live demo. Points the stability guard refuses are rows with stable: false and no run "
             "(unless force). Bad knobs or values: 422, nothing started. Location: the sweep's status URL. At most "
             f"{MAX_UNFINISHED} sweeps unfinished at once (503 with Retry-After beyond).",
             responses=refusals(
                 422, 503,
                 c422="Invalid, also where the schema cannot say it (nothing started): more than "
                 f"{MAX_POINTS} points; a point's law against the configuration in force or between its fields (q_lead "
                 "at most a1 + a2 of the Q variant, the hand-over hysteresis below its speed, …); a point's simulated "
                 "bike (the slalom rider needs speed_m_s > 0, rider_params.<name> a parameter of the base's rider "
                 "profile, …); the base condition's own rules (as POST /api/experiments).",
                 c503=RUN_LIMIT_503))
def start_sweep(body: SweepIn, manager: SweepsDep, response: Response) -> dict[str, Any]:
    try:
        specs = body.base.specs()
    except ValueError as exc:
        raise Invalid(str(exc)) from None
    sweep = manager.start(
        specs[0], body.grid, seed=body.seed, record=body.record, force=body.force)
    response.headers["Location"] = f"/api/sweeps/{sweep.sweep_id}"
    return sweep.status_dict()


@router.get("", summary="All sweeps (this server's and those found in data_dir), newest first, without rows")
def list_sweeps(manager: SweepsDep) -> list[dict[str, Any]]:
    return manager.list()


@router.get("/{sweep_id}", response_model=SweepOut, summary="Status, progress and the rows so far",
            responses={404: {"model": RefusedOut}})
def get_sweep(sweep_id: str, manager: SweepsDep) -> dict[str, Any]:
    return _known(manager, sweep_id)


@router.post("/{sweep_id}/cancel", response_model=SweepOut, dependencies=[WriteAuth],
             summary="Cancel a sweep (points not started are dropped; the rows so far are kept)",
             responses={401: {"model": RefusedOut}, 404: {"model": RefusedOut}})
def cancel_sweep(sweep_id: str, manager: SweepsDep) -> dict[str, Any]:
    body = manager.cancel(sweep_id)
    if body is None:
        raise HTTPException(404, f"no sweep {sweep_id!r}")
    return body


@router.delete("/{sweep_id}", response_model=SweepOut, dependencies=[WriteAuth], summary="Cancel a sweep (same as POST …/cancel)",
               responses={401: {"model": RefusedOut}, 404: {"model": RefusedOut}})
def delete_sweep(sweep_id: str, manager: SweepsDep) -> dict[str, Any]:
    return cancel_sweep(sweep_id, manager)


@router.get("/{sweep_id}/table.csv", summary="The rows as CSV: the knobs, stable, ran, the metrics",
            response_class=Response, responses={404: {"model": RefusedOut}, 409: {"model": RefusedOut}})
def get_table(sweep_id: str, manager: SweepsDep) -> Response:
    body = _ended(manager, sweep_id)
    return Response(table_csv(body), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="{sweep_id}-table.csv"'})


@router.get("/{sweep_id}/heatmap.png", summary="The heat map of a two-knob sweep, coloured by a metric",
            response_class=Response, responses={404: {"model": RefusedOut}, 409: {"model": RefusedOut}, 422: {"model": RefusedOut}})
def get_heatmap(sweep_id: str, manager: SweepsDep,
                metric: Annotated[MetricName, Query(description="The row column that colours the cells.")] = "rider_torque_rms_nm") -> Response:
    body = _ended(manager, sweep_id)
    try:
        png = heatmap_png(body, metric)
    except ValueError as exc:
        raise Invalid(str(exc)) from None
    return Response(png, media_type="image/png")
