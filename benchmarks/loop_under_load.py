"""Loop timing of the live server under load: the 1 kHz loop while REST traffic and view clients run.

    python benchmarks/loop_under_load.py [--seconds 60] [--rate 50] [--view-clients 2]
                                         [--variants default,no_gc_freeze,spin0,spin500,rt50]

Per variant: `powersteer serve` (simulated bike, paced at 1 kHz) in its own process on loopback
ports, as deployed. This process connects `--view-clients` websocket clients to the live view
(each announces its camera, as a browser does — viser counts a client, and the view builds its
per-client controls, only then — and then only reads), lets the
server settle, starts the loop's timing statistics afresh (POST /api/status/timing/reset),
then sends `--rate` requests/s on an open-loop schedule — in every 5: GET /api/state,
GET /api/status, GET /api/state, GET /api/status, PATCH /api/config (a new ω_c within 6…10 Hz each time,
which runs the stability guard and the discretisation in the request thread) — for `--seconds`.
At the end GET /api/status gives the loop's own figures:

* lateness: start of the tick − its deadline (p50/p99/p99.9/max, ~1 % histogram bins);
* period p99: between successive tick starts;
* overruns: ticks that ended after the next deadline (so at least one cycle was skipped);
  missed cycles: the cycles skipped; late ticks: ticks starting > 1 period late;
* drift: ticks done + missed cycles against elapsed time × 1 kHz (the deadline grid is absolute,
  so this should be 0), and ticks done against elapsed × rate (what the bike felt);
* the collector's pauses per generation (server/gcstats.py).

Before the variants, a machine probe: a bare sleep-then-spin 1 kHz loop in a separate process
with nothing else running, so that what the machine does (timer slack, hypervisor, other
tenants) can be told from what the program does (GIL, collector, request work).

Variants (each a fresh server): default (gc freeze on, 200 µs spin, 200 µs GIL switch interval,
normal scheduling), no_gc_freeze, spin0 (sleep only), spin500, rt50 (SCHED_FIFO 50 for the loop
thread, where permitted), switch50 / switch1000 (sys.setswitchinterval 50 µs / 1 ms), and
isolated_loop: the default server under the same load, and beside it the same LoopRunner on its
own simulated bike in a separate process with no HTTP and no view — what the loop gets on this
machine under this load when nothing else wants its interpreter lock; isolated_loop_rt50 the same
with SCHED_FIFO 50 for that loop thread.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import REPO, Bar, finish, now_utc, parser  # noqa: E402
from tests.web.conftest import free_port, viser_camera_message  # noqa: E402

VARIANTS: dict[str, list[str]] = {
    "default": [],
    "no_gc_freeze": ["--no-gc-freeze"],
    "spin0": ["--loop-spin-us", "0"],
    "spin500": ["--loop-spin-us", "500"],
    "rt50": ["--rt-priority", "50"],
    "switch50": ["--gil-switch-us", "50"],
    "switch1000": ["--gil-switch-us", "1000"],
    "isolated_loop": [],
    "isolated_loop_rt50": [],
}
RATE_HZ = 1000.0


def process_cpu_s(pid: int) -> float:
    """User + system CPU time of a process (all its threads), s, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def machine_probe(seconds: float, spin_s: float = 200e-6) -> dict[str, Any]:
    """Lateness of a bare sleep-then-spin 1 kHz loop in a fresh interpreter (no other threads)."""
    code = f"""
import time, json
import numpy as np
period, spin, n = 1e-3, {spin_s!r}, int({seconds!r} * 1000)
late = np.empty(n)
perf = time.perf_counter
deadline = perf() + period
for i in range(n):
    remaining = deadline - perf()
    if remaining > spin:
        time.sleep(remaining - spin)
    while perf() < deadline:
        pass
    late[i] = perf() - deadline
    deadline += period
print(json.dumps({{"p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)),
                  "p999": float(np.percentile(late, 99.9)), "max": float(late.max()),
                  "over_100us": int((late > 100e-6).sum()), "over_period": int((late > period).sum()), "ticks": n}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=seconds + 60)
    import json

    return json.loads(out.stdout)


ISOLATED_LOOP_CODE = """
import json, sys, time
from hwio.registry import open_backend
from server.lifespan import build_runner
from server.settings import Settings
seconds, settle = float(sys.argv[1]), float(sys.argv[3])
settings = Settings(viser_port=None, **json.loads(sys.argv[2]))
backend = open_backend("sim", mass_kg=10.0)
runner = build_runner(settings, backend)
runner.start()
time.sleep(settle)
runner.reset_timing()
time.sleep(seconds)
status = runner.status_snapshot()
runner.stop()
print(json.dumps({"timing": status["timing"], "gc": status["gc"]}))
"""


def isolated_loop(seconds: float, settings: dict[str, Any], settle_s: float) -> subprocess.Popen[str]:
    """The same LoopRunner + simulated bike in its own process (no HTTP, no view: no one else wants its GIL)."""
    import json

    return subprocess.Popen([sys.executable, "-c", ISOLATED_LOOP_CODE, str(seconds), json.dumps(settings), str(settle_s)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class Server:
    """`powersteer serve` on loopback ports in a child process."""

    def __init__(self, extra_args: list[str], data_dir: Path) -> None:
        self.port, self.view_port = free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(self.port), "--viser-port", str(self.view_port),
               "--data-dir", str(data_dir), "--log-level", "warning", *extra_args]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.proc.stderr.read() if self.proc.stderr else ''}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    with socket.create_connection(("127.0.0.1", self.view_port), timeout=1.0):
                        return
            except (httpx.HTTPError, OSError):
                pass
            time.sleep(0.2)
        raise RuntimeError("server did not become ready")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


async def _view_client(url: str, stop: asyncio.Event, counts: list[int]) -> None:
    import viser
    import websockets

    async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, compression=None) as ws:  # type: ignore[list-item]
        await ws.send(viser_camera_message())  # as a browser does: only then viser counts the client (and builds its controls)
        while not stop.is_set():
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except asyncio.TimeoutError:
                continue
            counts[0] += len(raw)
            counts[1] += 1


async def _load(server: Server, seconds: float, rate: float, view_clients: int, settle_s: float) -> dict[str, Any]:
    stop = asyncio.Event()
    view_counts = [[0, 0] for _ in range(view_clients)]
    viewers = [asyncio.create_task(_view_client(f"ws://127.0.0.1:{server.view_port}", stop, view_counts[i]))
               for i in range(view_clients)]
    latencies: dict[str, list[float]] = {"state": [], "status": [], "patch": []}
    errors: dict[str, int] = {}
    async with httpx.AsyncClient(base_url=server.url, timeout=5.0) as http:
        await asyncio.sleep(settle_s)  # view clients receive the initial scene; the loop settles
        reset = await http.post("/api/status/timing/reset")
        reset.raise_for_status()
        sim_t0 = (await http.get("/api/state")).json()["t_s"]
        cpu0 = (process_cpu_s(server.proc.pid), time.process_time())
        wall_t0 = time.perf_counter()
        for c in view_counts:
            c[0] = c[1] = 0
        in_flight: set[asyncio.Task[None]] = set()

        async def one(kind: str, k: int) -> None:
            a = time.perf_counter()
            try:
                if kind == "patch":
                    # a new ω_c every time (6.00…9.99 Hz), so every PATCH runs the full guard and discretisation
                    r = await http.patch("/api/config", json={"omega_c_hz": round(6.0 + 0.01 * (k % 400), 2)})
                else:
                    r = await http.get(f"/api/{kind}")
                if r.status_code != 200:
                    errors[f"{kind} {r.status_code}"] = errors.get(f"{kind} {r.status_code}", 0) + 1
            except httpx.HTTPError as exc:
                errors[f"{kind} {type(exc).__name__}"] = errors.get(f"{kind} {type(exc).__name__}", 0) + 1
                return
            latencies[kind].append(time.perf_counter() - a)

        cycle = ("state", "status", "state", "status", "patch")
        n_requests = int(seconds * rate) if rate > 0 else 0
        for k in range(n_requests):
            due = wall_t0 + k / rate  # open loop: a slow answer does not slow the offered load
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            task = asyncio.create_task(one(cycle[k % len(cycle)], k // len(cycle)))
            in_flight.add(task)
            task.add_done_callback(in_flight.discard)
        remaining = wall_t0 + seconds - time.perf_counter()
        if remaining > 0:
            await asyncio.sleep(remaining)
        status = (await http.get("/api/status")).json()
        wall = time.perf_counter() - wall_t0
        cpu1 = (process_cpu_s(server.proc.pid), time.process_time())
        sim_t1 = (await http.get("/api/state")).json()["t_s"]
        if in_flight:
            await asyncio.wait(in_flight, timeout=5.0)
    stop.set()
    await asyncio.gather(*viewers, return_exceptions=True)
    return {
        "status": status,
        "wall_s": wall,
        "sim_advance_s": sim_t1 - sim_t0,
        "requests": {k: len(v) for k, v in latencies.items()},
        "request_errors": errors,
        "request_latency_ms_p50": {k: 1e3 * float(np.median(v)) for k, v in latencies.items() if v},
        "request_latency_ms_p99": {k: 1e3 * float(np.percentile(v, 99)) for k, v in latencies.items() if v},
        "view_bytes_per_s": [c[0] / wall for c in view_counts],
        # share of one core used over the measured span (the machine has os.cpu_count() cores)
        "server_cpu_cores": (cpu1[0] - cpu0[0]) / wall,
        "load_generator_cpu_cores": (cpu1[1] - cpu0[1]) / wall,
    }


def _timing_figures(timing: dict[str, Any]) -> dict[str, Any]:
    since = timing["since_start"]
    elapsed = timing["last_tick_s"] - timing["first_tick_s"]
    grid = elapsed * RATE_HZ + 1  # deadlines between the first and the last tick, both included
    ticks, missed = timing["ticks"], timing["overruns"]
    return {
        "ticks": ticks,
        "elapsed_s": elapsed,
        "lateness_us": {q: 1e6 * since["lateness_s"][q] for q in ("p50", "p99", "p999", "max")},
        "period_us": {q: 1e6 * since["period_s"][q] for q in ("p50", "p99", "p999", "max")},
        "compute_us": {q: 1e6 * since["compute_s"][q] for q in ("p50", "p99", "max")},
        "overrun_ticks": timing["overrun_ticks"],
        "overrun_fraction": timing["overrun_ticks"] / ticks if ticks else None,
        "missed_cycles": missed,
        "late_ticks": timing["late_ticks"],
        "grid_drift_fraction": (ticks + missed - grid) / grid if grid > 0 else None,
        "ticks_vs_elapsed_fraction": (ticks - grid) / grid if grid > 0 else None,
    }


def run_variant(name: str, seconds: float, rate: float, view_clients: int, settle_s: float) -> dict[str, Any]:
    isolated = None
    with tempfile.TemporaryDirectory() as tmp:
        server = Server(VARIANTS.get(name, []), Path(tmp))
        try:
            server.wait_ready()
            if name.startswith("isolated_loop"):
                # measured from 0.5 s after the load starts to 0.5 s before it ends
                extra = {"rt_priority": 50} if name.endswith("_rt50") else {}
                isolated = isolated_loop(seconds - 1.0, extra, settle_s + 0.5)
            raw = asyncio.run(_load(server, seconds, rate, view_clients, settle_s))
        finally:
            server.stop()
            if isolated is not None:
                out, err = isolated.communicate(timeout=seconds + 60)
    st = raw.pop("status")
    if isolated is not None:
        import json

        if isolated.returncode != 0:
            raise RuntimeError(f"isolated loop failed: {err[-2000:]}")
        raw["isolated_loop"] = {**_timing_figures(json.loads(out)["timing"]), "gc": json.loads(out)["gc"]}
    timing = st["timing"]
    safety = st["safety"]
    return {
        "variant": name,
        "args": VARIANTS.get(name, []),
        "rt_priority_in_force": st.get("rt_priority") is not None
        and not any(e["kind"] == "rt_priority_unavailable" for e in st["events"]),
        **_timing_figures(timing),
        "sim_vs_wall_fraction": raw["sim_advance_s"] / raw["wall_s"] - 1.0,
        "gc": st.get("gc"),
        "safe_state": safety["safe_state"],
        "safe_cause": safety["cause"],
        **raw,
    }


def main() -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="measured span per variant, s")
    ap.add_argument("--rate", type=float, default=50.0, help="requests per second (0 = no REST load)")
    ap.add_argument("--view-clients", type=int, default=2)
    ap.add_argument("--variants", default="default", help=f"comma-separated, of {','.join(VARIANTS)} (or 'all')")
    ap.add_argument("--probe-seconds", type=float, default=10.0, help="machine probe length, s (0 = skip)")
    args = ap.parse_args()
    if args.smoke:
        args.seconds, args.probe_seconds = 2.0, 1.0
    names = list(VARIANTS) if args.variants == "all" else [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    started = now_utc()
    figures: dict[str, Any] = {}
    if args.probe_seconds > 0:
        figures["machine_probe_lateness_us"] = {k: (1e6 * v if k in ("p50", "p99", "p999", "max") else v)
                                                for k, v in machine_probe(args.probe_seconds).items()}
    settle = 1.0 if args.smoke else 3.0
    for name in names:
        figures[name] = run_variant(name, args.seconds, args.rate, args.view_clients, settle)
        v = figures[name]
        print(f"{name:13s} late p50 {v['lateness_us']['p50']:7.1f} p99 {v['lateness_us']['p99']:7.1f} "
              f"p99.9 {v['lateness_us']['p999']:8.1f} max {v['lateness_us']['max']:8.1f} µs | period p99 "
              f"{v['period_us']['p99']:7.1f} µs | overruns {v['overrun_ticks']} ({100 * (v['overrun_fraction'] or 0):.3f} %), "
              f"missed {v['missed_cycles']} | drift {100 * (v['grid_drift_fraction'] or 0):+.4f} % | "
              f"gc2 max {1e3 * v['gc']['generations'][2]['max_s']:.2f} ms", flush=True)
    first = figures[names[0]]
    bars = [
        Bar(f"lateness p99 ({names[0]})", first["lateness_us"]["p99"], 100.0, "<=", "µs"),
        Bar(f"overruns, fraction of ticks ({names[0]})", 100 * (first["overrun_fraction"] or 0.0), 0.1, "<=", "%"),
        Bar(f"|drift| ticks+missed vs elapsed×rate ({names[0]})", 100 * abs(first["grid_drift_fraction"] or 0.0), 0.1, "<=", "%"),
        Bar(f"|ticks done − elapsed×rate| ({names[0]})", 100 * abs(first["ticks_vs_elapsed_fraction"] or 0.0), 0.1, "<=", "%"),
    ]
    notes = [
        "lateness and period percentiles from the loop's log-spaced histogram (~1 % bins)",
        f"{args.rate:g} requests/s open-loop (2/5 GET state, 2/5 GET status, 1/5 PATCH ω_c), {args.view_clients} view clients",
    ]
    finish("loop_under_load", args,
           {"seconds": args.seconds, "rate": args.rate, "view_clients": args.view_clients, "variants": names,
            "probe_seconds": args.probe_seconds, "cpus": os.cpu_count()},
           figures, bars, notes, started)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
