"""The 1 kHz loop of `powersteer serve` as shipped, under load, beside what the machine gives a bare loop.

    python benchmarks/loop_under_load.py [--seconds 60] [--variants all] [--rate 50] [--view-clients 2]
                                         [--rate-high 150] [--high-seconds 60] [--estops 100]
                                         [--supervision 5] [--probe-seconds 10]

Everything runs against the real `python -m server.cli serve` (simulated bike, 1 kHz), each server
a fresh process in its own session on loopback ports; its loop runs in the loop process the server
starts. The load (benchmarks/serve_load.py): 2 websocket clients on the live view and 50 requests/s
open-loop (GET state, GET status, GET state, GET status, PATCH ω_c within ±10 % of the initial ω_c,
which the stability guard accepts). Parts, in this order:

1. Machine probes (benchmarks/pacing_probe.py): a bare sleep+spin 1 kHz loop (the loop's own
   ClockPacer, catching up to 4 periods as it does for the simulated bike, an empty tick) in a fresh process with normal scheduling, and the same under
   SCHED_FIFO 50 — before the variants and again at the end (the machine's tail changes by the hour).
   Beside them the HTTP floor (benchmarks/http_floor.py): a bare FastAPI POST over a raw socket,
   what any request costs here before powersteer code runs — the e-stop over REST's floor.
2. Variants, each a fresh server under the load for --seconds, measured from a timing reset
   (POST /api/status/timing/reset) after the view clients settled: default (what ships:
   SCHED_FIFO 50 where permitted, memory locked, collector frozen, 200 µs spin), no_rt (--no-rt),
   loop_cpu (--loop-cpu = this machine's last CPU), no_lock_memory, loop_gc_off (--loop-gc off),
   loop_gc_on (--loop-gc on). Figures from GET /api/status → timing (the loop's own LoopTiming,
   since the reset, ~1 % histogram bins) and the loop's live words in shared memory.
3. On one more default server: --rate-high requests/s for --high-seconds (simulated time / wall
   time), then --estops e-stops + resets under the 50 requests/s load from a separate process
   (benchmarks/estop_probe.py), first to the e-stop port (server/api/estop_port.py: the e-stop
   beside the loop, not through the server), then as many through the REST server, then, unloaded, --supervision × (SIGSTOP the server → the loop
   ramps its assist down, then latches; SIGKILL the loop process → /healthz 503, then its restart)
   (benchmarks/supervision.py).
   Beside it, --estops e-stops through LoopClient directly in this process (no HTTP, no load): the
   command channel's own share of the e-stop latency.
4. --supervision fresh servers (no view), each SIGKILLed → the loop's safe state and its exit.

Definitions (controller/timing.py, server/loop/pacing.py): lateness = tick start − its deadline;
a late tick starts more than one period (1 ms) after its deadline; an overrun is a tick that ended
after the next deadline (counted as missed cycles); the simulated bike's pacer then catches up,
the owed ticks run back to back (up to 4 periods behind, the gap policy's hold), and skips only
what a longer stall left, so simulated time / wall time falls below 1 only by those dropped periods. Clock: CLOCK_MONOTONIC throughout (the loop's perf_counter and monotonic, this
process's, the e-stop acknowledgement's applied_mono_s).

The bars (issue 11): with the default variant under the load, lateness p99 ≤ 100 µs and overruns
≤ 0.1 % of ticks when the bare probe's p99 (normal scheduling, before and after pooled) is ≤ 200 µs;
on a noisier day late ticks no more than 1.5× the probe's (as fractions of ticks) — the run states
which rule applied and why. At 150 requests/s |sim/wall − 1| ≤ 0.001. E-stop request (to the
e-stop port) → 0 N·m written: p99 ≤ 2 ms, and within 2 ticks (p99); through the REST server it is
reported beside. Server killed or hung → the loop in the
safe state (killed) or ramping its assist down (hung: SIGSTOP) within 100 ms; loop killed → /healthz
503 within 100 ms (the worst of the repeats).
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import supervision
from benchmarks.common import REPO, Bar, cpu_times, finish, now_utc, parser, steal_fraction
from benchmarks import http_floor
from benchmarks.pacing_probe import PERIOD_S, summarise
from controller.loop import SensorGapPolicy
from server.loop.pacing import catch_up_periods
from benchmarks.serve_load import LoadSpec, live_mark, offered_load, sim_over_wall
from server.process_sessions import ServerProcess
from server.process_sessions import become_subreaper

VARIANTS = ("default", "no_rt", "loop_cpu", "no_lock_memory", "loop_gc_off", "loop_gc_on")
QUIET_PROBE_P99_US = 200.0
"""The issue's line between a quiet and a noisy day: the bare probe's lateness p99, µs."""
PROBE_FIFO_PRIORITY = 50
"""The shipped loop's SCHED_FIFO priority (server/api/settings.py rt_priority)."""


