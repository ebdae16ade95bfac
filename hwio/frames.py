"""The power-steering CAN frames (hwio/powersteer.dbc): encode, decode and protect.

Every frame is 8 bytes, little-endian, with end-to-end protection in the spirit of
AUTOSAR E2E profile 1:

    byte 6, low nibble   alive counter, +1 (mod 16) per transmission of that frame
    byte 7               CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final XOR 0xFF) over the
                         11-bit identifier (2 bytes, little-endian) then bytes 0…6

Putting the identifier into the CRC catches a frame that arrives with the wrong ID. The
receiver checks the CRC first, then the counter (`AliveCounterCheck`); a frame failing
either is counted and dropped, never decoded.

`bus_load` gives the load of the frame set at the DBC cycle times for a bitrate, with the
nominal and the worst-case bit-stuffed length of a classical CAN frame, and
`frame_bits` the exact stuffed length of one concrete frame.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Mapping

import can
import cantools
from cantools.database.can import Database

DBC_PATH = Path(__file__).with_name("powersteer.dbc")

MOTOR_TORQUE_CMD = "MotorTorqueCmd"
ENCODERS = "Encoders"
RIDER_TORQUE = "RiderTorque"
IMU = "Imu"
DRIVE_STATUS = "DriveStatus"
WHEEL_SPEED = "WheelSpeed"

COUNTER_SIGNAL = "AliveCounter"
CHECKSUM_SIGNAL = "Checksum"
COUNTER_MODULO = 16
CHECKSUM_BYTE = 7
COUNTER_BYTE = 6

DRIVE_FAULT_SIGNALS = (
    "FaultOverCurrent",
    "FaultOverTemp",
    "FaultEncoder",
    "FaultCommandTimeout",
    "FaultCommandInvalid",
)


@functools.lru_cache(maxsize=1)
def load_database() -> Database:
    """The parsed DBC (cached; cantools databases are read-only in use)."""
    db = cantools.database.load_file(str(DBC_PATH))
    assert isinstance(db, Database)
    return db


def _crc8_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_CRC8 = _crc8_table()


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, final XOR 0xFF (check value of b"123456789" is 0x4B)."""
    crc = 0xFF
    for byte in data:
        crc = _CRC8[crc ^ byte]
    return crc ^ 0xFF


def frame_checksum(arbitration_id: int, data: bytes | bytearray) -> int:
    """The checksum byte of a frame: CRC over the ID (2 bytes LE) and data bytes 0…6."""
    return crc8_j1850(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + bytes(data[:CHECKSUM_BYTE]))


