"""What recording costs the server, and what the writer sustains (the loop process itself records nothing).

The loop process writes one telemetry row per tick into its shared ring and nothing else; in the
server the telemetry pump (server/loop/pump.py) reads the ring every 10 ms and hands each block to
the attached recorders, and a triggered capture copies its window out of the ring when it saves.

1. pump:       a TelemetryRing in this process gets 10 rows every 10 ms (1 kHz worth, appended the
               way the loop appends them), a TelemetryPump with a Recorder attached is pumped after
               each block (as its thread does), its writer thread running; each pump() call is
               timed (perf_counter_ns), and the files' size per row and per second at 1 kHz.
2. tight loop: mean cost of Recorder.offer() per row and of Recorder.offer_rows() per 10-row block,
               writer not running.
3. throughput: rows queued at once, timed until the writer has written and flushed them all →
               sustained rows/s and bytes/s.
4. capture:    time from a trigger to its saved file, for a 10 s window already in the ring.

    python benchmarks/recording_cost.py [--duration 10] [--rows 200000]

Prints the figures and writes them as JSON (benchmarks/common.py).
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import finish, now_utc, parser
from controller.telemetry import FIELDS, TelemetryRing
from server.loop.pump import TelemetryPump
from server.recording.capture import CaptureBuffer
from server.recording.recorder import Recorder

BLOCK_ROWS = 10
"""Rows per pump call at 1 kHz with the pump's 10 ms period."""


def _row(i: int) -> tuple[float, ...]:
    """A plausible telemetry row of tick i, its columns by name (no IMU, standstill)."""
    t = i * 1e-3
    values = {"t_s": t, "theta_h_rad": math.sin(t), "theta_m_rad": math.sin(t) * 0.9, "rider_torque_nm": 1.0 / 3.0 + t,
              "rider_torque_est_nm": 0.25 * t, "assist_cmd_nm": -0.5, "assist_torque_nm": -0.49, "speed_m_s": 0.0,
              "safe_state": 0.0}
    return tuple(values.get(name, math.nan) for name in FIELDS)


def _us(values_ns: list[int]) -> dict[str, float]:
    v = np.asarray(values_ns, dtype=np.float64) / 1000.0
    p50, p99, p999 = np.percentile(v, [50.0, 99.0, 99.9])
    return {"mean": float(v.mean()), "p50": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(v.max())}


def pump_run(duration_s: float, run_dir: Path) -> dict[str, Any]:
    """1 kHz worth of rows through the pump into a running Recorder; pump() call times (µs), files."""
    ring = TelemetryRing(1 << 14)
    pump = TelemetryPump(ring)
    rec = Recorder(run_dir, {"benchmark": "recording_cost"})
    rec.start()
    pump.attach(rec)
    pump_ns: list[int] = []
    n_blocks = int(duration_s * 1000 / BLOCK_ROWS)
    cpu0 = time.process_time()
    next_t = time.perf_counter() + BLOCK_ROWS * 1e-3
    for b in range(n_blocks):
        for i in range(b * BLOCK_ROWS, (b + 1) * BLOCK_ROWS):
            ring.append(_row(i))
        a = time.perf_counter_ns()
        pump.pump()
        pump_ns.append(time.perf_counter_ns() - a)
        delay = next_t - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        next_t += BLOCK_ROWS * 1e-3
    stats = rec.close()
    cpu_s = time.process_time() - cpu0
    n_rows = n_blocks * BLOCK_ROWS
    mcap_b = stats.mcap_path.stat().st_size
    csv_b = stats.csv_path.stat().st_size if stats.csv_path else 0
    return {
        "rows": n_rows,
        "pump_call_us": _us(pump_ns),
        "process_cpu_percent_of_one_core": round(100 * cpu_s / duration_s, 1),
        "overflow_count": stats.overflow_count,
        "rows_written": stats.rows_written,
        "rows_lost_by_pump": pump.lost_rows,
        "bytes_per_s_at_1kHz": {"mcap": round(mcap_b / duration_s), "csv": round(csv_b / duration_s)},
        "bytes_per_row": {"mcap": round(mcap_b / n_rows, 1), "csv": round(csv_b / n_rows, 1)},
    }


def offer_tight(n: int, run_dir: Path) -> dict[str, Any]:
    """Mean cost of offer() per row and of offer_rows() per block (no timer per call, writer not running), ns."""
    rec = Recorder(run_dir, {}, queue_rows=2 * n)
    row = _row(1)
    t0 = time.perf_counter_ns()
    for _ in range(n):
        rec.offer(row)
    t1 = time.perf_counter_ns()
    block = np.array([_row(i) for i in range(BLOCK_ROWS)])
    blocks = n // BLOCK_ROWS
    for k in range(blocks):
        rec.offer_rows(block, k * BLOCK_ROWS)
    t2 = time.perf_counter_ns()
    return {"calls": n, "offer_mean_ns": round((t1 - t0) / n), f"offer_rows_{BLOCK_ROWS}_mean_ns": round((t2 - t1) / blocks)}


def throughput(n_rows: int, run_dir: Path) -> dict[str, Any]:
    """Writer-limited rate: everything queued at once, timed until all is written and flushed."""
    rec = Recorder(run_dir, {"benchmark": "throughput"}, queue_rows=n_rows)
    rows = [_row(i) for i in range(n_rows)]
    for r in rows:  # queued before start: the writer alone is timed
        rec.offer(r)
    t0 = time.perf_counter()
    rec.start()
    while rec.stats.rows_written < n_rows:
        time.sleep(0.002)
    stats = rec.close()
    dt = time.perf_counter() - t0
    total = stats.mcap_path.stat().st_size + (stats.csv_path.stat().st_size if stats.csv_path else 0)
    return {"rows": n_rows, "seconds": round(dt, 3), "rows_per_s": round(n_rows / dt), "bytes_per_s": round(total / dt),
            "mcap_bytes": stats.mcap_path.stat().st_size}


def capture_save(seconds: float, run_dir: Path) -> dict[str, Any]:
    """Time from a trigger whose window (`seconds` before it, none after) is in the ring to its saved file, s."""
    sample_hz = 1000.0
    ring = TelemetryRing(1 << 15)
    for i in range(int(seconds * sample_hz) + 10):
        ring.append(_row(i))
    capture = CaptureBuffer(ring, seconds, sample_hz, run_dir / "captures", poll_s=0.001)
    capture.start()
    t0 = time.perf_counter()
    capture.trigger(ring.count * 1e-3, "benchmark", post_s=0.0)
    capture.wait_idle(60.0)
    dt = time.perf_counter() - t0
    saved = capture.close()
    return {"window_s": seconds, "rows": int(seconds * sample_hz), "save_s": round(dt, 4), "files": len(saved),
            "bytes": saved[0].stat().st_size if saved else None}


def main() -> None:
    ap = parser(__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of 1 kHz rows through the pump")
    ap.add_argument("--rows", type=int, default=200_000, help="rows for the throughput run")
    args = ap.parse_args()
    if args.smoke:
        args.duration, args.rows = 1.0, 5_000
    started = now_utc()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        figures = {
            "pump_recording": pump_run(args.duration, base / "a"),
            "writer_throughput": throughput(args.rows, base / "c"),
            "tight_loop": offer_tight(2_000 if args.smoke else 100_000, base / "d"),
            "capture": capture_save(1.0 if args.smoke else 10.0, base / "e"),
        }
    print(json.dumps(figures, indent=2))
    finish("recording_cost", args, {"duration_s": args.duration, "rows": args.rows, "block_rows": BLOCK_ROWS}, figures, [], [], started)


if __name__ == "__main__":
    main()
