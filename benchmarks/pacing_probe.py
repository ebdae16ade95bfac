"""The machine's own timer tail: a bare 1 kHz sleep+spin loop in a fresh process, nothing else in it.

    python -m benchmarks.pacing_probe --seconds 10 [--fifo 50] [--catch-up 4] [--raw FILE.npz]

It waits with the loop process's own pacer (`server.loop.pacing.ClockPacer`: absolute deadlines,
sleep until `spin` before, then spin; a tick that ends after the next deadline skips the missed
cycles, or with `--catch-up N` runs the owed ticks back to back up to N periods behind, as the
loop paces a simulated bike) and does nothing in its tick, so what it measures is what the kernel, the hypervisor and
the other tenants give a process that wants the CPU every millisecond — the floor under the
loop's own figures. `--fifo N` asks for SCHED_FIFO N first (what the shipped loop runs with,
where permitted). The collector is off (nothing here allocates a tracked object).

Prints one JSON object: lateness percentiles (s), late ticks (started more than one period
after their deadline: `controller.timing.LoopTiming`'s definition), overruns (ticks that ended
after the next deadline) and the deadlines they missed, and whether SCHED_FIFO was granted.
`--raw` also saves every tick's lateness (s) and missed deadlines (npz) for pooling several probes.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import cpu_times, steal_fraction
from server.loop.pacing import ClockPacer

PERIOD_S = 1e-3


def probe(seconds: float, spin_s: float, catch_up: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(lateness per tick, s; deadlines missed, first counted at each tick) of an empty 1 kHz tick."""
    n = int(round(seconds / PERIOD_S))
    lateness = np.empty(n)
    missed = np.zeros(n, dtype=np.int64)
    pacer = ClockPacer(PERIOD_S, spin_s, catch_up)
    perf = time.perf_counter
    for i in range(n):
        pacer.wait()
        start = perf()
        late, missed_now, _ = pacer.account(start, perf(), 0.0, 1)
        lateness[i] = late
        missed[i] = missed_now
    return lateness, missed


def summarise(lateness: np.ndarray, missed: np.ndarray) -> dict[str, Any]:
    """The probe's figures (s and counts) from its per-tick arrays."""
    p50, p99, p999 = np.percentile(lateness, [50.0, 99.0, 99.9])
    ticks = int(lateness.size)
    late = int((lateness > PERIOD_S).sum())
    return {
        "ticks": ticks, "p50": float(p50), "p99": float(p99), "p999": float(p999), "max": float(lateness.max()),
        "late_ticks": late, "late_fraction": late / ticks if ticks else None,
        "over_100us": int((lateness > 100e-6).sum()),
        "overrun_ticks": int((missed > 0).sum()), "missed_cycles": int(missed.sum()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fifo", type=int, default=None, help="SCHED_FIFO priority (where permitted)")
    ap.add_argument("--spin-us", type=float, default=200.0, help="busy-wait before each deadline, µs (the shipped 200)")
    ap.add_argument("--catch-up", type=int, default=0, help="periods the pacer may run behind, catching up (the loop's for a simulated bike: 4)")
    ap.add_argument("--raw", type=Path, default=None, help="save every tick's lateness (s) and missed deadlines here, .npz")
    args = ap.parse_args(argv)
    granted = None
    refused = None
    if args.fifo is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
            granted = args.fifo
        except OSError as exc:
            refused = f"SCHED_FIFO {args.fifo}: {exc}"
    gc.disable()
    cpu0 = cpu_times()
    lateness, missed = probe(args.seconds, args.spin_us * 1e-6, args.catch_up)
    steal = steal_fraction(cpu0)
    if args.raw is not None:
        np.savez(args.raw, lateness=lateness, missed=missed)
    print(json.dumps({**summarise(lateness, missed), "fifo_asked": args.fifo, "fifo_granted": granted, "refused": refused,
                      "spin_us": args.spin_us, "catch_up": args.catch_up, "cpu_steal_fraction": steal}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
