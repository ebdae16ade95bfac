"""The emulator in another process, reached over loopback TCP with python-can's socketcand interface."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path
from collections.abc import Iterator

import pytest

from controller.assist import AssistConfig, AssistController
from controller.sample import Health
from hwio.can_backend import CanBike
from hwio.experiment import run_closed_loop
from hwio.sim import SimBike

REPO = Path(__file__).resolve().parents[2]
COUNT_RAD = 2 * math.pi / 10_000


@pytest.fixture
def emulator_port() -> Iterator[tuple[subprocess.Popen[str], int]]:
    process = subprocess.Popen(
        [sys.executable, "-m", "hwio.emulator", "--socketcand", "127.0.0.1:0", "--mass-kg", "10"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        banner = process.stdout.readline() if process.stdout else ""
        found = re.search(r"socketcand on [\d.]+:(\d+)", banner)
        if not found:
            process.kill()
            pytest.fail(f"emulator did not start: {banner!r} {process.communicate(timeout=10)}")
        yield process, int(found.group(1))
    finally:
        process.terminate()
        try:
            process.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()


def test_closed_loop_across_processes_matches_the_loop_on_sim(emulator_port: tuple[subprocess.Popen[str], int]) -> None:
    process, port = emulator_port
    config = AssistConfig(omega_c_hz=2.0)
    direct = run_closed_loop(SimBike(mass_kg=10.0), AssistController(config), 1500)
    bike = CanBike(
        interface="socketcand", channel="can0", host="127.0.0.1", port=port, rx_wait_s=2.0, stale_after_s=1.0, slow_stale_after_s=1.0
    )
    try:
        over_tcp = run_closed_loop(bike, AssistController(config), 1500)
        assert max(abs(a - b) for a, b in zip(direct.theta_h_rad, over_tcp.theta_h_rad)) <= 2 * COUNT_RAD
        assert max(abs(v) for v in direct.theta_h_rad) > math.radians(10)
        assert bike.counters.bad_checksum == bike.counters.bad_counter == 0

        # the emulator process dies: reported as stale (and bus errors once sends fail), never raised
        process.kill()
        process.wait(timeout=10)
        samples = []
        for _ in range(3):
            samples.append(bike.read())
            bike.write(0.0)
        assert all(not s.usable for s in samples[1:])
        assert samples[-1].health & (Health.STALE | Health.BUS_ERROR)
    finally:
        bike.close()


def test_socketcand_server_serves_a_reconnecting_controller() -> None:
    """In-process: emulator thread behind the socketcand server; two controllers one after the other."""
    from hwio.emulator import BikeEmulator
    from hwio.socketcand_server import SocketcandServerBus

    server = SocketcandServerBus(host="127.0.0.1", port=0)
    emulator = BikeEmulator(server, SimBike(mass_kg=10.0))
    try:
        with emulator.start():
            for _ in range(2):
                bike = CanBike(
                    interface="socketcand", channel="can0", host="127.0.0.1", port=server.port,
                    rx_wait_s=2.0, stale_after_s=60.0, slow_stale_after_s=60.0,
                )
                try:
                    samples = []
                    for _ in range(50):
                        samples.append(bike.read())
                        bike.write(0.5)
                finally:
                    bike.close()
                assert samples[-1].health == Health.OK
                assert bike.counters.bad_checksum == bike.counters.bad_counter == 0
    finally:
        server.shutdown()
    assert server.clients_served == 2
    # the second controller's command counter restarts at 0: a new connection resets the drive's check
    assert emulator.counters["bad_counter"] == 0
    assert emulator.counters["commands_rx"] >= 100
