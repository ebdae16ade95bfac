"""Fixtures for the web tests: the real server (uvicorn on loopback ports, in a child process:
server.live_server.LiveServer, which the view benchmark uses too) and headless Chromium.

The browser tests skip, with the reason, when /usr/bin/chromium is absent
(CI: `apt-get install -y chromium`). Screenshots go to artifacts/screenshots/.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any
from collections.abc import Iterator

import pytest

from server.live_server import CHROMIUM, LiveServer, launch_chromium

REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO / "artifacts" / "screenshots"
TOKEN = "web-test-token"


@pytest.fixture(scope="session")
def live_server() -> Iterator[LiveServer]:
    server = LiveServer(token=TOKEN).start()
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

