"""Fixtures: a real uvicorn server on an ephemeral loopback port, in a thread, with a real httpx
client; the server starts its loop as a real process of its own, as deployed."""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Callable

import httpx
import pytest
import uvicorn

from server.api.app import create_app
from server.api.settings import Settings
from server.loop.client import LoopClient


@dataclass
class LiveServer:
    """A running server: base URL, the app, its loop client, an httpx client, the settings in force."""

    url: str
    app: Any
    client: httpx.Client
    settings: Settings

    @property
    def loop(self) -> LoopClient:
        loop = self.app.state.loop
        assert loop is not None
        return loop

    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.settings.token}"} if self.settings.token else {}


def start_server(settings: Settings, tcp_nodelay: bool = False) -> tuple[LiveServer, Callable[[], None]]:
    """Serve create_app(settings) on 127.0.0.1:<ephemeral> (whatever settings.host says — never off loopback).

    `tcp_nodelay`: the accepted connections send without Nagle's delay (they inherit it from this
    socket; uvicorn does not set it on sockets it is given): without it each request on a kept-alive
    connection waits ≈ 40 ms for the client's delayed ACK — what a client making many requests
    (the schemathesis fuzz) notices."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if tcp_nodelay:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    app = create_app(settings.model_copy(update={"port": port}))  # the app knows the port it is served on
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))

    def serve() -> None:
        try:
            server.run(sockets=[sock])
        except SystemExit:  # uvicorn exits when the lifespan's start-up fails; start_server reports it
            pass

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60.0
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
        "estop_port": 0,  # ephemeral: a fixed port would collide between test servers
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
