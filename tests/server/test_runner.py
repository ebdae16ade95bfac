"""LoopRunner without HTTP: free-run vs paced give identical numbers, notifications, faults, heartbeat."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from controller.assist import AssistConfig
from controller.limiter import LimiterConfig
from hwio.sim import SimBike
from server.runner import ChangeRefused, LoopRunner
from tests.server.conftest import start_server, test_settings
from tests.server.fake_backends import FakeBike


def _run_ticks(runner: LoopRunner, n: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while runner.telemetry.count < n:
        assert time.monotonic() < deadline
        time.sleep(0.005)


def test_free_run_and_paced_give_identical_numbers() -> None:
    n = 600
    data = {}
    for free in (True, False):
        runner = LoopRunner(SimBike(mass_kg=10.0), AssistConfig(), LimiterConfig(), free_run=free, watchdog_s=None)
        assert runner.free_run is free
        runner.start()
        try:
            _run_ticks(runner, n)
        finally:
            runner.stop()
        w = runner.telemetry.last(runner.telemetry.count)
        assert w is not None and w.first_index == 0
        data[free] = np.column_stack([w.data[k][:n] for k in ("t_s", "theta_h_rad", "assist_cmd_nm", "assist_torque_nm")])
    np.testing.assert_array_equal(data[True], data[False])


def test_subscribe_sees_changes_and_events() -> None:
    runner = LoopRunner(FakeBike(), AssistConfig(), LimiterConfig(), free_run=False, watchdog_s=None)
    seen: list[tuple[str, dict[str, Any]]] = []
    unsubscribe = runner.subscribe(lambda kind, payload: seen.append((kind, payload)))
    runner.start()
    try:
        new = runner.request_config_change({"omega_c_hz": 9.0})
        assert new["omega_c_hz"] == 9.0 and runner.config_snapshot() == new
        runner.request_sim_change({"mass_kg": 5.0})
        assert runner.sim_snapshot() == {"mass_kg": 5.0, "rider_profile": "sine"}
        with pytest.raises(ChangeRefused) as refused:
            runner.request_sim_change({"mass_kg": 500.0})
        assert refused.value.status_code == 422
        with pytest.raises(ChangeRefused) as refused:
            runner.request_config_change({"omega_c_hz": 30.0})
        assert refused.value.status_code == 409
        with pytest.raises(ChangeRefused) as refused:
            runner.request_config_change({"omega_c_hz": True})
        assert refused.value.status_code == 422
        assert runner.estop("test")["safe_state"] is True
        assert runner.reset()["safe_state"] is False
        time.sleep(0.1)
    finally:
        runner.stop()
    kinds = [k for k, _ in seen]
    assert "config" in kinds and "sim" in kinds and "event" in kinds
    assert any(k == "event" and p["kind"] == "safe_state_entered" for k, p in seen)
    unsubscribe()


def test_stop_ramps_torque_to_zero_and_closes() -> None:
    bike = FakeBike()
    runner = LoopRunner(bike, AssistConfig(mode="proportional", proportional_gain=5.0), LimiterConfig(), watchdog_s=None)
    runner.start()
    _run_ticks(runner, 1200)
    assert abs(bike.writes[-1]) > 0.5
    runner.stop()
    assert bike.closed
    tail = np.abs(np.array(bike.writes[-80:]))
    assert tail[-1] == 0.0
    peak = int(np.argmax(tail))
    assert np.all(np.diff(tail[peak:]) <= 1e-12)  # monotone ramp to zero
    assert len(tail) - peak <= 52  # within safe_ramp_s (50 ms at 1 kHz) + the final write


def test_backend_exception_enters_safe_state_and_loop_survives() -> None:
    bike = FakeBike()
    runner = LoopRunner(bike, AssistConfig(), LimiterConfig(), watchdog_s=None)
    runner.start()
    try:
        _run_ticks(runner, 100)
        bike.raise_on_read = True
        time.sleep(0.05)
        status = runner.status_snapshot()
        assert status["safety"]["safe_state"] is True and status["safety"]["cause"] == "backend_error"
        assert "adapter gone" in status["safety"]["detail"]
        assert runner.running
        bike.raise_on_read = False
        ticks = runner.telemetry.count
        time.sleep(0.05)
        assert runner.telemetry.count > ticks
    finally:
        runner.stop()


def test_heartbeat_required_over_http() -> None:
    live, stop = start_server(test_settings(heartbeat_timeout_s=0.8))
    try:
        c = live.client
        for _ in range(5):
            assert c.post("/api/heartbeat").status_code == 204
            time.sleep(0.1)
        assert c.get("/api/state").json()["safe_state"] is False
        time.sleep(1.3)
        status = c.get("/api/status").json()
        assert status["safety"]["safe_state"] is True and status["safety"]["cause"] == "heartbeat"
        assert status["heartbeat"]["required"] is True
        # still latched after heartbeats resume; reset (which counts as a heartbeat) leaves it
        c.post("/api/heartbeat")
        time.sleep(0.05)
        assert c.get("/api/state").json()["safe_state"] is True
        assert c.post("/api/reset").json()["safe_state"] is False
    finally:
        stop()


def test_start_in_safe_state_needs_reset() -> None:
    live, stop = start_server(test_settings(start_in_safe_state=True))
    try:
        c = live.client
        time.sleep(0.1)
        state = c.get("/api/state").json()
        assert state["safe_state"] is True and state["assist_torque_nm"] == 0.0
        assert c.post("/api/reset").json()["safe_state"] is False
    finally:
        stop()


def test_unstable_initial_config_starts_in_safe_state() -> None:
    runner = LoopRunner(FakeBike(), AssistConfig(omega_c_hz=25.0), LimiterConfig(), watchdog_s=None)
    snap = runner.safety_snapshot()
    assert snap["safe_state"] is True and "unstable" in snap["detail"]
    assert runner.config_snapshot()["forced_unstable"] is True


def test_healthz_503_when_the_loop_stalls(monkeypatch: pytest.MonkeyPatch) -> None:
    import threading as _threading

    from server.routers import status as status_router

    monkeypatch.setattr(status_router, "STALL_S", 0.2)
    gate = _threading.Event()
    gate.set()

    class StallingBike(FakeBike):
        def read(self):  # type: ignore[no-untyped-def]
            gate.wait()
            return super().read()

    live, stop = start_server(test_settings(watchdog_s=None), backend_factory=lambda _s: StallingBike())
    try:
        assert live.client.get("/healthz").status_code == 200
        gate.clear()  # the loop blocks in read()
        time.sleep(0.4)
        r = live.client.get("/healthz")
        assert r.status_code == 503 and r.json()["ok"] is False and r.json()["running"] is True
        gate.set()
        time.sleep(0.1)
        assert live.client.get("/healthz").status_code == 200
    finally:
        gate.set()
        stop()


def test_watchdog_on_a_hardware_backend_stall() -> None:
    class HardwareBike(FakeBike):
        stall_s = 0.0

        @property
        def paced_by_simulation(self) -> bool:
            return False

        def read(self):  # type: ignore[no-untyped-def]
            if self.stall_s:
                time.sleep(self.stall_s)
                self.stall_s = 0.0
            return super().read()

    bike = HardwareBike()
    runner = LoopRunner(bike, AssistConfig(), LimiterConfig(), watchdog_s=0.1)
    runner.start()
    try:
        _run_ticks(runner, 50)
        runner.reset()
        t0 = time.time()
        bike.stall_s = 0.3
        time.sleep(0.5)
        safety = runner.safety_snapshot()
        assert safety["safe_state"] is True and safety["cause"] == "watchdog"
        events = runner.status_snapshot()["events"]
        assert any(e["kind"] == "safe_state_entered" and e["cause"] == "watchdog" and e["t"] >= t0 for e in events)
    finally:
        runner.stop()


@pytest.mark.parametrize("knob, value", [("spin_s", -1e-6), ("spin_s", 0.02), ("spin_s", float("nan")),
                                         ("gil_switch_s", 1e-6), ("gil_switch_s", 0.01)])
def test_timing_knobs_out_of_range_are_refused(knob: str, value: float) -> None:
    with pytest.raises(ValueError, match=knob):
        LoopRunner(FakeBike(), AssistConfig(), LimiterConfig(), **{knob: value})


def test_timing_knobs_take_effect_and_switch_interval_is_restored() -> None:
    import sys

    before = sys.getswitchinterval()
    runner = LoopRunner(FakeBike(), AssistConfig(), LimiterConfig(), watchdog_s=None, spin_s=0.0, gil_switch_s=5e-5)
    runner.start()
    try:
        _run_ticks(runner, 50)
        status = runner.status_snapshot()
        assert status["spin_s"] == 0.0 and status["gil_switch_s"] == pytest.approx(5e-5)
        assert sys.getswitchinterval() == pytest.approx(5e-5)
        gc_stats = status["gc"]
        assert [set(g) for g in gc_stats["generations"]] == [{"count", "total_s", "max_s", "slow"}] * 3
    finally:
        runner.stop()
    assert sys.getswitchinterval() == pytest.approx(before)


def test_gc_pauses_are_timed_per_generation() -> None:
    import gc

    from server.gcstats import GcPauses

    pauses = GcPauses().install()
    try:
        gc.collect(0)
        gc.collect(2)
        snap = pauses.snapshot()
    finally:
        pauses.uninstall()
    gens = snap["generations"]
    assert gens[0]["count"] >= 1 and gens[2]["count"] >= 1
    assert all(g["max_s"] <= g["total_s"] for g in gens)
    assert gens[2]["max_s"] > 0.0
    gc.collect(2)  # after uninstall nothing more is counted
    assert pauses.snapshot()["generations"][2]["count"] == gens[2]["count"]


def test_free_run_until_returns_to_pacing_at_that_sample() -> None:
    runner = LoopRunner(SimBike(mass_kg=10.0), AssistConfig(), LimiterConfig(), free_run=False, watchdog_s=None)
    runner.start()
    try:
        _run_ticks(runner, 10)
        assert runner.set_free_run(True, until_t_s=2.0) is True
        deadline = time.monotonic() + 20.0
        while runner.free_run and time.monotonic() < deadline:
            time.sleep(0.001)
        assert runner.free_run is False
        # the loop thread itself stopped at the first sample at or after 2 s, not when this thread looked
        stopped = runner.free_run_stopped_at_t_s
        assert stopped is not None and 2.0 <= stopped < 2.0 + 1.5e-3
        # and a plain set_free_run(True) forgets any earlier bound
        runner.set_free_run(True, until_t_s=1e9)
        runner.set_free_run(False)
        runner.set_free_run(True)
        assert runner._free_until_t_s is None
    finally:
        runner.stop()
