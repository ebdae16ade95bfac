"""The dashboard's experiments panel in headless Chromium against the real server."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from server.live_server import LiveServer
from tests.web.test_dashboard import open_dashboard, reset_config, unexpected_errors


def test_experiment_started_from_the_page_runs_and_offers_its_recording(
    page: Any, live_server: LiveServer, screenshots: Path
) -> None:
    reset_config(live_server)
    before = {run["id"] for run in live_server.http.get("/api/experiments").json()}
    open_dashboard(page, live_server)
    page.select_option("#exp-condition", "1")
    page.fill("#exp-duration", "1")
    page.uncheck("#exp-realtime")
    page.click("#exp-start")
    page.wait_for_function("document.getElementById('exp-result').textContent.startsWith('started')", timeout=15_000)
    page.wait_for_function(
        "[...document.querySelectorAll('#experiments .exp-run[data-status=\"done\"]')].length > 0", timeout=90_000
    )
    done = [el.get_attribute("data-id") for el in page.query_selector_all("#experiments .exp-run[data-status='done']")]
    new = [run_id for run_id in done if run_id not in before]
    assert new, "the run started from the page is listed as done"
    run_id = new[0]
    csv = live_server.http.get(f"/api/experiments/{run_id}/data.csv")
    assert csv.status_code == 200
    lines = csv.text.splitlines()
    assert lines[0].startswith("t_s,theta_h_rad")
    assert len(lines) > 900  # ≈ 1 s at 1 kHz, every tick
    assert live_server.http.get(f"/api/experiments/{run_id}/data.mcap").content[:5] == b"\x89MCAP"
    page.screenshot(path=str(screenshots / "dashboard_experiments.png"), full_page=True)
    assert not unexpected_errors(page)


def test_experiment_without_token_is_refused_in_the_page(page: Any, live_server: LiveServer) -> None:
    assert live_server.token  # the session server requires one
    open_dashboard(page, live_server, with_token=False)
    page.click("#exp-start")
    page.wait_for_function("document.getElementById('exp-result').textContent.includes('401')", timeout=15_000)
    assert not unexpected_errors(page, also_allowed=("/api/experiments",))
