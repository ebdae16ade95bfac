"""Parameter sweeps: one condition over a grid of knobs, every point a batch run in the worker pool.

A sweep is a base condition (any named or custom condition, with its law) and a grid — knob name →
values, the cartesian product of all of them. A knob is
* a controller or limiter field (`server.loop.changes.CONFIG_FIELDS`: ω_c, J_T, C_T, K_p, the mode,
  the torque limit …), applied on top of the condition's own law;
* a field of the condition: `mass_kg`, `duration_s`, `rider_profile`, `spring` (model and bike),
  `seed` (the sensor noise);
* a parameter of its rider, `rider_params.<name>`;
* any knob of the simulated bike by its flat name (`hwio.sim.KNOB_NAMES`: the tyre contact
  `tyre_torsional_stiffness_nm_per_rad`, `speed_m_s`, `dry_friction_scale`, …).

Each point is resolved like an experiment's condition (server.experiments.offline), judged by the
stability guard — in the workers, in parallel, the verdicts then kept in the server's guard cache —
and run only if the guard accepts it (or the sweep is forced): a refused point is a row with
`"stable": false` and no run, not an error. A row holds the point's knobs, the verdict and the
metrics of `offline.point_metrics`. Recordings per point are optional (`record`), summaries only by
default. The sweep's state is data_dir/sweeps/<id>/sweep.json, its table table.csv; a two-knob grid
has a heat map of any metric.
"""

from __future__ import annotations

import builtins
import csv
import io
import itertools
import math
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from collections.abc import Mapping, Sequence

from controller.conditions import ConditionSpec
from hwio.sim import KNOB_NAMES
from server.errors import Invalid
from server.experiments.offline import OfflineCondition, point_metrics, resolve, run_condition
from server.experiments.pool import SimPool
from server.experiments.registry import FINAL, RunRegistry, write_status
from server.experiments.runs import iso, software
from server.loop.changes import CONFIG_FIELDS, build_config
from server.loop.verdict import judge
from server.loop.client import LoopClient
from server.recording.run_file import RunPart, write_run

SWEEP_ID_PREFIX = "sweep-"
STATUS_FILE = "sweep.json"
MAX_POINTS = 2000
"""Largest grid (points) a sweep may have."""
CONDITION_KNOBS = ("mass_kg", "duration_s", "rider_profile", "spring", "seed")
CONFIG_KNOBS = tuple(k for k in CONFIG_FIELDS if k not in ("sample_hz", "spring"))
SIM_KNOBS = tuple(k for k in KNOB_NAMES if k not in ("mass_kg", "rider_profile", "rider_params", "spring", "seed"))
RIDER_PARAM_PREFIX = "rider_params."
METRICS = ("rider_torque_min_nm", "rider_torque_max_nm", "rider_torque_rms_nm", "assist_torque_rms_nm",
           "assist_torque_peak_nm", "limiter_saturated_fraction", "roll_rms_deg", "guard_margin")
"""Numeric columns of a row a heat map can show. `guard_margin` is the stability guard's worst-case
margin ρ over the envelope (controller.robustness: > 0 stable, the larger the safer), for every
point whether it ran or not; the others come from the point's run."""
POLL_S = 0.05
"""How often a sweep's thread looks at its cancel flag while it waits for the workers, s."""
CANCEL_WAIT_S = 30.0
"""How long `cancel` waits for a sweep's running points to finish, s."""


def knob_kind(name: str) -> str:
    """"condition", "config", "rider" or "sim"; Invalid for a name that is none of them."""
    if name in CONDITION_KNOBS:
        return "condition"
    if name in CONFIG_KNOBS:
        return "config"
    if name.startswith(RIDER_PARAM_PREFIX) and len(name) > len(RIDER_PARAM_PREFIX):
        return "rider"
    if name in SIM_KNOBS:
        return "sim"
    raise Invalid(f"unknown sweep knob {name!r}: a controller field ({', '.join(CONFIG_KNOBS)}), "
                  f"{', '.join(CONDITION_KNOBS)}, rider_params.<name>, or a sim knob ({', '.join(SIM_KNOBS)})")


