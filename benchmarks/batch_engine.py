"""How fast the compiled batch engine (hwio.batch) runs, and what compiling it costs.

    python benchmarks/batch_engine.py [--duration-s 50] [--repeat 5] [--out FILE] [--no-compile-probe]

Measured, on one core (the run is single-threaded), each the median of --repeat runs after one
untimed warm-up, wall-clock and CPU (process) time:

* **condition 3**: `controller.conditions.named_condition("3")` on the server's default controller
  and limiter (`server.loop.changes.build_config`, as benchmarks/batch_sim.py sets it up): 10 kg,
  the DOB at the default ω_c, the calibrated alternating-30° rider, a fresh standstill SimBike (Karnopp
  friction, tyre scrub, 10 substeps), every tick's telemetry row kept (duration·1000 + 1 rows);
* **rolling slalom**: the rolling bike (`speed_m_s` 1.5, the slalom condition's speed) with the
  slalom rider on the default course (8 cones 5 m apart), the torque-sensor proportional law K_p = 1
  (the paper's slalom assist), the same duration;
* for comparison the same two runs tick by tick through LoopCore.tick in Python (`compiled=False`,
  the live loop's path; one run each);
* **compile time**: `import hwio.batch` in a fresh interpreter with an empty numba cache
  (NUMBA_CACHE_DIR = a new temporary directory: every kernel compiles, as on a fresh clone), then
  again with that cache filled (what every later process pays), and whether numba's cache=True
  wrote its files where a checkout keeps them (`__pycache__` beside the sources).

Setting up a run (a SimBike, the controller's discretisation with scipy, for the slalom the
rider's Riccati design, cached per process) is part of each timed run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any
from collections.abc import Callable

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from controller.assist import AssistConfig  # noqa: E402
from controller.conditions import named_condition  # noqa: E402
from controller.limiter import LimiterConfig  # noqa: E402
from hwio.batch import RunSpec, Segment, run  # noqa: E402
from hwio.sim import SimConfig, apply_knobs  # noqa: E402
from server.loop.changes import build_config  # noqa: E402


def condition3_spec(duration_s: float) -> RunSpec:
    condition = named_condition("3", duration_s=duration_s, omega_c_hz=AssistConfig().omega_c_hz)
    config, limits = build_config(AssistConfig(), LimiterConfig(), condition.config_changes())
    ticks = round(duration_s * 1000.0) + 1
    return RunSpec(sim=apply_knobs(SimConfig(), condition.sim_changes()), config=config, limits=limits,
                   segments=(Segment(ticks),))


def slalom_spec(duration_s: float) -> RunSpec:
    sim = apply_knobs(SimConfig(), {"mass_kg": 10.0, "speed_m_s": 1.5, "rider_profile": "slalom", "rider_params": {}})
    ticks = round(duration_s * 1000.0) + 1
    return RunSpec(sim=sim, config=AssistConfig(mode="proportional", proportional_gain=1.0), limits=LimiterConfig(),
                   segments=(Segment(ticks),))


def timed(fn: Callable[[], Any]) -> tuple[float, float, Any]:
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn()
    return time.perf_counter() - wall, time.process_time() - cpu, result


def measure(name: str, spec: RunSpec, duration_s: float, repeat: int) -> dict[str, Any]:
    run(spec)  # warm-up: per-process caches (the slalom rider's design), page faults
    walls, cpus = [], []
    for _ in range(repeat):
        wall, cpu, result = timed(lambda: run(spec))
        walls.append(wall)
        cpus.append(cpu)
    py_wall, py_cpu, reference = timed(lambda: run(spec, compiled=False))
    identical = bool((result.rows.shape == reference.rows.shape) and
                     __import__("numpy").array_equal(result.rows, reference.rows, equal_nan=True))
    wall, cpu = statistics.median(walls), statistics.median(cpus)
    return {
        "run": name, "simulated_s": duration_s, "rows": int(result.rows.shape[0]),
        "compiled_ticks": result.compiled_ticks, "events": [e.as_dict() for e in result.events],
        "wall_s": walls, "cpu_s": cpus, "x_realtime_wall": duration_s / wall, "x_realtime_cpu": duration_s / cpu,
        "us_per_tick_wall": wall / result.rows.shape[0] * 1e6,
        "python_wall_s": py_wall, "python_cpu_s": py_cpu, "python_x_realtime_cpu": duration_s / py_cpu,
        "rows_identical_to_python": identical,
    }


PROBE = ("import time; t, c = time.perf_counter(), time.process_time(); import hwio.batch; "
         "print(time.perf_counter() - t, time.process_time() - c)")


def _import_time(env: dict[str, str]) -> tuple[float, float]:
    """(wall s, CPU s) of `import hwio.batch` in a fresh interpreter."""
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=REPO, env=env, capture_output=True, text=True, check=True)
    wall, cpu = out.stdout.split()
    return float(wall), float(cpu)


def compile_probe() -> dict[str, Any]:
    """Import time of hwio.batch with an empty numba cache, then with the cache it wrote, then with the
    checkout's own cache (__pycache__)."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        cold = _import_time(env)
        files = sum(1 for _ in Path(cache).rglob("*.nbc"))
        warm = _import_time(env)
    default = _import_time({k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"})
    in_repo = sorted(str(p.relative_to(REPO)) for p in REPO.glob("*/__pycache__/*.nbi"))
    return {"import_wall_cpu_s_empty_cache": cold, "import_wall_cpu_s_filled_cache": warm, "cached_functions": files,
            "import_wall_cpu_s_repo_cache": default, "repo_cache_index_files": len(in_repo),
            "repo_cache_dirs": sorted({p.split("/")[0] for p in in_repo})}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration-s", type=float, default=50.0)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--out", type=Path, default=REPO / "artifacts" / "benchmarks" / "batch_engine.json")
    parser.add_argument("--no-compile-probe", action="store_true")
    args = parser.parse_args()
    import numba

    figures: dict[str, Any] = {"numba": numba.__version__, "load_average": os.getloadavg()}
    if not args.no_compile_probe:
        figures["compile"] = compile_probe()
    figures["runs"] = [measure("condition 3", condition3_spec(args.duration_s), args.duration_s, args.repeat),
                       measure("rolling slalom", slalom_spec(args.duration_s), args.duration_s, args.repeat)]
    figures["load_average_after"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=2))
    for r in figures["runs"]:
        print(f"{r['run']:15s} {r['simulated_s']:.0f} s: {r['x_realtime_cpu']:.0f}× real time (CPU), "
              f"{r['x_realtime_wall']:.0f}× (wall), {r['us_per_tick_wall']:.2f} µs/tick; Python tick by tick "
              f"{r['python_x_realtime_cpu']:.0f}×; rows identical: {r['rows_identical_to_python']}")
    if "compile" in figures:
        c = figures["compile"]
        (cold_wall, cold_cpu), (warm_wall, warm_cpu) = c["import_wall_cpu_s_empty_cache"], c["import_wall_cpu_s_filled_cache"]
        print(f"import hwio.batch: {cold_wall:.1f} s wall / {cold_cpu:.1f} s CPU compiling ({c['cached_functions']} "
              f"functions), {warm_wall:.2f} s / {warm_cpu:.2f} s from that cache; the checkout's cache: "
              f"{c['repo_cache_index_files']} index files in {c['repo_cache_dirs']}")
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
