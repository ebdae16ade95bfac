"""CanBike: the real bike over CAN (registry name "can"), frames of hwio/powersteer.dbc.

Any python-can interface works without code changes — `interface`, `channel`, `bitrate`
and any extra keyword (e.g. `host`, `port` for socketcand) go straight to `can.Bus`:

    CanBike(interface="socketcan", channel="can0")
    CanBike(interface="slcan", channel="/dev/ttyACM0", bitrate=1_000_000)
    CanBike(interface="pcan", channel="PCAN_USBBUS1")
    CanBike(interface="virtual", channel="bike")                       # tests, in-process
    CanBike(interface="socketcand", channel="can0", host="127.0.0.1", port=29536)  # emulator

Reading. `read()` takes every frame waiting in the receive queue; if no new `Encoders`
frame (the frame that closes a sensor cycle) has arrived since the previous read it waits
up to `rx_wait_s` for one. It then returns the latest accepted value of every sensor.
Frames with a wrong checksum or alive counter are counted and dropped, never used. So the
bike's own sensor cycle paces a loop that calls `read()` right after each `write()`
(`capabilities.paced_by_sensor_cycle`): the loop wakes when the frame arrives, and `rx_wait_s` is its watchdog.

Staleness. Each sample carries `age_s`, the age of its per-tick (1 kHz) values on this
process's clock. Older than `stale_after_s` (default 1.5 ms: one cycle missed) marks the
sample STALE — a sensor gap, graded by the loop (hold, ramp, latch; controller.loop); a
100 Hz frame (IMU, drive status) older than `slow_stale_after_s` (default 50 ms) marks it
STATUS_STALE (the drive's faults can no longer be seen: the loop latches). The wheel speed
(`WheelSpeed`, 100 Hz) is optional: no assist depends on it alone, so a WheelSpeed frame older than
`slow_stale_after_s`, never received, or reporting its fault bit gives `speed_m_s` None (counted),
never a stale number and never an unusable sample.

Tap. `frame_tap(msg, is_tx)`, if given, sees every accepted-or-not frame received and every
command sent (the loop process copies them to shared memory for the run's can.asc).

Errors. A send or receive error, an error frame or a bus in the ERROR (bus-off) state set
BUS_ERROR on the next sample and count in `counters`; nothing raises out of `read()` or
`write()`. Only the constructor raises: ValueError for bad options, ConnectionError when
the bus cannot be opened.

A lost bus is reopened. A python-can bus whose connection went away does not come back by
itself: socketcand's client keeps its dead TCP socket (every send "Broken pipe", every receive
empty), a socketcan socket bound to a USB adapter that was unplugged stays bound to an interface
that no longer exists, a PCAN handle of a replugged adapter stays stale. So `reopen_after_errors`
sends or receives in a row that raise (none succeeding in between: a transmit queue full once is
not a lost bus) make the bus *lost*: from then on every sample is BUS_ERROR ("CAN bus lost: …",
the loop stays in the safe state: no assist on a broken bus), `write()` sends nothing (the drive's
own command timeout zeroes the motor), `read()` waits `rx_wait_s` as in a sensor gap, and a
background thread shuts the old bus down and tries to open a new one every `reopen_interval_s`
until one opens. Off the tick thread because an attempt may block: python-can's socketcand client
retries a refused TCP connect for 10 s in a busy loop and waits without a timeout for the server's
greeting, so an attempt there first probes the server (connect, its "< hi >" within
`PROBE_TIMEOUT_S`, close) and opens only when it answered. The new bus is taken over at the next
`read()` with everything received before cleared (alive-counter checks too): the samples say "CAN
bus reopened" and are STALE until fresh frames arrive. The safe state stays latched: leaving it is
the operator's `POST /api/reset`. A bus passed in (`bus=`) is not ours to reopen: its failures stay
plain bus errors. Counted in `counters.extra`: `bus_lost`, `reopen_attempts`, `reopen_failures`,
`reopens`.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import can

from controller.sample import UNUSABLE, Health, SensorSample
from hwio.base import BackendCapabilities, BackendCounters, BikeIO
from hwio.frames import (
    DRIVE_FAULT_SIGNALS,
    DRIVE_STATUS,
    ENCODERS,
    IMU,
    MOTOR_TORQUE_CMD,
    RIDER_TORQUE,
    WHEEL_SPEED,
    AliveCounterCheck,
    FrameCodec,
    FrameError,
)

TWO_PI = 2.0 * math.pi
TORQUE_CMD_LIMIT_NM = 32.767
"""Largest torque the command frame can carry, N·m."""
FAST_FRAMES = (ENCODERS, RIDER_TORQUE)
SLOW_FRAMES = (IMU, DRIVE_STATUS)
OPTIONAL_FRAMES = (WHEEL_SPEED,)
"""Frames whose loss only makes their value absent (None), never the sample stale or unusable."""
PROBE_TIMEOUT_S = 0.5
"""Longest wait for a socketcand server's TCP port to answer before a reopen attempt, s."""
CLOSE_JOIN_S = 2.0
"""How long `close()` waits for the reopen thread to finish its attempt, s."""


