"""Live view: websocket bytes/s per viser client, what carries them, sample-to-screen lag, loop impact.

    python benchmarks/view_traffic.py [--duration 10] [--clients 2] [--smoke] [--out FILE]

Runs the real server (server.live_server: uvicorn + web.view, and the loop process on the sim backend
paced at 1 kHz) in its own process on loopback ports, as deployed, then

1. idle:        no view client, for DURATION — the loop's rate and overruns as a baseline;
2. raw clients: N plain websocket clients (subprotocol viser-v<version>, one run per N in
                --clients, default 2) count the bytes and frames the server sends each for
                DURATION, after a settle time (the initial scene/GUI burst is not steady
                state). Client 0 also decodes every frame (16-byte header, zstd msgpack, raw
                binary tail) and attributes the bytes to message types — a message's binary
                arrays exactly, the compressed msgpack in proportion to each message's
                uncompressed msgpack — and measures sample → websocket: on a "sim time (s)"
                update, GET /api/state, t_s(state) − t_s(shown) − half the round trip.
                The loop's rate and overruns over the same window (tick counters of GET
                /api/status at its start and end);
3. browser:     headless Chromium (/usr/bin/chromium) on the view; sample-to-screen lag, once
                with the charts running and once with them paused (the GUI's "pause charts",
                which pauses them for every client), each for DURATION (extended by up to
                10 s until the page has painted 5 changes), the loop's rate meanwhile. The
                measurement starts once the page paints steadily (10 animation frames, none
                more than 400 ms apart): a freshly opened view stalls for seconds in software
                WebGL first.

Bars (issue 7, item 5): bytes/s per client with 2 clients ≤ 200 kB/s (the largest of the two),
sample-to-screen lag p95 ≤ 100 ms (charts running). `--smoke` runs every part for 1.5 s.
"""

from __future__ import annotations

import asyncio
import collections
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx
import msgspec
import numpy as np
import viser
import websockets
import zstandard

from benchmarks.common import Bar, finish, now_utc, parser
from server.live_server import CHROMIUM, LiveServer, launch_chromium
from web.view import viser_camera_message

BYTES_PER_CLIENT_LIMIT = 200_000.0
"""Bar: websocket bytes/s per connected view client with two clients, B/s."""
LAG_P95_LIMIT_MS = 100.0
"""Bar: sample-to-screen lag p95, ms."""
BYTES_BAR = "bytes/s per client (2 clients)"
LAG_BAR = "sample-to-screen lag p95"


# --- the loop ---------------------------------------------------------------------------------


def _counters(status: dict[str, Any]) -> dict[str, Any]:
    timing = status.get("timing") or {}
    ticks = timing.get("ticks", status.get("ticks"))
    overruns = timing.get("overruns", status.get("overruns"))
    return {"t": time.perf_counter(), "ticks": ticks, "overruns": overruns, "status": status}


def loop_mark(server: LiveServer) -> dict[str, Any]:
    """The loop's tick/overrun counters now (GET /api/status)."""
    return _counters(server.http.get("/api/status").json())


async def aloop_mark(http: httpx.AsyncClient, url: str) -> dict[str, Any]:
    return _counters((await http.get(url + "/api/status")).json())


