"""CanBike's staleness and health rules at their exact bounds, with frames sent by hand and a clock
the test sets (no emulator, no waiting): what makes a sample STALE, STATUS_STALE, HW_FAULT,
BUS_ERROR or IMPLAUSIBLE, and which frames are used at all."""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Iterator
from typing import Any

import can
import pytest

from controller.sample import Health
from hwio.can_backend import TORQUE_CMD_LIMIT_NM, CanBike
from hwio.frames import DRIVE_STATUS, ENCODERS, IMU, MOTOR_TORQUE_CMD, RIDER_TORQUE, WHEEL_SPEED, FrameCodec

STALE_S = 0.0015
SLOW_STALE_S = 0.05


class Clock:
    """The bike's monotonic clock, set by the test; a code path that asks it the time endlessly
    (a wait that never ends) fails instead of hanging."""

    def __init__(self) -> None:
        self.t = 0.0  # ages are then exact: 0 + 0.0015 − 0 == 0.0015
        self.calls = 0

    def __call__(self) -> float:
        self.calls += 1
        if self.calls > 100_000:
            raise AssertionError("the clock was asked the time endlessly")
        return self.t


class Rig:
    """A CanBike on a private virtual channel, a sender on the same channel, and the bike's clock."""

    def __init__(self, **options: Any) -> None:
        channel = f"stale-{uuid.uuid4().hex}"
        self.clock = Clock()
        self.tapped: list[tuple[int, bool]] = []
        self.bike = CanBike(interface="virtual", channel=channel, rx_wait_s=0.0, clock=self.clock,
                            frame_tap=lambda msg, tx: self.tapped.append((msg.arbitration_id, tx)), **options)
        self.tx = can.Bus(interface="virtual", channel=channel)
        self.codec = FrameCodec()
        self.counters: dict[str, int] = {}

    def send(self, name: str, **signals: Any) -> None:
        counter = self.counters.get(name, 0)
        self.counters[name] = (counter + 1) % 16
        self.tx.send(self.codec.encode(name, signals, counter=counter))

    def cycle(self, handlebar_counts: int = 100, **torque: Any) -> None:
        self.send(ENCODERS, HandlebarCounts=handlebar_counts, MotorCounts=handlebar_counts)
        self.send(RIDER_TORQUE, RiderTorque=torque.pop("RiderTorque", 1.5), **torque)

    def slow(self, imu: dict[str, Any] | None = None, status: dict[str, Any] | None = None) -> None:
        self.send(IMU, **(imu or {}))
        self.send(DRIVE_STATUS, **(status or {}))

    def close(self) -> None:
        self.bike.close()
        self.tx.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def test_a_full_cycle_is_a_usable_sample_with_the_decoded_values(rig: Rig) -> None:
    rig.cycle(handlebar_counts=250, RiderTorque=-2.25)
    rig.slow(imu={"Roll": 0.125, "RollRate": -0.5})
    s = rig.bike.read()
    assert s.health == Health.OK and s.usable and s.detail == ""
    assert s.theta_h_rad == pytest.approx(250 * 2 * math.pi / 10_000)
    assert s.rider_torque_nm == pytest.approx(-2.25)
    assert (s.roll_rad, s.roll_rate_rad_s) == (pytest.approx(0.125), pytest.approx(-0.5))
    assert s.age_s == 0.0 and rig.bike.cycles_last_read == 1
    assert rig.bike.counters.frames_rx == 4 and rig.bike.counters.stale_samples == 0
    assert s.t_s == 0.0  # the Encoders frame's arrival on the bike's clock, from its start


def test_nothing_received_is_stale_and_status_stale_never_received(rig: Rig) -> None:
    s = rig.bike.read()
    assert s.health & Health.STALE and s.health & Health.STATUS_STALE and not s.usable
    assert math.isinf(s.age_s)
    assert "Encoders never received" in s.detail and "DriveStatus never received" in s.detail
    assert rig.bike.counters.stale_samples == 1 and rig.bike.cycles_last_read == 0


