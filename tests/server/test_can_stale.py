"""The stale-sensor path through the real CanBike on a python-can `virtual` bus with the real emulator."""

from __future__ import annotations

import time
import uuid

import can
import pytest

from hwio.emulator import BikeEmulator
from hwio.sim import SimBike
from tests.server.conftest import start_server, test_settings


def _wait(predicate, timeout_s: float = 10.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.02)


def test_frames_stop_enters_safe_state_with_cause_stale() -> None:
    channel = f"powersteer-test-{uuid.uuid4().hex[:8]}"
    live, stop = start_server(test_settings(backend="can", can_interface="virtual", can_channel=channel))
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    emulator = BikeEmulator(emulator_bus, SimBike(mass_kg=10.0), pacing="command")
    try:
        c = live.client
        status = c.get("/api/status").json()
        assert status["backend"] == "can"
        # before the emulator runs there are no frames: the loop is latched in the safe state (stale)
        _wait(lambda: c.get("/api/state").json()["safe_state"] is True)
        assert c.get("/api/status").json()["safety"]["cause"] == "stale"
        emulator.start()
        # frames flow (the loop's commands pace the emulator); an explicit reset leaves the safe state
        def reset_ok() -> bool:
            return c.post("/api/reset").json()["safe_state"] is False

        _wait(reset_ok)
        _wait(lambda: (c.get("/api/state").json()["t_s"] or 0) > 0.5)
        counters = c.get("/api/status").json()["backend_counters"]
        assert counters["frames_rx"] > 100 and counters["frames_tx"] > 100
        # a drive fault (DriveStatus frame) → safe state with cause hw_fault; cleared + reset → normal
        # (on a loaded machine a scheduling stall > 5 ms may latch "stale" first; hw_fault is then
        # recorded as a further cause of the same latch, so look for it among the events)
        t_fault = time.time()
        emulator.fault_injection["drive_fault"] = "FaultOverTemp"

        def hw_fault_recorded() -> bool:
            events = c.get("/api/status").json()["events"]
            return any(e["cause"] == "hw_fault" and e["t"] >= t_fault for e in events)

        _wait(hw_fault_recorded, timeout_s=5.0)
        assert c.get("/api/state").json()["safe_state"] is True
        emulator.fault_injection.clear()
        _wait(reset_ok)
        # the emulator stops: frames stop → STALE → safe state with cause stale, torque ramped to 0
        t_stop = time.time()
        emulator.stop()
        _wait(lambda: c.get("/api/state").json()["safe_state"] is True, timeout_s=5.0)
        time.sleep(0.2)
        status = c.get("/api/status").json()
        assert status["safety"]["cause"] == "stale", status["safety"]
        entered = [e for e in status["events"] if e["kind"] == "safe_state_entered" and e["t"] >= t_stop]
        assert entered and entered[-1]["cause"] == "stale"
        assert c.get("/api/state").json()["assist_torque_nm"] == 0.0
        assert status["running"] is True  # the loop keeps running (estimator, zero torque)
        # still latched; reset refused in effect while stale (re-entered at once)
        assert c.post("/api/reset").json()["safe_state"] is True
    finally:
        emulator.stop()
        stop()
        emulator_bus.shutdown()


def test_sim_endpoints_404_with_can_backend() -> None:
    channel = f"powersteer-test-{uuid.uuid4().hex[:8]}"
    live, stop = start_server(test_settings(backend="can", can_interface="virtual", can_channel=channel))
    try:
        assert live.client.get("/api/sim").status_code == 404
        assert live.client.patch("/api/sim", json={"mass_kg": 3.0}).status_code == 404
    finally:
        stop()


def test_bad_can_interface_fails_at_startup() -> None:
    from server.lifespan import open_backend_from_settings

    with pytest.raises((ConnectionError, ValueError, ImportError)):
        open_backend_from_settings(test_settings(backend="can", can_interface="no-such-interface", can_channel="x"))
