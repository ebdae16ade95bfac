"""The dashboard's tuning map in headless Chromium against the real server: Compute map runs a
forced sweep of condition 3 over ω_c × J_T (and condition 2 for the no-assist baseline), every cell
carries the guard's worst-case margin, and a click on a cell proposes that tuning in the candidate form."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from server.live_server import LiveServer
from tests.web.test_dashboard import open_dashboard, reset_config, unexpected_errors

OMEGAS, INERTIAS = [1, 2, 3, 4, 5], [0.2, 0.4, 0.6, 0.787]
"""The map's grid (web/static/tuning_map.js)."""
LEFT, TOP, RIGHT, BOTTOM = 70, 10, 10, 40
"""The map's margins in canvas pixels (tuning_map.js `geometry`)."""


def _painted(page: Any) -> int:
    return int(page.evaluate(
        """() => { const c = document.getElementById('tmap'); const d = c.getContext('2d')
                  .getImageData(0, 0, c.width, c.height).data; let n = 0;
                  for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n; }"""))


@pytest.mark.slow
def test_the_map_colours_every_cell_and_a_click_proposes_it(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server)
    page.wait_for_function("document.getElementById('t-omega_c_hz').value !== ''", timeout=15_000)
    before = len(live_server.http.get("/api/sweeps").json())
    page.click("#tmap-compute")
    page.wait_for_function("document.getElementById('tmap-status').textContent.startsWith('sweep ')", timeout=240_000)
    assert _painted(page) > 5000
    # the sweep behind it: the whole grid, forced so every point ran, each with the guard's margin
    sweeps = live_server.http.get("/api/sweeps").json()
    assert len(sweeps) == before + 2
    map_id = page.text_content("#tmap-status").split()[1]
    rows = live_server.http.get(f"/api/sweeps/{map_id}").json()["rows"]
    assert sorted((r["omega_c_hz"], r["target_inertia_kgm2"]) for r in rows) == sorted((w, j) for w in OMEGAS for j in INERTIAS)
    assert all(r["ran"] and isinstance(r["guard_margin"], float) for r in rows)
    assert all((r["guard_margin"] > 0) >= r["stable"] for r in rows)  # stable implies a positive margin
    # the lightest felt bar at the highest cut-off is outside the envelope: the guard says so
    lightest = next(r for r in rows if (r["omega_c_hz"], r["target_inertia_kgm2"]) == (5, 0.2))
    assert lightest["stable"] is False and lightest["guard_margin"] <= 0
    # colour by reduction redraws; a click on the cell (2 Hz, 0.6 kg·m²) proposes it
    page.select_option("#tmap-by", "reduction")
    w_css, h_css, w_px, h_px = page.eval_on_selector(
        "#tmap", "c => { const r = c.getBoundingClientRect(); return [r.width, r.height, c.width, c.height]; }")
    cell_w, cell_h = (w_px - LEFT - RIGHT) / len(OMEGAS), (h_px - TOP - BOTTOM) / len(INERTIAS)
    i, j = OMEGAS.index(2), INERTIAS.index(0.6)
    px, py = LEFT + (i + 0.5) * cell_w, TOP + (len(INERTIAS) - 1 - j + 0.5) * cell_h
    page.locator("#tmap").click(position={"x": px * w_css / w_px, "y": py * h_css / h_px})  # scrolls it into view
    page.wait_for_selector("#tmap-result.ok", timeout=10_000)
    assert page.input_value("#t-omega_c_hz") == "2" and page.input_value("#t-target_inertia_kgm2") == "0.6"
    # proposing is not applying: the running configuration is unchanged
    assert live_server.http.get("/api/config").json()["omega_c_hz"] != 2
    page.screenshot(path=str(screenshots / "dashboard-tuning-map.png"), full_page=True)
    assert unexpected_errors(page) == []