def variant_args(name: str, loop_cpu: int) -> list[str]:
    """`serve` options of a variant (default = none: what ships)."""
    return {
        "default": [], "no_rt": ["--no-rt"], "loop_cpu": ["--loop-cpu", str(loop_cpu)],
        "no_lock_memory": ["--no-lock-memory"], "loop_gc_off": ["--loop-gc", "off"], "loop_gc_on": ["--loop-gc", "on"],
    }[name]


# --- probes ------------------------------------------------------------------------------------


def run_probe(seconds: float, fifo: int | None, raw: Path) -> dict[str, Any]:
    """benchmarks/pacing_probe.py in a fresh process; its figures (s), its raw lateness saved at `raw`."""
    # paced as the loop paces the simulated bike it is compared with (the served default gap policy)
    catch_up = catch_up_periods(SensorGapPolicy().hold_s, PERIOD_S)
    cmd = [sys.executable, "-m", "benchmarks.pacing_probe", "--seconds", str(seconds), "--catch-up", str(catch_up), "--raw", str(raw)]
    if fifo is not None:
        cmd += ["--fifo", str(fifo)]
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=seconds + 60, check=True)
    return dict(json.loads(out.stdout))


def _us(figures: dict[str, Any]) -> dict[str, Any]:
    return {k: (1e6 * v if k in ("p50", "p99", "p999", "max") and v is not None else v) for k, v in figures.items()}


def pooled_probe(raws: list[Path]) -> dict[str, Any]:
    """The figures of several probe runs taken together (late ticks and percentiles over all ticks)."""
    lateness, missed = [], []
    for path in raws:
        with np.load(path) as raw:
            lateness.append(raw["lateness"])
            missed.append(raw["missed"])
    return _us(summarise(np.concatenate(lateness), np.concatenate(missed)))


# --- one server under load ---------------------------------------------------------------------


def timing_figures(timing: dict[str, Any]) -> dict[str, Any]:
    """The loop's timing since the reset, in µs and fractions."""
    since = timing["since_start"]
    ticks, missed = timing["ticks"], timing["overruns"]
    first, last = timing["first_tick_s"], timing["last_tick_s"]
    grid = (last - first) / PERIOD_S + 1 if first is not None and last is not None else 0.0  # deadlines, both ends included
    us = lambda d, keys: {q: (None if d[q] is None else 1e6 * d[q]) for q in keys}  # noqa: E731
    return {
        "ticks": ticks,
        "elapsed_s": (last - first) if grid else None,
        "lateness_us": us(since["lateness_s"], ("p50", "p99", "p999", "max")),
        "period_us": us(since["period_s"], ("p50", "p99", "p999", "max")),
        "compute_us": us(since["compute_s"], ("p50", "p99", "p999", "max")),
        "overrun_ticks": timing["overrun_ticks"],
        "overrun_fraction": timing["overrun_ticks"] / ticks if ticks else None,
        "missed_cycles": missed,
        "late_ticks": timing["late_ticks"],
        "late_fraction": timing["late_ticks"] / ticks if ticks else None,
        "grid_drift_fraction": (ticks + missed - grid) / grid if grid > 0 else None,
    }


