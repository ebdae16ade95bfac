"""Fixtures: a real uvicorn server on an ephemeral loopback port, in a thread, with a real httpx client."""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import httpx
import pytest
import uvicorn

from server.lifespan import BackendFactory
from server.main import create_app
from server.runner import LoopRunner
from server.settings import Settings


@dataclass
class LiveServer:
    """A running server: base URL, the app's runner, an httpx client, the settings in force."""

    url: str
    app: Any
    client: httpx.Client
    settings: Settings

    @property
    def runner(self) -> LoopRunner:
        runner = self.app.state.runner
        assert runner is not None
        return runner

    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.settings.token}"} if self.settings.token else {}


def start_server(settings: Settings, backend_factory: BackendFactory | None = None) -> tuple[LiveServer, Callable[[], None]]:
    """Serve create_app(settings) on 127.0.0.1:<ephemeral> (whatever settings.host says — never off loopback)."""
    app = create_app(settings, backend_factory=backend_factory)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10.0
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    url = f"http://127.0.0.1:{port}"
    client = httpx.Client(base_url=url, timeout=10.0)
    live = LiveServer(url=url, app=app, client=client, settings=app.state.settings)

    def stop() -> None:
        client.close()
        server.should_exit = True
        thread.join(10.0)
        sock.close()

    return live, stop


def test_settings(**overrides: Any) -> Settings:
    """Settings for tests: sim backend, DOB (the law most tests are about), no view, generous
    watchdog (CI machines stall)."""
    base: dict[str, Any] = {
        "viser_port": None,
        "watchdog_s": 1.0,
        "port": 0,
        "assist_mode": "dob",
        # Captures of estop/fault tests and any recording go to a fresh temp dir, not ./data.
        "data_dir": Path(tempfile.mkdtemp(prefix="powersteer-test-data-")),
    }
    base.update(overrides)
    return Settings(**base)


test_settings.__test__ = False  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def sim_server() -> Iterator[LiveServer]:
    """One real-time sim server shared by a test module."""
    live, stop = start_server(test_settings())
    try:
        yield live
    finally:
        stop()
