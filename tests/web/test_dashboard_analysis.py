"""The dashboard's analysis panels in headless Chromium against the real server: the moving bicycle
(eigenvalues against speed, GET /api/analysis/bicycle) and the tuning view (the robust guard's verdict
and the felt handlebar, GET /api/analysis/robustness and /frequency-response; PATCH /api/config)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from controller.assist import DEFAULT_OMEGA_C_HZ, DEFAULT_TARGET_DAMPING_NMS_PER_RAD, DEFAULT_TARGET_INERTIA_KGM2
from controller.params import TABLE_I_IDEAL
from server.live_server import LiveServer
from tests.web.test_dashboard import open_dashboard, reset_config, unexpected_errors

DEFAULT_TUNING = {"omega_c_hz": DEFAULT_OMEGA_C_HZ, "target_inertia_kgm2": DEFAULT_TARGET_INERTIA_KGM2,
                  "target_damping_nms_per_rad": DEFAULT_TARGET_DAMPING_NMS_PER_RAD, "q_lead": 0.0,
                  "injected_damping_nms_per_rad": 0.0}
TIMEOUT_MS = 60_000  # an analysis not yet cached runs in the guard's worker on a shared 2-core machine


def default_tuning(server: LiveServer) -> None:
    """The demo's DOB with the default tuning of controller.assist (other tests may have changed it)."""
    reset_config(server)
    r = server.http.patch("/api/config", json=DEFAULT_TUNING, headers=server.auth)
    assert r.status_code == 200, r.text


def numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+\.\d+", text)]


def wait_for_plot(page: Any, parameter_set: str, modes: int) -> None:
    page.wait_for_function(
        f"""() => {{ const p = document.getElementById('bike-plot');
              return p.dataset.status === 'ok' && p.dataset.set === '{parameter_set}' && p.dataset.modes === '{modes}'; }}""",
        timeout=TIMEOUT_MS)


# --- the moving bicycle --------------------------------------------------------------------------------------