@pytest.mark.parametrize("age_s, stale", [(0.0, False), (STALE_S, False), (STALE_S + 1e-6, True), (0.010, True)])
def test_the_fast_frames_are_stale_strictly_beyond_stale_after_s(rig: Rig, age_s: float, stale: bool) -> None:
    rig.cycle()
    rig.slow()
    rig.bike.read()
    rig.clock.t += age_s  # no new frame since
    s = rig.bike.read()
    assert bool(s.health & Health.STALE) is stale and not s.health & Health.STATUS_STALE
    assert s.age_s == pytest.approx(age_s)
    assert rig.bike.counters.stale_samples == int(stale)
    if stale:
        assert f"Encoders {age_s * 1e3:.1f} ms old" in s.detail and "RiderTorque" in s.detail


def test_the_age_is_that_of_the_oldest_fast_frame(rig: Rig) -> None:
    rig.cycle()
    rig.slow()
    rig.bike.read()
    rig.clock.t += 0.003
    rig.send(ENCODERS, HandlebarCounts=1, MotorCounts=1)  # fresh encoders, the torque frame lost
    s = rig.bike.read()
    assert s.age_s == pytest.approx(0.003) and s.health == Health.STALE
    assert "RiderTorque 3.0 ms old" in s.detail and "Encoders" not in s.detail


@pytest.mark.parametrize("age_s, stale", [(SLOW_STALE_S, False), (SLOW_STALE_S + 1e-6, True)])
def test_the_slow_frames_are_status_stale_strictly_beyond_slow_stale_after_s(rig: Rig, age_s: float, stale: bool) -> None:
    rig.cycle()
    rig.slow()
    rig.bike.read()  # drained now: received now
    rig.clock.t += age_s
    rig.cycle()  # the fast frames fresh
    s = rig.bike.read()
    assert not s.health & Health.STALE and s.age_s == 0.0
    assert bool(s.health & Health.STATUS_STALE) is stale
    assert bool(s.health) is stale and rig.bike.counters.stale_samples == int(stale)
    if stale:
        assert "Imu" in s.detail and "DriveStatus" in s.detail


def test_a_bike_without_torque_sensor_or_imu_does_not_wait_for_them() -> None:
    r = Rig(torque_sensor=False, imu=False)
    try:
        r.send(ENCODERS, HandlebarCounts=10, MotorCounts=10)
        r.send(DRIVE_STATUS)
        s = r.bike.read()
        assert s.health == Health.NO_TORQUE_SENSOR and s.usable  # flagged, not a fault
        assert s.rider_torque_nm is None and s.roll_rad is None
    finally:
        r.close()


def test_the_wheel_speed_is_decoded_and_none_until_its_first_frame(rig: Rig) -> None:
    rig.cycle()
    rig.slow()
    before = rig.bike.read()
    assert before.speed_m_s is None and before.health == Health.OK  # optional: never waited for
    rig.send(WHEEL_SPEED, Speed=4.321)
    rig.cycle()
    s = rig.bike.read()
    assert s.speed_m_s == pytest.approx(4.321, abs=1e-9) and s.health == Health.OK
    assert rig.bike.counters.extra["wheel_speed_stale"] == rig.bike.counters.extra["wheel_speed_faults"] == 0


@pytest.mark.parametrize("age_s, dropped", [(SLOW_STALE_S, False), (SLOW_STALE_S + 1e-6, True)])
def test_a_stale_wheel_speed_is_none_and_the_sample_stays_usable(rig: Rig, age_s: float, dropped: bool) -> None:
    rig.cycle()
    rig.slow()
    rig.send(WHEEL_SPEED, Speed=2.5)
    rig.bike.read()
    rig.clock.t += age_s
    rig.cycle()
    rig.slow()  # the IMU and the drive fresh: only the wheel speed is old
    s = rig.bike.read()
    assert s.health == Health.OK and s.usable and s.detail == ""
    assert s.speed_m_s == (None if dropped else pytest.approx(2.5))
    assert rig.bike.counters.extra["wheel_speed_stale"] == int(dropped)
    assert rig.bike.counters.stale_samples == 0  # not a stale sample: nothing the loop must act on
    rig.send(WHEEL_SPEED, Speed=1.25)  # the sensor is back
    assert rig.bike.read().speed_m_s == pytest.approx(1.25)


