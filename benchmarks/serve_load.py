"""What the server benchmarks share: the benchmark load and a read-only view of the loop's shared
memory; `powersteer serve` in a process of its own is server.process_sessions.ServerProcess (the
fault campaign's too).

    offered_load    the benchmark load (issue 11): `view_clients` websocket clients on the live
                    view (each announces a camera, as a browser does, and then only reads) and
                    `rate` requests/s on an open-loop schedule — in every 5: GET /api/state,
                    GET /api/status, GET /api/state, GET /api/status, PATCH /api/config with a new
                    ω_c each time (400 values within −10…+10 % of the server's initial ω_c, which the
                    guard accepts: every PATCH runs the stability guard, the discretisation and
                    the change at a tick boundary)
    live_mark       the loop's tick count, its monotonic time and the backend (sim) time of its
                    last sample, read from the shared memory's live words in one consistent read

Its processes are started and ended with server/process_sessions.py (shared with the tests and the
fault campaign).

Every clock here is CLOCK_MONOTONIC (time.monotonic() and time.perf_counter() on Linux), the same
clock the loop process stamps its ticks, timing and acknowledgements with.
"""

from __future__ import annotations

import asyncio
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Awaitable, Callable

import httpx
import numpy as np

from server.loop import shm as shm_words
from server.loop.shm import LoopShm
from server.process_sessions import ServerProcess

"""The loop's nominal period at the shipped 1 kHz, s."""


def process_cpu_s(pid: int) -> float:
    """User + system CPU time of a process (all its threads), s, from /proc (NaN once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def process_memory_kib(pid: int) -> dict[str, int]:
    """VmRSS and VmLck (locked memory) of a process, KiB, from /proc ({} once it is gone)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except (FileNotFoundError, ProcessLookupError):
        return {}
    return {key: int(line.split()[1]) for line in lines for key in ("VmRSS", "VmLck") if line.startswith(key + ":")}


def live_mark(shm: LoopShm) -> dict[str, float]:
    """{ticks, mono_s, sample_t_s}: the loop's last finished tick, read without a torn pair."""
    live = shm.live
    for _ in range(1000):
        ticks = live[shm_words.W_TICKS]
        mono, sample_t = live[shm_words.W_LAST_TICK_MONO], live[shm_words.W_LAST_SAMPLE_T]
        if live[shm_words.W_TICKS] == ticks:
            return {"ticks": float(ticks), "mono_s": float(mono), "sample_t_s": float(sample_t)}
    raise RuntimeError("the loop's live words kept changing during the read")


def sim_over_wall(first: dict[str, float], last: dict[str, float]) -> float | None:
    """Simulated time advanced / wall time elapsed between two live marks (None if no time passed)."""
    wall = last["mono_s"] - first["mono_s"]
    return (last["sample_t_s"] - first["sample_t_s"]) / wall if wall > 0 else None


# --- the load --------------------------------------------------------------------------------


async def _view_client(url: str, stop: asyncio.Event, counts: list[int]) -> None:
    import viser
    import websockets

    from web.view import viser_camera_message

    async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, compression=None) as ws:  # type: ignore[list-item]
        await ws.send(viser_camera_message())  # as a browser does: only then viser counts the client (and builds its controls)
        while not stop.is_set():
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except TimeoutError:
                continue
            counts[0] += len(raw)
            counts[1] += 1


@dataclass(frozen=True)
class LoadSpec:
    """The offered load: requests/s (0 = none), view clients, measured span and settle time, s."""

    rate: float = 50.0
    view_clients: int = 2
    seconds: float = 60.0
    settle_s: float = 3.0


Hook = Callable[[httpx.AsyncClient], Awaitable[Any]]
MAX_IN_FLIGHT = 32
"""Requests awaiting an answer at most; a due request beyond that is counted as not offered. An
unbounded open loop against a server that has fallen behind grew to ~90 connections, and httpx's
async pool then spun in its own bookkeeping and the run never ended (2026-12-21)."""