class CanBike(BikeIO):
    """The bike behind the seam over a python-can bus; see the module docstring.

    Args:
        interface: python-can interface name ("socketcan", "slcan", "pcan", "virtual", "socketcand", …).
        channel: the interface's channel.
        bitrate: bit/s (ignored by interfaces without one, e.g. virtual).
        encoder_counts_per_rev: encoder resolution, counts/rev (must match the bike).
        stale_after_s: age limit of the 1 kHz sensor frames, s.
        slow_stale_after_s: age limit of the 100 Hz frames (IMU, drive status, wheel speed), s.
        rx_wait_s: how long `read()` waits for a new sensor cycle, s (the loop's watchdog).
        frame_tap: called with every frame received and every command sent, and whether it was sent.
        counter_max_delta: alive-counter steps accepted between two frames (2 = one may be lost).
        torque_sensor: False when the bike has no rider-torque sensor (rider_torque_nm None).
        imu: False when the bike has no IMU (roll None).
        wheel_speed: False when the bike has no wheel-speed sensor (speed None, nothing counted).
        clock: monotonic time source, s (tests inject a fake one).
        bus: an already open bus to use instead of opening one (not shut down by close(), never reopened).
        reopen_after_errors: sends/receives raising in a row that make the bus lost (reopened).
        reopen_interval_s: time between two reopen attempts of a lost bus, s; None: never reopened.
        **bus_options: passed to `can.Bus` (host, port, receive_own_messages, …).
    """

    name = "can"
    capabilities = BackendCapabilities(real_hardware=True, frame_tap=True, paced_by_sensor_cycle=True)
    """The real bike; frames to a tap; the Encoders frame paces the loop (`cycles_last_read`)."""

    def __init__(
        self,
        interface: str = "socketcan",
        channel: str | int = "can0",
        bitrate: int = 1_000_000,
        encoder_counts_per_rev: int = 10_000,
        stale_after_s: float = 0.0015,
        slow_stale_after_s: float = 0.05,
        rx_wait_s: float = 0.0015,
        counter_max_delta: int = 2,
        torque_sensor: bool = True,
        imu: bool = True,
        wheel_speed: bool = True,
        clock: Callable[[], float] = time.monotonic,
        bus: can.BusABC | None = None,
        frame_tap: Callable[[can.Message, bool], None] | None = None,
        reopen_after_errors: int = 3,
        reopen_interval_s: float | None = 0.5,
        **bus_options: Any,
    ) -> None:
        for name, value in (("stale_after_s", stale_after_s), ("slow_stale_after_s", slow_stale_after_s), ("rx_wait_s", rx_wait_s)):
            if not (math.isfinite(value) and 0.0 <= value <= 60.0):
                raise ValueError(f"{name} must be within 0…60 s, got {value!r}")
        if not (isinstance(reopen_after_errors, int) and reopen_after_errors >= 1):
            raise ValueError(f"reopen_after_errors must be an integer ≥ 1, got {reopen_after_errors!r}")
        if reopen_interval_s is not None and not (math.isfinite(reopen_interval_s) and 0.01 <= reopen_interval_s <= 60.0):
            raise ValueError(f"reopen_interval_s must be within 0.01…60 s or None, got {reopen_interval_s!r}")
        if not (isinstance(encoder_counts_per_rev, int) and encoder_counts_per_rev >= 16):
            raise ValueError(f"encoder_counts_per_rev must be an integer ≥ 16, got {encoder_counts_per_rev!r}")
        self._codec = FrameCodec()
        self._rad_per_count = TWO_PI / encoder_counts_per_rev
        self._stale_after_s = stale_after_s
        self._slow_stale_after_s = slow_stale_after_s
        self._rx_wait_s = rx_wait_s
        self._torque_sensor = torque_sensor
        self._imu = imu
        self._wheel_speed = wheel_speed
        self._clock = clock
        self._frame_tap = frame_tap
        self.cycles_last_read = 0
        """Sensor cycles (Encoders frames) the last read() took in: 1 normally, 0 in a gap, > 1 after a late read."""
        self._counters = BackendCounters(
            extra={
                "unknown_id": 0,
                "bad_length": 0,
                "decode_errors": 0,
                "error_frames": 0,
                "send_errors": 0,
                "recv_errors": 0,
                "commands_clamped": 0,
                "nonfinite_commands": 0,
                "wheel_speed_stale": 0,
                "wheel_speed_faults": 0,
                "bus_lost": 0,
                "reopen_attempts": 0,
                "reopen_failures": 0,
                "reopens": 0,
            }
        )
        self._counter_max_delta = counter_max_delta
        self._checks: dict[str, AliveCounterCheck] = {}
        self._latest: dict[str, dict[str, Any]] = {}
        self._received_at: dict[str, float] = {}
        self._forget_frames()  # the checks
        self._cycle_seen = False
        self._pending_bus_error = ""
        self._closed = False
        self._owns_bus = bus is None
        self._bus_args: dict[str, Any] = dict(interface=interface, channel=channel, bitrate=bitrate, **bus_options)
        self._reopen_after_errors = reopen_after_errors
        self._reopen_interval_s = reopen_interval_s
        self._errors_in_a_row = 0
        self._lost = ""
        """Why the bus is lost ("" while it works); set and cleared by the tick thread only."""
        self._reopen_error = ""
        self._reopened_note = ""
        self._reopened = threading.Event()
        self._stop_reopening = threading.Event()
        self._handover = threading.Lock()
        self._new_bus: can.BusABC | None = None
        self._reopener: threading.Thread | None = None
        if bus is None:
            try:
                bus = can.Bus(**self._bus_args)
            except (can.CanError, OSError, ImportError, TimeoutError) as exc:
                raise ConnectionError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc
        self._bus: can.BusABC = bus
        self.channel_info = f"{interface}:{channel}"
        self._t0 = clock()

    # --- the seam ------------------------------------------------------------------------

    @property
    def counters(self) -> BackendCounters:
        return self._counters

    def read(self) -> SensorSample:
        self._cycle_seen = False
        self.cycles_last_read = 0
        # the loop's pace while there is no bus: rx_wait_s, as in a sensor gap, or less if it comes back
        if self._lost and not self._closed and self._reopened.wait(self._rx_wait_s):
            self._take_reopened_bus()
        if not self._closed and not self._lost:
            self._drain(wait_s=0.0)
            if not self._cycle_seen and self._rx_wait_s > 0.0:
                deadline = self._clock() + self._rx_wait_s
                while not self._cycle_seen and not self._pending_bus_error:
                    remaining = deadline - self._clock()
                    if remaining <= 0.0:
                        break
                    self._drain(wait_s=remaining)
        return self._sample()

    def write(self, motor_torque_nm: float) -> None:
        if self._closed or self._lost:
            return
        if not math.isfinite(motor_torque_nm):
            self._counters.extra["nonfinite_commands"] += 1
            self._send_command(0.0, enable=False)
            return
        if abs(motor_torque_nm) > TORQUE_CMD_LIMIT_NM:
            self._counters.extra["commands_clamped"] += 1
            motor_torque_nm = math.copysign(TORQUE_CMD_LIMIT_NM, motor_torque_nm)
        self._send_command(float(motor_torque_nm), enable=True)

    def close(self) -> None:
        """Command zero torque (drive disabled), then release the bus (a lost bus: stop reopening it,
        waiting up to CLOSE_JOIN_S for an attempt under way). Idempotent."""
        if self._closed:
            return
        if not self._lost:
            self._send_command(0.0, enable=False)
        self._closed = True
        if self._lost:
            self._stop_reopening.set()
            if self._reopener is not None:
                self._reopener.join(CLOSE_JOIN_S)
            with self._handover:
                new_bus, self._new_bus = self._new_bus, None
            if new_bus is not None:
                _shut_down(new_bus)
        elif self._owns_bus:
            _shut_down(self._bus)

    # --- receiving -----------------------------------------------------------------------

    def _drain(self, wait_s: float) -> None:
        """Handle every waiting frame; block up to wait_s for the first one."""
        timeout: float = wait_s
        while True:
            try:
                msg = self._bus.recv(timeout=timeout)
            except Exception as exc:  # noqa: BLE001 - adapter gone, bus shut down, socket error …
                self._counters.extra["recv_errors"] += 1
                self._failed(f"receive failed: {exc}")
                return
            if msg is None:
                return
            self._errors_in_a_row = 0
            self._handle(msg)
            timeout = 0.0

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._counters.extra["error_frames"] += 1
            self._bus_error("error frame on the bus")
            return
        name = self._codec.name_of(msg.arbitration_id)
        if self._frame_tap is not None:
            self._frame_tap(msg, False)
        if name is None or name == MOTOR_TORQUE_CMD:
            if name is None:
                self._counters.extra["unknown_id"] += 1
            return  # our own command (echo) or a frame of another node
        self._counters.frames_rx += 1
        try:
            frame = self._codec.decode(msg)
        except FrameError as exc:
            key = {"checksum": None, "length": "bad_length", "decode": "decode_errors"}.get(exc.kind, "decode_errors")
            if key is None:
                self._counters.bad_checksum += 1
            else:
                self._counters.extra[key] += 1
            return
        if not self._checks[name].check(frame.counter):
            self._counters.bad_counter += 1
            return
        self._latest[name] = frame.signals
        self._received_at[name] = self._arrival_time(msg)
        if name == ENCODERS:
            self._cycle_seen = True
            self.cycles_last_read += 1

    def _arrival_time(self, msg: can.Message) -> float:
        """When the frame arrived, on this backend's clock.

        python-can stamps frames on arrival (wall time); how long ago that was is what makes a
        value stale, not when a late loop got round to draining it. With an injected clock (tests)
        or an implausible stamp, the drain time is used.
        """
        now = self._clock()
        if self._clock is time.monotonic and msg.timestamp:
            waited = time.time() - msg.timestamp
            if 0.0 <= waited < 10.0:
                return now - waited
        return now

    def _bus_error(self, detail: str) -> None:
        self._counters.bus_errors += 1
        self._pending_bus_error = detail

    def _forget_frames(self) -> None:
        """Nothing received yet: no latest values, fresh alive-counter checks (a new bus, a restarted sender)."""
        self._checks = {name: AliveCounterCheck(self._counter_max_delta) for name in (*FAST_FRAMES, *SLOW_FRAMES, *OPTIONAL_FRAMES)}
        self._latest.clear()
        self._received_at.clear()

    # --- a lost bus ----------------------------------------------------------------------

    def _failed(self, detail: str) -> None:
        """A send or receive raised: a bus error; the bus is lost after reopen_after_errors in a row (when it is
        ours to reopen)."""
        self._bus_error(detail)
        self._errors_in_a_row += 1
        interval = self._reopen_interval_s
        if self._errors_in_a_row >= self._reopen_after_errors and not self._lost and self._owns_bus and interval is not None:
            self._lose_bus(detail, interval)

    def _lose_bus(self, detail: str, interval_s: float) -> None:
        """Stop using the bus and hand it to the reopen thread, which shuts it down and opens a new one."""
        self._lost = detail
        self._reopen_error = ""
        self._counters.extra["bus_lost"] += 1
        self._reopened.clear()
        self._reopener = threading.Thread(target=self._reopen, args=(self._bus, interval_s), name="can-reopen", daemon=True)
        self._reopener.start()

    def _reopen(self, old: can.BusABC, interval_s: float) -> None:
        """The reopen thread: shut the lost bus down, then try to open a new one every interval_s (the
        first after one interval too: a bus that has just failed is not back at once)."""
        _shut_down(old)
        while not self._stop_reopening.wait(interval_s):
            self._counters.extra["reopen_attempts"] += 1
            try:
                self._probe()
                bus = can.Bus(**self._bus_args)
            except Exception as exc:  # noqa: BLE001 - can.CanError, OSError, TimeoutError, an interface's own …
                self._counters.extra["reopen_failures"] += 1
                self._reopen_error = f"attempt {self._counters.extra['reopen_attempts']} failed: {exc}"
                continue
            with self._handover:
                if self._stop_reopening.is_set():  # closed meanwhile: nobody will take it over
                    _shut_down(bus)
                else:
                    self._new_bus = bus
                    self._reopened.set()
            return

    def _probe(self) -> None:
        """socketcand only: connect to the server, wait for its greeting and close; OSError when it does not
        greet within PROBE_TIMEOUT_S. python-can's client would spin for 10 s on a refused connect, and wait
        for ever for the greeting of a server that accepts but does not serve (a one-client server still
        serving the connection that was lost)."""
        if self._bus_args["interface"] != "socketcand":
            return
        with socket.create_connection((self._bus_args["host"], int(self._bus_args["port"])), timeout=PROBE_TIMEOUT_S) as probe:
            greeting = probe.recv(16)
        if not greeting.startswith(b"< hi >"):
            raise ConnectionError(f"socketcand server did not greet: {greeting!r}")

    def _take_reopened_bus(self) -> None:
        """On the tick thread: use the bus the reopen thread opened, with nothing of the old one's frames."""
        with self._handover:
            bus, self._new_bus = self._new_bus, None
        self._reopened.clear()
        assert bus is not None  # set before _reopened, both under the handover lock
        self._bus = bus
        self._forget_frames()
        self._pending_bus_error = ""
        self._errors_in_a_row = 0
        self._counters.extra["reopens"] += 1
        self._reopened_note = f"CAN bus reopened (lost: {self._lost}; attempt {self._counters.extra['reopen_attempts']})"
        self._lost = ""

    # --- the sample ----------------------------------------------------------------------

    def _age(self, name: str, now: float) -> float:
        received = self._received_at.get(name)
        return math.inf if received is None else now - received

    def _sample(self) -> SensorSample:
        now = self._clock()
        health = Health.OK
        details: list[str] = []
        fast = [ENCODERS] + ([RIDER_TORQUE] if self._torque_sensor else [])
        slow = ([IMU] if self._imu else []) + [DRIVE_STATUS]
        ages = {name: self._age(name, now) for name in (*fast, *slow)}
        for name in fast:
            if ages[name] > self._stale_after_s:
                health |= Health.STALE
                details.append(f"{name} {'never received' if math.isinf(ages[name]) else f'{ages[name] * 1e3:.1f} ms old'}")
        for name in slow:
            if ages[name] > self._slow_stale_after_s:
                health |= Health.STATUS_STALE
                details.append(f"{name} {'never received' if math.isinf(ages[name]) else f'{ages[name] * 1e3:.1f} ms old'}")
        if health & (Health.STALE | Health.STATUS_STALE):
            self._counters.stale_samples += 1

        encoders = self._latest.get(ENCODERS, {})
        theta_h = encoders.get("HandlebarCounts", 0) * self._rad_per_count
        theta_m = encoders.get("MotorCounts", 0) * self._rad_per_count

        rider_torque: float | None = None
        if self._torque_sensor:
            torque_frame = self._latest.get(RIDER_TORQUE)
            rider_torque = float(torque_frame["RiderTorque"]) if torque_frame else 0.0
            if torque_frame and torque_frame.get("TorqueSensorFault"):
                health |= Health.HW_FAULT
                details.append("torque sensor fault")
        else:
            health |= Health.NO_TORQUE_SENSOR

        roll = roll_rate = None
        if self._imu and IMU in self._latest:
            roll, roll_rate = float(self._latest[IMU]["Roll"]), float(self._latest[IMU]["RollRate"])
            if self._latest[IMU].get("ImuFault"):
                health |= Health.HW_FAULT
                details.append("IMU fault")

        speed = self._speed(now)

        status = self._latest.get(DRIVE_STATUS)
        if status:
            faults = [name[5:] for name in DRIVE_FAULT_SIGNALS if status.get(name)]
            if faults:
                health |= Health.HW_FAULT
                details.append("drive fault: " + ", ".join(faults))

        if self._reopened_note:  # until a sample is usable again
            details.insert(0, self._reopened_note)
        if self._lost:
            health |= Health.BUS_ERROR
            details.append(f"CAN bus lost: {self._lost}; reopening" + (f" ({self._reopen_error})" if self._reopen_error else ""))
            self._pending_bus_error = ""
        elif self._pending_bus_error:
            health |= Health.BUS_ERROR
            details.append(self._pending_bus_error)
            self._pending_bus_error = ""
        elif self._bus_state_is_error():
            health |= Health.BUS_ERROR
            details.append("bus in error state (bus-off)")
            self._counters.bus_errors += 1

        if not (math.isfinite(theta_h) and math.isfinite(theta_m)) or abs(theta_h) > math.pi:
            health |= Health.IMPLAUSIBLE
            details.append(f"handlebar angle {theta_h:.3f} rad out of range")

        if not health & UNUSABLE:
            self._reopened_note = ""
        age = max(ages[name] for name in fast)
        received_encoders = self._received_at.get(ENCODERS)
        return SensorSample(
            t_s=(received_encoders if received_encoders is not None else now) - self._t0,
            theta_h_rad=theta_h,
            theta_m_rad=theta_m,
            rider_torque_nm=rider_torque,
            roll_rad=roll,
            roll_rate_rad_s=roll_rate,
            speed_m_s=speed,
            age_s=age,
            health=health,
            detail="; ".join(details),
        )

    def _speed(self, now: float) -> float | None:
        """The wheel speed, m/s, or None: no sensor, no frame yet, a frame older than
        slow_stale_after_s (counted: a held speed would be a lie) or one flagging a fault (counted).
        Never a health flag: the sample stays usable without it."""
        frame = self._latest.get(WHEEL_SPEED) if self._wheel_speed else None
        if frame is None:
            return None
        if self._age(WHEEL_SPEED, now) > self._slow_stale_after_s:
            self._counters.extra["wheel_speed_stale"] += 1
            return None
        if frame.get("WheelSpeedFault"):
            self._counters.extra["wheel_speed_faults"] += 1
            return None
        return float(frame["Speed"])

    def _bus_state_is_error(self) -> bool:
        try:
            return self._bus.state == can.BusState.ERROR
        except Exception:  # noqa: BLE001 - interfaces without state reporting
            return False

    # --- sending -------------------------------------------------------------------------

    def _send_command(self, torque_nm: float, enable: bool) -> None:
        msg = self._codec.encode(MOTOR_TORQUE_CMD, {"TorqueCmd": round(torque_nm, 3), "Enable": int(enable)})
        try:
            self._bus.send(msg, timeout=0.001)
        except Exception as exc:  # noqa: BLE001 - can.CanError, OSError, a closed bus …
            self._counters.extra["send_errors"] += 1
            self._failed(f"send failed: {exc}")
            return
        self._errors_in_a_row = 0
        self._counters.frames_tx += 1
        if self._frame_tap is not None:
            msg.timestamp = time.time()
            self._frame_tap(msg, True)


def _shut_down(bus: can.BusABC) -> None:
    """Release a bus; one that is already gone may raise, and is released as far as it can be."""
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001 - a bus that is already gone cannot be shut down twice
        pass
