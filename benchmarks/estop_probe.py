"""E-stop latency, from a process of its own beside the loaded server.

    python -m benchmarks.estop_probe --url http://127.0.0.1:PORT --token T --shm powersteer-PID-HEX --count 100
                                     [--estop-url http://127.0.0.1:EPORT/api/estop]

`count` times: make sure the loop assists (POST /api/reset until a telemetry row with safe_state 0
and a non-zero assist torque appears), wait a random 0.1…0.3 s (so the e-stops fall at every
phase of the tick), note the loop's tick count (shared memory), then POST the e-stop — to the REST
server's /api/estop, or with --estop-url to the e-stop port (server/api/estop_port.py) — and, while
that request runs, watch the telemetry ring (every ~0.1 ms) for the first row with safe_state 1
and assist torque exactly 0 N·m. The e-stop goes over a raw kept-alive socket (benchmarks/http_floor.py
`RawHttp`), its start the moment its bytes are written: httpx's own client work (≈ 1–2 ms a request
on this VM) is not the server's. Per e-stop, on this machine's CLOCK_MONOTONIC:

    applied_s   request start → 0 N·m was written to the drive (the answer's applied_mono_s: the
                loop acknowledges an e-stop after that write)
    sent_s      request start → the e-stop left HTTP: the REST server sent it to the loop
                (sent_mono_s), or the e-stop port had the request and wrote it to the wire
                (received_mono_s)
    row_seen_s  request start → this process saw that tick's telemetry row (an upper bound: it
                includes the ring poll interval and this process's scheduling)
    answer_s    request start → the HTTP answer arrived
    ticks       loop ticks finished between the request start and the tick that took it
    row_is_applying_tick  the first safe/zero row is the row of the tick the answer names (a
                check that the row and the acknowledgement describe the same tick; False when
                another cause — e.g. the supervisor timeout of a starved server — latched first)
    cause       the safe state's cause in the answer ("estop", or the cause that latched first)

Prints one JSON object with the per-e-stop lists.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.http_floor import RawHttp
from controller.telemetry import COLUMN, TelemetryRing
from server.loop import shm as shm_words
from server.loop.shm import LoopShm, ShmLayout

POLL_S = 1e-4
SAFE, ASSIST = COLUMN["safe_state"], COLUMN["assist_torque_nm"]


class RowWatch(threading.Thread):
    """Polls `ring` from row `start` for the first row matching `want(safe, assist)`; notes when it saw it."""

    def __init__(self, ring: TelemetryRing, start: int, want: Any, timeout_s: float = 5.0) -> None:
        super().__init__(daemon=True)
        self.ring, self.next, self.want, self.timeout_s = ring, start, want, timeout_s
        self.index: int | None = None
        self.seen_mono_s: float | None = None

    def run(self) -> None:
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            window = self.ring.since(self.next)
            if window is not None:
                safe, assist = window.data["safe_state"], window.data["assist_torque_nm"]
                for i in range(len(window)):
                    if self.want(float(safe[i]), float(assist[i])):
                        self.seen_mono_s = time.monotonic()
                        self.index = window.first_index + i
                        return
                self.next = window.first_index + len(window)
            time.sleep(POLL_S)


def assisting(http: httpx.Client, ring: TelemetryRing, timeout_s: float = 10.0) -> None:
    """Reset until the loop writes a row with safe_state 0 and a non-zero assist torque."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        start = ring.count
        http.post("/api/reset").raise_for_status()
        watch = RowWatch(ring, start, lambda safe, assist: safe < 0.5 and assist != 0.0, timeout_s=1.0)
        watch.run()
        if watch.index is not None:
            return
    raise RuntimeError("the loop does not leave the safe state")


def row_offset(shm: LoopShm, reads: int = 200) -> int:
    """Telemetry rows written before this loop process's first tick (ring count − its ticks).

    The loop appends a tick's row before it publishes its tick count, so count − ticks read in
    that order is the offset, or one more while a tick is between the two: the minimum is it.
    """
    best = None
    for _ in range(reads):
        ticks = int(shm.live[shm_words.W_TICKS])
        diff = shm.telemetry.count - ticks
        best = diff if best is None else min(best, diff)
        time.sleep(POLL_S)
    assert best is not None
    return best


def run(url: str, token: str, shm_name: str, count: int, seed: int, estop_url: str | None = None) -> dict[str, Any]:
    shm = LoopShm.attach(shm_name, ShmLayout(), 1e-3)
    rng = random.Random(seed)
    out: dict[str, list[Any]] = {k: [] for k in ("applied_s", "sent_s", "row_seen_s", "answer_s", "ticks", "row_is_applying_tick", "cause")}
    failures: list[str] = []
    try:
        target = httpx.URL(estop_url or f"{url.rstrip('/')}/api/estop")
        raw = RawHttp(target.host, target.port or 80, {"Authorization": f"Bearer {token}"})
        with httpx.Client(base_url=url, timeout=30.0, headers={"Authorization": f"Bearer {token}"}) as http:
            ring = shm.telemetry
            offset = row_offset(shm)
            for _ in range(count):
                assisting(http, ring)
                time.sleep(rng.uniform(0.1, 0.3))
                row0 = ring.count
                watch = RowWatch(ring, row0, lambda safe, assist: safe >= 0.5 and assist == 0.0)
                watch.start()
                mark: dict[str, int] = {}

                def note_ticks() -> None:  # the tick count at the request's start, not before the watch's start
                    mark["ticks0"] = int(shm.live[shm_words.W_TICKS])

                t0, t_answer, status, body = raw.request("POST", target.path, {"cause": "benchmark e-stop"}, before_send=note_ticks)
                ticks0 = mark["ticks0"]
                watch.join()
                body = body if status == 200 and isinstance(body, dict) else {}
                if status != 200 or body.get("applied_mono_s") is None or watch.index is None:
                    failures.append(f"status {status}, body {body}, row seen {watch.index}")
                    continue
                tick = int(body["applied_at_tick"])
                out["applied_s"].append(float(body["applied_mono_s"]) - t0)
                out["sent_s"].append(float(body.get("sent_mono_s", body.get("received_mono_s"))) - t0)
                out["row_seen_s"].append(watch.seen_mono_s - t0)
                out["answer_s"].append(t_answer - t0)
                out["ticks"].append(tick - ticks0)
                out["row_is_applying_tick"].append(watch.index == offset + tick)
                out["cause"].append(body.get("cause"))
            assisting(http, ring)
        raw.close()
    finally:
        shm.close()
    return {**out, "failures": failures, "poll_s": POLL_S}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True)
    ap.add_argument("--token", required=True, help="the server's bearer token (writes)")
    ap.add_argument("--shm", required=True, help="the loop's shared-memory segment name (in /dev/shm)")
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--estop-url", default=None, help="the e-stop port's URL (default: the REST server's /api/estop)")
    args = ap.parse_args(argv)
    print(json.dumps(run(args.url, args.token, args.shm, args.count, args.seed, args.estop_url)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
