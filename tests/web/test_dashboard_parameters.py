"""The dashboard's parameter-sets panel in headless Chromium against the real server: it lists the sets,
shows the chosen one beside the running model, plots the loop with each, and Switch changes the
controller's model (GET /api/config parameter_set) or shows the stability guard's refusal."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.assist import DEFAULT_TARGET_DAMPING_NMS_PER_RAD, DEFAULT_TARGET_INERTIA_KGM2
from server.live_server import LiveServer
from tests.web.test_dashboard import open_dashboard, reset_config, unexpected_errors

TABLE_I = {"k_nm_per_rad": 33.6805, "J_H_kgm2": 0.783815, "C_H_nms_per_rad": 0.340948, "f_H_nm": 0.269411,
           "J_M_kgm2": 0.002975, "C_M_nms_per_rad": 0.002530, "f_M_nm": 0.095591}
"""The paper's Table I (spring B), as printed."""
STIFFER = {**TABLE_I, "k_nm_per_rad": 25.0, "f_H_nm": 0.2, "f_M_nm": 0.08}
"""Another spring and friction: at the default tuning the stability guard accepts it."""
LIGHT = {**TABLE_I, "J_H_kgm2": 0.5}
"""A much lighter handlebar: the guard refuses it under a chosen target heavier than that bar."""


def _config(server: LiveServer) -> dict[str, Any]:
    return server.http.get("/api/config").json()


@pytest.fixture()
def saved_sets(live_server: LiveServer) -> Iterator[None]:
    reset_config(live_server)
    back = {"parameter_set": "table_I", "target_inertia_kgm2": DEFAULT_TARGET_INERTIA_KGM2,
            "target_damping_nms_per_rad": DEFAULT_TARGET_DAMPING_NMS_PER_RAD, "force": True}
    assert live_server.http.patch("/api/config", json=back, headers=live_server.auth).status_code == 200
    for name, values in (("web_stiffer", STIFFER), ("web_light", LIGHT)):
        r = live_server.http.post("/api/parameter-sets", json={"name": name, **values, "overwrite": True}, headers=live_server.auth)
        assert r.status_code == 201, r.text
    try:
        yield
    finally:
        assert live_server.http.patch("/api/config", json=back, headers=live_server.auth).status_code == 200
        for name in ("web_stiffer", "web_light"):
            live_server.http.delete(f"/api/parameter-sets/{name}", headers=live_server.auth)


def _drawn_pixels(page: Any, canvas_id: str) -> int:
    return int(page.evaluate(
        """(id) => { const c = document.getElementById(id); const d = c.getContext('2d')
                  .getImageData(0, 0, c.width, c.height).data; let n = 0;
                  for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n; }""", canvas_id))


def test_the_panel_lists_the_sets_and_switch_changes_the_running_set(
    page: Any, live_server: LiveServer, saved_sets: None, screenshots: Path
) -> None:
    open_dashboard(page, live_server)
    page.wait_for_function("[...document.querySelectorAll('#ps-choice option')].some(o => o.value === 'web_stiffer')",
                           timeout=15_000)
    names = page.eval_on_selector_all("#ps-choice option", "os => os.map(o => o.value)")
    assert {"table_I", "table_I_spring_A", "table_I_no_load", "web_stiffer", "web_light"} <= set(names)
    assert page.text_content("#ps-running") == "table_I"
    page.select_option("#ps-choice", "web_stiffer")
    # the values side by side, with the difference
    page.wait_for_function("document.getElementById('ps-chosen-head').textContent === 'web_stiffer'")
    k_row = page.eval_on_selector("tr[data-parameter='k_nm_per_rad']", "r => [...r.cells].map(c => c.textContent)")
    assert k_row[1] == "33.68" and k_row[2] == "25.00"
    assert k_row[3].startswith("-8.68") and "-25.8 %" in k_row[3]  # 25 − 33.6805, relative to the running k
    j_row = page.eval_on_selector("tr[data-parameter='J_H_kgm2']", "r => [...r.cells].map(c => c.textContent)")
    assert j_row[3] == "0"  # same handlebar
    # the loop with each set, and how far apart they are
    page.wait_for_function("document.getElementById('ps-bode-diff').textContent.includes('dB')", timeout=15_000)
    assert _drawn_pixels(page, "ps-bode") > 1000
    page.screenshot(path=str(screenshots / "dashboard_parameters.png"), full_page=True)
    # Switch: the controller's model is that set now
    page.click("#ps-switch")
    page.wait_for_function("document.getElementById('ps-result').textContent.startsWith('switched')", timeout=15_000)
    config = _config(live_server)
    assert config["parameter_set"] == "web_stiffer" and config["plant"] == STIFFER
    page.wait_for_function("document.getElementById('ps-running').textContent === 'web_stiffer'", timeout=10_000)
    assert page.is_disabled("#ps-switch")  # the chosen set is the running one
    # a set the guard refuses: its refusal in the page, the running set unchanged. Under the shipped
    # (unassisted) target every set is accepted, because that target follows the model; a felt
    # handlebar the user chose stays, and with the lighter bar of web_light the DOB would render
    # more inertia than there is. (The chosen target is itself outside the envelope: forced.)
    chosen = {"target_inertia_kgm2": 0.6, "target_damping_nms_per_rad": 0.3, "force": True}
    assert live_server.http.patch("/api/config", json=chosen, headers=live_server.auth).status_code == 200
    page.select_option("#ps-choice", "web_light")
    page.click("#ps-switch")
    page.wait_for_function("document.getElementById('ps-result').textContent.includes('409')", timeout=15_000)
    assert "refused" in page.text_content("#ps-result")
    assert _config(live_server)["parameter_set"] == "web_stiffer"
    assert not unexpected_errors(page, also_allowed=("/api/config",))


def test_switch_without_token_is_refused_in_the_page(page: Any, live_server: LiveServer, saved_sets: None) -> None:
    assert live_server.token  # the session server requires one
    open_dashboard(page, live_server, with_token=False)
    page.wait_for_function("[...document.querySelectorAll('#ps-choice option')].some(o => o.value === 'web_stiffer')",
                           timeout=15_000)
    page.select_option("#ps-choice", "web_stiffer")
    page.click("#ps-switch")
    page.wait_for_function("document.getElementById('ps-result').textContent.includes('401')", timeout=15_000)
    assert _config(live_server)["parameter_set"] == "table_I"
    assert not unexpected_errors(page, also_allowed=("/api/config",))