def _delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: v - before.get(k, 0) for k, v in after.items() if v - before.get(k, 0)}


def loaded_window(server: ServerProcess, spec: LoadSpec) -> dict[str, Any]:
    """The load on `server`, measured from a timing reset to the end: timing, sim/wall, safety, load figures."""
    shm = server.shm()
    faults_before_settle = dict(server.status()["fault_counts"])

    async def begin(http: Any) -> dict[str, Any]:
        status = (await http.post("/api/status/timing/reset")).json()
        return {"mark": live_mark(shm), "faults": dict(status["fault_counts"])}

    async def end(http: Any) -> dict[str, Any]:
        status = (await http.get("/api/status")).json()
        return {"mark": live_mark(shm), "status": status}

    cpu0 = cpu_times()
    raw = asyncio.run(offered_load(server, spec, begin, end))
    steal = steal_fraction(cpu0)
    began, ended = raw.pop("began"), raw.pop("ended")
    status = ended["status"]
    ratio = sim_over_wall(began["mark"], ended["mark"])
    return {
        **timing_figures(status["timing"]),
        "sim_over_wall": ratio,
        "ticks_vs_wall_fraction": (ended["mark"]["ticks"] - began["mark"]["ticks"]) * PERIOD_S
        / (ended["mark"]["mono_s"] - began["mark"]["mono_s"]) - 1.0,
        "loop": {k: status["loop"][k] for k in ("pid", "rt_priority", "cpu", "memory_locked", "scheduling_refused", "gc_mode")},
        "gc": status["gc"],
        "safe_state_entries": _delta(status["fault_counts"], began["faults"]),
        "safe_state_entries_while_view_clients_settled": _delta(began["faults"], faults_before_settle),
        "safe_state_at_end": status["safety"]["safe_state"],
        "safe_cause_at_end": status["safety"]["cause"],
        "sensor_gaps": status.get("sensor_gaps"),
        "cpu_steal_fraction": steal,
        **raw,
    }


def run_variant(name: str, args: list[str], spec: LoadSpec, tmp: Path) -> dict[str, Any]:
    work = tmp / name
    work.mkdir()
    server = ServerProcess(args, work)
    try:
        startup = server.assist()
        figures = loaded_window(server, spec)
    finally:
        server.stop()
    return {"variant": name, "args": args, "startup_safety": {k: startup.get(k) for k in ("safe_state", "cause", "detail")},
            **figures}


def _dist(values: list[float], scale: float = 1.0) -> dict[str, Any]:
    if not values:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.asarray(values) * scale
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "min": float(a.min())}


def _print_floor(when: str, floor: dict[str, Any]) -> None:
    print(f"http floor {when:6s} bare FastAPI POST, raw socket: p50 {floor['p50_ms']:.2f} p99 {floor['p99_ms']:.2f} "
          f"max {floor['max_ms']:.2f} ms (×{floor['count']}, benchmarks/http_floor.py)", flush=True)


