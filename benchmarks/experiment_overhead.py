"""What an experiment's sinks cost now: the telemetry pump's throughput into them, in the server.

The loop process runs no sink (it only appends one row per tick to its shared ring); an experiment
attaches a RowBuffer (every tick in memory) and a Recorder (MCAP + CSV) to the server's telemetry
pump (server/loop/pump.py), which reads the ring every 10 ms. This measures how many rows per second
the pump moves into each sink set — none, RowBuffer, Recorder + RowBuffer (what an experiment
attaches) — in blocks of 10 rows (its steady state at 1 kHz) and of 1000 rows (catching up after
the server was held up). Only the pump() calls are timed; the Recorder's writer thread runs
meanwhile, as in the server. The headroom over the loop is rows/s ÷ 1000; 1000 ÷ rows/s is the
share of one core the pump needs at 1 kHz.

    python benchmarks/experiment_overhead.py [--rows 100000]
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import finish, now_utc, parser
from controller.telemetry import FIELDS, TelemetryRing
from server.experiments.live import RowBuffer
from server.loop.pump import TelemetryPump
from server.recording.recorder import Recorder

SINK_SETS = ("none", "row_buffer", "recorder_and_row_buffer")
BLOCKS = (10, 1000)


def _row(i: int) -> tuple[float, ...]:
    """A plausible telemetry row of tick i, its columns by name (no IMU, standstill)."""
    t = i * 1e-3
    values = {"t_s": t, "theta_h_rad": math.sin(t), "theta_m_rad": math.sin(t) * 0.9, "rider_torque_nm": 1.0 / 3.0 + t,
              "rider_torque_est_nm": 0.25 * t, "assist_cmd_nm": -0.5, "assist_torque_nm": -0.49, "speed_m_s": 0.0,
              "safe_state": 0.0}
    return tuple(values.get(name, math.nan) for name in FIELDS)


def pump_throughput(rows: int, block: int, sinks: str, run_dir: Path) -> dict[str, Any]:
    """Rows per second of pump() time, `rows` rows appended `block` at a time, with the named sink set."""
    ring = TelemetryRing(1 << 17)
    pump = TelemetryPump(ring)
    closers = []
    if sinks != "none":
        buffer = RowBuffer(rows)
        pump.attach(buffer)
    if sinks == "recorder_and_row_buffer":
        rec = Recorder(run_dir, {"benchmark": "experiment_overhead"}, queue_rows=rows)
        rec.start()
        pump.attach(rec)
        closers.append(rec.close)
    pumped = 0
    spent = 0.0
    for start in range(0, rows, block):
        for i in range(start, min(start + block, rows)):
            ring.append(_row(i))
        a = time.perf_counter()
        pumped += pump.pump()
        spent += time.perf_counter() - a
    stats = [close() for close in closers]
    rate = pumped / spent
    return {"rows": pumped, "block": block, "pump_s": spent, "rows_per_s": rate, "headroom_over_1kHz": rate / 1000.0,
            "core_share_at_1kHz": 1000.0 / rate, "recorder_overflow": stats[0].overflow_count if stats else None,
            "rows_lost_by_pump": pump.lost_rows}


def main() -> None:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=100_000, help="rows per measurement")
    args = ap.parse_args()
    rows = 5_000 if args.smoke else args.rows
    started = now_utc()
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        for sinks in SINK_SETS:
            for block in BLOCKS:
                key = f"{sinks}_block{block}"
                figures[key] = pump_throughput(rows, block, sinks, Path(d) / key)
                print(f"sinks {sinks:24s} block {block:5d}: {figures[key]['rows_per_s']:10.0f} rows/s "
                      f"({100 * figures[key]['core_share_at_1kHz']:.2f} % of a core at 1 kHz)", flush=True)
    finish("experiment_overhead", args, {"rows": rows, "blocks": list(BLOCKS), "sink_sets": list(SINK_SETS)}, figures, [],
           ["only TelemetryPump.pump() is timed; appending the rows (the loop process's work) is not"], started)


if __name__ == "__main__":
    main()