async def offered_load(server: ServerProcess, spec: LoadSpec, begin: Hook | None = None, end: Hook | None = None,
                       keep_going: Callable[[], bool] | None = None, max_extra_s: float = 600.0) -> dict[str, Any]:
    """Run the load against `server` (see the module docstring).

    The view clients connect, `spec.settle_s` passes, `begin(http)` runs (e.g. a timing reset),
    then the requests are offered for `spec.seconds` (and on while `keep_going()`, at most
    `max_extra_s` longer), then `end(http)` runs while the view clients are still connected.
    Returns the load's own figures and what the hooks returned.
    """
    stop = asyncio.Event()
    view_counts = [[0, 0] for _ in range(spec.view_clients)]
    viewers = [asyncio.create_task(_view_client(f"ws://127.0.0.1:{server.view_port}", stop, view_counts[i]))
               for i in range(spec.view_clients)] if server.view_port else []
    latencies: dict[str, list[float]] = {"state": [], "status": [], "patch": []}
    errors: dict[str, int] = {}
    loop_pid = server.loop_pid()
    async with httpx.AsyncClient(base_url=server.url, timeout=30.0, headers=server.headers) as http:
        omega0 = float((await http.get("/api/config")).json()["omega_c_hz"])
        await asyncio.sleep(spec.settle_s)  # view clients receive the initial scene
        began = await begin(http) if begin is not None else None
        cpu0 = (process_cpu_s(server.pid), process_cpu_s(loop_pid), time.process_time())
        wall_t0 = time.perf_counter()
        for c in view_counts:
            c[0] = c[1] = 0
        in_flight: set[asyncio.Task[None]] = set()
        not_offered = 0

        async def one(kind: str, k: int) -> None:
            a = time.perf_counter()
            try:
                if kind == "patch":
                    r = await http.patch("/api/config", json={"omega_c_hz": round(omega0 * (0.9 + 0.0005 * (k % 400)), 4)})
                else:
                    r = await http.get(f"/api/{kind}")
                if r.status_code != 200:
                    errors[f"{kind} {r.status_code}"] = errors.get(f"{kind} {r.status_code}", 0) + 1
            except httpx.HTTPError as exc:
                errors[f"{kind} {type(exc).__name__}"] = errors.get(f"{kind} {type(exc).__name__}", 0) + 1
                return
            latencies[kind].append(time.perf_counter() - a)

        cycle = ("state", "status", "state", "status", "patch")
        step = 1.0 / spec.rate if spec.rate > 0 else 0.05
        k = 0

        def more(due: float) -> bool:
            if due < wall_t0 + spec.seconds:
                return True
            return keep_going is not None and keep_going() and due < wall_t0 + spec.seconds + max_extra_s

        while more(wall_t0 + k * step):
            delay = wall_t0 + k * step - time.perf_counter()  # open loop: a slow answer does not slow the offered load
            if delay > 0:
                await asyncio.sleep(delay)
            if spec.rate > 0 and len(in_flight) >= MAX_IN_FLIGHT:
                not_offered += 1  # the server is this far behind: counted, not piled onto httpx's pool
            elif spec.rate > 0:
                task = asyncio.create_task(one(cycle[k % len(cycle)], k // len(cycle)))
                in_flight.add(task)
                task.add_done_callback(in_flight.discard)
            k += 1
        n_requests = k if spec.rate > 0 else 0
        wall = time.perf_counter() - wall_t0
        cpu1 = (process_cpu_s(server.pid), process_cpu_s(loop_pid), time.process_time())
        loop_memory = process_memory_kib(loop_pid)
        ended = await end(http) if end is not None else None
        if in_flight:
            await asyncio.wait(in_flight, timeout=10.0)
    stop.set()
    await asyncio.gather(*viewers, return_exceptions=True)
    return {
        "began": began,
        "ended": ended,
        "wall_s": wall,
        "requests_offered": n_requests - not_offered,
        "requests_not_offered": not_offered,
        "requests": {k: len(v) for k, v in latencies.items()},
        "request_errors": errors,
        "request_latency_ms_p50": {k: 1e3 * float(np.median(v)) for k, v in latencies.items() if v},
        "request_latency_ms_p99": {k: 1e3 * float(np.percentile(v, 99)) for k, v in latencies.items() if v},
        "view_bytes_per_s": [c[0] / wall for c in view_counts],
        # share of one core over the measured span (the machine has os.cpu_count() cores)
        "server_cpu_cores": (cpu1[0] - cpu0[0]) / wall,
        "loop_process_cpu_cores": (cpu1[1] - cpu0[1]) / wall,
        "load_generator_cpu_cores": (cpu1[2] - cpu0[2]) / wall,
        "loop_process_memory_kib": loop_memory,
    }
