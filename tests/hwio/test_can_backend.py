"""CanBike against the emulator on python-can's virtual bus: equivalence and every failure path."""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator

import can
import pytest

from controller.assist import AssistConfig, AssistController
from controller.sample import Health, SensorSample
from hwio.can_backend import CanBike
from hwio.emulator import BikeEmulator
from hwio.experiment import run_closed_loop
from hwio.registry import open_backend
from hwio.sim import SimBike

COUNT_RAD = 2 * math.pi / 10_000


class FakeClock:
    """A monotonic clock the test advances by hand: no timing in the tests."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Lockstep(CanBike):
    """CanBike whose write() lets the in-process emulator answer at once (deterministic)."""

    emulator: BikeEmulator
    fake_clock: FakeClock

    def write(self, motor_torque_nm: float) -> None:
        super().write(motor_torque_nm)
        self.fake_clock.t += 0.001  # one control period passes
        self.emulator.poll(0.0)


@pytest.fixture
def rig() -> Iterator[tuple[Lockstep, BikeEmulator]]:
    channel = f"bike-{uuid.uuid4().hex}"
    clock = FakeClock()
    bike = Lockstep(interface="virtual", channel=channel, rx_wait_s=0.0, clock=clock)
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    emulator = BikeEmulator(emulator_bus, SimBike(mass_kg=10.0))
    bike.emulator, bike.fake_clock = emulator, clock
    emulator.start_cycle()  # after the bike's bus exists, so it sees the t = 0 cycle
    yield bike, emulator
    bike.close()
    emulator_bus.shutdown()


def _ticks(bike: CanBike, n: int, torque: float = 0.0) -> list[SensorSample]:
    samples = []
    for _ in range(n):
        samples.append(bike.read())
        bike.write(torque)
    return samples


def test_closed_loop_over_can_matches_the_loop_on_sim(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, _ = rig
    config = AssistConfig(omega_c_hz=2.0)
    direct = run_closed_loop(SimBike(mass_kg=10.0), AssistController(config), 3000)
    over_can = run_closed_loop(bike, AssistController(config), 3000)
    worst_angle = max(abs(a - b) for a, b in zip(direct.theta_h_rad, over_can.theta_h_rad))
    worst_torque = max(abs(a - b) for a, b in zip(direct.motor_torque_nm, over_can.motor_torque_nm))
    assert worst_angle <= 2 * COUNT_RAD  # the command frame's 1 mN·m resolution moves it by ≤ 2 counts
    assert worst_torque < 0.05
    assert max(abs(v) for v in direct.theta_h_rad) > math.radians(15)  # it did steer
    assert bike.counters.bad_checksum == bike.counters.bad_counter == bike.counters.stale_samples == 0


def test_threaded_emulator_gives_the_same_numbers() -> None:
    """Emulator in its own thread, CanBike waiting for each cycle: command pacing keeps it exact."""
    channel = f"bike-{uuid.uuid4().hex}"
    config = AssistConfig(omega_c_hz=2.0)
    direct = run_closed_loop(SimBike(mass_kg=10.0), AssistController(config), 1500)
    bike = CanBike(interface="virtual", channel=channel, rx_wait_s=5.0, stale_after_s=60, slow_stale_after_s=60)
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    try:
        with BikeEmulator(emulator_bus, SimBike(mass_kg=10.0)).start():
            over_can = run_closed_loop(bike, AssistController(config), 1500)
    finally:
        bike.close()
        emulator_bus.shutdown()
    assert max(abs(a - b) for a, b in zip(direct.theta_h_rad, over_can.theta_h_rad)) <= 2 * COUNT_RAD


def test_bad_checksum_frames_are_counted_and_never_used(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, emulator = rig
    _ticks(bike, 600, torque=1.0)  # the motor side moves
    good = bike.read()
    emulator.fault_injection["corrupt_checksum"] = 3  # the next three Encoders frames
    bike.write(1.0)
    during = _ticks(bike, 3, torque=1.0)
    assert bike.counters.bad_checksum == 3
    # no new encoder value was taken: the angles are the last good ones, getting older
    assert all(s.theta_m_rad == good.theta_m_rad for s in during)
    assert during[-1].age_s > during[0].age_s
    # three lost frames exceed the counter's tolerance: the check resynchronises after a run of
    # three in-sequence frames (AliveCounterCheck.RESYNC_RUN), so allow a few ticks
    after = _ticks(bike, 4, torque=1.0)
    assert after[-1].theta_m_rad != good.theta_m_rad and after[-1].health == Health.OK


def test_long_run_of_bad_frames_makes_the_sample_stale(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, emulator = rig
    _ticks(bike, 20)
    emulator.fault_injection["corrupt_checksum"] = 8
    samples = _ticks(bike, 8)
    assert any(s.health & Health.STALE for s in samples)
    assert not samples[-1].usable and "Encoders" in samples[-1].detail


def test_repeated_alive_counter_is_rejected_and_counted(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, emulator = rig
    _ticks(bike, 5)
    emulator.fault_injection["repeat_counter"] = 1
    _ticks(bike, 5)
    assert bike.counters.bad_counter == 1
    assert bike.read().health == Health.OK


def test_frames_that_stop_are_detected_as_stale_and_recover(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, emulator = rig
    assert _ticks(bike, 20)[-1].health == Health.OK
    emulator.fault_injection["drop"] = {"Encoders", "RiderTorque"}
    samples = _ticks(bike, 10)
    assert samples[0].health == Health.OK  # the first read still got the last cycle
    assert samples[1].health == Health.OK  # 1 ms old: within the 1.5 ms limit (one cycle may be late)
    assert samples[2].health == Health.STALE  # 2 ms old: a gap, and only that (the slow frames still arrive)
    assert samples[-1].health & Health.STALE
    assert samples[-1].age_s == pytest.approx(0.009, abs=1e-9)  # the first read still got the last cycle
    stale_count = bike.counters.stale_samples
    assert stale_count == 8
    emulator.fault_injection["drop"] = set()
    assert _ticks(bike, 2)[-1].health == Health.OK
    assert bike.counters.stale_samples == stale_count + 1  # the read before the resumed cycle arrived


def test_slow_frames_have_their_own_limit(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, emulator = rig
    emulator.fault_injection["drop"] = {"Imu"}
    samples = _ticks(bike, 80)
    assert samples[30].health == Health.OK  # IMU 30 ms old, limit 50 ms
    assert samples[-1].health == Health.STATUS_STALE and "Imu" in samples[-1].detail
    assert samples[-1].age_s < 0.0015  # the per-tick values are fresh: not a sensor gap


def test_bus_that_goes_away_is_reported_never_raised(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, _ = rig
    _ticks(bike, 5)
    bike._bus.shutdown()  # the adapter is unplugged
    sample = bike.read()
    bike.write(1.0)
    bike.write(float("nan"))
    later = bike.read()
    assert sample.health & Health.BUS_ERROR and "receive failed" in sample.detail
    assert later.health & Health.BUS_ERROR and not later.usable
    assert bike.counters.bus_errors >= 3 and bike.counters.extra["send_errors"] == 2
    bike.close()
    bike.close()  # idempotent, and still nothing raises


def test_error_frame_sets_bus_error_for_the_next_sample(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, emulator = rig
    _ticks(bike, 3)
    emulator.bus.send(can.Message(is_error_frame=True, arbitration_id=0x20000080, is_extended_id=True, data=bytes(8)))
    sample = bike.read()
    assert sample.health & Health.BUS_ERROR and bike.counters.extra["error_frames"] == 1
    bike.write(0.0)
    assert bike.read().health == Health.OK


def test_drive_fault_in_the_status_frame_is_a_hw_fault(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, emulator = rig
    emulator.fault_injection["drive_fault"] = "FaultOverTemp"
    samples = _ticks(bike, 12)
    assert samples[-1].health & Health.HW_FAULT and "OverTemp" in samples[-1].detail


def test_motor_command_is_clamped_and_nonfinite_is_zero(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, emulator = rig
    bike.read()
    bike.write(100.0)
    assert bike.counters.extra["commands_clamped"] == 1
    assert emulator.sim.truth.motor_torque_nm == pytest.approx(20.0)  # the drive's own limit
    bike.read()
    bike.write(float("inf"))
    assert emulator.sim.truth.motor_torque_nm == 0.0
    assert bike.counters.extra["nonfinite_commands"] == 1


def test_registry_and_options() -> None:
    channel = f"bike-{uuid.uuid4().hex}"
    with open_backend("can", interface="virtual", channel=channel, torque_sensor=False, imu=False, rx_wait_s=0.0) as bike:
        sample = bike.read()
        assert sample.rider_torque_nm is None and sample.roll_rad is None
        assert sample.health & Health.NO_TORQUE_SENSOR and sample.health & Health.STALE
        assert math.isinf(sample.age_s)  # nothing ever received
    with pytest.raises(ValueError, match="stale_after_s"):
        CanBike(interface="virtual", channel=channel, stale_after_s=-1.0)
    with pytest.raises(ConnectionError, match="cannot open CAN bus"):
        CanBike(interface="no_such_interface", channel="x")


def test_clock_paced_drive_holds_the_command_then_times_out_to_zero() -> None:
    """pacing="clock": the drive steps on its own clock; a silent controller gets zero torque."""
    channel = f"bike-{uuid.uuid4().hex}"
    clock = FakeClock()
    bike = CanBike(interface="virtual", channel=channel, rx_wait_s=0.0, clock=clock)
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    emulator = BikeEmulator(emulator_bus, SimBike(mass_kg=10.0), pacing="clock", clock=clock)
    try:
        emulator.start_cycle()
        bike.read()
        bike.write(2.0)
        for _ in range(10):  # the drive runs ten periods on one command: no step per command
            emulator.poll(0.0)
            clock.t += 0.001
            emulator.clock_tick()
        assert emulator.sim.truth.t_s == pytest.approx(0.010)
        assert emulator.sim.truth.motor_torque_nm == pytest.approx(2.0)
        for _ in range(30):  # 30 ms without a command: beyond the 20 ms timeout
            clock.t += 0.001
            emulator.clock_tick()
        assert emulator.sim.truth.motor_torque_nm == 0.0
        sample = bike.read()
        assert sample.health & Health.HW_FAULT and "CommandTimeout" in sample.detail
    finally:
        bike.close()
        emulator_bus.shutdown()


def test_a_diverged_simulation_is_seen_as_encoder_fault_and_stale_never_a_crash(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, emulator = rig
    _ticks(bike, 5)
    emulator.sim.set_state(theta_h_rad=float("nan"))
    samples = _ticks(bike, 20)
    assert samples[-1].health & Health.STALE and samples[-1].health & Health.HW_FAULT
    assert "Encoder" in samples[-1].detail


def test_a_frame_drained_late_is_as_old_as_its_arrival() -> None:
    """The loop stalls 40 ms (under the watchdog) after the sensors' last frames: the sample must be
    stale, because the frames arrived 40 ms ago, even though read() only drains them now."""
    import time as _time

    from hwio.frames import DRIVE_STATUS, ENCODERS, IMU, RIDER_TORQUE, FrameCodec

    codec = FrameCodec()
    tx = can.Bus(interface="virtual", channel="late-drain")
    bike = CanBike(interface="virtual", channel="late-drain", rx_wait_s=0.0)
    try:
        def cycle(counter: int) -> None:
            tx.send(codec.encode(ENCODERS, {"HandlebarCounts": 100, "MotorCounts": 100}, counter=counter))
            tx.send(codec.encode(RIDER_TORQUE, {"RiderTorque": 1.0}, counter=counter))
            tx.send(codec.encode(IMU, {}, counter=counter))
            tx.send(codec.encode(DRIVE_STATUS, {}, counter=counter))

        for counter in range(3):
            cycle(counter)
            fresh = bike.read()
        assert fresh.usable
        cycle(3)  # the last frames; then the sensors go silent
        _time.sleep(0.040)
        late = bike.read()
        assert not late.usable and late.health & Health.STALE
        assert late.age_s >= 0.035
    finally:
        bike.close()
        tx.shutdown()


def _emulated(sim: SimBike, **bike_options: object) -> tuple[Lockstep, BikeEmulator, list[int], can.BusABC]:
    """A Lockstep CanBike on the emulator of `sim`, with a tap listing the IDs of the frames it received."""
    channel = f"bike-{uuid.uuid4().hex}"
    clock = FakeClock()
    received: list[int] = []
    bike = Lockstep(interface="virtual", channel=channel, rx_wait_s=0.0, clock=clock,
                    frame_tap=lambda msg, tx: None if tx else received.append(msg.arbitration_id), **bike_options)
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    emulator = BikeEmulator(emulator_bus, sim)
    bike.emulator, bike.fake_clock = emulator, clock
    emulator.start_cycle()
    return bike, emulator, received, emulator_bus


def test_the_emulator_sends_the_wheel_speed_at_100_hz_and_the_backend_gives_it() -> None:
    from hwio.frames import ENCODERS, WHEEL_SPEED, FrameCodec

    codec = FrameCodec()
    bike, _, received, emulator_bus = _emulated(SimBike(mass_kg=10.0, speed_m_s=3.0, rider_profile="hold"))
    try:
        samples = _ticks(bike, 100)
        assert received.count(codec.frame_id(WHEEL_SPEED)) == 10 and received.count(codec.frame_id(ENCODERS)) == 100
        assert all(s.health == Health.OK for s in samples)
        assert all(s.speed_m_s is not None and abs(s.speed_m_s - 3.0) <= 0.0005 for s in samples)  # 1 mm/s steps
    finally:
        bike.close()
        emulator_bus.shutdown()


def test_the_standstill_emulator_reports_zero_speed(rig: tuple[Lockstep, BikeEmulator]) -> None:
    bike, _ = rig
    assert all(s.speed_m_s == 0.0 for s in _ticks(bike, 15))


def test_a_lost_wheel_speed_frame_makes_the_speed_none_and_the_assist_goes_on(rig: tuple[Lockstep, BikeEmulator]) -> None:
    """The same loss as the IMU's in test_slow_frames_have_their_own_limit, without its STATUS_STALE."""
    bike, emulator = rig
    emulator.fault_injection["drop"] = {"WheelSpeed"}
    samples = _ticks(bike, 80)
    assert samples[30].speed_m_s == 0.0  # 30 ms old, limit 50 ms
    assert samples[-1].speed_m_s is None and all(s.health == Health.OK and s.usable for s in samples)
    assert bike.counters.extra["wheel_speed_stale"] > 0 and bike.counters.stale_samples == 0
    emulator.fault_injection["drop"] = set()
    assert _ticks(bike, 11)[-1].speed_m_s == 0.0  # the next frame (within 10 cycles) brings it back


def test_a_bike_without_a_torque_sensor_sends_no_rider_torque_frames() -> None:
    """The emulator of a sim without a torque sensor sends no RiderTorque; CanBike configured so
    (torque_sensor=False) gives usable NO_TORQUE_SENSOR samples; configured with one, it waits for
    the sensor it was told of: STALE, never a silent 0 N·m."""
    from hwio.frames import RIDER_TORQUE, FrameCodec

    rider_torque_id = FrameCodec().frame_id(RIDER_TORQUE)
    bike, _, received, emulator_bus = _emulated(SimBike(mass_kg=10.0, torque_sensor=False), torque_sensor=False)
    try:
        samples = _ticks(bike, 20)
        assert rider_torque_id not in received
        assert all(s.health == Health.NO_TORQUE_SENSOR and s.usable and s.rider_torque_nm is None for s in samples)
    finally:
        bike.close()
        emulator_bus.shutdown()
    expecting, _, _, emulator_bus = _emulated(SimBike(mass_kg=10.0, torque_sensor=False))
    try:
        s = _ticks(expecting, 5)[-1]
        assert s.health & Health.STALE and "RiderTorque never received" in s.detail
    finally:
        expecting.close()
        emulator_bus.shutdown()
