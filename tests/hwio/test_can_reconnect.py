"""A lost CAN bus is reopened in the background (CanBike): on python-can's virtual bus (the adapter
"unplugged" by shutting its bus down) and over socketcand in-process (the server gone, then a new
one on the same port). Conditions are waited for, never timed."""

from __future__ import annotations

import socket
import uuid
from collections.abc import Callable, Iterator

import can
import pytest

from controller.sample import Health, SensorSample
from hwio.can_backend import CanBike
from hwio.emulator import BikeEmulator
from hwio.sim import SimBike
from hwio.socketcand_server import SocketcandServerBus
from tests.server.processes import wait_for

INTERVAL_S = 0.05
"""reopen_interval_s of these tests, s (the default is 0.5 s)."""


class Answering(CanBike):
    """CanBike whose write() lets the in-process emulator answer at once (it gets nothing while the bus is lost)."""

    emulator: BikeEmulator

    def write(self, motor_torque_nm: float) -> None:
        super().write(motor_torque_nm)
        self.emulator.poll(0.0)


@pytest.fixture
def rig() -> Iterator[tuple[Answering, BikeEmulator]]:
    channel = f"bike-{uuid.uuid4().hex}"
    bike = Answering(interface="virtual", channel=channel, rx_wait_s=0.0, stale_after_s=60.0, slow_stale_after_s=60.0,
                     reopen_interval_s=INTERVAL_S)
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    emulator = BikeEmulator(emulator_bus, SimBike(mass_kg=10.0))
    bike.emulator = emulator
    emulator.start_cycle()
    yield bike, emulator
    bike.close()
    emulator_bus.shutdown()


def _tick(bike: CanBike, torque: float = 0.0) -> SensorSample:
    sample = bike.read()
    bike.write(torque)
    return sample


def _tick_until(bike: CanBike, ok: Callable[[SensorSample], bool], what: str, timeout_s: float = 30.0) -> SensorSample:
    """Tick (read, write) until a sample satisfies `ok`; that sample."""
    found: list[SensorSample] = []

    def ticked() -> bool:
        sample = _tick(bike)
        if ok(sample):
            found.append(sample)
        return bool(found)

    wait_for(ticked, timeout_s, what, poll_s=0.001)
    return found[0]


def test_an_unplugged_adapter_is_reopened_and_fresh_frames_make_the_sample_ok(rig: tuple[Answering, BikeEmulator]) -> None:
    bike, emulator = rig
    assert _tick_until(bike, lambda s: s.health == Health.OK, "frames flow").usable
    bike._bus.shutdown()  # the adapter is unplugged: every send and receive raises from now on
    lost = _tick_until(bike, lambda s: "CAN bus lost" in s.detail, "the bus lost")
    assert lost.health & Health.BUS_ERROR and not lost.usable
    counters = bike.counters.extra
    assert counters["bus_lost"] == 1
    sent = bike.counters.frames_tx
    commands = emulator.counters["commands_rx"]
    # lost: nothing is sent (the drive's command timeout zeroes the motor), every sample a bus error
    # until the reopen thread's bus is taken over; then the samples say so until fresh frames make one OK
    reopened = _tick_until(bike, lambda s: not (s.health & Health.BUS_ERROR), "the bus reopened")
    assert "CAN bus reopened" in reopened.detail and "closed bus" in reopened.detail
    assert counters["reopens"] == 1 and counters["reopen_attempts"] >= 1
    assert bike.counters.frames_tx == sent + 1  # only the command written after that sample
    assert reopened.health & Health.STALE and "never received" in reopened.detail  # nothing of the old bus kept
    assert _tick_until(bike, lambda s: s.health == Health.OK, "fresh frames").usable
    assert "CAN bus reopened" not in _tick(bike).detail
    assert emulator.counters["commands_rx"] > commands
    assert counters["bus_lost"] == 1  # it stays open


def test_a_transient_send_error_is_no_lost_bus(rig: tuple[Answering, BikeEmulator]) -> None:
    bike, _ = rig
    _tick_until(bike, lambda s: s.health == Health.OK, "frames flow")
    real_send = bike._bus.send
    failures = iter([can.CanOperationError("Transmit buffer full")] * 2)

    def send(msg: can.Message, timeout: float | None = None) -> None:
        failure = next(failures, None)
        if failure is not None:
            raise failure
        real_send(msg, timeout)

    bike._bus.send = send  # type: ignore[method-assign]
    samples = [_tick(bike) for _ in range(4)]  # two failed sends, fewer than reopen_after_errors (3) in a row
    assert any(s.health & Health.BUS_ERROR and "Transmit buffer full" in s.detail for s in samples)
    assert bike.counters.extra["send_errors"] == 2 and bike.counters.extra["bus_lost"] == 0
    assert _tick_until(bike, lambda s: s.health == Health.OK, "frames flow again").usable