def expand(grid: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """The grid's points in order (the last knob varies fastest); Invalid for an empty or huge grid."""
    if not grid:
        raise Invalid("the grid needs at least one knob")
    for name, values in grid.items():
        knob_kind(name)
        if not values:
            raise Invalid(f"grid knob {name!r} has no values")
    n = math.prod(len(v) for v in grid.values())
    if n > MAX_POINTS:
        raise Invalid(f"the grid has {n} points; at most {MAX_POINTS}")
    names = list(grid)
    return [dict(zip(names, combo)) for combo in itertools.product(*(grid[k] for k in names))]


def point_condition(base: ConditionSpec, config: Any, limits: Any, knobs: Mapping[str, Any], seed: int) -> OfflineCondition:
    """The resolved condition of one grid point (Invalid for a bad value)."""
    spec = base
    sim_knobs = dict(base.sim_knobs)
    rider_params = dict(base.rider_params)
    changes: dict[str, Any] = {}
    for name, value in knobs.items():
        kind = knob_kind(name)
        if kind == "condition" and name == "seed":
            seed = value
        elif kind == "condition":
            extra: dict[str, Any] = {"settle_s": min(base.settle_s, 0.5 * value)} if name == "duration_s" and isinstance(value, (int, float)) else {}
            try:
                spec = replace(spec, **{name: value}, **extra)
            except (TypeError, ValueError) as exc:
                raise Invalid(f"{name} = {value!r}: {exc}") from None
            if name == "rider_profile" and not any(k.startswith(RIDER_PARAM_PREFIX) for k in knobs):
                rider_params = {}  # another profile: its own defaults
        elif kind == "rider":
            rider_params[name[len(RIDER_PARAM_PREFIX):]] = value
        elif kind == "sim":
            sim_knobs[name] = value
        else:
            changes[name] = value
    spec = replace(spec, rider_params=rider_params, sim_knobs=sim_knobs)
    cond = resolve(spec, config, limits, seed)
    if changes:
        cfg, lim = build_config(cond.config, cond.limits, changes)
        cond = replace(cond, config=cfg, limits=lim)
    return cond


@dataclass(frozen=True)
class PointResult:
    """One point's outcome: the guard's verdict on its configuration, its metrics if it ran."""

    stable: bool
    metrics: dict[str, Any] | None
    describe: str | None = None
    margin: float | None = None


def run_point(cond: OfflineCondition, record_dir: Path | None) -> PointResult:
    """Run one judged point (in a worker): its metrics, and its recording if asked."""
    result = run_condition(cond, keep_rows=record_dir is not None)
    if record_dir is not None and result.rows is not None:
        events = [{**e, "t_s": e["sample_t_s"] if e.get("sample_t_s") is not None else e["t"], "wall_time_s": None}
                  for e in result.events]
        write_run(record_dir, {"kind": "sweep point", "resolved": cond.as_dict(), "software": software()},
                  [RunPart(result.rows, events)])
    return PointResult(True, point_metrics(result.summary))  # `stable`: the caller's verdict replaces it


@dataclass
class Sweep:
    """One sweep's state (mutated by its thread; read by the API)."""

    sweep_id: str
    sweep_dir: Path
    base: ConditionSpec
    grid: dict[str, list[Any]]
    points: list[dict[str, Any]]
    seed: int
    record: bool
    force: bool
    status: str = "queued"
    rows: list[dict[str, Any] | None] = field(default_factory=list)
    started_wall: float = field(default_factory=time.time)
    ended_wall: float | None = None
    error: str | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None
    elapsed_s: float | None = None

    @property
    def done_points(self) -> int:
        return sum(r is not None for r in self.rows)

    def status_dict(self) -> dict[str, Any]:
        n = len(self.points)
        return {
            "id": self.sweep_id, "status": self.status, "progress": round(self.done_points / n, 4) if n else 1.0,
            "points": n, "points_done": self.done_points, "base": self.base.as_dict(), "grid": self.grid,
            "seed": self.seed, "record": self.record, "force": self.force,
            "started": iso(self.started_wall), "ended": iso(self.ended_wall) if self.ended_wall else None,
            "elapsed_s": self.elapsed_s, "error": self.error,
            "simulated_s": sum(r.get("simulated_s", 0.0) for r in self.rows if r),
            "rows": [r for r in self.rows if r is not None],
        }

    def write(self) -> None:
        """sweep.json, atomically; table.csv once the sweep has ended."""
        write_status(self.sweep_dir, STATUS_FILE, self.status_dict())
        if self.status in FINAL:
            (self.sweep_dir / "table.csv").write_text(table_csv(self.status_dict()))


def table_csv(body: Mapping[str, Any]) -> str:
    """The rows as CSV: the knobs, stable, the metrics (empty cells where there is no value)."""
    knobs = list(body["grid"])
    columns = ["point", *knobs, "stable", "ran", *METRICS, "safe_state_entered", "safe_state_cause"]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(columns)
    for row in body["rows"]:
        writer.writerow(["" if row.get(c) is None else row[c] for c in columns])
    return out.getvalue()


class SweepManager:
    """Runs sweeps in the `SimPool`, keeps their state, finds earlier ones in data_dir/sweeps.

    Args:
        loop: the loop client (its running configuration is a sweep's base; its guard's cache is shared).
        pool: the worker processes.
        data_dir: the server's data directory.
    """

    def __init__(self, loop: LoopClient, pool: SimPool, data_dir: Path) -> None:
        self.loop = loop
        self.pool = pool
        self.runs: RunRegistry[Sweep] = RunRegistry(Path(data_dir) / "sweeps", SWEEP_ID_PREFIX, STATUS_FILE, what="sweeps")

    def start(self, base: ConditionSpec, grid: Mapping[str, Sequence[Any]], *, seed: int = 0, record: bool = False,
              force: bool = False) -> Sweep:
        """Check every point (Invalid for a bad knob or value, nothing started) and start the sweep."""
        points = expand(grid)
        config, limits = self.loop.current_configs()
        conditions = [point_condition(base, config, limits, p, seed) for p in points]
        sweep_id = self.runs.new_id()
        sweep = Sweep(sweep_id, self.runs.root / sweep_id, base, {k: list(v) for k, v in grid.items()}, points, seed, record,
                      force)
        sweep.rows = [None] * len(points)
        self.runs.add(sweep_id, sweep)
        sweep.status = "running"
        sweep.thread = threading.Thread(target=self._run, args=(sweep, conditions), name=sweep_id, daemon=True)
        sweep.thread.start()
        return sweep

    def get(self, sweep_id: str) -> dict[str, Any] | None:
        return self.runs.get(sweep_id)

    def list(self) -> list[dict[str, Any]]:
        """Every sweep (this server's and those on disk), newest first, without their rows."""
        return self.runs.list(lambda body: {k: v for k, v in body.items() if k != "rows"})

    def cancel(self, sweep_id: str) -> dict[str, Any] | None:
        """Stop a sweep: points not started are dropped, running ones finish; the rows so far are kept."""
        return self.runs.cancel(sweep_id, CANCEL_WAIT_S)

    def close(self) -> None:
        self.runs.close(CANCEL_WAIT_S)

    def _run(self, sweep: Sweep, conditions: builtins.list[OfflineCondition]) -> None:
        """The sweep's thread: the guard once per distinct configuration (in the workers), each point's
        run as soon as its configuration is judged; rows fill in as results arrive."""
        started = time.monotonic()
        jobs: dict[Future[Any], tuple[str, Any]] = {}  # future → ("guard", config) | ("point", index)
        by_config: dict[Any, list[int]] = {}
        verdict_of: dict[Any, Any] = {}  # the guard's verdict per configuration of this sweep
        for i, cond in enumerate(conditions):
            by_config.setdefault(cond.config, []).append(i)
        try:
            sweep.write()
            for cfg, indices in by_config.items():
                known = self.loop.stability.known(cfg)
                if known is None:
                    jobs[self.pool.submit(judge, cfg)] = ("guard", cfg)
                else:
                    verdict_of[cfg] = known
                    self._submit_points(sweep, conditions, indices, known, jobs)
            pending = set(jobs)
            while pending and not sweep.cancel.is_set():
                finished, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
                for future in finished:
                    kind, what = jobs.pop(future)
                    result = self.pool.result(future)
                    if kind == "guard":
                        self.loop.stability.remember(what, result)
                        verdict_of[what] = result
                        pending |= self._submit_points(sweep, conditions, by_config[what], result, jobs)
                    else:
                        verdict = verdict_of[conditions[what].config]
                        sweep.rows[what] = self._row(what, sweep.points[what], conditions[what],
                                                     replace(result, stable=verdict.stable, margin=verdict.robust.worst.margin))
            sweep.status = "cancelled" if sweep.cancel.is_set() else "done"
        except Exception as exc:  # noqa: BLE001 - a worker lost, a point that raised: the sweep failed
            sweep.status, sweep.error = "failed", f"{type(exc).__name__}: {exc}"
        finally:
            for future in jobs:
                future.cancel()
            sweep.elapsed_s = time.monotonic() - started
            sweep.ended_wall = time.time()
            try:
                sweep.write()
            except OSError as exc:
                sweep.status, sweep.error = "failed", f"writing the sweep's files: {exc}"

    def _submit_points(self, sweep: Sweep, conditions: builtins.list[OfflineCondition], indices: builtins.list[int], verdict: Any,
                       jobs: dict[Future[Any], tuple[str, Any]]) -> set[Future[Any]]:
        """Runs for the points of one judged configuration (refused ones: their rows at once); the new futures."""
        new: set[Future[Any]] = set()
        for i in indices:
            if not verdict.stable and not sweep.force:
                sweep.rows[i] = self._row(i, sweep.points[i], conditions[i],
                                          PointResult(False, None, verdict.describe(), verdict.robust.worst.margin))
                continue
            record_dir = sweep.sweep_dir / f"point-{i:04d}" if sweep.record else None
            future = self.pool.submit(run_point, conditions[i], record_dir)
            jobs[future] = ("point", i)
            new.add(future)
        return new

    @staticmethod
    def _row(index: int, knobs: dict[str, Any], cond: OfflineCondition, result: PointResult) -> dict[str, Any]:
        row: dict[str, Any] = {"point": index, **knobs, "stable": result.stable, "ran": result.metrics is not None,
                               **dict.fromkeys(METRICS), "safe_state_entered": None, "safe_state_cause": None}
        if result.describe is not None:
            row["guard"] = result.describe
        if result.metrics is not None:
            row.update(result.metrics)
            row["simulated_s"] = cond.t0_s + cond.spec.duration_s
        row["guard_margin"] = result.margin
        return row