def test_the_bicycle_panel_draws_the_benchmark_as_the_api_answers_it(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    api = live_server.http.get("/api/analysis/bicycle", params={"parameter_set": "benchmark", "front_load_kg": 0, "assist": "off"},
                               timeout=60.0).json()
    open_dashboard(page, live_server, with_token=False)
    page.select_option("#bike-set", "benchmark")
    wait_for_plot(page, "benchmark", 4)
    series = page.locator("#bike-plot path.bike-re")
    assert series.count() == api["modes"] == 4  # one curve per eigenvalue of the 2-DOF bicycle
    for i in range(series.count()):  # every speed of the answer is a vertex of every curve
        assert len(re.findall(r"[ML]", series.nth(i).get_attribute("d"))) == len(api["speeds_m_s"]) == 101
    lo, hi = api["self_stable_range_m_s"]
    assert numbers(page.text_content("#bike-stable")) == [round(lo, 3), round(hi, 3)] == [4.292, 6.024]
    assert numbers(page.text_content("#bike-weave")) == [round(api["weave_speed_m_s"], 3)]
    assert numbers(page.text_content("#bike-capsize")) == [round(api["capsize_speed_m_s"], 3)]
    assert page.locator("#bike-plot rect.bike-band").count() == 1
    assert page.locator("#bike-plot line.bike-mark").count() == 2  # weave and capsize
    assert page.locator("#bike-load").is_disabled() and page.locator("#bike-assist").is_disabled()
    page.check("#bike-imag")
    page.wait_for_function("document.querySelectorAll('#bike-plot circle.bike-im').length > 0")
    assert page.locator("#bike-plot path.bike-re").count() == 4
    page.locator("#bicycle-card").screenshot(path=str(screenshots / "dashboard_bicycle_benchmark.png"))
    assert not unexpected_errors(page)


def test_the_bicycle_panel_closes_the_running_law_around_the_toddler_bike(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    default_tuning(live_server)
    params = {"parameter_set": "toddler_ebike", "front_load_kg": 12, "assist": "on"}
    api = live_server.http.get("/api/analysis/bicycle", params=params, timeout=60.0).json()
    open_dashboard(page, live_server, with_token=False)
    page.select_option("#bike-set", "toddler_ebike")
    page.fill("#bike-load", "12")
    page.select_option("#bike-assist", "on")
    wait_for_plot(page, "toddler_ebike", api["modes"])
    drawn = int(page.get_attribute("#bike-plot", "data-series"))
    assert page.locator("#bike-plot path.bike-re").count() == drawn
    visible = sum(1 for k in range(api["modes"]) if any(row[k][0] >= -25.0 for row in api["eigenvalues"]))
    assert drawn == visible and 0 < drawn < api["modes"]  # the controller's fast filter modes lie far left
    note = page.text_content("#bike-note")
    assert f"{api['modes'] - drawn} faster modes" in note and "dob" in note and "12 kg" in note
    band = api["self_stable_range_m_s"]
    shown = numbers(page.text_content("#bike-stable"))
    assert shown[:1] == ([round(band[0], 3)] if band else [])
    page.locator("#bicycle-card").screenshot(path=str(screenshots / "dashboard_bicycle_toddler_assist.png"))
    assert not unexpected_errors(page)


# --- the tuning view -----------------------------------------------------------------------------------------


def wait_for_running_verdict(page: Any) -> None:
    page.wait_for_function(
        "document.getElementById('tune-running-verdict').dataset.margin !== undefined"
        " && document.getElementById('tune-running-feel').dataset.felt !== undefined", timeout=TIMEOUT_MS)


def test_the_tuning_panel_shows_that_the_default_is_safe_but_assists_little(page: Any, live_server: LiveServer, screenshots: Path) -> None:
    default_tuning(live_server)
    open_dashboard(page, live_server)
    wait_for_running_verdict(page)
    guard = live_server.http.get("/api/analysis/robustness", params={"search": "guard", "grid": "false"}, timeout=60.0).json()
    verdict = page.locator("#tune-running-verdict")
    assert verdict.get_attribute("data-stable") == "true" == str(guard["stable_everywhere"] and guard["free_handlebar"]["stable"]).lower()
    assert float(verdict.get_attribute("data-margin")) == guard["worst_case"]["margin"]
    text = verdict.text_content()
    assert "SAFE" in text and f"ρ = {guard['worst_case']['margin']:.3f}" in text
    assert f"spring {guard['worst_case']['point']['spring']}" in text
    assert "stable" in verdict.get_attribute("class")

    fr = live_server.http.get("/api/analysis/frequency-response", params={"f_min_hz": 0.05, "f_max_hz": 2, "n": 80}).json()
    off = live_server.http.get("/api/analysis/frequency-response",
                               params={"f_min_hz": 0.05, "f_max_hz": 2, "n": 80, "assist_mode": "off"}).json()
    felt, unassisted = fr["target_match"]["felt_inertia_kgm2"]["0.5"], off["target_match"]["felt_inertia_kgm2"]["0.5"]
    feel = page.locator("#tune-running-feel")
    assert float(feel.get_attribute("data-felt")) == felt
    # the share of the toddler's inertia taken away, against the paper's empty bar J_R (G_R is a pure J s² + C s)
    share = (unassisted - felt) / (unassisted - TABLE_I_IDEAL.inertia_kgm2)
    assert float(feel.get_attribute("data-share")) == pytest.approx(share, abs=1e-6)
    assert share < 0.25 and "assists little" in feel.text_content() and "weak" in feel.get_attribute("class")
    page.locator("#tuning-card").screenshot(path=str(screenshots / "dashboard_tuning_default.png"))
    assert not unexpected_errors(page)


def test_a_candidate_is_previewed_against_the_guard_and_a_refused_one_changes_nothing(page: Any, live_server: LiveServer,
                                                                                       screenshots: Path) -> None:
    default_tuning(live_server)
    open_dashboard(page, live_server)
    wait_for_running_verdict(page)
    page.fill("#t-target_inertia_kgm2", "0.3")  # a lighter felt bar: unstable with hands off on an empty seat
    page.wait_for_function(
        """() => { const el = document.getElementById('tune-cand-verdict');
              return el.dataset.status === 'ok' && (el.dataset.changes || '').includes('0.3'); }""", timeout=TIMEOUT_MS)
    guard = live_server.http.get("/api/analysis/robustness", params={"search": "guard", "grid": "false", "target_inertia_kgm2": 0.3},
                                 timeout=60.0).json()
    candidate = page.locator("#tune-cand-verdict")
    assert candidate.get_attribute("data-stable") == str(guard["stable_everywhere"] and guard["free_handlebar"]["stable"]).lower()
    assert float(candidate.get_attribute("data-margin")) == guard["worst_case"]["margin"]
    assert guard["stable_everywhere"] is False and "UNSAFE" in candidate.text_content()
    page.locator("#tuning-card").screenshot(path=str(screenshots / "dashboard_tuning_candidate.png"))
    page.click("#tune-apply")
    page.wait_for_function("document.getElementById('tune-result').textContent.includes('409')", timeout=TIMEOUT_MS)
    assert live_server.http.get("/api/config").json()["target_inertia_kgm2"] == pytest.approx(DEFAULT_TARGET_INERTIA_KGM2)
    assert not unexpected_errors(page, also_allowed=("/api/config",))


@pytest.fixture()
def restore_tuning(live_server: LiveServer) -> Any:
    yield
    default_tuning(live_server)


@pytest.mark.usefixtures("restore_tuning")
def test_a_safe_candidate_applied_from_the_panel_becomes_the_running_tuning(page: Any, live_server: LiveServer) -> None:
    default_tuning(live_server)
    lead = 0.5  # a lead in Q: the guard passes it (checked here, before Apply; J_T, C_T or injected damping
    # moved off the default by as little as 0.05 are refused: hands off on an empty seat)
    guard = live_server.http.get("/api/analysis/robustness", params={"search": "guard", "grid": "false", "q_lead": lead},
                                 timeout=60.0).json()
    assert guard["stable_everywhere"] and guard["free_handlebar"]["stable"]
    open_dashboard(page, live_server)
    wait_for_running_verdict(page)
    page.fill("#t-q_lead", str(lead))
    page.wait_for_function(
        """() => { const el = document.getElementById('tune-cand-verdict');
              return el.dataset.status === 'ok' && (el.dataset.changes || '').includes('q_lead'); }""", timeout=TIMEOUT_MS)
    assert float(page.get_attribute("#tune-cand-verdict", "data-margin")) == guard["worst_case"]["margin"]
    assert page.get_attribute("#tune-cand-verdict", "data-stable") == "true"
    page.click("#tune-apply")
    page.wait_for_function("document.getElementById('tune-result').textContent.startsWith('applied')", timeout=TIMEOUT_MS)
    assert live_server.http.get("/api/config").json()["q_lead"] == pytest.approx(lead)
    # the running verdict follows the new running tuning
    running = live_server.http.get("/api/analysis/robustness", params={"search": "guard", "grid": "false"}, timeout=60.0).json()
    page.wait_for_function(
        f"parseFloat(document.getElementById('tune-running-verdict').dataset.margin) === {running['worst_case']['margin']!r}",
        timeout=TIMEOUT_MS)
    assert not unexpected_errors(page)
