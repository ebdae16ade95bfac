"""The dashboard page in headless Chromium against the real server (uvicorn + LoopRunner + sim)."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import pytest

from controller.assist import DEFAULT_OMEGA_C_HZ

from server.process_sessions import alive
from tests.server.processes import wait_for
from server.live_server import LiveServer

# Console errors Chromium logs for HTTP statuses the page handles on purpose.
EXPECTED_RESOURCE_ERRORS = ("/api/experiments",)


def unexpected_errors(page: Any, also_allowed: tuple[str, ...] = ()) -> list[tuple[str, str]]:
    allowed = EXPECTED_RESOURCE_ERRORS + also_allowed
    return [
        (text, url)
        for text, url in page.console_errors
        if not (text.startswith("Failed to load resource") and any(a in url for a in allowed))
    ]


def open_dashboard(page: Any, server: LiveServer, with_token: bool = True) -> None:
    page.goto(server.url + "/")
    page.wait_for_function("document.getElementById('s-t_s').textContent !== '—'", timeout=15_000)
    if with_token and server.token:
        page.fill("#token", server.token)
        page.dispatch_event("#token", "change")


def reset_config(server: LiveServer) -> None:
    # the bike at rest first, so no test inherits another's motion (POST /api/sim/rest latches; the reset leaves it)
    assert server.http.post("/api/sim/rest", headers=server.auth).status_code == 200
    server.http.post("/api/reset", headers=server.auth)
    r = server.http.patch(
        "/api/config",
        json={"omega_c_hz": DEFAULT_OMEGA_C_HZ, "assist_mode": "dob", "spring": "B", "proportional_gain": 1.0},
        headers=server.auth,
    )
    assert r.status_code == 200, r.text


def test_dashboard_loads_without_console_errors(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server, with_token=False)
    page.wait_for_selector("#verdict.stable", timeout=15_000)
    page.wait_for_function("!document.getElementById('experiments').textContent.includes('checking')")
    # The Bode canvas has been drawn on (some non-transparent pixels).
    drawn = page.evaluate(
        """() => { const c = document.getElementById('bode'); const d = c.getContext('2d')
                  .getImageData(0, 0, c.width, c.height).data; let n = 0;
                  for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n; }"""
    )
    assert drawn > 1000
    t0 = float(page.text_content("#s-t_s"))
    page.wait_for_function(f"parseFloat(document.getElementById('s-t_s').textContent) > {t0}", timeout=5_000)
    assert page.get_attribute("#view-link", "href") == live_server.view_url
    page.screenshot(path=str(screenshots / "dashboard.png"), full_page=True)
    page.set_viewport_size({"width": 390, "height": 844})
    page.wait_for_timeout(300)
    page.screenshot(path=str(screenshots / "dashboard_phone.png"), full_page=True)
    assert unexpected_errors(page) == []


def test_omega_change_in_page_reaches_api(page: Any, live_server: LiveServer) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server)
    page.wait_for_function("document.getElementById('f-omega_c_hz').value === '3'")
    page.fill("#f-omega_c_hz", "4")
    page.wait_for_selector("#verdict.stable")
    page.click("#apply")
    page.wait_for_function("document.getElementById('apply-result').textContent.startsWith('applied')", timeout=10_000)
    assert live_server.http.get("/api/config").json()["omega_c_hz"] == pytest.approx(4.0)
    assert unexpected_errors(page) == []


def test_the_bicycle_law_is_set_up_and_followed_in_page(page: Any, live_server: LiveServer) -> None:
    """Its schedule and load are configuration like any field, and the page shows which law is in force."""
    reset_config(live_server)
    open_dashboard(page, live_server)
    page.wait_for_function("document.getElementById('f-omega_c_hz').value === '3'")
    page.wait_for_function("document.getElementById('bicycle-state').textContent.startsWith('not running')", timeout=5_000)
    page.select_option("#f-assist_mode", "bicycle")
    page.fill("#f-handover_speed_m_s", "2")
    page.select_option("#f-estimate_load", "false")
    page.fill("#f-seat_load_kg", "8")
    page.click("#apply")
    page.wait_for_function("document.getElementById('apply-result').textContent.startsWith('applied')", timeout=60_000)
    body = live_server.http.get("/api/config").json()
    assert (body["assist_mode"], body["handover_speed_m_s"], body["estimate_load"], body["seat_load_kg"]) == ("bicycle", 2.0, False, 8.0)
    # the standstill rig does not roll: the standstill law is in force, with the configured load
    page.wait_for_function("document.getElementById('bicycle-state').textContent.includes('standstill law')", timeout=10_000)
    assert "load 8.0 kg" in page.text_content("#bicycle-state")
    reset_config(live_server)
    assert unexpected_errors(page) == []


def test_write_without_token_is_refused_in_page(page: Any, live_server: LiveServer) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server, with_token=False)
    page.wait_for_function("document.getElementById('f-omega_c_hz').value === '3'")
    page.fill("#f-omega_c_hz", "3.5")
    page.click("#apply")
    page.wait_for_selector("#apply-result.refused")
    assert "401" in page.text_content("#apply-result")
    assert live_server.http.get("/api/config").json()["omega_c_hz"] == pytest.approx(DEFAULT_OMEGA_C_HZ)


def test_rest_change_appears_in_page(page: Any, live_server: LiveServer) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server)
    page.wait_for_function("document.getElementById('f-omega_c_hz').value === '3'")
    r = live_server.http.patch("/api/config", json={"omega_c_hz": 3.25}, headers=live_server.auth)
    assert r.status_code == 200, r.text
    page.wait_for_function("document.getElementById('f-omega_c_hz').value === '3.25'", timeout=5_000)
    assert "3.25" in page.text_content("#running-config")


def test_refused_unstable_change_shows_reason(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server)
    page.wait_for_function("document.getElementById('f-omega_c_hz').value === '3'")
    page.select_option("#f-assist_mode", "dob")
    page.fill("#f-omega_c_hz", "25")
    # The analysis flags it before anything is sent.
    page.wait_for_selector("#verdict.unstable", timeout=10_000)
    assert "least-stable pole" in page.text_content("#verdict")
    page.click("#apply")
    page.wait_for_selector("#apply-result.refused", timeout=10_000)
    text = page.text_content("#apply-result")
    assert "409" in text and "least-stable pole" in text
    assert live_server.http.get("/api/config").json()["omega_c_hz"] == pytest.approx(DEFAULT_OMEGA_C_HZ)
    page.screenshot(path=str(screenshots / "dashboard_refused.png"), full_page=True)
    assert unexpected_errors(page, also_allowed=("/api/config",)) == []


# --- the E-STOP button and the e-stop port -------------------------------------------------------


def _port(server: LiveServer) -> dict[str, Any]:
    info = server.http.get("/api/status").json()["loop"]["estop_port"]
    assert info is not None
    return dict(info)


def _estop_routes(server: LiveServer) -> list[str]:
    """The routes of the e-stops audited so far, oldest first."""
    return [e["cause"] for e in server.http.get("/api/status").json()["events"]
            if e["kind"] == "write" and "/api/estop" in e["cause"]]


def _through_the_port(page: Any, server: LiveServer, audited_before: int) -> None:
    """The page's E-STOP was applied through the e-stop port (its answer, the loop's cause, the audit)."""
    page.wait_for_function("document.getElementById('apply-result').textContent.includes('through the e-stop port')",
                           timeout=10_000)
    safety = server.http.get("/api/status").json()["safety"]
    assert safety["safe_state"] is True and safety["detail"] == "e-stop port: dashboard e-stop", safety
    wait_for(lambda: len(_estop_routes(server)) > audited_before, 5.0, "the e-stop's audit event")
    assert _estop_routes(server)[audited_before:] == ["POST /api/estop (e-stop port)"]  # and none through REST


def test_after_the_port_process_is_killed_the_button_uses_its_replacement(page: Any, live_server: LiveServer) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server)
    before = _port(live_server)
    page.wait_for_function(f"ui.estopPort === {before['port']}", timeout=10_000)
    os.kill(before["pid"], signal.SIGKILL)
    wait_for(lambda: _port(live_server)["alive"] and _port(live_server)["pid"] != before["pid"], 10.0,
             "a new e-stop port process")  # a hang detector, not a timing bar
    after = _port(live_server)
    assert after["url"] == before["url"] and not alive(before["pid"])
    page.wait_for_function(f"ui.estopPort === {after['port']}", timeout=10_000)  # the page read the status again
    audited = len(_estop_routes(live_server))
    page.click("#estop")
    _through_the_port(page, live_server, audited)
    assert live_server.http.post("/api/reset", headers=live_server.auth).json()["safe_state"] is False


def test_a_port_request_that_fails_reads_the_port_again_before_falling_back(page: Any, live_server: LiveServer) -> None:
    """The first e-stop to the port fails at once (as the one in flight when its process died): the
    page reads the port from GET /api/status again and sends it there, not through REST."""
    reset_config(live_server)
    port = _port(live_server)["port"]
    seen: list[str] = []  # in order: "post" (to the port), "status" (GET /api/status) once the first post was made

    def first_post_fails(route: Any) -> None:
        if route.request.method == "POST":
            seen.append("post")
            if seen.count("post") == 1:
                route.abort()
                return
        route.continue_()

    page.route(f"http://127.0.0.1:{port}/**", first_post_fails)
    open_dashboard(page, live_server)
    page.wait_for_function(f"ui.estopPort === {port}", timeout=10_000)
    page.on("request", lambda r: seen.append("status") if r.url.endswith("/api/status") and "post" in seen else None)
    audited = len(_estop_routes(live_server))
    page.click("#estop")
    _through_the_port(page, live_server, audited)
    tried = [k for k in seen if k == "post"]
    assert len(tried) == 2 and "status" in seen[seen.index("post"):seen.index("post", seen.index("post") + 1)], seen
    assert live_server.http.post("/api/reset", headers=live_server.auth).json()["safe_state"] is False
