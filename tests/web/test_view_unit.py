"""LiveView against the stand-in runner (no browser): frames flow, the window can change, stop is clean."""

from __future__ import annotations

import time
from typing import Iterator

import numpy as np
import pytest

from tests.web.conftest import free_port
from tests.web.fake_runner import FakeRunner
from web.view import LiveView


@pytest.fixture()
def view() -> Iterator[LiveView]:
    runner = FakeRunner()
    v = LiveView(runner, host="127.0.0.1", port=free_port(), token_required=True, token_ok=lambda t: t == "s3cret")
    yield v
    v.stop()
    runner.stop()


def test_frames_flow_and_window_changes(view: LiveView) -> None:
    deadline = time.monotonic() + 5.0
    while (view.frames < 5 or view.chart_frames < 3) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert view.frames >= 5 and view.chart_frames >= 3
    assert view.readouts["t_s"].value != "—"
    t_shown = float(view.readouts["t_s"].value)
    assert abs(t_shown - view.runner.telemetry.latest()["t_s"]) < 0.5  # type: ignore[attr-defined]
    view.window.value = 4.0  # as if the user moved the slider
    deadline = time.monotonic() + 2.0
    while view._window_s != 4.0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert view._window_s == 4.0
    n0 = view.chart_frames
    while view.chart_frames == n0 and time.monotonic() < deadline + 2.0:
        time.sleep(0.05)
    x = view.charts[0].data[0]
    assert x[-1] == pytest.approx(0.0, abs=0.05) and x[0] >= -4.1
    # Sent as float32 (web.view.set_chart_data), not as viser's default float64.
    assert all(a.dtype == np.float32 and len(a) == len(x) for chart in view.charts for a in chart.data)


def test_safe_state_and_cause_reach_status_text(view: LiveView) -> None:
    view.runner.estop("unit test")
    deadline = time.monotonic() + 3.0
    while "SAFE STATE" not in view.status_md.content and time.monotonic() < deadline:
        time.sleep(0.05)
    text = view.status_md.content
    assert "SAFE STATE" in text and "estop" in text and "unit test" in text


def test_preview_of_a_pending_edit_agrees_with_the_guard() -> None:
    from controller.assist import AssistConfig
    from controller.limiter import LimiterConfig
    from web.controls import preview_text

    class Runner:
        def current_configs(self) -> tuple[AssistConfig, LimiterConfig]:
            return AssistConfig(), LimiterConfig()

    assert "UNSTABLE" in preview_text(Runner(), {"omega_c_hz": 25.0, "assist_mode": "dob"})
    assert "**stable**" in preview_text(Runner(), {"omega_c_hz": 12.0})
    assert "invalid" in preview_text(Runner(), {"omega_c_hz": -1.0})
    assert preview_text(Runner(), {}) == ""
    assert preview_text(object(), {"omega_c_hz": 12.0}) == ""  # a runner without current_configs