def loop_between(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """The loop between two marks: tick rate and overruns (cycles skipped), plus its own
    recent-window period p99/max and safe state at the second mark."""
    dt = b["t"] - a["t"]
    out: dict[str, Any] = {"window_s": round(dt, 3)}
    if isinstance(a["ticks"], int) and isinstance(b["ticks"], int) and dt > 0:
        ticks = b["ticks"] - a["ticks"]
        missed = (b["overruns"] or 0) - (a["overruns"] or 0)
        out.update(rate_hz=ticks / dt, ticks=ticks, overruns=missed,
                   overrun_fraction=missed / (ticks + missed) if ticks + missed > 0 else 0.0)
    recent = ((b["status"].get("timing") or {}).get("recent") or {})
    period = recent.get("period_s") or {}
    if isinstance(period.get("p99"), (int, float)):
        out["recent_period_p99_ms"] = 1e3 * period["p99"]
    if isinstance(period.get("max"), (int, float)):
        out["recent_period_max_ms"] = 1e3 * period["max"]
    safety = b["status"].get("safety") or {}
    out["safe_state"] = safety.get("safe_state")
    out["cause"] = safety.get("cause")
    return out


# --- raw websocket clients --------------------------------------------------------------------


def _decode(raw: bytes, zd: Any) -> tuple[dict[str, Any], int]:
    """One viser websocket frame → (its msgpack payload, compressed msgpack length).

    Layout (viser.infra._infra._message_producer): 8 bytes uncompressed length, 8 bytes
    compressed length, zstd msgpack {messages, timestampSec, binaryBufferLengths}, then the
    numpy arrays raw, each 8-byte aligned.
    """
    n = int.from_bytes(raw[:8], "little")
    c = int.from_bytes(raw[8:16], "little")
    return msgspec.msgpack.decode(zd.decompress(raw[16 : 16 + c], max_output_size=n)), c


def _kind(m: dict[str, Any]) -> str:
    """Message type, with the updated property names for property updates."""
    t = str(m.get("type"))
    updates = m.get("updates")
    if isinstance(updates, dict):
        return f"{t}[{','.join(sorted(updates))}]"
    return t


def _binary_bytes(obj: Any, lengths: list[int]) -> int:
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            return int(lengths[obj["__binary_index"]])
        return sum(_binary_bytes(v, lengths) for v in obj.values())
    if isinstance(obj, list):
        return sum(_binary_bytes(v, lengths) for v in obj)
    return 0


def attribute(raw: bytes, zd: Any, by_kind: collections.Counter[str], count: collections.Counter[str]) -> list[dict[str, Any]]:
    """Add one frame's bytes to `by_kind` (per message type); returns its messages."""
    payload, c = _decode(raw, zd)
    lengths = list(payload.get("binaryBufferLengths") or ())
    messages = list(payload["messages"])
    sizes = [len(msgspec.msgpack.encode(m)) for m in messages]
    total = sum(sizes) or 1
    binary = 0
    for m, size in zip(messages, sizes):
        k = _kind(m)
        b = _binary_bytes(m, lengths)
        binary += b
        by_kind[k] += b + c * size / total
        count[k] += 1
    by_kind["(frame header, alignment)"] += len(raw) - c - binary
    return messages


async def _client(
    index: int, url: str, http_url: str, duration_s: float, settle_s: float, marks: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """One client: bytes and frames received; client 0 also decodes (breakdown, server lag) and
    marks the loop's counters at the start and the end of the measured window."""
    decode = index == 0
    zd = zstandard.ZstdDecompressor()
    sim_time_uuid: str | None = None
    lags: list[float] = []
    by_kind: collections.Counter[str] = collections.Counter()
    count: collections.Counter[str] = collections.Counter()
    async with httpx.AsyncClient(timeout=10.0) as http, websockets.connect(
        url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, compression=None  # type: ignore[list-item]
    ) as ws:
        await ws.send(viser_camera_message())  # as a browser does: only then viser counts the client
        t_end_settle = time.perf_counter() + settle_s
        while time.perf_counter() < t_end_settle:
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except TimeoutError:
                continue
            if decode:
                payload, _ = _decode(raw, zd)  # type: ignore[arg-type]
                for m in payload["messages"]:
                    if m.get("type") == "GuiTextMessage" and (m.get("props") or {}).get("label") == "sim time (s)":
                        sim_time_uuid = m["uuid"]
        if decode:
            marks["start"] = await aloop_mark(http, http_url)
        nbytes = frames = updates = 0
        t0 = time.perf_counter()
        while (now := time.perf_counter()) - t0 < duration_s:
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=max(0.01, duration_s - (now - t0)))
            except TimeoutError:
                break
            nbytes += len(raw)
            frames += 1
            if not decode:
                continue
            for m in attribute(raw, zd, by_kind, count):  # type: ignore[arg-type]
                if sim_time_uuid is not None and m.get("type") == "GuiUpdateMessage" and m.get("uuid") == sim_time_uuid:
                    updates += 1
                    if updates % 4 == 0 and "value" in m["updates"]:
                        shown = float(m["updates"]["value"])
                        a = time.perf_counter()
                        t_state = float((await http.get(http_url + "/api/state")).json()["t_s"])
                        rtt = time.perf_counter() - a
                        lags.append(t_state - shown - 0.5 * rtt)
        dt = time.perf_counter() - t0
        if decode:
            marks["end"] = await aloop_mark(http, http_url)
    out: dict[str, Any] = {"bytes_per_s": nbytes / dt, "frames_per_s": frames / dt, "mean_frame_bytes": nbytes / max(frames, 1)}
    if decode:
        out["bytes_per_s_by_message"] = {k: round(v / dt, 1) for k, v in by_kind.most_common()}
        out["messages_per_s"] = {k: round(v / dt, 2) for k, v in count.most_common()}
        if lags:
            q = 1e3 * np.percentile(lags, [50.0, 95.0])
            out["sample_to_websocket_ms"] = {"median": float(q[0]), "p95": float(q[1]), "samples": len(lags)}
    return out


def raw_clients(server: LiveServer, n: int, duration_s: float, settle_s: float) -> dict[str, Any]:
    """N concurrent raw clients: per-client figures, client 0's breakdown, the loop meanwhile."""
    url = f"ws://127.0.0.1:{server.view_port}"
    marks: dict[str, dict[str, Any]] = {}

    async def run() -> list[dict[str, Any]]:
        return list(await asyncio.gather(*[_client(i, url, server.url, duration_s, settle_s, marks) for i in range(n)]))

    results = asyncio.run(run())
    first = results[0]
    return {
        "clients": n,
        "per_client_bytes_per_s": [r["bytes_per_s"] for r in results],
        "max_bytes_per_s": max(r["bytes_per_s"] for r in results),
        "per_client_frames_per_s": [r["frames_per_s"] for r in results],
        "mean_frame_bytes": statistics.mean(r["mean_frame_bytes"] for r in results),
        "client0_bytes_per_s_by_message": first.get("bytes_per_s_by_message"),
        "client0_messages_per_s": first.get("messages_per_s"),
        "sample_to_websocket_ms": first.get("sample_to_websocket_ms"),
        "loop": loop_between(marks["start"], marks["end"]) if "start" in marks and "end" in marks else None,
    }


# --- headless Chromium ------------------------------------------------------------------------

_FIND = """(() => { if (window.__lagInput && window.__lagInput.isConnected) return window.__lagInput;
  const l = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'sim time (s)');
  window.__lagInput = l && l.closest('.mantine-Flex-root').querySelector('input'); return window.__lagInput; })()"""
_INSTALL = (
    "() => { window.__lag = []; let last = null; const step = () => { const i = " + _FIND + ";"
    " if (i && i.value !== last) { last = i.value; window.__lag.push([Date.now(), parseFloat(i.value)]); }"
    " if (!window.__lagStop) requestAnimationFrame(step); }; window.__lagStop = false; requestAnimationFrame(step); }"
)


def _lag_run(page: Any, server: LiveServer, duration_s: float, min_paints: int = 5, max_extra_s: float = 10.0) -> dict[str, Any]:
    """One lag measurement on an open page (see browser_lag): `duration_s`, extended by up to
    `max_extra_s` until the page has logged `min_paints` changes (a stalled software renderer)."""
    page.evaluate(_INSTALL)
    server_log: list[tuple[float, float]] = []
    a0 = loop_mark(server)
    t_start = time.time()
    t_end = t_start + duration_s
    next_check = t_end
    while True:
        a = time.time()
        if a >= t_end:
            if a > t_end + max_extra_s:
                break
            if a >= next_check:
                if page.evaluate("() => window.__lag.length") >= min_paints:
                    break
                next_check = time.time() + 0.25
        t_s = float(server.http.get("/api/state").json()["t_s"])
        server_log.append((0.5 * (a + time.time()), t_s))
        time.sleep(0.005)
    measured_s = time.time() - t_start
    shown = page.evaluate("() => { window.__lagStop = true; return window.__lag; }")
    loop = loop_between(a0, loop_mark(server))
    sw = [w for w, _ in server_log]
    st = [t for _, t in server_log]
    lags = []
    for wall_ms, t_shown in shown:
        # First server observation at which the shown sample (or a newer one) was the newest.
        k = next((i for i, t in enumerate(st) if t >= t_shown), None)
        if k is None or k == 0:
            continue
        frac = (t_shown - st[k - 1]) / (st[k] - st[k - 1]) if st[k] > st[k - 1] else 1.0
        w_sample = sw[k - 1] + frac * (sw[k] - sw[k - 1])
        lags.append(wall_ms / 1e3 - w_sample)
    if not lags:
        return {"error": "no overlapping samples", "loop": loop}
    q = 1e3 * np.percentile(lags, [50.0, 95.0, 100.0])
    return {
        "lag_ms_median": float(q[0]),
        "lag_ms_p95": float(q[1]),
        "lag_ms_max": float(q[2]),
        "samples": len(lags),
        "paints_per_s": len(shown) / measured_s,
        "measured_s": measured_s,
        "sim_pace": (st[-1] - st[0]) / (sw[-1] - sw[0]) if sw[-1] > sw[0] else None,
        "loop": loop,
    }


STEADY_FRAMES = 10
"""Consecutive animation frames the page must paint ..."""
STEADY_MAX_GAP_MS = 400.0
"""... each within this gap of the previous one, before the lag is measured."""
_STEADY = """([frames, maxGap, timeout]) => new Promise(resolve => {
  const t0 = performance.now(); let prev = t0, run = 0;
  const f = () => { const now = performance.now(); run = (now - prev <= maxGap) ? run + 1 : 0; prev = now;
    if (run >= frames) resolve({steady: true, after_ms: now - t0});
    else if (now - t0 > timeout) resolve({steady: false, after_ms: now - t0});
    else requestAnimationFrame(f); };
  requestAnimationFrame(f); })"""


def browser_lag(
    server: LiveServer, duration_s: float, settle_s: float, viewport: tuple[int, int], steady_timeout_s: float = 30.0
) -> dict[str, Any]:
    """Sample-to-screen lag in headless Chromium, charts running, then charts paused.

    In the page, a requestAnimationFrame loop logs (Date.now(), shown sim time) whenever the
    "sim time (s)" field changes — i.e. when the browser is about to paint it. Meanwhile this
    process polls GET /api/state every ~5 ms, logging (time.time(), t_s): the wall time at
    which the server held each sample. lag = paint wall time − wall time at which the shown
    sample was the newest (interpolated). Same machine, same clock.
    """
    if not CHROMIUM.exists():
        return {"skipped": f"{CHROMIUM} not found"}
    from playwright.sync_api import sync_playwright

    steps: dict[str, float] = {}
    t0 = time.perf_counter()

    def step(name: str) -> None:
        nonlocal t0
        now = time.perf_counter()
        steps[name] = round(now - t0, 2)
        t0 = now

    with sync_playwright() as p:
        b = launch_chromium(p)
        step("launch")
        try:
            page = b.new_page(viewport={"width": viewport[0], "height": viewport[1]})
            page.goto(server.view_url)
            page.wait_for_function("() => { const i = " + _FIND + "; return i && !isNaN(parseFloat(i.value)); }", timeout=30_000)
            step("page_load")
            # A freshly opened view stalls for seconds in software WebGL (scene and environment
            # map set-up) before it paints steadily: measure after that, not into it.
            steady = page.evaluate(_STEADY, [STEADY_FRAMES, STEADY_MAX_GAP_MS, 1e3 * steady_timeout_s])
            step("wait_steady")
            time.sleep(settle_s)
            live = _lag_run(page, server, duration_s)
            step("charts_running")
            # force: no actionability wait (it needs steady animation frames, which a loaded
            # machine's software WebGL delivers a few per second).
            page.locator(
                "xpath=//label[normalize-space(.)='pause charts']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
            ).first.check(force=True)
            step("pause_click")
            time.sleep(min(settle_s, 1.0))
            paused = _lag_run(page, server, duration_s)
            step("charts_paused")
        finally:
            b.close()
            step("close")
    return {"viewport": list(viewport), "steps_s": steps, "steady_before_measuring": steady,
            "charts_running": live, "charts_paused": paused}


# --- main -------------------------------------------------------------------------------------


def _finite(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else None


def main() -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per measurement (idle, each client run, each browser run)")
    ap.add_argument("--clients", type=int, nargs="+", default=[2], help="raw client counts, one run each (the bar uses the run with 2)")
    args = ap.parse_args()
    started = now_utc()
    duration_s = 1.5 if args.smoke else args.duration
    settle_s = 0.5 if args.smoke else 2.0
    clients = sorted(set(args.clients)) if args.clients else [2]
    viewport = (640, 480) if args.smoke else (1280, 900)  # software WebGL: pixels cost paint time

    import web.view as view
    from web.charts import DEFAULT_BUCKETS

    figures: dict[str, Any] = {}
    phases: dict[str, float] = {}
    t_phase = time.perf_counter()

    def phase(name: str) -> None:
        nonlocal t_phase
        now = time.perf_counter()
        phases[name] = round(now - t_phase, 2)
        t_phase = now

    server = LiveServer(token=None).start()
    phase("server_start")
    try:
        time.sleep(settle_s)
        a = loop_mark(server)
        time.sleep(duration_s)
        figures["loop_0_clients"] = loop_between(a, loop_mark(server))
        phase("idle")
        for n in clients:
            figures[f"raw_clients_{n}"] = raw_clients(server, n, duration_s, settle_s)
            figures[f"loop_{n}_clients"] = figures[f"raw_clients_{n}"].pop("loop")
            phase(f"raw_clients_{n}")
        server.http.post("/api/reset")
        figures["browser"] = browser_lag(server, duration_s, settle_s, viewport, steady_timeout_s=4.0 if args.smoke else 30.0)
        phase("browser")
    finally:
        server.stop()
        phase("server_stop")
    figures["phase_s"] = phases

    two = figures.get("raw_clients_2")
    live = (figures["browser"].get("charts_running") or {}) if isinstance(figures.get("browser"), dict) else {}
    figures["summary"] = {
        "bytes_per_s_per_client_2_clients_max": two["max_bytes_per_s"] if two else None,
        "bytes_per_s_per_client_2_clients": two["per_client_bytes_per_s"] if two else None,
        "lag_ms_median": live.get("lag_ms_median"),
        "lag_ms_p95": live.get("lag_ms_p95"),
        "lag_ms_max": live.get("lag_ms_max"),
        "sample_to_websocket_ms": (two or {}).get("sample_to_websocket_ms"),
        "loop_rate_hz_0_clients": (figures.get("loop_0_clients") or {}).get("rate_hz"),
        "loop_rate_hz_2_clients": (figures.get("loop_2_clients") or {}).get("rate_hz"),
        "loop_overruns_0_clients": (figures.get("loop_0_clients") or {}).get("overruns"),
        "loop_overruns_2_clients": (figures.get("loop_2_clients") or {}).get("overruns"),
        "loop_rate_hz_browser": (live.get("loop") or {}).get("rate_hz"),
        "browser_paints_per_s": live.get("paints_per_s"),
    }
    bars = [
        Bar(BYTES_BAR, _finite(two["max_bytes_per_s"]) if two else None, BYTES_PER_CLIENT_LIMIT, "<=", "B/s"),
        Bar(LAG_BAR, _finite(live.get("lag_ms_p95")), LAG_P95_LIMIT_MS, "<=", "ms"),
    ]
    parameters = {
        "duration_s": duration_s,
        "settle_s": settle_s,
        "clients": clients,
        "view": {"tick_hz": view.TICK_HZ, "scene_hz": view.SCENE_HZ, "chart_hz": view.CHART_HZ, "chart_buckets": DEFAULT_BUCKETS,
                 "chart_dtype": np.dtype(getattr(view, "CHART_DTYPE", np.float64)).name, "viser": viser.__version__},
        "server": "server.live_server (server.api.app.create_app under uvicorn, sim backend paced at 1 kHz), own process, loopback",
        "browser": str(CHROMIUM) if CHROMIUM.exists() else None,
        "browser_viewport": list(viewport),
    }
    notes = [
        "Bytes are websocket message payloads as received (viser sends no permessage-deflate); the bytes bar takes the "
        "largest per-client figure of the 2-client run.",
        "Breakdown (client 0): a message's numpy arrays are counted exactly (viser sends them raw after the zstd msgpack); "
        "the compressed msgpack is shared among a frame's messages in proportion to their uncompressed msgpack size.",
        "Sample → websocket: t_s of GET /api/state minus the shown 'sim time (s)' (rounded to 10 ms: ±5 ms) minus half the "
        "request's round trip, sim seconds (sim paced at 1 kHz, so ≈ wall seconds).",
        "Sample → screen: headless Chromium with software WebGL on the same machine, competing for its cores with the "
        "server; includes the SCENE_HZ display quantisation and the browser's own paint rate (figures.browser.*.paints_per_s). "
        "Measured once the page paints steadily (figures.browser.steady_before_measuring). Charts paused is the same page "
        "with 'pause charts' checked.",
        "Loop figures: tick and overrun counters of GET /api/status at the start and end of each window; the machine is "
        "shared, see the load average.",
    ]
    if 2 not in clients:
        notes.append("--clients without 2: the bytes bar is not measured")
    finish("view_traffic", args, parameters, figures, bars, notes, started)
    s = figures["summary"]

    def f(x: Any, fmt: str = ".0f") -> str:
        return "—" if not isinstance(x, (int, float)) else format(x, fmt)

    per_client = ", ".join(f(b) for b in s["bytes_per_s_per_client_2_clients"] or [])
    print(f"  2 clients: {per_client} B/s each; lag median / p95 / max {f(s['lag_ms_median'])} / {f(s['lag_ms_p95'])} / "
          f"{f(s['lag_ms_max'])} ms ({f(s['browser_paints_per_s'], '.1f')} paints/s); loop {f(s['loop_rate_hz_0_clients'])} Hz "
          f"(0 clients), {f(s['loop_rate_hz_2_clients'])} Hz (2 clients), {f(s['loop_rate_hz_browser'])} Hz (browser)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
