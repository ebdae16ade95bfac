"""The dashboard's identification and sweeps panel in headless Chromium against the real server:
Identify runs a spring identification on the batch engine, its result is listed with its plot,
and "Save as parameter set" stores it; Run sweep runs a two-knob sweep whose heat map loads."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from server.live_server import LiveServer
from tests.web.test_dashboard import open_dashboard, unexpected_errors

SAVED = "web_identified_spring"


def test_identify_then_save_the_result_as_a_parameter_set(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    live_server.http.delete(f"/api/parameter-sets/{SAVED}", headers=live_server.auth)
    open_dashboard(page, live_server)
    page.select_option("#id-kind", "spring")
    page.click("#id-start")
    page.wait_for_selector("#id-result.ok", timeout=15_000)
    run_id = page.text_content("#id-result").split()[1]
    item = f"#identifications li[data-id='{run_id}'][data-status='done']"
    page.wait_for_selector(item, timeout=120_000)
    # the identified k is in the table, with the twist plot linked
    body = live_server.http.get(f"/api/identification/{run_id}").json()
    k = body["parameters"]["k_nm_per_rad"]["value"]
    assert 20.0 < k < 50.0, body["parameters"]
    assert page.locator(f"{item} a", has_text="twist plot").count() == 1
    assert page.locator(f"{item} a", has_text="frequency response").count() == 0  # no chirp in a spring test
    assert "k_nm_per_rad" in page.text_content(f"{item} table")
    page.fill(f"{item} .id-save-name", SAVED)
    page.click(f"{item} button")
    page.wait_for_function("document.getElementById('id-result').textContent.includes('saved as')", timeout=15_000)
    try:
        saved = live_server.http.get(f"/api/parameter-sets/{SAVED}")
        assert saved.status_code == 200, saved.text
        assert saved.json()["k_nm_per_rad"] == k
        # the same name again is refused, and the page says so
        page.click(f"{item} button")
        page.wait_for_selector("#id-result.refused", timeout=15_000)
        assert "409" in page.text_content("#id-result")
    finally:
        live_server.http.delete(f"/api/parameter-sets/{SAVED}", headers=live_server.auth)
    page.screenshot(path=str(screenshots / "dashboard-identification.png"), full_page=True)
    assert unexpected_errors(page, also_allowed=("/api/parameter-sets",)) == []


def test_a_two_knob_sweep_runs_and_shows_its_heat_map(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    open_dashboard(page, live_server)
    page.select_option("#sw-condition", "2")
    page.fill("#sw-duration", "1.5")
    page.select_option("#sw-knob1", "mass_kg")
    page.fill("#sw-values1", "0, 10")
    page.select_option("#sw-knob2", "tyre_torsional_stiffness_nm_per_rad")
    page.fill("#sw-values2", "20, 40")
    page.click("#sw-start")
    page.wait_for_selector("#sw-result.ok", timeout=15_000)
    assert "(4 points)" in page.text_content("#sw-result")
    sweep_id = page.text_content("#sw-result").split()[1]
    item = f"#sweeps li[data-id='{sweep_id}'][data-status='done']"
    page.wait_for_selector(item, timeout=180_000)
    page.wait_for_function(f"(() => {{ const i = document.querySelector(\"{item} img\"); return i && i.complete && i.naturalWidth > 0; }})()",
                           timeout=30_000)
    rows = live_server.http.get(f"/api/sweeps/{sweep_id}").json()["rows"]
    assert sorted((r["mass_kg"], r["tyre_torsional_stiffness_nm_per_rad"]) for r in rows) == [(0, 20), (0, 40), (10, 20), (10, 40)]
    # a bad value is the server's 422, shown on the page; nothing starts
    before = len(live_server.http.get("/api/sweeps").json())
    page.fill("#sw-values1", "heavy")
    page.select_option("#sw-knob2", "")
    page.click("#sw-start")
    page.wait_for_selector("#sw-result.refused", timeout=15_000)
    assert "422" in page.text_content("#sw-result")
    assert len(live_server.http.get("/api/sweeps").json()) == before
    page.screenshot(path=str(screenshots / "dashboard-sweep.png"), full_page=True)
    assert unexpected_errors(page, also_allowed=("/api/sweeps",)) == []
