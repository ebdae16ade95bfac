"""Measure the live view: websocket bytes/s per viser client, sample-to-screen lag, loop impact.

Runs the real server (uvicorn + LoopRunner + sim backend + web.view) on loopback ports, then

1. idle:        no view client — the loop's rate and overruns as a baseline;
2. raw clients: N plain websocket clients (subprotocol viser-v<version>) count the bytes and
                frames the server sends each, for DURATION_S;
3. browser:     headless Chromium on the view; sample-to-screen lag = newest t_s (GET
                /api/state just before and just after reading the page, averaged) − t_s shown
                in the "sim time (s)" field, sampled repeatedly, converted from sim seconds
                to wall seconds by the sim's pace.

The server runs in its own process (tests.web.serve), as deployed.

    python benchmarks/view_traffic.py [--duration 10] [--clients 1 3] [--out artifacts/view_traffic.json]

Prints a JSON summary (machine, date, numbers).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx  # noqa: E402
import msgspec  # noqa: E402
import viser  # noqa: E402
import websockets  # noqa: E402
import zstandard  # noqa: E402

from tests.web.conftest import CHROMIUM, CHROMIUM_ARGS, LiveServer  # noqa: E402


def loop_status(server: LiveServer) -> dict[str, Any]:
    st = server.http.get("/api/status").json()
    recent = st["timing"]["recent"]
    return {
        "rate_hz": recent.get("rate_hz"),
        "recent_overruns": recent.get("overruns"),
        "period_p99_ms": (recent.get("period_s") or {}).get("p99") and 1e3 * recent["period_s"]["p99"],
        "period_max_ms": (recent.get("period_s") or {}).get("max") and 1e3 * recent["period_s"]["max"],
        "safe_state": st["safety"]["safe_state"],
        "cause": st["safety"]["cause"],
    }


def _decode(raw: bytes, zd: Any) -> list[dict[str, Any]]:
    """The messages of one viser websocket frame (16-byte header, zstd msgpack, binary tail)."""
    n = int.from_bytes(raw[:8], "little")
    c = int.from_bytes(raw[8:16], "little")
    return list(msgspec.msgpack.decode(zd.decompress(raw[16 : 16 + c], max_output_size=n))["messages"])


async def _count(url: str, state_url: str | None, duration_s: float, settle_s: float) -> dict[str, Any]:
    """Bytes and frames one client receives; with `state_url`, also the server-side lag.

    Server-side lag: when a "sim time (s)" update arrives, GET /api/state and take
    t_s(state) − t_s(shown), minus half the request's round trip (sim seconds).
    """
    zd = zstandard.ZstdDecompressor()
    sim_time_uuid: str | None = None
    lags: list[float] = []
    async with httpx.AsyncClient(verify=False) as http, websockets.connect(
        url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, compression=None  # type: ignore[list-item]
    ) as ws:
        t_end_settle = time.perf_counter() + settle_s
        while time.perf_counter() < t_end_settle:  # the initial scene/GUI burst is not steady state
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except asyncio.TimeoutError:
                continue
            for m in _decode(raw, zd):  # type: ignore[arg-type]
                if m.get("type") == "GuiTextMessage" and m.get("props", {}).get("label") == "sim time (s)":
                    sim_time_uuid = m["uuid"]
        nbytes = frames = updates = 0
        t0 = time.perf_counter()
        while (now := time.perf_counter()) - t0 < duration_s:
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=max(0.01, duration_s - (now - t0)))
            except asyncio.TimeoutError:
                break
            nbytes += len(raw)
            frames += 1
            if state_url is None or sim_time_uuid is None:
                continue
            for m in _decode(raw, zd):  # type: ignore[arg-type]
                if m.get("type") == "GuiUpdateMessage" and m.get("uuid") == sim_time_uuid:
                    updates += 1
                    if updates % 4 == 0:
                        shown = float(m["updates"]["value"])
                        a = time.perf_counter()
                        t_state = float((await http.get(state_url)).json()["t_s"])
                        rtt = time.perf_counter() - a
                        lags.append(t_state - shown - 0.5 * rtt)
        dt = time.perf_counter() - t0
    out: dict[str, Any] = {"bytes_per_s": nbytes / dt, "frames_per_s": frames / dt, "mean_frame_bytes": nbytes / max(frames, 1)}
    if lags:
        lags.sort()
        out["server_lag_sim_ms_median"] = 1e3 * statistics.median(lags)
        out["server_lag_sim_ms_p95"] = 1e3 * lags[int(0.95 * (len(lags) - 1))]
    return out


async def _raw_clients(server: LiveServer, n: int, duration_s: float) -> list[dict[str, Any]]:
    url = f"ws://127.0.0.1:{server.view_port}"
    state = server.url + "/api/state"
    return list(await asyncio.gather(*[_count(url, state if i == 0 else None, duration_s, settle_s=2.0) for i in range(n)]))


def browser_lag(server: LiveServer, duration_s: float = 8.0, pause_charts: bool = False) -> dict[str, Any]:
    """Sample-to-screen lag in headless Chromium on the view.

    In the page, a requestAnimationFrame loop logs (Date.now(), shown sim time) whenever the
    "sim time (s)" field changes — i.e. when the browser is about to paint it. Meanwhile this
    process polls GET /api/state every ~5 ms, logging (time.time(), t_s): the wall time at
    which the server held each sample. lag = paint wall time − wall time at which the shown
    sample was the newest (interpolated). Same machine, same clock.
    """
    if not CHROMIUM.exists():
        return {"skipped": f"{CHROMIUM} not found"}
    from playwright.sync_api import sync_playwright

    find = """const l = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'sim time (s)');
              const i = l && l.closest('.mantine-Flex-root').querySelector('input');"""
    install = (
        "() => { window.__lag = []; let last = null; const step = () => { "
        + find
        + " if (i && i.value !== last) { last = i.value; window.__lag.push([Date.now(), parseFloat(i.value)]); }"
        + " requestAnimationFrame(step); }; requestAnimationFrame(step); }"
    )
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        page = b.new_page(viewport={"width": 1280, "height": 900})
        page.goto(server.view_url)
        page.wait_for_function("() => { " + find + " return i && !isNaN(parseFloat(i.value)); }", timeout=30_000)
        if pause_charts:
            page.locator(
                "xpath=//label[normalize-space(.)='pause charts']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
            ).first.check()
        time.sleep(2.0)
        page.evaluate(install)
        server_log: list[tuple[float, float]] = []
        t_end = time.time() + duration_s
        while time.time() < t_end:
            a = time.time()
            t_s = float(server.http.get("/api/state").json()["t_s"])
            server_log.append((0.5 * (a + time.time()), t_s))
            time.sleep(0.005)
        shown = page.evaluate("() => window.__lag")
        b.close()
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
        return {"error": "no overlapping samples"}
    lags.sort()
    pace = (st[-1] - st[0]) / (sw[-1] - sw[0])
    return {
        "sim_pace": pace,
        "paints_per_s": len(shown) / duration_s,
        "lag_ms_median": 1e3 * statistics.median(lags),
        "lag_ms_p95": 1e3 * lags[int(0.95 * (len(lags) - 1))],
        "lag_ms_max": 1e3 * lags[-1],
        "samples": len(lags),
        "note": "paint-ready time of the shown sample minus the time the server held it; "
        "includes the 30 Hz display quantisation and the 10 ms resolution of the shown value",
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per traffic measurement")
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON summary here")
    args = ap.parse_args()
    server = LiveServer(token=None).start()
    out: dict[str, Any] = {
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {
            "cpu": next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), platform.processor())
            if os.path.exists("/proc/cpuinfo")
            else platform.processor(),
            "cpus": os.cpu_count(),
            "load_avg_1m_at_start": os.getloadavg()[0],
            "python": platform.python_version(),
            "viser": viser.__version__,
        },
    }
    try:
        time.sleep(3.0)
        out["idle"] = loop_status(server)
        for n in args.clients:
            results = asyncio.run(_raw_clients(server, n, args.duration))
            out[f"raw_clients_{n}"] = {
                "per_client_bytes_per_s": [round(r["bytes_per_s"]) for r in results],
                "per_client_frames_per_s": [round(r["frames_per_s"], 1) for r in results],
                "mean_frame_bytes": round(statistics.mean(r["mean_frame_bytes"] for r in results)),
                "server_lag_sim_ms_median": results[0].get("server_lag_sim_ms_median"),
                "server_lag_sim_ms_p95": results[0].get("server_lag_sim_ms_p95"),
                "loop": loop_status(server),
            }
        out["browser"] = browser_lag(server)
        out["browser"]["loop"] = loop_status(server)
        server.http.post("/api/reset")
        out["browser_charts_paused"] = browser_lag(server, pause_charts=True)
        out["browser_charts_paused"]["loop"] = loop_status(server)
        out["machine"]["load_avg_1m_at_end"] = os.getloadavg()[0]
    finally:
        server.stop()
    text = json.dumps(out, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
