"""The CAN path through a real server: the loop process's CanBike on python-can's socketcand
interface, the bike emulator in a process of its own (clock-paced, with the drive's command
timeout), faults injected into the emulator by signal."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator

import pytest

from tests.server.conftest import LiveServer, start_server, test_settings
from tests.server.processes import EmulatorProcess, wait_for


@pytest.fixture
def can_rig() -> Iterator[tuple[LiveServer, EmulatorProcess]]:
    emulator = EmulatorProcess(pacing="clock")
    try:  # a server that fails to start must not leave the emulator running (it takes a core's fifth)
        live, stop = start_server(test_settings(backend="can", can_interface="socketcand", can_channel="can0",
                                                backend_options=emulator.backend_options(), watchdog_s=0.1,
                                                token="can-token"))  # writes to the real bike need one
    except BaseException:
        emulator.stop()
        raise
    try:
        yield live, emulator
    finally:
        stop()
        emulator.stop()


def _reset_until_assisting(live: LiveServer) -> None:
    wait_for(lambda: live.client.post("/api/reset", headers=live.auth()).json()["safe_state"] is False, 10.0, "leave the safe state", 0.05)


def test_faults_of_the_bike_enter_the_safe_state_with_their_cause(can_rig: tuple[LiveServer, EmulatorProcess]) -> None:
    live, emulator = can_rig
    c = live.client
    status = c.get("/api/status").json()
    assert status["backend"] == "can"
    _reset_until_assisting(live)  # the loop starts latched until the first frames (stale)
    wait_for(lambda: c.get("/api/status").json()["backend_counters"]["frames_rx"] > 300, 10.0, "frames flow")
    # a drive fault (DriveStatus frame) → safe state with cause hw_fault; cleared + reset → normal
    emulator.toggle_drive_fault()
    wait_for(lambda: c.get("/api/status").json()["safety"]["cause"] == "hw_fault", 5.0, "hw_fault latched")
    emulator.toggle_drive_fault()
    _reset_until_assisting(live)
    # the sensor frames stop: a gap beyond the bound → the safe state, cause stale, torque ramped to 0
    emulator.toggle_sensor_frames()
    wait_for(lambda: c.get("/api/status").json()["safety"]["cause"] == "stale", 5.0, "stale latched")
    wait_for(lambda: c.get("/api/state").json()["assist_torque_nm"] == 0.0, 2.0, "torque at zero")
    status = c.get("/api/status").json()
    assert status["running"] is True  # the loop keeps running (estimator, zero torque)
    assert status["sensor_gaps"]["latched"] >= 1
    assert c.post("/api/reset", headers=live.auth()).json()["safe_state"] is True  # re-entered at once while the frames are missing
    emulator.toggle_sensor_frames()
    _reset_until_assisting(live)


def test_the_drives_command_timeout_zeroes_the_motor_when_the_loop_dies(can_rig: tuple[LiveServer, EmulatorProcess]) -> None:
    live, emulator = can_rig
    c = live.client
    _reset_until_assisting(live)
    assert c.patch("/api/config", json={"assist_mode": "proportional", "proportional_gain": 2.0},
                   headers=live.auth()).status_code == 200

    def assisting() -> bool:  # on a loaded machine a sensor gap may latch the loop again: reset then
        if c.get("/api/state").json()["safe_state"]:
            c.post("/api/reset", headers=live.auth())
        return abs(emulator.status().get("applied_torque_nm", 0.0)) > 0.2

    wait_for(assisting, 20.0, "the drive applies torque", 0.05)
    assert emulator.status()["command_timed_out"] is False
    os.kill(c.get("/api/status").json()["loop"]["pid"], signal.SIGKILL)
    wait_for(lambda: emulator.status().get("command_timed_out") is True, 2.0, "the drive's command timeout")
    assert emulator.status()["applied_torque_nm"] == 0.0
    wait_for(lambda: c.get("/healthz").status_code == 503, 2.0, "the server reports the loop dead")


def test_can_backend_that_cannot_open_fails_the_start_up() -> None:
    from server.api.lifespan import build_loop

    settings = test_settings(backend="can", can_interface="no-such-interface", can_channel="x")
    loop = build_loop(settings)
    with pytest.raises(RuntimeError, match="could not open the backend.*no-such-interface"):
        loop.start()  # the reason comes back from the loop process, which opened the backend
    loop.stop()
    with pytest.raises(RuntimeError):
        start_server(settings)  # and the server does not start without it


def test_sim_endpoints_404_with_can_backend(can_rig: tuple[LiveServer, EmulatorProcess]) -> None:
    live, _ = can_rig
    assert live.client.get("/api/sim").status_code == 404
    assert live.client.patch("/api/sim", json={"mass_kg": 3.0}, headers=live.auth()).status_code == 404
    assert live.client.patch("/api/sim", json={"mass_kg": 3.0}).status_code == 401  # no token: refused first
    r = live.client.post("/api/sim/rest", headers=live.auth())  # no simulated bike to put at rest
    assert r.status_code == 404 and "no simulated bike" in r.json()["detail"], r.text
    assert live.client.post("/api/sim/rest").status_code == 401
    assert not any(e["kind"] == "sim_rest" for e in live.client.get("/api/status").json()["events"])
