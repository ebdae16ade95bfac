"""The live viser view in headless Chromium against the real server (its sim running)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.web.conftest import LiveServer


def field(page: Any, label: str) -> Any:
    """The input of the viser GUI row labelled `label`."""
    return page.locator(
        f"xpath=//label[normalize-space(text())='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
    ).first


def open_view(page: Any, server: LiveServer) -> None:
    page.goto(server.view_url)
    field(page, "sim time (s)").wait_for(timeout=20_000)
    page.wait_for_function(
        """() => [...document.querySelectorAll('input')].some(i => /^\\d+\\.\\d\\d$/.test(i.value))""",
        timeout=20_000,
    )


def test_view_connects_and_values_change(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    open_view(page, live_server)
    sim_time = field(page, "sim time (s)")
    theta = field(page, "θ_H (deg)")
    t0, th0 = float(sim_time.input_value()), theta.input_value()
    page.wait_for_timeout(1500)
    t1, th1 = float(sim_time.input_value()), theta.input_value()
    assert t1 > t0 + 0.5, (t0, t1)
    assert th1 != th0
    # The charts are drawn (uPlot canvases present).
    assert page.locator("canvas").count() >= 4  # three charts + the 3-D scene
    page.screenshot(path=str(screenshots / "view.png"))


def test_view_controls_need_token_and_apply_through_runner(page: Any, live_server: LiveServer) -> None:
    httpx.patch(live_server.url + "/api/config", json={"omega_c_hz": 8.0, "assist_mode": "dob"}, headers=live_server.auth)
    open_view(page, live_server)
    omega = field(page, "ω_c (Hz)")
    assert omega.is_disabled()
    field(page, "token").fill("wrong")
    page.wait_for_timeout(300)
    assert omega.is_disabled()
    field(page, "token").fill(live_server.token)
    page.wait_for_function(
        """() => { const l = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'ω_c (Hz)');
                  const i = l && l.closest('.mantine-Flex-root').querySelector('input'); return i && !i.disabled; }""",
        timeout=5_000,
    )
    # A REST change shows up in the view's control.
    assert httpx.patch(live_server.url + "/api/config", json={"omega_c_hz": 9.5}, headers=live_server.auth).status_code == 200
    page.wait_for_function(
        """() => { const l = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'ω_c (Hz)');
                  return l.closest('.mantine-Flex-root').querySelector('input').value === '9.5'; }""",
        timeout=5_000,
    )
    # A change from the view goes through the runner (visible over REST).
    omega.fill("7.5")
    page.wait_for_timeout(300)
    page.get_by_role("button", name="Apply").click()
    page.wait_for_function("document.body.innerText.includes('applied omega_c_hz')", timeout=5_000)
    assert httpx.get(live_server.url + "/api/config").json()["omega_c_hz"] == pytest.approx(7.5)
    # An unstable change is refused and the guard's reason is shown.
    omega.fill("25")
    page.wait_for_timeout(300)
    page.get_by_role("button", name="Apply").click()
    page.wait_for_function("document.body.innerText.includes('least-stable pole')", timeout=5_000)
    assert "409" in page.inner_text("body")
    assert httpx.get(live_server.url + "/api/config").json()["omega_c_hz"] == pytest.approx(7.5)
