"""DBC frames: checksum, alive counter, encode/decode, bus load."""

from __future__ import annotations

import can
import pytest

from hwio.frames import (
    ENCODERS,
    MOTOR_TORQUE_CMD,
    WHEEL_SPEED,
    AliveCounterCheck,
    FrameCodec,
    FrameError,
    bus_load,
    crc8_j1850,
    frame_bits,
    load_database,
    worst_case_frame_bits,
)


def test_crc8_sae_j1850_check_value() -> None:
    assert crc8_j1850(b"123456789") == 0x4B


def test_every_dbc_frame_is_8_bytes_with_counter_and_checksum_and_a_cycle_time() -> None:
    for message in load_database().messages:
        names = {s.name for s in message.signals}
        assert message.length == 8 and {"AliveCounter", "Checksum"} <= names, message.name
        assert message.cycle_time in (1, 10), message.name


def test_round_trip_and_counter_advances() -> None:
    codec = FrameCodec()
    first = codec.encode(ENCODERS, {"HandlebarCounts": -1234, "MotorCounts": 4_000_000})
    second = codec.encode(ENCODERS, {"HandlebarCounts": 1, "MotorCounts": 2})
    a, b = codec.decode(first), codec.decode(second)
    assert (a.signals["HandlebarCounts"], a.signals["MotorCounts"]) == (-1234, 4_000_000)
    assert (b.counter - a.counter) % 16 == 1
    cmd = codec.decode(codec.encode(MOTOR_TORQUE_CMD, {"TorqueCmd": -2.345, "Enable": 1}))
    assert cmd.signals["TorqueCmd"] == pytest.approx(-2.345)


def test_corrupted_payload_or_wrong_id_fails_the_checksum() -> None:
    codec = FrameCodec()
    msg = codec.encode(ENCODERS, {"HandlebarCounts": 10, "MotorCounts": 20})
    flipped = bytearray(msg.data)
    flipped[0] ^= 0x01
    with pytest.raises(FrameError) as bad:
        codec.decode(can.Message(arbitration_id=msg.arbitration_id, data=bytes(flipped), is_extended_id=False))
    assert bad.value.kind == "checksum"
    # same payload under another known ID: the ID is inside the CRC
    with pytest.raises(FrameError) as moved:
        codec.decode(can.Message(arbitration_id=codec.frame_id("RiderTorque"), data=msg.data, is_extended_id=False))
    assert moved.value.kind == "checksum"
    with pytest.raises(FrameError) as unknown:
        codec.decode(can.Message(arbitration_id=0x7FF, data=msg.data, is_extended_id=False))
    assert unknown.value.kind == "unknown_id"


def test_out_of_range_values_are_refused_by_the_encoder() -> None:
    with pytest.raises(ValueError):
        FrameCodec().encode(MOTOR_TORQUE_CMD, {"TorqueCmd": 40.0, "Enable": 1})


def test_alive_counter_rejects_repeats_and_jumps_and_resynchronises() -> None:
    check = AliveCounterCheck(max_delta=2)
    assert [check.check(c) for c in (3, 4, 6)] == [True, True, True]  # one lost frame tolerated
    assert check.check(6) is False  # frozen sender
    assert check.check(7) is True
    assert check.check(12) is False  # jump
    assert check.check(8) is True  # the stream goes on from the last good one
    # a restarted sender: two frames lost, then resync
    assert [check.check(c) for c in (0, 1, 2, 3)] == [False, False, True, True]
    assert [check.check(c) for c in (15, 0, 1)] == [False, False, True]  # wraps mod 16


def test_a_sender_replaying_two_frames_never_gets_through() -> None:
    check = AliveCounterCheck(max_delta=2)
    assert [check.check(c) for c in (4, 5, 6)] == [True, True, True]
    assert not any(check.check(c) for c in (5, 6) * 50)


def test_bus_load_of_the_frame_set() -> None:
    load = bus_load(1_000_000)
    assert load.per_frame_hz == {"MotorTorqueCmd": 1000.0, "Encoders": 1000.0, "RiderTorque": 1000.0, "Imu": 100.0,
                                 "DriveStatus": 100.0, "WheelSpeed": 100.0}
    assert load.frames_per_s == 3300.0
    assert load.nominal_fraction == pytest.approx(3300 * 111 / 1e6)
    assert load.worst_case_fraction == pytest.approx(3300 * 135 / 1e6)  # 44.55 %: the figure of README and docs/hwio.md
    assert bus_load(500_000).worst_case_fraction > 0.8  # 500 kbit/s is too slow for this set
    assert worst_case_frame_bits(8) == 135


def test_exact_stuffed_length_lies_between_nominal_and_worst_case() -> None:
    codec = FrameCodec()
    for counts in (0, -1, 123456, -4_000_000):
        bits = frame_bits(codec.encode(ENCODERS, {"HandlebarCounts": counts, "MotorCounts": counts}))
        assert 111 <= bits <= 135


def test_every_frame_has_an_id_of_its_own() -> None:
    ids = [message.frame_id for message in load_database().messages]
    assert len(ids) == len(set(ids)) and all(i < 0x800 for i in ids)  # standard 11-bit identifiers


def test_the_wheel_speed_frame_round_trips_at_1_mm_per_s_with_its_fault_bit() -> None:
    codec = FrameCodec()
    message = load_database().get_message_by_name(WHEEL_SPEED)
    assert message.frame_id == 0x104 and message.cycle_time == 10  # 100 Hz, like the IMU
    for speed in (0.0, 3.0, 4.1234, -0.5, 32.767, -32.767):
        frame = codec.decode(codec.encode(WHEEL_SPEED, {"Speed": round(speed, 3), "WheelSpeedFault": 0}))
        assert frame.name == WHEEL_SPEED and frame.signals["Speed"] == pytest.approx(round(speed, 3), abs=5e-4)
        assert frame.signals["WheelSpeedFault"] == 0
    faulty = codec.decode(codec.encode(WHEEL_SPEED, {"Speed": 0.0, "WheelSpeedFault": 1}))
    assert faulty.signals["WheelSpeedFault"] == 1
    with pytest.raises(ValueError):
        codec.encode(WHEEL_SPEED, {"Speed": 40.0})  # beyond the signal's range


def test_the_wheel_speed_frame_counts_up_and_a_corrupted_one_fails_the_checksum() -> None:
    codec = FrameCodec()
    first, second = (codec.encode(WHEEL_SPEED, {"Speed": 2.0}) for _ in range(2))
    assert (codec.decode(second).counter - codec.decode(first).counter) % 16 == 1
    flipped = bytearray(first.data)
    flipped[1] ^= 0x10
    with pytest.raises(FrameError) as bad:
        codec.decode(can.Message(arbitration_id=first.arbitration_id, data=bytes(flipped), is_extended_id=False))
    assert bad.value.kind == "checksum"
    with pytest.raises(FrameError) as moved:  # the IMU's payload under the WheelSpeed ID: the ID is in the CRC
        imu = codec.encode("Imu", {"Roll": 0.1})
        codec.decode(can.Message(arbitration_id=first.arbitration_id, data=imu.data, is_extended_id=False))
    assert moved.value.kind == "checksum"