def estops_under_load(server: ServerProcess, count: int, spec: LoadSpec, via_port: bool) -> dict[str, Any]:
    """`count` e-stops + resets from benchmarks/estop_probe.py while `spec`'s load runs, to the
    e-stop port (`via_port`) or through the REST server; ms and ticks."""
    probe: dict[str, Any] = {}
    port = ["--estop-url", server.status()["loop"]["estop_port"]["url"]] if via_port else []

    async def begin(http: Any) -> None:
        probe["proc"] = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.estop_probe", "--url", server.url, f"--token={server.token}", "--shm", server.shm().name,
             "--count", str(count), *port],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    async def end(http: Any) -> None:
        probe["done_under_load"] = probe["proc"].poll() is not None

    load = asyncio.run(offered_load(server, spec, begin, end, keep_going=lambda: probe["proc"].poll() is None))
    out, err = probe["proc"].communicate(timeout=120)
    if probe["proc"].returncode != 0:
        raise RuntimeError(f"estop probe failed: {err[-3000:]}")
    raw = json.loads(out)
    own_row = [seen for seen, ok in zip(raw["row_seen_s"], raw["row_is_applying_tick"]) if ok]
    causes: dict[str, int] = {}
    for cause in raw["cause"]:
        causes[str(cause)] = causes.get(str(cause), 0) + 1
    return {
        "count": len(raw["applied_s"]),
        "all_under_load": probe["done_under_load"],
        "request_to_applied_ms": _dist(raw["applied_s"], 1e3),
        "request_to_sent_ms": _dist(raw["sent_s"], 1e3),
        "sent_to_applied_ms": _dist([a - s for a, s in zip(raw["applied_s"], raw["sent_s"])], 1e3),
        "request_to_row_seen_ms": _dist(own_row, 1e3),
        "request_to_answer_ms": _dist(raw["answer_s"], 1e3),
        "ticks_request_to_applied": _dist(raw["ticks"]),
        "rows_not_the_applying_tick": len(raw["row_is_applying_tick"]) - len(own_row),
        "per_estop": {"applied_ms": [1e3 * v for v in raw["applied_s"]], "sent_ms": [1e3 * v for v in raw["sent_s"]],
                      "answer_ms": [1e3 * v for v in raw["answer_s"]],
                      "ticks": raw["ticks"]},
        "safe_cause_in_answer": causes,
        "failures": raw["failures"],
        "ring_poll_ms": 1e3 * raw["poll_s"],
        "load": {k: load[k] for k in ("requests", "request_errors", "requests_not_offered", "wall_s")},
    }


def estops_direct(count: int, seed: int = 11) -> dict[str, Any]:
    """The e-stop through LoopClient itself (the server's handle, here in this process), no HTTP, no load.

    The loop process as the server starts it (server.api.lifespan.build_loop with the default
    settings); what the command channel alone takes, beside the figures through REST.
    """
    import random
    import time

    from server.api.lifespan import build_loop
    from server.api.settings import Settings
    from server.loop import shm as shm_words

    rng = random.Random(seed)
    client = build_loop(Settings(viser_port=None))
    client.start()
    applied, answered, ticks = [], [], []
    try:
        for _ in range(count):
            client.reset("benchmark")
            time.sleep(rng.uniform(0.05, 0.15))
            ticks0 = int(client.shm.live[shm_words.W_TICKS])
            t0 = time.monotonic()
            result = client.estop("benchmark e-stop")
            answered.append(time.monotonic() - t0)
            applied.append(result["applied_mono_s"] - t0)
            ticks.append(result["applied_at_tick"] - ticks0)
    finally:
        client.stop()
    return {"count": count, "request_to_applied_ms": _dist(applied, 1e3), "request_to_answer_ms": _dist(answered, 1e3),
            "ticks_request_to_applied": _dist(ticks)}


def phases(spec: LoadSpec, high: LoadSpec, estops: int, repeats: int, tmp: Path) -> dict[str, Any]:
    """Part 3: one default server for the high rate, the e-stops and the unloaded supervision repeats."""
    work = tmp / "phases"
    work.mkdir()
    out: dict[str, Any] = {}
    server = ServerProcess([], work)
    try:
        server.assist()
        if high.seconds > 0:
            out["rate_high"] = {"rate": high.rate, **loaded_window(server, high)}
        if estops > 0:
            estop_spec = LoadSpec(spec.rate, spec.view_clients, seconds=1.0, settle_s=spec.settle_s)  # on until the probe is done
            out["estop"] = estops_under_load(server, estops, estop_spec, via_port=True)
            out["estop_rest"] = estops_under_load(server, estops, estop_spec, via_port=False)
        if repeats > 0:
            out["server_stopped"] = [supervision.server_stopped(server) for _ in range(repeats)]
            out["loop_killed"] = [supervision.loop_killed(server) for _ in range(repeats)]
    finally:
        server.stop()
    return out


