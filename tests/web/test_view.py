"""The live viser view in headless Chromium against the real server (its sim running)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from server.live_server import LiveServer
from web.view import viser_camera_message


def field(page: Any, label: str) -> Any:
    """The input of the viser GUI row labelled `label`."""
    return page.locator(
        f"xpath=//label[normalize-space(.)='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
    ).first


def open_view(page: Any, server: LiveServer) -> None:
    page.set_viewport_size({"width": 1000, "height": 760})  # software WebGL: fewer pixels, faster paints
    page.goto(server.view_url)
    field(page, "sim time (s)").wait_for(timeout=20_000)
    page.wait_for_function(
        """() => [...document.querySelectorAll('input')].some(i => /^\\d+\\.\\d\\d$/.test(i.value))""",
        timeout=20_000,
    )


def test_view_connects_and_values_change(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    live_server.http.post("/api/reset", headers=live_server.auth)
    open_view(page, live_server)
    sim_time = field(page, "sim time (s)")
    theta = field(page, "θ_H (deg)")
    t0, th0 = float(sim_time.input_value()), theta.input_value()
    # Values keep changing while the sim runs (polled: a loaded CI box may paint slowly).
    page.wait_for_function(
        """([t0, th0]) => { const get = (name) => { const l = [...document.querySelectorAll('label')]
                 .find(l => l.textContent.trim() === name);
               return l.closest('.mantine-Flex-root').querySelector('input').value; };
               return parseFloat(get('sim time (s)')) > t0 + 0.5 && get('θ_H (deg)') !== th0; }""",
        arg=[t0, th0],
        timeout=15_000,
    )
    assert float(sim_time.input_value()) > t0 + 0.5
    # The charts are drawn (uPlot canvases present).
    assert page.locator("canvas").count() >= 4  # three charts + the 3-D scene
    page.screenshot(path=str(screenshots / "view.png"))


@pytest.mark.slow
def test_view_controls_need_token_and_apply_through_the_loop(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    live_server.http.patch("/api/config", json={"omega_c_hz": 3.0, "assist_mode": "dob"}, headers=live_server.auth)
    open_view(page, live_server)
    omega = field(page, "ω_c (Hz)")
    assert omega.is_disabled()
    field(page, "token").fill("wrong")
    page.wait_for_timeout(300)
    page.get_by_role("button", name="Unlock").click()
    page.wait_for_function("document.body.innerText.includes('wrong token')", timeout=5_000)
    assert omega.is_disabled()
    field(page, "token").fill(live_server.token)
    page.wait_for_timeout(300)
    assert omega.is_disabled()  # typing alone unlocks nothing: the token is checked on Unlock
    page.get_by_role("button", name="Unlock").click()
    page.wait_for_function(
        """() => { const l = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'ω_c (Hz)');
                  const i = l && l.closest('.mantine-Flex-root').querySelector('input'); return i && !i.disabled; }""",
        timeout=5_000,
    )
    # A REST change shows up in the view's control.
    assert live_server.http.patch("/api/config", json={"omega_c_hz": 3.5}, headers=live_server.auth).status_code == 200
    page.wait_for_function(
        """() => { const l = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'ω_c (Hz)');
                  return l.closest('.mantine-Flex-root').querySelector('input').value === '3.5'; }""",
        timeout=5_000,
    )
    # A change from the view goes through the loop client's guarded path (visible over REST).
    omega.fill("4")
    page.wait_for_timeout(300)
    page.get_by_role("button", name="Apply").click()
    page.wait_for_function("document.body.innerText.includes('applied omega_c_hz')", timeout=5_000)
    assert live_server.http.get("/api/config").json()["omega_c_hz"] == pytest.approx(4.0)
    # An unstable change is refused and the guard's reason is shown.
    omega.fill("25")
    # The pending edit is analysed before Apply …
    page.wait_for_function("document.body.innerText.includes('pending change: UNSTABLE')", timeout=10_000)
    page.get_by_role("button", name="Apply").click()
    page.wait_for_function("document.body.innerText.includes('least-stable pole')", timeout=5_000)
    body = page.inner_text("body")
    assert "Refused" in body and "would be unstable" in body  # the guard's own words, not an HTTP code
    assert live_server.http.get("/api/config").json()["omega_c_hz"] == pytest.approx(4.0)
    page.screenshot(path=str(screenshots / "view_refused.png"))


def test_view_traffic_per_client_is_bounded(live_server: LiveServer) -> None:
    """A plain websocket client (no browser) receives a bounded, steady stream (see web.view)."""
    import asyncio
    import time

    import viser
    import websockets

    async def measure(seconds: float) -> tuple[float, float]:
        async with websockets.connect(
            f"ws://127.0.0.1:{live_server.view_port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
            compression=None,
        ) as ws:
            await ws.send(viser_camera_message())  # a browser's first message; the view sends nothing to no one
            settle = time.perf_counter() + 1.0
            while time.perf_counter() < settle:  # initial scene/GUI burst
                try:
                    await asyncio.wait_for(ws.recv(), timeout=0.2)
                except TimeoutError:
                    pass
            frames, largest = 0, 0
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < seconds or frames == 0:
                try:
                    message = await asyncio.wait_for(ws.recv(), timeout=0.5)
                    frames += 1
                    largest = max(largest, len(message))
                except TimeoutError:
                    assert time.perf_counter() - t0 < 20.0, "no update from the view"
            return frames, largest

    # Playwright's sync API owns this thread's event loop: measure on a thread of our own.
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        frames, largest = pool.submit(lambda: asyncio.run(measure(2.0))).result(timeout=60)
    # The stream flows to a client that is not a browser, in bounded messages. Its rates (20–60 Hz,
    # 10 kB/s–1 MB/s) depend on the machine's speed: measured in benchmarks/view_traffic.py, not here.
    assert frames >= 1
    assert largest < 1_000_000, largest