def test_a_wheel_speed_sensor_reporting_a_fault_gives_no_speed_and_no_hardware_fault(rig: Rig) -> None:
    rig.cycle()
    rig.slow()
    rig.send(WHEEL_SPEED, Speed=3.0, WheelSpeedFault=1)
    s = rig.bike.read()
    assert s.speed_m_s is None and s.health == Health.OK
    assert rig.bike.counters.extra["wheel_speed_faults"] == 1


def test_wheel_speed_frames_failing_the_crc_or_the_counter_are_counted_and_never_used(rig: Rig) -> None:
    rig.cycle()
    rig.slow()
    rig.send(WHEEL_SPEED, Speed=1.0)  # counter 0
    assert rig.bike.read().speed_m_s == pytest.approx(1.0)
    good = rig.codec.encode(WHEEL_SPEED, {"Speed": 9.0}, counter=1)
    corrupted = bytearray(good.data)
    corrupted[0] ^= 0x01
    rig.tx.send(can.Message(arbitration_id=good.arbitration_id, data=bytes(corrupted), is_extended_id=False))
    rig.tx.send(rig.codec.encode(WHEEL_SPEED, {"Speed": 8.0}, counter=0))  # a repeated counter: a frozen sender
    rig.cycle()
    s = rig.bike.read()
    assert (rig.bike.counters.bad_checksum, rig.bike.counters.bad_counter) == (1, 1)
    assert s.speed_m_s == pytest.approx(1.0) and s.health == Health.OK  # the last good value, neither bad one
    rig.tx.send(good)  # the next in sequence is taken
    assert rig.bike.read().speed_m_s == pytest.approx(9.0)


def test_a_bike_without_a_wheel_speed_sensor_ignores_the_frame() -> None:
    r = Rig(wheel_speed=False)
    try:
        r.cycle()
        r.slow()
        r.send(WHEEL_SPEED, Speed=3.0)
        s = r.bike.read()
        assert s.speed_m_s is None and s.health == Health.OK
        r.clock.t += 1.0
        r.cycle()
        r.slow()
        assert r.bike.read().speed_m_s is None and r.bike.counters.extra["wheel_speed_stale"] == 0
    finally:
        r.close()


@pytest.mark.parametrize(
    "imu, status, torque, word",
    [
        ({"ImuFault": 1}, {}, {}, "IMU fault"),
        ({}, {"FaultOverTemp": 1}, {}, "drive fault: OverTemp"),
        ({}, {"FaultOverCurrent": 1, "FaultCommandTimeout": 1}, {}, "drive fault: OverCurrent, CommandTimeout"),
        ({}, {}, {"TorqueSensorFault": 1}, "torque sensor fault"),
    ],
)
def test_faults_reported_by_the_bike_are_hardware_faults(rig: Rig, imu: dict, status: dict, torque: dict, word: str) -> None:
    rig.cycle(**torque)
    rig.slow(imu=imu, status=status)
    s = rig.bike.read()
    assert s.health == Health.HW_FAULT and not s.usable and word in s.detail


@pytest.mark.parametrize("counts, implausible", [(5000, False), (5001, True), (-5001, True)])
def test_a_handlebar_beyond_half_a_turn_is_implausible(rig: Rig, counts: int, implausible: bool) -> None:
    rig.cycle(handlebar_counts=counts)
    rig.slow()
    s = rig.bike.read()
    assert bool(s.health & Health.IMPLAUSIBLE) is implausible and s.usable is not implausible


def test_frames_failing_a_check_are_counted_and_never_used(rig: Rig) -> None:
    rig.cycle(handlebar_counts=100)
    rig.slow()
    first = rig.bike.read()
    good = rig.codec.encode(ENCODERS, {"HandlebarCounts": 900, "MotorCounts": 900}, counter=rig.counters[ENCODERS])
    corrupted = bytearray(good.data)
    corrupted[7] ^= 0xFF
    rig.tx.send(can.Message(arbitration_id=good.arbitration_id, data=bytes(corrupted), is_extended_id=False))
    rig.tx.send(can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data)[:6], is_extended_id=False))
    rig.tx.send(can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False))
    rig.tx.send(rig.codec.encode(ENCODERS, {"HandlebarCounts": 700, "MotorCounts": 700}, counter=0))  # a repeated counter
    rig.tx.send(rig.codec.encode(MOTOR_TORQUE_CMD, {"TorqueCmd": 1.0, "Enable": 1}))  # a command seen on the bus
    rig.clock.t += 0.001
    s = rig.bike.read()
    c = rig.bike.counters
    assert (c.bad_checksum, c.extra["bad_length"], c.extra["unknown_id"], c.bad_counter) == (1, 1, 1, 1)
    assert c.frames_rx == 4 + 3  # the three known-ID sensor frames counted as received; the unknown and the command not
    assert s.theta_h_rad == first.theta_h_rad and rig.bike.cycles_last_read == 0  # none of them used
    assert s.age_s == pytest.approx(0.001)
    assert len(rig.tapped) == 4 + 5 and all(not tx for _, tx in rig.tapped)  # the tap sees every frame received