def servers_killed(repeats: int, tmp: Path) -> list[dict[str, Any]]:
    """Part 4: fresh servers (no view), each SIGKILLed once."""
    results = []
    for i in range(repeats):
        work = tmp / f"killed{i}"
        work.mkdir()
        server = ServerProcess([], work, view=False)
        try:
            results.append(supervision.server_killed(server))
        finally:
            server.stop()
    return results


def _worst_ms(items: list[dict[str, Any]], key: str) -> float | None:
    values = [i[key] for i in items if i.get(key) is not None]
    return 1e3 * max(values) if values and len(values) == len(items) else None


# --- main ----------------------------------------------------------------------------------------


def _print_variant(name: str, v: dict[str, Any]) -> None:
    late = v["lateness_us"]
    print(f"{name:15s} late p50 {late['p50']:7.1f} p99 {late['p99']:7.1f} p99.9 {late['p999']:8.1f} max {late['max']:8.1f} µs | "
          f"late ticks {v['late_ticks']} ({100 * (v['late_fraction'] or 0):.3f} %) | overruns {v['overrun_ticks']} "
          f"({100 * (v['overrun_fraction'] or 0):.3f} %), missed {v['missed_cycles']} | sim/wall {v['sim_over_wall']:.5f} | "
          f"rt {v['loop']['rt_priority']} cpu {v['loop']['cpu']} locked {v['loop']['memory_locked']} gc {v['loop']['gc_mode']} | "
          f"server {v['server_cpu_cores']:.2f} + loop {v['loop_process_cpu_cores']:.2f} cores | steal {_pct(v['cpu_steal_fraction'])}", flush=True)


def _pct(fraction: float | None) -> str:
    return "n/a" if fraction is None else f"{100 * fraction:.1f} %"


