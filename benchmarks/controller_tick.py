"""Cost of one controller tick (compute + commit), per assist mode, and of the stability guard.

Run: python benchmarks/controller_tick.py  — prints the machine, the date and the figures.
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import time

import numpy as np

from controller.analysis import stability
from controller.assist import AssistConfig, AssistController, AssistMode


def machine() -> str:
    model = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}"


def tick_cost_us(mode: AssistMode, ticks: int = 50_000) -> tuple[float, float, float]:
    controller = AssistController(AssistConfig(mode=mode))
    samples = np.empty(ticks)
    for k in range(ticks):
        theta = 0.5 * math.sin(k * 1e-3)
        t0 = time.perf_counter_ns()
        out = controller.compute(theta, 0.1)
        controller.commit(max(-10.0, min(10.0, out.motor_torque_cmd_nm)))
        samples[k] = time.perf_counter_ns() - t0
    us = samples / 1000.0
    return float(np.median(us)), float(np.percentile(us, 99)), float(us.max())


def main() -> None:
    print(f"# controller tick — {machine()} — {datetime.date.today().isoformat()}")
    for mode in AssistMode:
        p50, p99, worst = tick_cost_us(mode)
        print(f"tick {mode.value:24s} p50 {p50:6.1f} µs  p99 {p99:6.1f} µs  max {worst:7.1f} µs")
    t0 = time.perf_counter()
    n = 50
    for _ in range(n):
        stability(AssistConfig(omega_c_hz=12.0))
    print(f"stability guard (continuous + discrete poles): {1000 * (time.perf_counter() - t0) / n:.1f} ms per call")
    controller = AssistController(AssistConfig())
    t0 = time.perf_counter()
    prepared = [controller.prepare(AssistConfig(omega_c_hz=fc)) for fc in (9.0, 8.0) * n]
    t1 = time.perf_counter()
    for p in prepared:
        controller.reconfigure(p)
    t2 = time.perf_counter()
    print(f"prepare (discretise, off the loop): {1e3 * (t1 - t0) / (2 * n):.1f} ms per call")
    print(f"reconfigure with a prepared config (at the tick boundary): {1e6 * (t2 - t1) / (2 * n):.0f} µs per call")


if __name__ == "__main__":
    main()
