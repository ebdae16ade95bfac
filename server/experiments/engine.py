"""The experiment engine: takes a run, refuses what cannot run, hands it to a runner, keeps its state.

Two runners (docs/experiments.md):
* **batch** (server.experiments.pooled) — the simulated bike with "realtime": false (the default of
  a script): every condition resolved into a pure function of its spec and run in worker
  processes, several at once, beside the live demo, which they do not touch;
* **live** (server.experiments.live) — the real bike (always), and the simulated bike with
  "realtime": true (the live view follows): on the live loop, one run at a time.

Refusals, in the caller's thread, before anything changes: Invalid for a bad condition or knob,
Unstable if a condition's controller configuration is unstable (the PATCH /api/config guard)
unless `force`; Conflict for a live run while another live run is going or the loop is in the
safe state. Each run has a thread of its own that waits for its runner; its directory is
data_dir/<run_id>/ (server.experiments.runs), found again after a restart
(server.experiments.registry).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any
from collections.abc import Callable

from controller.conditions import ConditionSpec
from server.errors import Conflict, Invalid
from server.experiments.analysis import condition_summary, verdicts
from server.experiments.live import LiveRunner
from server.experiments.offline import OfflineCondition, resolve
from server.experiments.pool import SimPool
from server.experiments.pooled import PooledRunner
from server.experiments.registry import RunRegistry, write_status
from server.experiments.runs import (
    STATUS_FILE, ExperimentRun, LiveLoopLease, brief, files, iso, software, spec_from_dict, table_row,
)
from server.loop.changes import build_config
from server.loop.client import LoopClient
from server.loop.pump import TelemetryPump

CANCEL_WAIT_S = 15.0
"""How long `cancel` waits for a run to wind down (restoring the configuration), s."""


class ExperimentManager:
    """Runs experiments, keeps their state, finds earlier ones in `data_dir`.

    Args:
        loop: the loop client.
        pump: the telemetry pump feeding live recordings.
        data_dir: where run directories are created (data_dir/<run_id>/).
        pool: worker processes for batch runs (None: every run is live).
        recorder_options: extra keyword options for each live `Recorder` (tests: a tiny queue).
        can_channel: the CAN channel name written into can.asc (CAN backend), None: no raw log.
    """

    def __init__(
        self,
        loop: LoopClient,
        pump: TelemetryPump,
        data_dir: Path,
        *,
        pool: SimPool | None = None,
        recorder_options: dict[str, Any] | None = None,
        can_channel: str | None = None,
        lease: LiveLoopLease | None = None,
    ) -> None:
        self.loop = loop
        self.data_dir = Path(data_dir)
        self.live = LiveRunner(loop, pump, recorder_options=recorder_options, can_channel=can_channel)
        self.batch = PooledRunner(pool) if pool is not None else None
        self.runs: RunRegistry[ExperimentRun] = RunRegistry(self.data_dir, "", STATUS_FILE, restore=self._restore,
                                                                what="experiments")
        self._lock = threading.Lock()
        self.lease = lease or LiveLoopLease()

    @property
    def has_sim(self) -> bool:
        return self.loop.sim_snapshot() is not None

    # --- requests (callers' threads) ---------------------------------------------------

    def check(self, specs: list[ConditionSpec], force: bool) -> None:
        """Validate every condition before anything changes: Invalid, or Unstable unless `force`."""
        base, limits = self.loop.current_configs()
        sim_cfg = self.loop.sim_config if self.has_sim else None
        for spec in specs:
            if spec.sim_only and not self.has_sim:
                raise Invalid(f"condition {spec.name!r} needs the simulated bike (backend {self.loop.backend_name!r}): "
                              'it injects a rider torque; on the real bike use "frf_assist" (the chirp on the assist path)')
            try:
                cfg, _ = build_config(base, limits, spec.config_changes())
            except Invalid as exc:
                raise Invalid(f"condition {spec.name}: {exc.detail}") from None
            if sim_cfg is not None:
                from hwio.sim import SimConfig, apply_knobs

                if isinstance(sim_cfg, SimConfig):
                    try:
                        apply_knobs(sim_cfg, spec.sim_changes())
                    except (ValueError, TypeError) as exc:
                        raise Invalid(f"condition {spec.name}: {exc}") from None
            if cfg != base:
                self.loop.stability.check(cfg, force, what=f"condition {spec.name}'s discrete closed loop", condition=spec.as_dict())

    def start(self, specs: list[ConditionSpec], *, kind: str, realtime: bool = True, force: bool = False,
              request: dict[str, Any] | None = None, seed: int = 0) -> ExperimentRun:
        """Check and start an experiment; returns its run (status "running"). Invalid / Unstable / Conflict."""
        if not specs:
            raise Invalid("no condition given")
        batch = self.batch is not None and self.has_sim and not realtime
        with self._lock:
            self.check(specs, force)  # bad input is refused whatever the state
            conditions: list[OfflineCondition] = []
            if batch:
                base, limits = self.loop.current_configs()
                conditions = [resolve(spec, base, limits, seed) for spec in specs]
            else:
                if self.loop.safety_snapshot()["safe_state"]:
                    raise Conflict({"message": "the loop is in the safe state; POST /api/reset first"})
            run_id = self.runs.new_id()
            run = ExperimentRun(run_id=run_id, run_dir=self.data_dir / run_id, specs=list(specs), kind=kind,
                                realtime=realtime, force=force, request=dict(request or {}), seed=seed,
                                engine="batch" if batch else "live")
            run.resolved = [c.as_dict() for c in conditions] if batch else None
            self.runs.add(run_id, run)
            if not batch:
                try:
                    self.lease.claim("experiment", run)
                except Conflict:
                    self.runs.withdraw(run_id)
                    raise
            metadata = self._metadata(run)
            target: Callable[[], None]
            if batch:
                assert self.batch is not None
                runner = self.batch
                target = lambda: runner.run(run, metadata, conditions)  # noqa: E731
            else:
                target = lambda: self.live.run(run, metadata)  # noqa: E731
            run.status = "running"
            run.thread = threading.Thread(target=target, name=f"experiment-{run_id}", daemon=True)
            run.thread.start()
            return run

    def get(self, run_id: str) -> dict[str, Any] | None:
        """Status body of a run in memory or on disk (None if unknown)."""
        return self.runs.get(run_id)

    def list(self) -> list[dict[str, Any]]:
        """Every run: this server's and those found in data_dir, newest first (no summaries' detail)."""
        return self.runs.list(brief)

    def cancel(self, run_id: str) -> dict[str, Any] | None:
        """Ask a running experiment to stop (a live one restores the configuration; what was recorded is kept)."""
        return self.runs.cancel(run_id, CANCEL_WAIT_S)

    def status_of(self, run_id: str) -> str | None:
        """The run's status (None if unknown): the downloads wait for a final one."""
        body = self.get(run_id)
        return None if body is None else str(body.get("status"))

    def run_dir(self, run_id: str) -> Path | None:
        """The run's directory if the id is well-formed and known (memory or disk)."""
        return self.runs.run_dir(run_id)

    def wait(self, run_id: str, timeout_s: float = 60.0) -> dict[str, Any] | None:
        """Block until the run has ended (for in-process use: the report command, tests)."""
        run = self.runs.running(run_id)
        if run is not None and run.thread is not None:
            run.thread.join(timeout_s)
        return self.get(run_id)

    def close(self) -> None:
        """Cancel every run still going (a live one restores the configuration) before the loop stops."""
        self.runs.close(CANCEL_WAIT_S)

    # --- runs on disk ------------------------------------------------------------------

    def _restore(self, run_dir: Path, body: dict[str, Any], interrupted: bool) -> None:
        """A body read from disk: the files that exist; an interrupted run's cause and recovered summary."""
        if interrupted:
            body["error"] = body.get("error") or "the server stopped during the run; data up to the last flush is on disk"
            body["summary"] = self._recover(run_dir, body)
        body["files"] = files(run_dir, body.get("status"))

    def _recover(self, run_dir: Path, body: dict[str, Any]) -> dict[str, Any] | None:
        """Summary of an interrupted run from what its MCAP kept (cached in experiment.json)."""
        if body.get("summary"):
            return dict(body["summary"])
        try:
            from server.recording.mcap import read_mcap

            rec = read_mcap(run_dir / "run.mcap")
            conditions = []
            for ev in rec.events:
                if ev.get("kind") != "condition_start":
                    continue
                info = json.loads(ev["detail"])
                spec = spec_from_dict(info)
                run_meta = rec.metadata.get("powersteer.run") or {}
                summary = condition_summary(spec, rec.rows, float(info["t0_s"]), simulated=not run_meta.get("mass_is_label", True))
                summary.update(t0_s=float(info["t0_s"]), partial=True)
                conditions.append(summary)
            recovered = {"conditions": conditions, "verdicts": verdicts(conditions),
                         "table": [table_row(c) for c in conditions], "recovered_from": "run.mcap (interrupted run)",
                         "rows_recovered": int(rec.rows.shape[0]), "mcap_complete": rec.complete, "notes": rec.notes}
        except Exception as exc:  # noqa: BLE001 - a status must still be served
            return {"error": f"could not recover a summary: {exc!r}"}
        try:  # cache: an interrupted file does not change any more
            on_disk = json.loads((run_dir / STATUS_FILE).read_text())
            on_disk["summary"] = recovered
            write_status(run_dir, STATUS_FILE, on_disk)
        except (OSError, ValueError):
            pass
        return recovered

    def _metadata(self, run: ExperimentRun) -> dict[str, Any]:
        return {
            "run_id": run.run_id,
            "kind": run.kind,
            "engine": run.engine,
            "conditions": [s.as_dict() for s in run.specs],
            "request": run.request,
            "backend": self.loop.backend_name,
            "mass_is_label": not self.has_sim,
            "sample_hz": 1.0 / self.loop.period_s,
            "software": software(),
            "start_time_utc": iso(run.started_wall),
            "config_before": self.loop.config_snapshot(),
            "sim_before": self.loop.sim_snapshot(),
        }
