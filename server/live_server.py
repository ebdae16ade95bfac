"""The real app in a process of its own on loopback, and the headless Chromium that drives it.

The browser tests (tests/web: the dashboard, the view, cross-origin pages) and the view benchmark
(benchmarks/view_traffic.py) run the server and the browser the same way; both import it from
here, so neither tests nor benchmarks import the other.

    LiveServer       `python -m server.live_server` (below) on free loopback ports, in a child
                     process (as deployed: the loop has the GIL to itself, not shared with
                     Playwright or the caller's HTTP client), with an httpx client on it;
                     `start()` returns once the REST API and the view answer
    CHROMIUM         Debian's Chromium (POWERSTEER_CHROMIUM overrides /usr/bin/chromium)
    CHROMIUM_ARGS    the flags it needs on this machine (no sandbox, no GPU, no network chatter)
    launch_chromium  Playwright's Chromium launched with them (and any extra flags)

    python -m server.live_server --port 8000 --viser-port 8080 [--token T] [--data-dir D] [--estop-port P]

serves `server.api.app.create_app` (which includes the dashboard router) under uvicorn. LiveServer's
client is httpx, of the test extras (`pip install -e '.[test]'`).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any

import httpx
import uvicorn

from server.process_sessions import die_with_parent, free_port

CHROMIUM = Path(os.environ.get("POWERSTEER_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
REPO = Path(__file__).resolve().parents[1]


def launch_chromium(playwright: Any, *extra_args: str) -> Any:
    """Debian's Chromium, headless, with the flags this machine needs (and any extra ones)."""
    return playwright.chromium.launch(executable_path=str(CHROMIUM), args=[*CHROMIUM_ARGS, *extra_args])


class LiveServer:
    """The real app (server.api.app.create_app + web.dashboard.router) under uvicorn, in a child process.

    Args:
        token: the bearer token writes need (None: the open demo on loopback).
    """

    def __init__(self, token: str | None = None) -> None:
        self.port = free_port()
        self.viser_port = free_port()
        self.token = token
        self.proc: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None
        self.log_path = Path(tempfile.gettempdir()) / f"powersteer-live-server-{self.port}.log"
        self.data_dir = Path(tempfile.mkdtemp(prefix="powersteer-web-data-"))
        self.http = httpx.Client(base_url=self.url, verify=False, timeout=10.0)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def view_port(self) -> int:
        return self.viser_port

    @property
    def view_url(self) -> str:
        return f"http://127.0.0.1:{self.view_port}/"

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def start(self) -> LiveServer:
        cmd = [sys.executable, "-m", "server.live_server", "--port", str(self.port), "--viser-port", str(self.viser_port),
               "--data-dir", str(self.data_dir)]
        if self.token:
            cmd += ["--token", self.token]
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT, preexec_fn=die_with_parent if sys.platform == "linux" else None
        )
        deadline = time.monotonic() + 30.0
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}); log: {self.log_path.read_text()[-2000:]}")
            try:
                if self.http.get("/api/status").status_code == 200:
                    port = self.http.get("/view-info").json()["viser_port"]
                    if port:
                        self.viser_port = int(port)  # the port the view actually bound
                        break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"server did not start; log: {self.log_path.read_text()[-2000:]}")
            time.sleep(0.1)
        # The viser port answers too.
        while time.monotonic() < deadline:
            try:
                if self.http.get(self.view_url, timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        return self

    def stop(self) -> None:
        self.http.close()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # uvicorn's graceful shutdown: view, loop, backend
            try:
                self.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        if self._log is not None:
            self._log.close()


def main() -> None:
    """The server process of LiveServer: `create_app(settings)` on 127.0.0.1 under uvicorn."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--viser-port", type=int, required=True)
    ap.add_argument("--token", default=None)
    ap.add_argument("--data-dir", default="data")
    ap.add_argument("--estop-port", type=int, default=0, help="0: ephemeral; -1: none")
    args = ap.parse_args()

    from server.api.app import create_app
    from server.api.settings import Settings

    settings = Settings(host="127.0.0.1", port=args.port, viser_port=args.viser_port, token=args.token or None,
                        data_dir=args.data_dir, estop_port=None if args.estop_port < 0 else args.estop_port)
    app = create_app(settings)
    uvicorn.run(app, host="127.0.0.1", port=args.port, log_level="warning", lifespan="on")


if __name__ == "__main__":
    main()
