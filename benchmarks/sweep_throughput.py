"""Sweep throughput (issue 12): 12-point sweeps of 12 s condition-3 runs over REST, aggregate × real time.

    python benchmarks/sweep_throughput.py [--smoke] [--out FILE] [--duration-s 12]

Starts `powersteer serve` (server.process_sessions.ServerProcess, view off, the default worker pool)
and, over REST (POST /api/sweeps, then GET its Location every 0.05 s until the status is final):

  (a) cold   the first sweep after start: mass_kg × seed (6 × 2), one controller configuration →
             one guard verdict; the workers' first runs (numba cache load) included
  (b) warm   the same grid with other seeds: the same configuration, its verdict cached
  (c) config 12 distinct controller configurations, omega_c_hz × proportional_gain (6 × 2): every one
             is a distinct AssistConfig → a fresh guard analysis in the workers (K_p is not used by the
             DOB law, but it is part of the configuration the guard is keyed on); refused points do not run

Per sweep: wall s (POST → final, client side), the server's elapsed_s, simulated s that ran (the rows'
`simulated_s`: the condition's hold + its duration), aggregate ratio = simulated / wall, points ran / refused.
Bar (issue 12): (b) ≥ 200× real time in aggregate; (a) and (c) are reported beside it.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import Bar, finish, now_utc, parser
from benchmarks.serve_load import process_cpu_s
from server.process_sessions import ServerProcess
from server.experiments.runs import FINAL
from server.process_sessions import become_subreaper


def run_sweep(server: ServerProcess, duration_s: float, grid: dict[str, list[Any]], timeout_s: float = 600.0) -> dict[str, Any]:
    """One sweep over REST; its figures."""
    body = {"base": {"condition": "3", "duration_s": duration_s}, "grid": grid, "force": False}
    t0 = time.perf_counter()
    response = server.http.post("/api/sweeps", json=body)
    if response.status_code != 202:
        raise RuntimeError(f"POST /api/sweeps: {response.status_code} {response.text[:2000]}")
    location = response.headers["Location"]
    while True:
        status = server.http.get(location).json()
        if status["status"] in FINAL:
            break
        if time.perf_counter() - t0 > timeout_s:
            raise RuntimeError(f"sweep {location} not final after {timeout_s} s: {status['status']}")
        time.sleep(0.05)
    wall = time.perf_counter() - t0
    rows = status["rows"]
    simulated = sum(r.get("simulated_s", 0.0) or 0.0 for r in rows if r.get("ran"))
    return {
        "id": status["id"], "status": status["status"], "error": status.get("error"), "grid": grid,
        "points": status["points"], "ran": sum(bool(r.get("ran")) for r in rows),
        "refused": sum(not r.get("stable", True) and not r.get("ran") for r in rows),
        "wall_s": wall, "server_elapsed_s": status.get("elapsed_s"), "simulated_s": simulated,
        "x_realtime_aggregate": simulated / wall if wall > 0 else None,
        "safe_state_entered": sum(bool(r.get("safe_state_entered")) for r in rows),
    }


def main() -> None:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=None, help="each point's condition-3 length, s (default 12; --smoke 1)")
    args = ap.parse_args()
    duration = args.duration_s or (1.0 if args.smoke else 12.0)
    masses = [0, 2, 4, 6, 8, 10] if not args.smoke else [0, 10]
    omegas = [1.0, 1.5, 2.0, 2.5, 3.0, 3.5] if not args.smoke else [2.0, 2.5]
    cases = [
        ("a_cold_one_config", {"mass_kg": masses, "seed": [0, 1]}),
        ("b_warm_same_config", {"mass_kg": masses, "seed": [2, 3]}),
        ("c_distinct_configs", {"omega_c_hz": omegas, "proportional_gain": [1.0, 2.0]}),
    ]
    started = now_utc()
    become_subreaper()
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="sweep-bench-") as work:
        t_start = time.perf_counter()
        server = ServerProcess([], Path(work), view=False)
        figures["server_ready_s"] = time.perf_counter() - t_start
        try:
            figures["loop_pid"], figures["server_pid"] = server.loop_pid(), server.pid
            for name, grid in cases:
                cpu0 = process_cpu_s(server.pid)
                figures[name] = run_sweep(server, duration, grid)
                figures[name]["server_main_cpu_s"] = process_cpu_s(server.pid) - cpu0
                f = figures[name]
                print(f"{name:20s} {f['status']}: wall {f['wall_s']:.2f} s, simulated {f['simulated_s']:.1f} s, "
                      f"{f['x_realtime_aggregate']:.0f}× aggregate, ran {f['ran']}/{f['points']}, refused {f['refused']}", flush=True)
        finally:
            server.stop()
    b = figures["b_warm_same_config"]
    bars = [Bar("(b) warm 12-point sweep of 12 s condition-3 runs, aggregate × real time", b["x_realtime_aggregate"], 200.0, ">=", "×")]
    notes = [f"(a) cold {figures['a_cold_one_config']['x_realtime_aggregate']:.0f}×, "
             f"(c) distinct configs {figures['c_distinct_configs']['x_realtime_aggregate']:.0f}× "
             f"({figures['c_distinct_configs']['ran']} ran, {figures['c_distinct_configs']['refused']} refused)",
             "wall = POST → final status seen by a 0.05 s poll (client side); simulated = Σ rows' simulated_s of points that ran"]
    finish("sweep_throughput", args, {"duration_s": duration, "cases": dict(cases)}, figures, bars, notes, started)


if __name__ == "__main__":
    main()
