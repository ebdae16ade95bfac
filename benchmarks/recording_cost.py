"""Measure what recording costs the 1 kHz loop and what the writer sustains.

1. loop:       a thread ticking at 1 kHz (sleep to ~200 µs before the deadline, then spin, as
               server/runner.py does) builds a row per tick and calls Recorder.offer (and
               CaptureBuffer.push); each call is timed with perf_counter_ns. The same loop
               without recording gives the baseline lateness; the difference is the writer
               thread's GIL impact on the loop.
2. tight loop: mean cost of offer()/push() alone, without a timer around each call.
3. throughput: rows offered as fast as possible into a large queue; time until the writer
               has written and flushed them all → sustained rows/s and bytes/s.

    python benchmarks/recording_cost.py [--duration 10] [--rows 200000]

Prints the figures and writes them as JSON (benchmarks/common.py).
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import finish, now_utc, parser  # noqa: E402
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.recording import CaptureBuffer, Recorder  # noqa: E402


def _row(i: int) -> tuple[float, ...]:
    t = i * 1e-3
    return (t, math.sin(t), math.sin(t) * 0.9, 1.0 / 3.0 + t, 0.25 * t, -0.5, -0.49, math.nan, math.nan, 0.0)


def _pct(values: list[int], q: float) -> float:
    return float(np.percentile(np.array(values, dtype=np.float64), q)) / 1000.0  # ns → µs


def loop_run(duration_s: float, record: bool, run_dir: Path) -> dict[str, Any]:
    """One 1 kHz loop run; offer/push times and tick lateness in µs."""
    rec = Recorder(run_dir, {"benchmark": "recording_cost"}) if record else None
    cap = CaptureBuffer(10.0, 1000.0, run_dir / "captures") if record else None
    if rec and cap:
        rec.start()
        cap.start()
    offer_ns: list[int] = []
    push_ns: list[int] = []
    lateness_ns: list[int] = []
    n_ticks = int(duration_s * 1000)
    cpu0 = time.process_time()

    def loop() -> None:
        period = 1_000_000
        next_t = time.perf_counter_ns() + period
        for i in range(n_ticks):
            while True:  # sleep to ~200 µs before the deadline, then spin
                left = next_t - time.perf_counter_ns()
                if left <= 0:
                    break
                if left > 200_000:
                    time.sleep((left - 200_000) / 1e9)
            lateness_ns.append(time.perf_counter_ns() - next_t)
            row = _row(i)
            if rec and cap:
                a = time.perf_counter_ns()
                rec.offer(row)
                b = time.perf_counter_ns()
                cap.push(row)
                c = time.perf_counter_ns()
                offer_ns.append(b - a)
                push_ns.append(c - b)
            next_t += period

    th = threading.Thread(target=loop, name="loop")
    th.start()
    th.join()
    stats = None
    if rec and cap:
        cap.close()
        stats = rec.close()
    cpu_s = time.process_time() - cpu0
    out: dict[str, Any] = {
        "record": record,
        "ticks": n_ticks,
        "process_cpu_percent_of_one_core": round(100 * cpu_s / duration_s, 1),
        "lateness_us": {"p50": _pct(lateness_ns, 50), "p99": _pct(lateness_ns, 99), "p99.9": _pct(lateness_ns, 99.9), "max": max(lateness_ns) / 1000},
    }
    if stats is not None:
        out["offer_us"] = {"p50": _pct(offer_ns, 50), "p99": _pct(offer_ns, 99), "p99.9": _pct(offer_ns, 99.9), "max": max(offer_ns) / 1000}
        out["capture_push_us"] = {"p50": _pct(push_ns, 50), "p99": _pct(push_ns, 99), "max": max(push_ns) / 1000}
        out["overflow_count"] = stats.overflow_count
        out["rows_written"] = stats.rows_written
        mcap_b = stats.mcap_path.stat().st_size
        csv_b = stats.csv_path.stat().st_size if stats.csv_path else 0
        out["bytes_per_s_at_1kHz"] = {"mcap": round(mcap_b / duration_s), "csv": round(csv_b / duration_s)}
        out["bytes_per_row"] = {"mcap": round(mcap_b / n_ticks, 1), "csv": round(csv_b / n_ticks, 1)}
    return out


def offer_tight(n: int, run_dir: Path) -> dict[str, Any]:
    """Mean cost of offer() / push() alone (no timer per call, writer not running), ns."""
    rec = Recorder(run_dir, {}, queue_rows=n)
    cap = CaptureBuffer(10.0, 1000.0, run_dir / "captures")
    row = _row(1)
    t0 = time.perf_counter_ns()
    for _ in range(n):
        rec.offer(row)
    t1 = time.perf_counter_ns()
    for _ in range(n):
        cap.push(row)
    t2 = time.perf_counter_ns()
    return {"calls": n, "offer_mean_ns": round((t1 - t0) / n), "push_mean_ns": round((t2 - t1) / n)}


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
    return {"rows": n_rows, "seconds": round(dt, 3), "rows_per_s": round(n_rows / dt), "bytes_per_s": round(total / dt), "mcap_bytes": stats.mcap_path.stat().st_size}


def main() -> None:
    ap = parser(__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per 1 kHz run")
    ap.add_argument("--rows", type=int, default=200_000, help="rows for the throughput run")
    args = ap.parse_args()
    if args.smoke:
        args.duration, args.rows = 1.0, 5_000
    started = now_utc()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        figures = {
            "loop_baseline": loop_run(args.duration, False, base / "a"),
            "loop_recording": loop_run(args.duration, True, base / "b"),
            "writer_throughput": throughput(args.rows, base / "c"),
            "tight_loop": offer_tight(2_000 if args.smoke else 100_000, base / "d"),
        }
    print(json.dumps(figures, indent=2))
    finish("recording_cost", args, {"duration_s": args.duration, "rows": args.rows}, figures, [], [], started)


if __name__ == "__main__":
    main()
