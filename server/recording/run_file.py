"""A whole run written at once: the recording of a simulated experiment computed by the batch engine.

The live `Recorder` takes ticks as the loop produces them, from a queue that can overflow; a batch
run has every row before anything is written, so this writes them directly, synchronously, in the
worker process that ran it (nothing is queued, nothing can be dropped). The files are the same as
a live run's — run.mcap (topics, schemas and metadata of `server.recording.mcap`) and ticks.csv —
and end with the same ``recorder_closed`` event and summary metadata, so every reader treats them
alike. Cost: ≈ 27–56 µs per row (measured 2026-12-16, loaded machine) for both files on the 2-core VM (float repr dominates);
benchmarks/batch_sim.py measures it beside the simulation.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Sequence

import numpy as np

from controller.telemetry import FIELDS
from server.plain import plain
from server.recording.csv_file import CsvSink
from server.recording.mcap import SUMMARY_METADATA_NAME, McapSink
from server.recording.recorder import CSV_NAME, MCAP_NAME


@dataclass(frozen=True)
class RunPart:
    """One condition of a run, its times already on the run's time axis (s since the run's start).

    Attributes:
        rows: ticks, (n, len(FIELDS)).
        events: {"t_s", "kind", "cause", "detail", "wall_time_s"?} in time order.
        configs: (t_s, configuration dict) in force from t_s on.
        rows_lost: ticks missing from `rows` (a live identification's rows the telemetry ring
            overwrote before they were read; each hole marked by a ``telemetry_lost`` event).
    """

    rows: np.ndarray
    events: Sequence[dict[str, Any]] = ()
    configs: Sequence[tuple[float, dict[str, Any]]] = field(default_factory=tuple)
    rows_lost: int = 0


@dataclass(frozen=True)
class RunFileStats:
    """What was written (the counters a live `Recorder` reports, for the same summary)."""

    rows_written: int
    events_written: int
    bytes: int
    rows_lost: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"rows_offered": self.rows_written, "rows_written": self.rows_written, "overflow_count": 0,
                "rows_lost": self.rows_lost, "events_written": self.events_written, "events_dropped": 0, "bytes": self.bytes, "error": None}


def write_run(run_dir: Path, metadata: dict[str, Any], parts: Sequence[RunPart], *,
              start_epoch_ns: int | None = None, write_csv: bool = True) -> RunFileStats:
    """Write run_dir/run.mcap (and ticks.csv) from `parts`, in order; raises OSError on a write failure."""
    run_dir.mkdir(parents=True, exist_ok=True)
    start = time.time_ns() if start_epoch_ns is None else int(start_epoch_ns)
    meta = {**metadata, "fields": list(FIELDS), "start_epoch_ns": start}
    mcap = McapSink(run_dir / MCAP_NAME, start, meta)
    csv = CsvSink(run_dir / CSV_NAME) if write_csv else None
    rows = events = 0
    wall = start / 1e9
    last_t = float("nan")
    last_config: Any = None
    for part in parts:
        for t_s, cfg in part.configs:
            if cfg != last_config:
                mcap.config(t_s, cfg)
                last_config = cfg
        for ev in part.events:
            detail = ev.get("detail", "")
            mcap.event(ev.get("t_s"), str(ev["kind"]), str(ev.get("cause", "")),
                       detail if isinstance(detail, str) else json.dumps(plain(detail), sort_keys=True),
                       float(ev.get("wall_time_s") or wall))
            events += 1
        block = np.asarray(part.rows, dtype=np.float64)
        if block.size:
            mcap.ticks(block)
            if csv is not None:
                csv.ticks(block)
            rows += block.shape[0]
            last_t = float(block[-1, 0])
        mcap.flush()
    lost = sum(part.rows_lost for part in parts)
    totals = {"rows_offered": rows, "rows_written": rows, "overflow_count": 0, "rows_lost": lost, "events_dropped": 0, "bad_rows": 0}
    mcap.event(last_t, "recorder_closed", "close", json.dumps(totals, sort_keys=True), time.time())
    events += 1
    mcap.metadata(SUMMARY_METADATA_NAME, {**totals, "end_wall_time_s": time.time()})
    mcap.finish()
    if csv is not None:
        csv.close()
    size = (run_dir / MCAP_NAME).stat().st_size + ((run_dir / CSV_NAME).stat().st_size if write_csv else 0)
    return RunFileStats(rows, events, size, lost)
