"""The dashboard's slalom panel in headless Chromium against the real server: Run starts custom slalom
sweeps over speed_m_s (one per bike, or one per bike and speed when the duration is the course's), draws
the rider-torque RMS of each bike against speed, and its table carries the sweeps' own numbers; bad
inputs are refused on the page with nothing sent, and a refused request is shown."""

from __future__ import annotations

import json

from pathlib import Path
from typing import Any

import pytest

from server.live_server import LiveServer
from tests.web.test_dashboard import open_dashboard, reset_config, unexpected_errors

BIKES = ["unloaded", "loaded", "bicycle", "sensor"]
"""The panel's bikes (web/static/slalom.js SLALOM_BIKES), the torque-sensor law included (its default)."""


def _painted(page: Any) -> int:
    return int(page.evaluate(
        """() => { const c = document.getElementById('sl-plot'); const d = c.getContext('2d')
                  .getImageData(0, 0, c.width, c.height).data; let n = 0;
                  for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n; }"""))


def _line_pixels(page: Any) -> dict[str, int]:
    """Pixels of the loaded bike's red line and the bicycle law's blue one (slalom.js colours)."""
    return page.evaluate(
        """() => { const c = document.getElementById('sl-plot'); const d = c.getContext('2d')
                  .getImageData(0, 0, c.width, c.height).data; let red = 0, blue = 0;
                  for (let i = 0; i < d.length; i += 4) {
                    if (d[i] > 190 && d[i + 1] < 80 && d[i + 2] < 80) red++;
                    if (d[i] < 80 && d[i + 1] > 90 && d[i + 1] < 130 && d[i + 2] > 190) blue++; }
                  return {red, blue}; }""")


def _table(page: Any) -> list[dict[str, str]]:
    return page.evaluate(
        """() => [...document.querySelectorAll('#sl-rows tr')].map(tr => ({...tr.dataset,
                  text: [...tr.cells].map(c => c.textContent)}))""")


def _sweep_posts(page: Any) -> list[Any]:
    posts: list[Any] = []
    page.on("request", lambda req: posts.append(req) if req.method == "POST" and req.url.endswith("/api/sweeps") else None)
    return posts


def _run(page: Any, load: str, speeds: str, duration: str) -> None:
    page.fill("#sl-load", load)
    page.fill("#sl-speeds", speeds)
    page.fill("#sl-duration", duration)
    page.click("#sl-run")


def _check_against_rest(page: Any, server: LiveServer, speeds: list[float], load: float) -> set[str]:
    rows = _table(page)
    assert len(rows) == len(speeds) * len(BIKES)
    assert sorted((float(r["speed"]), r["bike"]) for r in rows) == sorted((v, b) for v in speeds for b in BIKES)
    ids = set()
    by = {}
    for r in rows:
        sweep = server.http.get(f"/api/sweeps/{r['sweep']}").json()
        assert sweep["status"] == "done"
        ids.add(sweep["id"])
        [rest] = [x for x in sweep["rows"] if x["speed_m_s"] == float(r["speed"])]
        assert rest["ran"] is True, rest
        assert float(r["rms"]) == rest["rider_torque_rms_nm"]  # the very number, not a rounding of it
        assert r["text"][2] == f"{rest['rider_torque_rms_nm']:.2f}"
        by[(float(r["speed"]), r["bike"])] = (rest, r)
    for v in speeds:
        unloaded, loaded = by[(v, "unloaded")][0]["rider_torque_rms_nm"], by[(v, "loaded")][0]["rider_torque_rms_nm"]
        assert loaded > unloaded  # the toddler adds torque
        for law in ("bicycle", "sensor"):
            rest, r = by[(v, law)]
            assert float(r["removed"]) == pytest.approx((loaded - rest["rider_torque_rms_nm"]) / (loaded - unloaded), rel=1e-12)
            assert r["text"][3] == f"{round(100 * float(r['removed']))} %"
        assert "removed" not in by[(v, "unloaded")][1] and "removed" not in by[(v, "loaded")][1]
    return ids


def test_bad_inputs_are_refused_on_the_page_and_send_nothing(page: Any, live_server: LiveServer) -> None:
    open_dashboard(page, live_server)
    posts = _sweep_posts(page)
    before = len(live_server.http.get("/api/sweeps").json())
    for load, speeds, duration, says in [("10", "0, 3", "", "speeds"), ("-5", "2, 3", "", "load"), ("10", "2, fast", "", "speeds"),
                                         ("10", "2, 3", "0", "duration"), ("", "2", "", "load"), ("10", "", "", "speeds")]:
        _run(page, load, speeds, duration)
        page.wait_for_selector("#sl-result.refused", timeout=5_000)
        assert page.text_content("#sl-result").startswith(says), (load, speeds, duration, page.text_content("#sl-result"))
        assert page.is_visible("#sl-result")
        page.evaluate("document.getElementById('sl-result').className = 'result'")
    assert posts == []
    assert len(live_server.http.get("/api/sweeps").json()) == before
    assert page.text_content("#sl-run") == "Run"
    assert unexpected_errors(page) == []