class FrameError(ValueError):
    """A received frame that must not be used; `kind` is what was wrong."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class AliveCounterCheck:
    """Receiver side of one frame's alive counter.

    Accepts a counter that advanced by 1…`max_delta` (mod 16) since the last accepted one
    (max_delta 2 tolerates one lost frame). A repeated counter (a frozen sender) or a jump
    is rejected. The check resynchronises only after `RESYNC_RUN` consecutive rejected frames
    that count up by exactly 1 among themselves, and accepts the frame that completes the run:
    a restarted sender costs two frames, while a sender stuck replaying two frames
    (n, n+1, n, n+1, …) never gets one through.
    """

    RESYNC_RUN = 3

    def __init__(self, max_delta: int = 2) -> None:
        if not 1 <= max_delta < COUNTER_MODULO:
            raise ValueError(f"max_delta must be within 1…{COUNTER_MODULO - 1}, got {max_delta}")
        self.max_delta = max_delta
        self._last_accepted: int | None = None
        self._last_rejected: int | None = None
        self._run = 0  # consecutive rejected frames counting up by 1, ending at _last_rejected

    def check(self, counter: int) -> bool:
        """True when the frame may be used; updates the state either way."""
        if self._last_accepted is None:
            ok = True
        else:
            delta = (counter - self._last_accepted) % COUNTER_MODULO
            ok = 1 <= delta <= self.max_delta
            if not ok:
                follows = self._last_rejected is not None and (counter - self._last_rejected) % COUNTER_MODULO == 1
                self._run = self._run + 1 if follows else 1
                ok = self._run >= self.RESYNC_RUN
        if ok:
            self._last_accepted, self._last_rejected, self._run = counter, None, 0
        else:
            self._last_rejected = counter
        return ok

    def reset(self) -> None:
        self._last_accepted = self._last_rejected = None
        self._run = 0


@dataclass(frozen=True)
class DecodedFrame:
    """A received frame that passed the checks: its DBC name, signals (physical units) and counter."""

    name: str
    signals: dict[str, Any]
    counter: int


class FrameCodec:
    """Encodes and decodes the DBC's frames with counters and checksums.

    Transmit counters are kept per frame; receive checks are the caller's
    (`AliveCounterCheck`), because only the caller knows which stream a frame belongs to.
    """

    def __init__(self, database: Database | None = None) -> None:
        self.db = database or load_database()
        self._tx_counter: dict[str, int] = {}
        self._by_id = {message.frame_id: message for message in self.db.messages}

    def frame_id(self, name: str) -> int:
        return self.db.get_message_by_name(name).frame_id

    def name_of(self, arbitration_id: int) -> str | None:
        message = self._by_id.get(arbitration_id)
        return message.name if message is not None else None

    def encode(self, name: str, signals: Mapping[str, Any], counter: int | None = None) -> can.Message:
        """A ready-to-send frame. `counter` None uses (and advances) this codec's own counter.

        Values outside a signal's DBC range raise ValueError (callers clamp first).
        """
        message = self.db.get_message_by_name(name)
        if counter is None:
            counter = self._tx_counter.get(name, 0)
            self._tx_counter[name] = (counter + 1) % COUNTER_MODULO
        values = {s.name: 0 for s in message.signals}
        values.update(signals)
        values[COUNTER_SIGNAL] = counter % COUNTER_MODULO
        values[CHECKSUM_SIGNAL] = 0
        try:
            data = bytearray(message.encode(values, scaling=True, strict=True))
        except (cantools.database.EncodeError, KeyError) as exc:
            raise ValueError(f"cannot encode {name}: {exc}") from None
        data[CHECKSUM_BYTE] = frame_checksum(message.frame_id, data)
        return can.Message(arbitration_id=message.frame_id, data=bytes(data), is_extended_id=False)

    def decode(self, msg: can.Message) -> DecodedFrame:
        """Check and decode a received frame; FrameError(kind) if it must not be used.

        kinds: "unknown_id", "length", "checksum", "decode". The counter check is left to
        the caller, who gets the counter in the result.
        """
        message = self._by_id.get(msg.arbitration_id)
        if message is None or msg.is_extended_id:
            raise FrameError("unknown_id", f"unknown frame id 0x{msg.arbitration_id:X}")
        data = bytes(msg.data)
        if len(data) != message.length:
            raise FrameError("length", f"{message.name}: {len(data)} bytes, expected {message.length}")
        if data[CHECKSUM_BYTE] != frame_checksum(message.frame_id, data):
            raise FrameError("checksum", f"{message.name}: checksum mismatch")
        try:
            signals = message.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:  # noqa: BLE001 - cantools raises several types for malformed payloads
            raise FrameError("decode", f"{message.name}: {exc}") from None
        assert isinstance(signals, dict)  # decode_containers=False: a container raises, any other a dict
        return DecodedFrame(message.name, dict(signals), int(data[COUNTER_BYTE]) & 0x0F)


# --- bus load -----------------------------------------------------------------------------

CLASSICAL_OVERHEAD_BITS = 47
"""SOF, 11-bit ID, RTR, IDE, r0, DLC, CRC 15, CRC delimiter, ACK 2, EOF 7, IFS 3."""


def nominal_frame_bits(payload_bytes: int) -> int:
    """Length of a classical standard-ID frame without stuff bits, bits (111 for 8 bytes)."""
    return CLASSICAL_OVERHEAD_BITS + 8 * payload_bytes


def worst_case_frame_bits(payload_bytes: int) -> int:
    """With the maximum number of stuff bits, bits (135 for 8 bytes; Davis et al., 2007)."""
    stuffable = 34 + 8 * payload_bytes
    return nominal_frame_bits(payload_bytes) + (stuffable - 1) // 4


def _crc15(bits: list[int]) -> int:
    crc = 0
    for bit in bits:
        crc_next = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if crc_next:
            crc ^= 0x4599
    return crc


def frame_bits(msg: can.Message) -> int:
    """Exact on-wire length of one classical standard-ID data frame incl. stuff bits and IFS."""
    bits = [0]  # SOF
    bits += [(msg.arbitration_id >> i) & 1 for i in range(10, -1, -1)]
    bits += [0, 0, 0]  # RTR, IDE, r0
    dlc = len(msg.data)
    bits += [(dlc >> i) & 1 for i in range(3, -1, -1)]
    for byte in bytes(msg.data):
        bits += [(byte >> i) & 1 for i in range(7, -1, -1)]
    crc = _crc15(bits)
    bits += [(crc >> i) & 1 for i in range(14, -1, -1)]
    stuffed, run, last = 0, 0, None
    for bit in bits:
        if bit == last:
            run += 1
            if run == 5:
                stuffed += 1
                last, run = 1 - bit, 1  # the stuff bit starts a new run
                continue
        else:
            last, run = bit, 1
    return len(bits) + stuffed + 1 + 2 + 7 + 3  # CRC delimiter, ACK, EOF, IFS


@dataclass(frozen=True)
class BusLoad:
    """Load of the frame set at one bitrate.

    Attributes:
        bitrate: bit/s.
        frames_per_s: frames per second of the whole set.
        nominal_fraction: load without stuff bits, 0…1.
        worst_case_fraction: load if every frame had the maximum stuff bits, 0…1.
        per_frame_hz: each frame's rate, Hz.
    """

    bitrate: int
    frames_per_s: float
    nominal_fraction: float
    worst_case_fraction: float
    per_frame_hz: dict[str, float]


def bus_load(bitrate: int = 1_000_000, database: Database | None = None, control_hz: float = 1000.0) -> BusLoad:
    """Bus load of every DBC frame at its GenMsgCycleTime (1 ms frames at `control_hz`)."""
    db = database or load_database()
    per_frame: dict[str, float] = {}
    nominal = worst = 0.0
    for message in db.messages:
        cycle_ms = message.cycle_time or 0
        if cycle_ms <= 0:
            continue
        rate = control_hz if cycle_ms == 1 else 1000.0 / cycle_ms
        per_frame[message.name] = rate
        nominal += rate * nominal_frame_bits(message.length)
        worst += rate * worst_case_frame_bits(message.length)
    return BusLoad(bitrate, sum(per_frame.values()), nominal / bitrate, worst / bitrate, per_frame)
