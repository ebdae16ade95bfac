"""Cost of one control step per assist mode, and of the off-loop work a configuration change needs.

    python benchmarks/controller_tick.py [--ticks 50000] [--smoke] [--out FILE]

Per mode, on a recorded-like input (θ_H a 0.5 rad, 0.16 Hz sine with encoder quantisation, the
torque sensor a sine with noise), each step timed with perf_counter_ns:

* step  = estimator + assist law (`AssistController.compute`) + the safety limiter
          (`TorqueLimiter.step`) + the commit of the applied torque (`AssistController.commit`):
          the control arithmetic of one tick;
* tick  = the whole `LoopCore.tick` (the step plus the safety checks, event bookkeeping and the
          telemetry row), on a `SensorSample`.

The bar is p99 ≤ 50 µs for the step (≤ 5 % of the 1 ms period). Then the mean cost of the
stability guard, `prepare` (discretise a new ω_c, request thread) and `reconfigure` (at the tick
boundary, loop thread).
"""

from __future__ import annotations

import gc
import math
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from benchmarks.common import Bar, finish, machine, now_utc, parser
from controller.analysis import stability
from controller.assist import AssistConfig, AssistController, AssistMode
from controller.limiter import LimiterConfig, TorqueLimiter
from controller.loop import LoopCore, TickInputs
from controller.sample import Health, SensorSample

COUNT_RAD = 2 * math.pi / 10_000


def _inputs(ticks: int) -> tuple[list[float], list[float]]:
    rng = np.random.default_rng(0)
    t = np.arange(ticks) * 1e-3
    theta = np.round(0.5 * np.sin(2 * math.pi * 0.16 * t) / COUNT_RAD) * COUNT_RAD
    torque = 3.0 * np.sin(2 * math.pi * 0.16 * t + 0.3) + 0.02 * rng.standard_normal(ticks)
    return theta.tolist(), torque.tolist()


def _summary(ns: np.ndarray) -> dict[str, float]:
    us = ns / 1000.0
    return {"p50": float(np.median(us)), "p99": float(np.percentile(us, 99)), "p999": float(np.percentile(us, 99.9)),
            "max": float(us.max()), "mean": float(us.mean())}


def step_cost(mode: AssistMode, ticks: int) -> dict[str, float]:
    """Estimator + law + limiter + commit per tick, µs (the bicycle law rolling at 3 m/s with its load
    known, so its observer runs and its blend is in)."""
    controller = AssistController(AssistConfig(mode=mode, estimate_load=False))
    limiter = TorqueLimiter(LimiterConfig())
    theta, torque = _inputs(ticks)
    samples = np.empty(ticks, dtype=np.int64)
    clock = time.perf_counter_ns
    controller.settle(theta[0], 0.0)
    for k in range(ticks):
        t0 = clock()
        out = controller.compute(theta[k], torque[k], theta[k], 0.5 * theta[k], 0.0, 3.0)
        applied = limiter.step(out.motor_torque_cmd_nm, 1e-3).applied_nm
        controller.commit(applied)
        samples[k] = clock() - t0
    return _summary(samples)


def tick_cost(mode: AssistMode, ticks: int) -> dict[str, float]:
    """The whole LoopCore.tick per tick, µs (sample objects built outside the timed span)."""
    core = LoopCore(AssistConfig(mode=mode), LimiterConfig())
    theta, torque = _inputs(ticks)
    samples_in = [SensorSample(t_s=k * 1e-3, theta_h_rad=theta[k], theta_m_rad=theta[k], rider_torque_nm=torque[k],
                               roll_rad=0.0, roll_rate_rad_s=0.0, age_s=0.0, health=Health.OK, detail="")
                  for k in range(ticks)]
    inputs = TickInputs(wall_t=0.0, dt_s=1e-3)
    samples = np.empty(ticks, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(ticks):
        t0 = clock()
        core.tick(samples_in[k], inputs)
        samples[k] = clock() - t0
    return _summary(samples)


def main() -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=50_000)
    args = ap.parse_args()
    ticks = 2_000 if args.smoke else args.ticks
    started = now_utc()
    print(f"# controller step — {machine()}", flush=True)
    figures: dict[str, Any] = {"step_us": {}, "tick_us": {}}
    gc.collect()
    for mode in AssistMode:
        figures["step_us"][mode.value] = step_cost(mode, ticks)
        figures["tick_us"][mode.value] = tick_cost(mode, ticks)
        s, t = figures["step_us"][mode.value], figures["tick_us"][mode.value]
        print(f"  {mode.value:24s} step p50 {s['p50']:5.1f} p99 {s['p99']:5.1f} max {s['max']:7.1f} µs | "
              f"LoopCore.tick p50 {t['p50']:5.1f} p99 {t['p99']:5.1f} µs", flush=True)
    n = 3 if args.smoke else 30
    t0 = time.perf_counter()
    for i in range(n):
        stability(AssistConfig(omega_c_hz=8.0 + 0.01 * i))
    figures["stability_guard_ms"] = 1e3 * (time.perf_counter() - t0) / n
    controller = AssistController(AssistConfig())
    t0 = time.perf_counter()
    prepared = [controller.prepare(AssistConfig(omega_c_hz=8.0 + 0.01 * i)) for i in range(n)]
    figures["prepare_ms"] = 1e3 * (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for p in prepared:
        controller.reconfigure(p)
    figures["reconfigure_us"] = 1e6 * (time.perf_counter() - t0) / n
    worst_mode = max(figures["step_us"], key=lambda m: figures["step_us"][m]["p99"])
    bars = [Bar(f"control step p99, worst mode ({worst_mode})", figures["step_us"][worst_mode]["p99"], 50.0, "<=", "µs")]
    bars += [Bar(f"control step p99, {m}", figures["step_us"][m]["p99"], 50.0, "<=", "µs") for m in figures["step_us"]]
    notes = [f"guard {figures['stability_guard_ms']:.1f} ms and prepare {figures['prepare_ms']:.1f} ms run in the request "
             f"thread; reconfigure {figures['reconfigure_us']:.0f} µs runs at the tick boundary"]
    finish("controller_tick", args, {"ticks": ticks}, figures, bars, notes, started)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
