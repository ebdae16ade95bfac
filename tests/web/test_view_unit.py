"""LiveView against the stand-in loop client (no browser): frames flow, the window can change, stop is clean."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from server.process_sessions import free_port
from web.view import viser_camera_message
from tests.web.fake_source import FakeSource
from web.controls import ViewChoices
from web.view import LiveView

CHOICES = ViewChoices(modes=("off", "proportional", "proportional_estimated", "dob"), springs=("A", "B"),
                      rider_profiles=("hold", "sine"))


class ViewClient:
    """A raw websocket client of the view (what a browser tab is to the server), reading in a thread."""

    def __init__(self, port: int) -> None:
        import viser
        from websockets.sync.client import connect

        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)  # type: ignore[list-item]
        self.ws.send(viser_camera_message())  # as a browser does; until then viser does not count the client
        self.frames = 0
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for _ in self.ws:
                self.frames += 1
        except Exception:  # noqa: BLE001 - closed by close()
            pass

    def close(self) -> None:
        self.ws.close()
        self._thread.join(2.0)


def _wait_connected(view: LiveView, n: int = 1, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while len(view.server.get_clients()) < n and time.monotonic() < deadline:
        time.sleep(0.02)
    assert len(view.server.get_clients()) >= n, "the view did not see the client"


@pytest.fixture()
def unwatched_view() -> Iterator[LiveView]:
    source = FakeSource()
    v = LiveView(source, host="127.0.0.1", port=free_port(), choices=CHOICES, token_required=True,
                 token_check=lambda t, who: None if t == "s3cret" else "locked")
    yield v
    v.stop()
    source.stop()


@pytest.fixture()
def view(unwatched_view: LiveView) -> Iterator[LiveView]:
    client = ViewClient(unwatched_view.server.get_port())
    _wait_connected(unwatched_view)
    yield unwatched_view
    client.close()


def test_nobody_watching_builds_no_frames_but_keeps_the_strips(unwatched_view: LiveView) -> None:
    view = unwatched_view
    time.sleep(0.6)  # ~18 scene periods, 6 chart periods
    assert view.frames == 0 and view.chart_frames == 0
    assert sum(len(strip.points()[0]) for strip in view._strips) > 0  # rows folded all the same
    client = ViewClient(view.server.get_port())
    try:
        _wait_connected(view)
        deadline = time.monotonic() + 5.0
        while (view.frames < 3 or view.chart_frames < 2 or client.frames < 3) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert view.frames >= 3 and view.chart_frames >= 2 and client.frames >= 3
        # the first chart sent already covers the time before the client came
        assert view.charts[0].data[0][0] < -0.4
    finally:
        client.close()


def test_frames_flow_and_window_changes(view: LiveView) -> None:
    deadline = time.monotonic() + 5.0
    while (view.frames < 5 or view.chart_frames < 3) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert view.frames >= 5 and view.chart_frames >= 3
    assert view.readouts["t_s"].value != "—"
    t_shown = float(view.readouts["t_s"].value)
    assert abs(t_shown - view.source.telemetry.latest()["t_s"]) < 0.5  # type: ignore[attr-defined]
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
    view.source.estop("unit test")
    deadline = time.monotonic() + 3.0
    while "SAFE STATE" not in view.status_md.content and time.monotonic() < deadline:
        time.sleep(0.05)
    text = view.status_md.content
    assert "SAFE STATE" in text and "estop" in text and "unit test" in text


def test_preview_of_a_pending_edit_agrees_with_the_guard() -> None:
    """The view's preview (LoopClient.preview_change) says what PATCH will do: stable ⇔ applied, unstable ⇔ refused."""
    from controller.assist import AssistConfig
    from controller.limiter import LimiterConfig
    from server.errors import Unstable
    from server.loop.client import LoopClient
    from server.loop.process import LoopOptions
    from web.controls import preview_text

    loop = LoopClient(LoopOptions(backend="tests.server.fake_backends:FakeBike", backend_options={}, rt_priority=None),
                      AssistConfig(), LimiterConfig())
    loop.start()
    try:
        verdicts = set()
        for changes in ({"omega_c_hz": 25.0, "assist_mode": "dob"}, {"omega_c_hz": 2.0, "assist_mode": "dob"},
                        {"omega_c_hz": 12.0, "assist_mode": "off"}):
            text = preview_text(loop, changes)
            try:
                loop.request_config_change(changes)
                applied = True
            except Unstable:
                applied = False
            assert ("**stable**" in text) is applied and ("UNSTABLE" in text) is (not applied), (changes, text)
            verdicts.add(applied)
        assert verdicts == {True, False}  # both answers were exercised
        assert "invalid" in preview_text(loop, {"omega_c_hz": -1.0})
        assert preview_text(loop, {}) == ""
    finally:
        loop.stop()