def test_a_refused_sweep_request_is_shown(page: Any, live_server: LiveServer) -> None:
    open_dashboard(page, live_server, with_token=False)  # no token: the server answers 401
    before = len(live_server.http.get("/api/sweeps").json())
    _run(page, "10", "2, 3", "2")
    page.wait_for_selector("#sl-result.refused", timeout=15_000)
    assert "refused (401)" in page.text_content("#sl-result")
    assert len(live_server.http.get("/api/sweeps").json()) == before
    assert page.text_content("#sl-run") == "Run"
    assert unexpected_errors(page, also_allowed=("/api/sweeps",)) == []


def test_fixed_duration_one_sweep_per_bike_draws_the_sweeps_numbers(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server)
    posts = _sweep_posts(page)
    _run(page, "10", "5, 3", "4")
    page.wait_for_selector("#sl-result.ok", timeout=240_000)
    assert page.text_content("#sl-result").startswith("done: 8 runs")
    assert len(posts) == len(BIKES)  # one sweep per bike, over both speeds
    bodies = [p.post_data_json for p in posts]
    assert all(b["grid"] == {"speed_m_s": [3, 5]} and b["base"]["custom"]["duration_s"] == 4 for b in bodies)
    assert [b["base"]["custom"]["mass_kg"] for b in bodies] == [0, 10, 10, 10]
    assert [b["base"]["custom"].get("sim", {}).get("torque_sensor", True) for b in bodies] == [True, True, False, True]
    assert _painted(page) > 20_000
    assert min(_line_pixels(page).values()) > 100
    ids = _check_against_rest(page, live_server, [3.0, 5.0], 10.0)
    assert len(ids) == len(BIKES)
    page.locator("#slalom-card").scroll_into_view_if_needed()
    page.locator("#slalom-card").screenshot(path=str(screenshots / "dashboard-slalom-fixed.png"))
    assert unexpected_errors(page) == []


@pytest.mark.slow
def test_course_duration_one_sweep_per_bike_and_speed(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server)
    posts = _sweep_posts(page)
    _run(page, "10", "5, 6", "")
    page.wait_for_selector("#sl-result.ok", timeout=240_000)
    # one sweep per bike and speed; the server takes a few at once (503), so a body may be posted again
    assert len({json.dumps(p.post_data_json, sort_keys=True) for p in posts}) == 2 * len(BIKES)
    durations = sorted({(b["grid"]["speed_m_s"][0], b["base"]["custom"]["duration_s"]) for b in (p.post_data_json for p in posts)})
    assert durations == [(5, 10.0), (6, 8.3)]  # (10 + 5·8 m)/v, to 0.1 s as slalom_study
    assert _painted(page) > 20_000
    assert min(_line_pixels(page).values()) > 100
    ids = _check_against_rest(page, live_server, [5.0, 6.0], 10.0)
    assert len(ids) == 2 * len(BIKES)
    page.locator("#slalom-card").scroll_into_view_if_needed()
    page.locator("#slalom-card").screenshot(path=str(screenshots / "dashboard-slalom.png"))
    assert unexpected_errors(page, also_allowed=("/api/sweeps",)) == []  # the 503s of the run limit, retried


@pytest.mark.slow
def test_a_second_click_cancels(page: Any, live_server: LiveServer) -> None:
    reset_config(live_server)
    open_dashboard(page, live_server)
    _run(page, "10", "2, 3, 4, 5, 6", "")
    # cancelled while its sweeps run, or while the rest of its plan waits for a place on the server
    page.wait_for_function("/^(running|started)/.test(document.getElementById('sl-status').textContent)", timeout=60_000)
    page.click("#sl-run")
    page.wait_for_selector("#sl-result.refused", timeout=60_000)
    assert page.text_content("#sl-result").startswith("cancelled")
    ids = page.text_content("#sl-status").split(" · ")[0].split()[1:]
    assert ids and all(live_server.http.get(f"/api/sweeps/{i}").json()["status"] in {"cancelled", "done"} for i in ids)
    assert page.text_content("#sl-run") == "Run"
    assert unexpected_errors(page, also_allowed=("/api/sweeps",)) == []  # the 503s of the run limit, retried
