"""Cost of the experiment sinks on the loop thread: free-running ticks/s of the real LoopRunner +
SimBike with no sink, with the always-on CaptureBuffer, and with capture + Recorder + RowBuffer
(what an experiment attaches). Free-running, so the number is the loop's throughput on this
machine (each tick = SimBike 10 substeps + LoopCore.tick + sinks); at 1 kHz paced, 1/throughput
is the share of each period the tick uses.

    python benchmarks/experiment_overhead.py [--seconds 3]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import finish, now_utc, parser  # noqa: E402

from controller.assist import AssistConfig  # noqa: E402
from controller.limiter import LimiterConfig  # noqa: E402
from hwio.sim import SimBike  # noqa: E402
from server.experiments import RowBuffer  # noqa: E402
from server.recording import CaptureBuffer, Recorder  # noqa: E402
from server.runner import LoopRunner  # noqa: E402


def throughput(seconds: float, sinks: str, tmp: Path) -> float:
    """Ticks per wall second, free-running, with the named sink set attached."""
    runner = LoopRunner(SimBike(mass_kg=10.0), AssistConfig(), LimiterConfig(), backend_name="sim", free_run=True)
    closers = []
    if sinks in ("capture", "all"):
        cap = CaptureBuffer(10.0, 1000.0, tmp / "captures")
        cap.start()
        runner.attach_sink(cap.push)
        closers.append(cap.close)
    if sinks == "all":
        rec = Recorder(tmp / f"run-{time.monotonic_ns()}", {"benchmark": True})
        rec.start()
        buf = RowBuffer(int(seconds * 30_000))
        runner.attach_sink(rec.offer)
        runner.attach_sink(buf.offer)
        closers.append(rec.close)
    runner.start()
    time.sleep(0.5)
    n0, t0 = runner.telemetry.count, time.perf_counter()
    time.sleep(seconds)
    n1, t1 = runner.telemetry.count, time.perf_counter()
    runner.stop()
    for close in closers:
        close()
    return (n1 - n0) / (t1 - t0)


def main() -> None:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()
    seconds = 0.5 if args.smoke else args.seconds
    started = now_utc()
    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as d:
        for sinks in ("none", "capture", "all"):
            rate = throughput(seconds, sinks, Path(d))
            figures[f"ticks_per_s_{sinks}"] = rate
            figures[f"us_per_tick_{sinks}"] = 1e6 / rate
            print(f"sinks={sinks:8s} {rate:8.0f} ticks/s  ({1e6 / rate:6.1f} µs per tick)", flush=True)
    finish("experiment_overhead", args, {"seconds": seconds}, figures, [], [], started)


if __name__ == "__main__":
    main()
