"""An experiment run as the API sees it: its state, its status body, its files, its directory on disk.

Shared by the two runners — `server.experiments.live` (on the live loop: real time, the view follows,
the only way on the real bike) and `server.experiments.pooled` (simulated conditions as pure functions
in worker processes). A run's directory holds experiment.json (its status, rewritten atomically at the
start and at the end), run.mcap and ticks.csv (the recording), comparison.png and, for a frequency
response, frequency_response.json.

Statuses: queued → running → analysing → done | failed | cancelled; "interrupted" for a run found
on disk still running (the server that ran it stopped; `server.experiments.registry`, which also
checks the ids). A run whose recording or analysis failed is "failed", never "done": a script that
checks `status` can trust it.
"""

from __future__ import annotations

import subprocess
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, UTC
from pathlib import Path
from typing import Any

from controller.conditions import ChirpExcitation, ConditionSpec
from server.errors import Conflict
from server.experiments.registry import FINAL, write_status
from server.recording.recorder import Recorder

STATUS_FILE = "experiment.json"
FRF_FILE = "frequency_response.json"
PNG_FILE = "comparison.png"


class LiveLoopLease:
    """Who drives the live loop: one live run at a time, of any kind (an experiment, an identification).

    Both change the loop's configuration and the sim's knobs and put them back afterwards; two at
    once would fight over the bike and each restore the other's settings. A holder counts until its
    run's status is final.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holder: tuple[str, Any] | None = None

    def claim(self, what: str, run: Any) -> None:
        """Make `run` (with `run_id` and `status`) the live loop's; Conflict while another holds it."""
        with self._lock:
            if self._holder is not None and self._holder[1].status not in FINAL:
                held_what, held = self._holder
                raise Conflict({"message": f"{held_what} {held.run_id} is running on the live loop; cancel it or wait",
                                "running": held.run_id})
            self._holder = (what, run)


@dataclass
class ExperimentRun:
    """One experiment's state (mutated by its runner thread only; read by the API).

    `detail` is runner-specific state (the live runner's row buffer and segments, the pooled
    runner's resolved conditions); `resolved` is what the pooled runner ran (OfflineCondition.as_dict()).
    """

    run_id: str
    run_dir: Path
    specs: list[ConditionSpec]
    kind: str
    realtime: bool
    force: bool
    request: dict[str, Any]
    seed: int = 0
    status: str = "queued"
    progress: float = 0.0
    current: int | None = None
    started_wall: float = field(default_factory=time.time)
    ended_wall: float | None = None
    error: str | None = None
    summary: dict[str, Any] | None = None
    recorder: Recorder | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None
    realtime_effective: bool = True
    engine: str = "live"
    """"live" (the live loop) or "batch" (worker processes)."""
    resolved: list[dict[str, Any]] | None = None
    detail: Any = None

    def add_error(self, text: str) -> None:
        self.error = (self.error + "; " if self.error else "") + text

    def status_dict(self) -> dict[str, Any]:
        """GET /api/experiments/{id} body."""
        return {
            "id": self.run_id,
            "status": self.status,
            "progress": round(self.progress, 4),
            "kind": self.kind,
            "engine": self.engine,
            "seed": self.seed,
            "conditions": [s.as_dict() for s in self.specs],
            "resolved": self.resolved,
            "current_condition": self.specs[self.current].name if self.current is not None else None,
            "realtime": self.realtime_effective,
            "started": iso(self.started_wall),
            "ended": iso(self.ended_wall) if self.ended_wall else None,
            "error": self.error,
            "recording": recording_stats(self.recorder),
            "summary": self.summary,
            "files": files(self.run_dir, self.status),
        }

    def write_status(self) -> None:
        """experiment.json, atomically (without `files`: a reader works them out from what exists)."""
        body = self.status_dict()
        body.pop("files", None)
        write_status(self.run_dir, STATUS_FILE, body)


def iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="seconds")