def main() -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="measured span per variant, s")
    ap.add_argument("--variants", default="all", help=f"comma-separated, of {','.join(VARIANTS)} (or 'all')")
    ap.add_argument("--rate", type=float, default=50.0, help="requests/s of the benchmark load")
    ap.add_argument("--view-clients", type=int, default=2)
    ap.add_argument("--rate-high", type=float, default=150.0, help="requests/s of the sim/wall run")
    ap.add_argument("--high-seconds", type=float, default=60.0, help="span of the sim/wall run, s (0 = skip)")
    ap.add_argument("--estops", type=int, default=100, help="e-stops under load (0 = skip)")
    ap.add_argument("--supervision", type=int, default=5, help="repeats of each supervision measurement (0 = skip)")
    ap.add_argument("--probe-seconds", type=float, default=10.0, help="each machine probe, s")
    args = ap.parse_args()
    if args.smoke:
        args.seconds, args.high_seconds, args.probe_seconds = 2.0, 2.0, 1.0
        args.estops, args.supervision = 3, 1
        args.variants = "default" if args.variants == "all" else args.variants
    names = list(VARIANTS) if args.variants == "all" else [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    become_subreaper()  # a killed server's loop process comes to us to be reaped
    loop_cpu = max(os.sched_getaffinity(0))
    settle = 1.0 if args.smoke else 3.0
    spec = LoadSpec(args.rate, args.view_clients, args.seconds, settle)
    high = LoadSpec(args.rate_high, args.view_clients, args.high_seconds, settle)
    started = now_utc()
    figures: dict[str, Any] = {"variants": {}}
    with tempfile.TemporaryDirectory(prefix="loop_under_load_") as tmp_name:
        tmp = Path(tmp_name)
        raws: dict[str, list[Path]] = {"normal": [], "fifo": []}

        def probes(when: str) -> None:
            for kind, fifo in (("normal", None), ("fifo", PROBE_FIFO_PRIORITY)):
                raw = tmp / f"probe_{kind}_{when}.npz"
                figures.setdefault("probes", {})[f"{kind}_{when}"] = _us(run_probe(args.probe_seconds, fifo, raw))
                raws[kind].append(raw)
                p = figures["probes"][f"{kind}_{when}"]
                print(f"probe {kind:6s} {when:6s} late p50 {p['p50']:6.1f} p99 {p['p99']:7.1f} p99.9 {p['p999']:8.1f} "
                      f"max {p['max']:8.1f} µs | late ticks {p['late_ticks']} of {p['ticks']} (fifo granted: {p['fifo_granted']}) "
                      f"| steal {_pct(p.get('cpu_steal_fraction'))}",
                      flush=True)

        probes("before")
        figures["http_floor"] = {"before": http_floor.measure(20 if args.smoke else 200)}
        _print_floor("before", figures["http_floor"]["before"])
        for name in names:
            figures["variants"][name] = run_variant(name, variant_args(name, loop_cpu), spec, tmp)
            _print_variant(name, figures["variants"][name])
        figures.update(phases(spec, high, args.estops, args.supervision, tmp))
        if "rate_high" in figures:
            _print_variant(f"{args.rate_high:g} req/s", figures["rate_high"])
        if args.estops > 0:
            figures["estop_channel"] = estops_direct(args.estops)
        for key, path in (("estop", "e-stop port"), ("estop_rest", "REST server")):
            if key not in figures:
                continue
            e = figures[key]
            print(f"e-stop via {path} ×{e['count']}: request → applied p50 {e['request_to_applied_ms']['p50']:.2f} p99 "
                  f"{e['request_to_applied_ms']['p99']:.2f} max {e['request_to_applied_ms']['max']:.2f} ms (request → sent p50 "
                  f"{e['request_to_sent_ms']['p50']:.2f} p99 {e['request_to_sent_ms']['p99']:.2f}, sent → applied p50 "
                  f"{e['sent_to_applied_ms']['p50']:.2f} p99 {e['sent_to_applied_ms']['p99']:.2f}); → row seen p99 "
                  f"{e['request_to_row_seen_ms']['p99']:.2f} ms; ticks p99 {e['ticks_request_to_applied']['p99']:.0f} "
                  f"max {e['ticks_request_to_applied']['max']:.0f}; without HTTP (LoopClient, idle) p99 "
                  f"{figures['estop_channel']['request_to_applied_ms']['p99']:.2f} ms", flush=True)
        if args.supervision > 0:
            figures["server_killed"] = servers_killed(args.supervision, tmp)
        probes("after")
        figures["http_floor"]["after"] = http_floor.measure(20 if args.smoke else 200)
        _print_floor("after", figures["http_floor"]["after"])
        figures["probe_pooled"] = {kind: pooled_probe(paths) for kind, paths in raws.items()}

    bars, rule = judge(figures, names, args)
    figures["rule"] = rule
    for key in ("server_stopped", "loop_killed", "server_killed"):
        if key in figures:
            print(f"{key}: {json.dumps(figures[key])}", flush=True)
    notes = [
        "lateness/period/compute percentiles: the loop's own LoopTiming histogram (~1 % bins) since the timing reset",
        f"load: {args.rate:g} requests/s open-loop (2/5 GET state, 2/5 GET status, 1/5 PATCH ω_c within ±10 % of the initial), "
        f"{args.view_clients} view clients",
        f"rule: {rule['applied']} — {rule['why']}",
        "probes: the loop's ClockPacer with an empty tick in a fresh process (benchmarks/pacing_probe.py); 'fifo' = SCHED_FIFO "
        f"{PROBE_FIFO_PRIORITY}, the shipped loop's priority; pooled = before and after together",
        "e-stop: request start (this machine's monotonic clock) → the answer's applied_mono_s (the loop's monotonic clock once "
        "0 N·m was written: at once when the e-stop came in the wait between ticks, else by the tick that took it); 'estop' "
        "through the e-stop port (server/api/estop_port.py), split at its received_mono_s (request → received: the port "
        "process's HTTP; received → applied: the wire and the loop); 'estop_rest' through the REST server, split at "
        "sent_mono_s; ticks from the loop's tick counter",
        "supervision runs unloaded (no requests, no view clients); killed servers run without the view",
    ]
    parameters = {"seconds": args.seconds, "variants": names, "rate": args.rate, "view_clients": args.view_clients,
                  "rate_high": args.rate_high, "high_seconds": args.high_seconds, "estops": args.estops,
                  "supervision_repeats": args.supervision, "probe_seconds": args.probe_seconds, "loop_cpu_variant": loop_cpu,
                  "cpus": os.cpu_count(), "affinity": sorted(os.sched_getaffinity(0))}
    finish("loop_under_load", args, parameters, figures, bars, notes, started)
    return 0


def judge(figures: dict[str, Any], names: list[str], args: Any) -> tuple[list[Bar], dict[str, Any]]:
    """The issue's bars, with the day's rule chosen by the pooled bare probe (normal scheduling)."""
    probe = figures["probe_pooled"]["normal"]
    quiet = probe["p99"] <= QUIET_PROBE_P99_US
    rule = {
        "probe_p99_us": probe["p99"],
        "probe_late_fraction": probe["late_fraction"],
        "quiet_day": quiet,
        "applied": "lateness p99 ≤ 100 µs and overruns ≤ 0.1 %" if quiet else "late ticks ≤ 1.5 × the probe's",
        "why": (f"the bare probe's pooled lateness p99 {probe['p99']:.0f} µs is {'≤' if quiet else '>'} "
                f"{QUIET_PROBE_P99_US:.0f} µs (normal scheduling, {probe['ticks']} ticks before and after the server runs)"),
    }
    bars: list[Bar] = []
    if "default" in figures["variants"]:
        v = figures["variants"]["default"]
        if quiet:
            bars += [Bar("lateness p99 (default, under load)", v["lateness_us"]["p99"], 100.0, "<=", "µs"),
                     Bar("overruns, fraction of ticks (default, under load)", 100 * (v["overrun_fraction"] or 0.0), 0.1, "<=", "%")]
        else:
            limit = 1.5 * 100 * probe["late_fraction"]
            bars.append(Bar("late ticks (default, under load) vs 1.5 × the probe's", 100 * (v["late_fraction"] or 0.0), limit, "<=", "%"))
    if "rate_high" in figures and figures["rate_high"]["sim_over_wall"] is not None:
        bars.append(Bar(f"|sim/wall − 1| at {args.rate_high:g} requests/s", abs(figures["rate_high"]["sim_over_wall"] - 1.0), 0.001, "<="))
    if "estop" in figures:
        e = figures["estop"]
        bars.append(Bar("e-stop (e-stop port) request → 0 N·m written, p99", e["request_to_applied_ms"]["p99"], 2.0, "<=", "ms"))
        bars.append(Bar("e-stop (e-stop port) request → first safe tick, ticks p99", e["ticks_request_to_applied"]["p99"], 2.0, "<=", "ticks"))
    for key, field, label in (("server_killed", "safe_entry_s", "server SIGKILL → loop safe state, worst"),
                              ("server_stopped", "ramp_start_seen_s", "server SIGSTOP → loop ramps the assist down, worst"),
                              ("loop_killed", "healthz_503_s", "loop SIGKILL → /healthz 503, worst")):
        if key in figures:
            bars.append(Bar(label, _worst_ms(figures[key], field), 100.0, "<=", "ms"))
    return bars, rule


if __name__ == "__main__":
    raise SystemExit(main())