def test_an_error_frame_is_a_bus_error_on_the_next_sample_only(rig: Rig) -> None:
    rig.cycle()
    rig.slow()
    rig.tx.send(can.Message(is_error_frame=True))
    s = rig.bike.read()
    assert s.health == Health.BUS_ERROR and "error frame" in s.detail
    assert rig.bike.counters.extra["error_frames"] == 1 and rig.bike.counters.bus_errors == 1
    rig.cycle()
    assert rig.bike.read().health == Health.OK


class ScriptedBus(can.BusABC):
    """A bus that hands out the frames it was given, records every receive timeout asked for, and
    never blocks: read() must bound its own waiting (a read that would wait forever fails fast)."""

    def __init__(self, clock: Clock, frames: list[tuple[float, can.Message]]) -> None:
        self.clock = clock
        self.frames = frames  # (arrival time on the bike's clock, frame)
        self.timeouts: list[float] = []
        self.channel_info = "scripted"

    def recv(self, timeout: float | None = None) -> can.Message | None:  # replaces BusABC's real-time wait
        self.timeouts.append(timeout if timeout is not None else math.inf)
        if len(self.timeouts) > 200:
            raise AssertionError("read() keeps waiting")
        if self.frames and self.frames[0][0] <= self.clock.t:
            return self.frames.pop(0)[1]
        if timeout:  # nothing yet: the time asked for passes (or up to the next frame)
            nxt = self.frames[0][0] if self.frames else math.inf
            self.clock.t = min(self.clock.t + timeout, nxt)
            if self.frames and self.frames[0][0] <= self.clock.t:
                return self.frames.pop(0)[1]
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise AssertionError("not used: recv() is replaced")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass


@pytest.mark.parametrize("arrives_after_s, waits", [(None, False), (0.0025, True), (0.0045, False)])
def test_read_waits_for_the_sensor_cycle_up_to_rx_wait_s(arrives_after_s: float | None, waits: bool) -> None:
    """read() drains what is waiting, then waits for an Encoders frame at most rx_wait_s (4 ms here)
    in total on the bike's clock; a frame arriving within that is taken, a later one is not."""
    clock = Clock()
    codec = FrameCodec()
    frames = [] if arrives_after_s is None else [(arrives_after_s, codec.encode(ENCODERS, {"HandlebarCounts": 7}, counter=0))]
    bus = ScriptedBus(clock, frames)
    bike = CanBike(bus=bus, rx_wait_s=0.004, clock=clock)
    s = bike.read()
    assert bus.timeouts[0] == 0.0  # first, what is already there, without waiting
    assert 0.0 < sum(bus.timeouts) <= 0.004 + 1e-12
    assert clock.t <= 0.004 + 1e-12
    assert (bike.cycles_last_read == 1) is waits and (s.theta_h_rad != 0.0) is waits
    if not waits:
        assert clock.t == pytest.approx(0.004)  # it waited the whole rx_wait_s, no longer


def test_read_does_not_wait_when_the_cycle_is_already_there_or_rx_wait_is_zero() -> None:
    clock = Clock()
    codec = FrameCodec()
    bus = ScriptedBus(clock, [(0.0, codec.encode(ENCODERS, {}, counter=0))])
    bike = CanBike(bus=bus, rx_wait_s=0.004, clock=clock)
    bike.read()
    assert set(bus.timeouts) == {0.0} and clock.t == 0.0
    idle = ScriptedBus(clock, [])
    CanBike(bus=idle, rx_wait_s=0.0, clock=clock).read()
    assert set(idle.timeouts) == {0.0} and clock.t == 0.0


