"""Loop timing of the real runner on the simulated bike: period, lateness, compute per tick.

Run: python benchmarks/loop_timing.py [--seconds 20] [--rt-priority 50] [--mode dob]
Prints the machine, the date, the load average and the figures of GET /api/status.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import time

from benchmarks.controller_tick import machine
from hwio.registry import open_backend
from server.lifespan import build_runner
from server.settings import Settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--rt-priority", type=int, default=None)
    parser.add_argument("--mode", default="proportional_estimated")
    args = parser.parse_args()
    settings = Settings(viser_port=None, rt_priority=args.rt_priority, assist_mode=args.mode)
    backend = open_backend("sim", mass_kg=10.0)
    runner = build_runner(settings, backend)
    runner.start()
    try:
        time.sleep(args.seconds)
        status = runner.status_snapshot()
    finally:
        runner.stop()
        backend.close()
    timing = status["timing"]["since_start"]
    print(f"# loop timing — {machine()} — {datetime.date.today().isoformat()} — load average {os.getloadavg()[0]:.2f}")
    print(f"mode {args.mode}, rt_priority {args.rt_priority}, {args.seconds:.0f} s, ticks {status['ticks']}, "
          f"overruns {status['overruns']} ({status['timing']['overrun_fraction']:.2%})")
    for name in ("period_s", "lateness_s", "compute_s"):
        s = timing[name]
        print(f"{name:11s} p50 {s['p50'] * 1e6:8.1f} µs  p99 {s['p99'] * 1e6:8.1f} µs  max {s['max'] * 1e6:9.1f} µs")
    print(json.dumps({"recent_rate_hz": status["timing"]["recent"]["rate_hz"]}))


if __name__ == "__main__":
    main()
