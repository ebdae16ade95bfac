"""Fixtures for the web tests: the real server (uvicorn on loopback ports, in a child process
started from tests/web/serve.py) and headless Chromium.

The browser tests skip, with the reason, when /usr/bin/chromium is absent
(CI: `apt-get install -y chromium`). Screenshots go to artifacts/screenshots/.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any
from collections.abc import Iterator

import httpx
import pytest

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
REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO / "artifacts" / "screenshots"
TOKEN = "web-test-token"


def _die_with_parent() -> None:
    """In the child: get SIGTERM if the test process dies (Linux), so no server outlives a crashed run."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def free_port() -> int:
    """An unused loopback TCP port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveServer:
    """The real app (server.api.app.create_app + web.dashboard.router) under uvicorn, in a child process."""

    def __init__(self, token: str | None = TOKEN) -> None:
        self.port = free_port()
        self.viser_port = free_port()
        self.token = token
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = Path(tempfile.gettempdir()) / f"powersteer-web-test-{self.port}.log"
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
        cmd = [sys.executable, "-m", "tests.web.serve", "--port", str(self.port), "--viser-port", str(self.viser_port),
               "--data-dir", str(self.data_dir)]
        if self.token:
            cmd += ["--token", self.token]
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT, preexec_fn=_die_with_parent if sys.platform == "linux" else None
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
        if getattr(self, "_log", None) is not None:
            self._log.close()


@pytest.fixture(scope="session")
def live_server() -> Iterator[LiveServer]:
    server = LiveServer().start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def playwright_session() -> Iterator[Any]:
    """The one Playwright of the test session (its sync API allows only one per process)."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found: install Debian's chromium (apt-get install -y chromium) to run browser tests")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


def launch_chromium(playwright: Any, *extra_args: str) -> Any:
    """Debian's Chromium, headless, with the flags this machine needs (and any extra ones)."""
    return playwright.chromium.launch(executable_path=str(CHROMIUM), args=[*CHROMIUM_ARGS, *extra_args])


@pytest.fixture(scope="session")
def browser(playwright_session: Any) -> Iterator[Any]:
    b = launch_chromium(playwright_session)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture()
def page(browser: Any) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = context.new_page()
    pg.console_errors = []  # type: ignore[attr-defined]

    def on_console(msg: Any) -> None:
        if msg.type == "error":
            pg.console_errors.append((msg.text, (msg.location or {}).get("url", "")))  # type: ignore[attr-defined]

    pg.on("console", on_console)
    pg.on("pageerror", lambda exc: pg.console_errors.append((f"pageerror: {exc}", "")))  # type: ignore[attr-defined]
    try:
        yield pg
    finally:
        context.close()


@pytest.fixture(scope="session")
def screenshots() -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    return SCREENSHOTS


def viser_camera_message() -> bytes:
    """What a browser sends first on the view's websocket: its camera.

    viser counts a client as connected (get_clients, on_client_connect, per-client controls) only
    after this message, so a raw websocket client that stands for a browser tab must send it.
    """
    import msgspec
    from viser._messages import ViewerCameraMessage

    message = ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.6, 1.3, 1.2), fov=1.0, near=0.01, far=100.0,
        image_height=900, image_width=1280, look_at=(0.0, 0.0, 0.55), up_direction=(0.0, 0.0, 1.0),
    )
    return msgspec.msgpack.encode(message.as_serializable_dict())
