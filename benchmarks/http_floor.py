"""What one HTTP request costs on this machine before any powersteer code runs: the e-stop's floor.

    python -m benchmarks.http_floor [--count 200]          # measure, print JSON
    python -m benchmarks.http_floor --serve PORT           # (the server it starts)

A bare FastAPI app under uvicorn (one `async def` POST that returns a constant, no middleware, no
dependencies), in a fresh process of its own on loopback, asked `count` times over one kept-alive
connection by `RawHttp` — the same raw-socket client the e-stop probe uses, so that neither
measures httpx's own client overhead (≈ 1–2 ms per request on this VM). On this 2-vCPU VM an idle
bare app answered in p50 1.4 / p99 4.3 ms (2026-12-21): every wake-up of a sleeping thread costs
here, and a request has several. The e-stop over REST cannot be faster than this; the loop under
load benchmark measures it in the same run and reports the e-stop beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any
from collections.abc import Callable

REPO = Path(__file__).resolve().parents[1]


class RawHttp:
    """HTTP/1.1 over one kept-alive loopback socket; `request` notes when its bytes were sent."""

    def __init__(self, host: str, port: int, headers: dict[str, str] | None = None, timeout_s: float = 30.0) -> None:
        self.host = host
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.headers = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())

    def request(self, method: str, path: str, body: Any = None,
                before_send: Callable[[], None] | None = None) -> tuple[float, float, int, Any]:
        """(monotonic s when the request was written, when its answer was read, status, JSON body or
        None); `before_send` runs just before that moment (to note something at the same instant)."""
        data = b"" if body is None else json.dumps(body).encode()
        head = (f"{method} {path} HTTP/1.1\r\nHost: {self.host}\r\n{self.headers}"
                f"Content-Type: application/json\r\nContent-Length: {len(data)}\r\n\r\n").encode()
        if before_send is not None:
            before_send()
        sent = time.monotonic()
        self.sock.sendall(head + data)
        buf = b""
        while b"\r\n\r\n" not in buf:
            buf += self._recv()
        header, rest = buf.split(b"\r\n\r\n", 1)
        lines = header.split(b"\r\n")
        status = int(lines[0].split()[1])
        length = next((int(line.split(b":", 1)[1]) for line in lines[1:] if line.lower().startswith(b"content-length:")), 0)
        while len(rest) < length:
            rest += self._recv()
        done = time.monotonic()
        return sent, done, status, json.loads(rest[:length]) if length else None

    def _recv(self) -> bytes:
        chunk = self.sock.recv(65536)
        if not chunk:
            raise ConnectionError("the server closed the connection")
        return chunk

    def close(self) -> None:
        self.sock.close()


def _serve(port: int) -> None:
    import uvicorn
    from fastapi import FastAPI

    app = FastAPI()

    @app.post("/floor")
    async def floor() -> dict[str, bool]:
        return {"ok": True}

    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning")


def measure(count: int = 200, pause_s: float = 0.02) -> dict[str, Any]:
    """`count` POSTs to a bare app in a fresh process; request written → answer read, ms."""
    import numpy as np

    from server.process_sessions import free_port

    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "benchmarks.http_floor", "--serve", str(port)], cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60.0
        while True:
            try:
                client = RawHttp("127.0.0.1", port)
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError("the bare app did not start") from None
                time.sleep(0.1)
        try:
            for _ in range(10):  # warm-up
                client.request("POST", "/floor")
            ms = []
            for _ in range(count):
                sent, done, status, _ = client.request("POST", "/floor")
                if status != 200:
                    raise RuntimeError(f"bare app answered {status}")
                ms.append(1e3 * (done - sent))
                time.sleep(pause_s)
        finally:
            client.close()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)
    a = np.asarray(ms)
    return {"count": count, "p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--serve", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, default=200)
    args = ap.parse_args(argv)
    if args.serve:
        _serve(args.serve)
        return 0
    sys.path.insert(0, str(REPO))
    print(json.dumps(measure(args.count)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