def files(run_dir: Path, status: str | None) -> dict[str, bool]:
    """Which downloads exist and are complete (none while the run is still being written)."""
    final = status in FINAL
    return {
        "data.csv": final and (run_dir / "ticks.csv").exists(),
        "data.mcap": final and (run_dir / "run.mcap").exists(),
        "comparison.png": final and (run_dir / PNG_FILE).exists(),
        "frequency-response": final and (run_dir / FRF_FILE).exists(),
    }


_GIT: str | None = None


def git_describe() -> str | None:
    """`git describe --always --dirty` of the source tree (None outside a checkout); cached."""
    global _GIT  # noqa: PLW0603 - one value cached for the process's life
    if _GIT is None:
        try:
            out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=Path(__file__).resolve().parents[1],
                                 capture_output=True, text=True, timeout=3.0)
            _GIT = out.stdout.strip() if out.returncode == 0 else ""
        except (OSError, subprocess.SubprocessError):
            _GIT = ""
    return _GIT or None


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("powersteer")
    except Exception:  # noqa: BLE001 - not installed: the source tree's own
        return "0.1.0"


def software() -> dict[str, Any]:
    """What wrote a recording: name, version, git describe."""
    return {"name": "powersteer", "version": software_version(), "git_describe": git_describe()}


def table_row(c: dict[str, Any]) -> dict[str, Any]:
    """One condition's line of the summary table."""
    rider = c.get("rider_torque_nm") or {}
    assist = c.get("assist_torque_nm") or {}
    track = c.get("tracking_error_deg") or {}
    est = c.get("estimate_error_nm") or {}
    return {
        "condition": c.get("name"), "label": c.get("label"),
        "rider_min_nm": rider.get("min"), "rider_max_nm": rider.get("max"), "rider_rms_nm": rider.get("rms"),
        "assist_peak_nm": assist.get("peak"), "tracking_rms_deg": track.get("rms"),
        "estimate_rms_nm": est.get("rms"), "roll_rms_deg": c.get("roll_rms_deg"),
        "paper_range_nm": c.get("paper_range_nm"),
    }


def brief(body: dict[str, Any]) -> dict[str, Any]:
    """A list entry: id, status, progress, conditions' names, start/end, table."""
    summary = body.get("summary") or {}
    return {
        "id": body.get("id"), "status": body.get("status"), "progress": body.get("progress"),
        "kind": body.get("kind"), "engine": body.get("engine"),
        "conditions": [c.get("name") for c in body.get("conditions", [])],
        "started": body.get("started"), "ended": body.get("ended"), "error": body.get("error"),
        "table": summary.get("table"),
    }


def spec_from_dict(info: dict[str, Any]) -> ConditionSpec:
    """A ConditionSpec back from its as_dict() form (a condition_start event's detail)."""
    exc = info.get("excitation")
    paper = info.get("paper_range_nm")
    return ConditionSpec(
        name=info["name"], label=info["label"], mass_kg=float(info["mass_kg"]), assist_mode=info["assist_mode"],
        omega_c_hz=info.get("omega_c_hz"), proportional_gain=info.get("proportional_gain"), spring=info.get("spring"),
        rider_profile=info["rider_profile"], rider_params=dict(info.get("rider_params") or {}),
        sim_knobs=dict(info.get("sim_knobs") or {}), duration_s=float(info["duration_s"]), settle_s=float(info["settle_s"]),
        excitation=ChirpExcitation(**exc) if exc else None, paper_range_nm=tuple(paper) if paper else None,
        injection=info.get("injection") or "rider", law=dict(info.get("law") or {}),
    )


def recording_stats(rec: Recorder | None) -> dict[str, Any] | None:
    """The recorder's counters for the summary."""
    if rec is None:
        return None
    st = rec.stats
    return {"rows_offered": st.rows_offered, "rows_written": st.rows_written, "overflow_count": st.overflow_count,
            "rows_lost": st.rows_lost, "events_written": st.events_written, "events_dropped": st.events_dropped, "bytes": st.bytes,
            "error": st.error}
