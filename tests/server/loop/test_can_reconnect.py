"""The CAN bus lost and back, through a real server: the loop process's CanBike over socketcand,
the emulator SIGKILLed (its TCP end gone, as a socketcand daemon that dies or a USB-CAN adapter
unplugged), then a new emulator on the same port. The backend reopens its bus by itself; leaving
the safe state stays the operator's reset. Conditions are waited for, never timed."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.server.conftest import LiveServer, start_server, test_settings
from tests.server.processes import REPO, EmulatorProcess, wait_for

LATCHING = ("safe_state_entered", "safe_state_cause")
"""Event kinds of a cause latching the safe state."""


class EmulatorOnPort(EmulatorProcess):
    """EmulatorProcess (clock-paced, SCHED_FIFO 60 where permitted) on a given port: the bike's electronics
    restarted where the server's backend options point."""

    def __init__(self, port: int) -> None:
        self._json = json
        self.status_path = Path(tempfile.mkdtemp(prefix="powersteer-emu-")) / "status.json"
        cmd = [sys.executable, "-m", "hwio.emulator", "--socketcand", f"127.0.0.1:{port}", "--pacing", "clock",
               "--mass-kg", "10.0", "--status-file", str(self.status_path), "--rt-priority", "60"]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True)
        assert self.proc.stdout is not None
        found = None
        for _ in range(3):  # a refused SCHED_FIFO is reported on a line before the banner
            found = re.search(rf"socketcand on [\d.]+:{port}\b", self.proc.stdout.readline())
            if found:
                break
        if not found:
            self.stop()
            raise AssertionError(f"emulator did not start on port {port}")
        self.port = port


@pytest.fixture
def rig() -> Iterator[tuple[LiveServer, list[EmulatorProcess]]]:
    """The server on the first emulator; the list holds every emulator started (all stopped at the end)."""
    emulators: list[EmulatorProcess] = [EmulatorProcess(pacing="clock")]
    try:
        live, stop = start_server(test_settings(backend="can", can_interface="socketcand", can_channel="can0",
                                                backend_options=emulators[0].backend_options(), watchdog_s=0.1,
                                                token="can-token"))
    except BaseException:
        emulators[0].stop()
        raise
    try:
        yield live, emulators
    finally:
        stop()
        for emulator in emulators:
            emulator.stop()


def _status(live: LiveServer) -> dict[str, Any]:
    body = live.client.get("/api/status").json()
    assert isinstance(body, dict)
    return body


def _extra(live: LiveServer) -> dict[str, int]:
    return dict(_status(live)["backend_counters"]["extra"])


def _reset(live: LiveServer) -> bool:
    """POST /api/reset; whether the loop is in the safe state after it."""
    return bool(live.client.post("/api/reset", headers=live.auth()).json()["safe_state"])


def test_a_killed_emulator_replaced_on_its_port_is_reconnected_and_one_reset_recovers(
    rig: tuple[LiveServer, list[EmulatorProcess]],
) -> None:
    live, emulators = rig
    c = live.client
    wait_for(lambda: not _reset(live), 20.0, "leave the start-up latch", 0.05)
    wait_for(lambda: _status(live)["backend_counters"]["frames_rx"] > 300, 20.0, "frames flow")

    # the emulator dies: its socket is gone, the sends fail → the bus is lost, the safe state with a bus cause
    first = emulators[0]
    os.kill(first.proc.pid, signal.SIGKILL)
    first.proc.wait(10)
    wait_for(lambda: _extra(live)["bus_lost"] >= 1, 20.0, "the bus declared lost")
    assert c.get("/api/state").json()["safe_state"] is True
    assert any(e["cause"] == "bus_error" for e in _status(live)["events"] if e["kind"] in LATCHING)
    # nothing to reopen yet: the attempts fail (counted, the reason in the sample's detail), resets do not help
    wait_for(lambda: _extra(live)["reopen_failures"] >= 2, 30.0, "reopen attempts refused")
    assert _reset(live) is True
    status = _status(live)
    assert status["safety"]["cause"] == "bus_error"
    assert "CAN bus lost" in status["last_unusable_detail"] and "failed" in status["last_unusable_detail"]
    assert any(e["kind"] == "safe_state_entered" and e["cause"] == "bus_error" and "CAN bus lost" in e["detail"]
               for e in status["events"])  # the reset's re-entry: its event says why
    assert status["backend_counters"]["extra"]["reopens"] == 0
    ticks = status["ticks"]
    wait_for(lambda: _status(live)["ticks"] > ticks + 100, 20.0, "the loop ticks on without a bus")

    # the bike's electronics are back on the same port: reopened by the backend, still latched
    emulators.append(EmulatorOnPort(first.port))
    wait_for(lambda: _extra(live)["reopens"] >= 1, 30.0, "the bus reopened")
    assert c.get("/api/state").json()["safe_state"] is True  # a reopen never leaves the safe state by itself
    reopened_rx = _status(live)["backend_counters"]["frames_rx"]
    wait_for(lambda: _status(live)["backend_counters"]["frames_rx"] > reopened_rx + 300, 20.0, "fresh frames")

    # one reset: assisting again, on fresh frames
    assert _reset(live) is False
    status = _status(live)
    rx, ticks, t_s = status["backend_counters"]["frames_rx"], status["ticks"], c.get("/api/state").json()["t_s"]
    wait_for(lambda: _status(live)["ticks"] > ticks + 300, 20.0, "ticks after the reset")
    status = _status(live)
    assert status["backend_counters"]["frames_rx"] > rx + 300
    assert c.get("/api/state").json()["t_s"] > t_s  # the sample's time moves: new Encoders frames
    assert status["backend_counters"]["extra"]["bus_lost"] == 1 and status["backend_counters"]["extra"]["reopens"] == 1
    assert emulators[1].status().get("command_timed_out") is False  # the drive gets the loop's commands again
