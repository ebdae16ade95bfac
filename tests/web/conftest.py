"""Fixtures for the web tests: the real server (uvicorn on loopback ports) and headless Chromium.

The browser tests skip, with the reason, when /usr/bin/chromium is absent
(CI: `apt-get install -y chromium`). Screenshots go to artifacts/screenshots/.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path
from typing import Any, Iterator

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
SCREENSHOTS = Path(__file__).resolve().parents[2] / "artifacts" / "screenshots"
TOKEN = "web-test-token"


def free_port() -> int:
    """An unused loopback TCP port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveServer:
    """The real app (server.main.create_app + web.dashboard.router) under uvicorn in a thread."""

    def __init__(self, token: str | None = TOKEN) -> None:
        import uvicorn

        from server.main import create_app
        from server.settings import Settings
        from web.dashboard import router

        self.port = free_port()
        self.viser_port = free_port()
        self.token = token
        self.settings = Settings(host="127.0.0.1", port=self.port, viser_port=self.viser_port, token=token)
        self.app = create_app(self.settings)
        if not any(getattr(r, "path", None) == "/view-info" for r in self.app.routes):
            self.app.include_router(router)  # until server.main includes it itself
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="uvicorn-test", daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def view_url(self) -> str:
        return f"http://127.0.0.1:{self.view_port}/"

    @property
    def view_port(self) -> int:
        view = getattr(self.app.state, "view", None)
        return int(view.port) if view is not None and getattr(view, "port", None) else self.viser_port

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def start(self) -> "LiveServer":
        self.thread.start()
        deadline = time.monotonic() + 20.0
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10.0)


@pytest.fixture(scope="session")
def live_server() -> Iterator[LiveServer]:
    server = LiveServer().start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found: install Debian's chromium (apt-get install -y chromium) to run browser tests")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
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