def test_a_bus_error_ends_the_wait() -> None:
    clock = Clock()
    bus = ScriptedBus(clock, [(0.001, can.Message(is_error_frame=True))])
    bike = CanBike(bus=bus, rx_wait_s=0.004, clock=clock)
    s = bike.read()
    assert s.health & Health.BUS_ERROR and clock.t == pytest.approx(0.001)


def test_a_frame_stamped_on_arrival_is_as_old_as_its_stamp() -> None:
    """With the real clock, the age counts from python-can's arrival stamp, not from the drain;
    a frame without a plausible stamp (none, or in the future) counts from the drain."""
    bike = CanBike(interface="virtual", channel=f"stamp-{uuid.uuid4().hex}", rx_wait_s=0.0)
    codec = FrameCodec()
    try:
        def arrival(stamp: float) -> tuple[float, float, float]:
            msg = codec.encode(ENCODERS, {}, counter=0)
            msg.timestamp = stamp
            before = time.monotonic()
            at = bike._arrival_time(msg)
            return before, at, time.monotonic()

        before, at, after = arrival(time.time() - 0.25)
        assert before - 0.25 - 0.05 <= at <= after - 0.25
        for stamp in (0.0, time.time() + 100.0, time.time() - 20.0):
            before, at, after = arrival(stamp)
            assert before <= at <= after
    finally:
        bike.close()


def _sent(rig: Rig) -> list[can.Message]:
    out = []
    while (msg := rig.tx.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


@pytest.mark.parametrize(
    "command, torque, enable, clamped, nonfinite",
    [
        (2.5, 2.5, 1, 0, 0),
        (-TORQUE_CMD_LIMIT_NM, -TORQUE_CMD_LIMIT_NM, 1, 0, 0),
        (40.0, TORQUE_CMD_LIMIT_NM, 1, 1, 0),
        (-1e9, -TORQUE_CMD_LIMIT_NM, 1, 1, 0),
        (math.nan, 0.0, 0, 0, 1),
        (math.inf, 0.0, 0, 0, 1),
    ],
)
def test_the_command_frame_carries_what_the_drive_may_do(rig: Rig, command: float, torque: float, enable: int,
                                                          clamped: int, nonfinite: int) -> None:
    rig.bike.write(command)
    (msg,) = _sent(rig)
    frame = rig.codec.decode(msg)
    assert frame.name == MOTOR_TORQUE_CMD
    assert frame.signals["TorqueCmd"] == pytest.approx(torque, abs=1e-3) and frame.signals["Enable"] == enable
    assert rig.bike.counters.extra["commands_clamped"] == clamped
    assert rig.bike.counters.extra["nonfinite_commands"] == nonfinite
    assert rig.bike.counters.frames_tx == 1 and rig.tapped[-1] == (msg.arbitration_id, True)


def test_close_disables_the_drive_and_later_writes_send_nothing(rig: Rig) -> None:
    rig.bike.write(1.0)
    rig.bike.close()
    rig.bike.write(3.0)
    frames = [rig.codec.decode(m) for m in _sent(rig)]
    assert [(f.signals["Enable"], round(f.signals["TorqueCmd"], 3)) for f in frames] == [(1, 1.0), (0, 0.0)]
    assert [f.counter for f in frames] == [0, 1]  # the command's own alive counter advances


def test_a_bus_in_the_error_state_is_a_bus_error_every_sample() -> None:
    clock = Clock()
    codec = FrameCodec()

    class BusOff(ScriptedBus):
        @property
        def state(self) -> can.BusState:
            return can.BusState.ERROR

    def frames() -> list[tuple[float, can.Message]]:
        return [(0.0, codec.encode(name, {}, counter=0)) for name in (ENCODERS, RIDER_TORQUE, IMU, DRIVE_STATUS)]

    bike = CanBike(bus=BusOff(clock, frames()), rx_wait_s=0.0, clock=clock)
    for n in (1, 2):
        s = bike.read()
        assert s.health == Health.BUS_ERROR and s.detail == "bus in error state (bus-off)"
        assert bike.counters.bus_errors == n
    healthy = CanBike(bus=ScriptedBus(clock, frames()), rx_wait_s=0.0, clock=clock)
    assert healthy.read().health == Health.OK and healthy.counters.bus_errors == 0