def test_a_bus_passed_in_or_reopening_switched_off_is_never_reopened() -> None:
    channel = f"bike-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    bikes = [CanBike(bus=bus, rx_wait_s=0.0), CanBike(interface="virtual", channel=channel, rx_wait_s=0.0, reopen_interval_s=None)]
    try:
        for bike in bikes:
            bike._bus.shutdown()
            samples = [_tick(bike) for _ in range(10)]
            assert all(s.health & Health.BUS_ERROR for s in samples[1:])
            assert "CAN bus lost" not in samples[-1].detail and bike.counters.extra["bus_lost"] == 0
    finally:
        for bike in bikes:
            bike.close()


def test_reopen_options_are_checked() -> None:
    channel = f"bike-{uuid.uuid4().hex}"
    with pytest.raises(ValueError, match="reopen_after_errors"):
        CanBike(interface="virtual", channel=channel, reopen_after_errors=0)
    for bad in (0.0, -1.0, float("nan"), 61.0):
        with pytest.raises(ValueError, match="reopen_interval_s"):
            CanBike(interface="virtual", channel=channel, reopen_interval_s=bad)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_socketcand_server_that_is_gone_is_tried_at_its_rate_then_reopened_when_back() -> None:
    """The server (the emulator's end) shut down: attempts fail (the port refuses: no 10 s connect
    spin) and are counted; a new server on the same port is connected to, and its frames used."""
    port = _free_port()
    server = SocketcandServerBus(host="127.0.0.1", port=port)
    emulator = BikeEmulator(server, SimBike(mass_kg=10.0))
    bike: CanBike | None = None
    try:
        with emulator.start():  # serving before the client connects: its handshake waits for the greeting
            bike = CanBike(interface="socketcand", channel="can0", host="127.0.0.1", port=port, rx_wait_s=0.01,
                           stale_after_s=60.0, slow_stale_after_s=60.0, reopen_interval_s=INTERVAL_S)
            _tick_until(bike, lambda s: s.health == Health.OK, "frames flow")
        server.shutdown()  # the daemon is gone: the client's socket is dead (sends: broken pipe)
        lost = _tick_until(bike, lambda s: "CAN bus lost" in s.detail, "the bus lost")
        assert "send failed" in lost.detail and lost.health & Health.BUS_ERROR
        failed = _tick_until(bike, lambda s: "attempt 2 failed" in s.detail, "two attempts refused")
        assert failed.health & Health.BUS_ERROR and "refused" in failed.detail
        assert bike.counters.extra["reopen_failures"] >= 2 and bike.counters.extra["reopens"] == 0

        server = SocketcandServerBus(host="127.0.0.1", port=port)  # restarted on the same port
        emulator = BikeEmulator(server, SimBike(mass_kg=10.0))
        with emulator.start():
            reopened = _tick_until(bike, lambda s: not (s.health & Health.BUS_ERROR), "the bus reopened")
            assert "CAN bus reopened" in reopened.detail
            ok = _tick_until(bike, lambda s: s.health == Health.OK, "fresh frames from the new server")
            assert ok.usable and bike.counters.extra["reopens"] == 1
        assert server.clients_served == 1  # the probe connection is no client: it never completed the handshake
    finally:
        if bike is not None:
            bike.close()
        server.shutdown()


def test_close_while_reopening_leaves_no_bus_open() -> None:
    """close() stops the reopen thread; a bus it opened meanwhile is shut down (the autouse fixture checks)."""
    channel = f"bike-{uuid.uuid4().hex}"
    bike = CanBike(interface="virtual", channel=channel, rx_wait_s=0.0, reopen_interval_s=INTERVAL_S)
    bike._bus.shutdown()
    _tick_until(bike, lambda s: "CAN bus lost" in s.detail, "the bus lost")
    wait_for(lambda: bike.counters.extra["reopen_attempts"] >= 1 and bike._reopened.is_set(), 30.0, "a bus reopened")
    bike.close()  # before any read took it over
    bike.close()
