"""The bike emulator: SimBike behind the DBC on a python-can bus, playing drive + sensors.

Pacing (`pacing`):

    "command"  (default) the emulator steps the simulation exactly once per accepted
               motor-command frame: apply T_M, advance one period, publish the sensor
               cycle of the new t_k. Simulated time then follows the controller, so a
               closed loop over CAN gives the same numbers as the loop on `sim` directly,
               whatever the scheduling — this is what the tests use.
    "clock"    the emulator steps on its own 1 kHz clock like a real drive, holding the
               last command; a command older than `command_timeout_s` (20 ms) is replaced by
               0 N·m and flagged in DriveStatus (FaultCommandTimeout): the drive's own hard
               stop when its controller goes silent.

A sensor cycle is RiderTorque, then every 10th cycle Imu, WheelSpeed and DriveStatus, then
Encoders last: the Encoders frame closes the cycle (CanBike waits for it). The first cycle (t = 0)
is published by `start_cycle()` before any command. A simulated bike without a torque sensor
(`torque_sensor` False) sends no RiderTorque frames, as such a bike would.

In-process: `BikeEmulator(bus, sim)` with `poll()` from the test's own thread (fully
deterministic), or `start()`/`stop()` for a background thread. Across processes, without
kernel CAN modules: `python -m hwio.emulator --socketcand 127.0.0.1:29536` serves the
socketcand text protocol on TCP, and the controller side opens python-can's stock
`socketcand` interface on it (see docs/hwio.md). As the bike's own electronics it gets the
same treatment as the loop: `--rt-priority` (SCHED_FIFO where permitted), so a test on a
busy machine measures the controller, not an emulator starved of CPU. For fault tests the
process answers signals — SIGUSR1 toggles an injected drive fault (over-temperature), SIGUSR2
toggles its sensor frames off and on (a sensor gap) — and `--status-file` keeps a JSON view
of the drive (applied torque, command timeout, counters) up to date every 20 ms.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable

import can

from controller.sample import SensorSample
from hwio.frames import (
    DRIVE_STATUS,
    ENCODERS,
    IMU,
    MOTOR_TORQUE_CMD,
    RIDER_TORQUE,
    WHEEL_SPEED,
    AliveCounterCheck,
    FrameCodec,
    FrameError,
    frame_checksum,
)
from hwio.sim import SimBike

TWO_PI = 2.0 * math.pi
SLOW_FRAME_DIVIDER = 10
"""Imu, WheelSpeed and DriveStatus go out every 10th cycle (100 Hz at 1 kHz)."""
SPEED_LIMIT_M_S = 32.767
"""Largest speed the WheelSpeed frame can carry, m/s."""
DRIVE_STATE_RUNNING = 1


INT24_MAX = (1 << 23) - 1


def _clamp(value: float | None, bound: float) -> float:
    """value limited to ±bound; None or non-finite → 0 (a frame field must hold a number)."""
    if value is None or not math.isfinite(value):
        return 0.0
    return min(max(value, -bound), bound)


def _counts(angle_rad: float, counts_per_rad: float) -> int | None:
    """Encoder counts of an angle, or None when it cannot be encoded (non-finite, beyond int24)."""
    if not math.isfinite(angle_rad):
        return None
    counts = int(round(angle_rad * counts_per_rad))
    return counts if -INT24_MAX - 1 <= counts <= INT24_MAX else None


class BikeEmulator:
    """SimBike as the drive, encoders, torque sensor, IMU and wheel-speed sensor of the bike; see the module docstring.

    Args:
        bus: any python-can bus (virtual, socketcand server, socketcan …).
        sim: the simulated bike (its sensor model gives the encoder resolution).
        pacing: "command" or "clock".
        command_timeout_s: with "clock", a command older than this is replaced by zero, s.
        clock: monotonic time source, s.
    """

    def __init__(
        self,
        bus: can.BusABC,
        sim: SimBike,
        pacing: str = "command",
        command_timeout_s: float = 0.02,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if pacing not in ("command", "clock"):
            raise ValueError(f"pacing must be 'command' or 'clock', got {pacing!r}")
        self.bus = bus
        self.sim = sim
        self.pacing = pacing
        self.command_timeout_s = command_timeout_s
        self._clock = clock
        self._codec = FrameCodec()
        self._command_check = AliveCounterCheck()
        self._clients_seen = getattr(bus, "clients_served", None)
        self._counts_per_rev = sim.sim_config.sensors.encoder_counts_per_rev
        self._cycle = 0
        self._started = False
        self._command_nm = 0.0
        self._command_at: float | None = None
        self._command_timed_out = False
        self._last_command_invalid = False
        self._encoder_fault = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.counters: dict[str, int] = {
            "commands_rx": 0,
            "bad_checksum": 0,
            "bad_counter": 0,
            "other_frames": 0,
            "frames_tx": 0,
            "send_errors": 0,
            "recv_errors": 0,
        }
        self.fault_injection: dict[str, Any] = {}
        """Test hook: {"corrupt_checksum": n} / {"repeat_counter": n} / {"drop": set of names} /
        {"drive_fault": "FaultOverTemp"} alter what is sent."""

    # --- publishing ----------------------------------------------------------------------

    def start_cycle(self) -> None:
        """Publish the t = 0 sensor cycle (once; later calls do nothing)."""
        if not self._started:
            self._started = True
            self._publish(self.sim.read())

    def _send(self, name: str, signals: dict[str, Any]) -> None:
        if name in self.fault_injection.get("drop", set()):
            return
        msg = self._codec.encode(name, signals)
        data = bytearray(msg.data)
        if self.fault_injection.get("corrupt_checksum", 0) > 0 and name == ENCODERS:
            self.fault_injection["corrupt_checksum"] -= 1
            data[7] ^= 0x5A
        if self.fault_injection.get("repeat_counter", 0) > 0 and name == ENCODERS:
            # resend the previous counter value with a valid checksum: a frozen sender
            self.fault_injection["repeat_counter"] -= 1
            previous = (data[6] - 1) & 0x0F
            data[6] = (data[6] & 0xF0) | previous
            data[7] = frame_checksum(msg.arbitration_id, data)
        msg = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False)
        try:
            self.bus.send(msg)
        except Exception:  # the far end went away; the emulator keeps its own state
            self.counters["send_errors"] += 1
            return
        self.counters["frames_tx"] += 1

    def _publish(self, sample: SensorSample) -> None:
        per_count = self._counts_per_rev / TWO_PI
        handlebar_counts = _counts(sample.theta_h_rad, per_count)
        motor_counts = _counts(sample.theta_m_rad, per_count)
        self._encoder_fault = handlebar_counts is None or motor_counts is None
        if sample.rider_torque_nm is not None:  # None: the simulated bike has no torque sensor, nothing to send
            self._send(RIDER_TORQUE, {"RiderTorque": round(_clamp(sample.rider_torque_nm, 32.767), 3), "TorqueSensorFault": 0})
        if self._cycle % SLOW_FRAME_DIVIDER == 0:
            self._send(
                IMU,
                {
                    "Roll": round(_clamp(sample.roll_rad, 3.2767), 4),
                    "RollRate": round(_clamp(sample.roll_rate_rad_s, 32.767), 3),
                    "ImuFault": 0,
                },
            )
            speed = sample.speed_m_s
            speed_ok = speed is not None and math.isfinite(speed)  # else the sensor reports a fault, not a number
            self._send(WHEEL_SPEED, {"Speed": round(_clamp(speed, SPEED_LIMIT_M_S), 3), "WheelSpeedFault": int(not speed_ok)})
            faults = {
                "FaultCommandTimeout": int(self._command_timed_out),
                "FaultCommandInvalid": int(self._last_command_invalid),
                "FaultEncoder": int(self._encoder_fault),
            }
            if "drive_fault" in self.fault_injection:
                faults[self.fault_injection["drive_fault"]] = 1
            self._send(
                DRIVE_STATUS,
                {
                    **faults,
                    "DriveState": DRIVE_STATE_RUNNING,
                    "AppliedTorque": round(_clamp(self.sim.truth.motor_torque_nm, 32.767), 3),
                    "BusVoltage": 36.0,
                },
            )
        if not self._encoder_fault:  # an encoder that cannot count sends nothing: the controller sees STALE
            self._send(ENCODERS, {"HandlebarCounts": handlebar_counts, "MotorCounts": motor_counts})
        self._cycle += 1

    def _step(self, torque_nm: float) -> None:
        self.sim.write(torque_nm)
        self._publish(self.sim.read())

    # --- receiving -----------------------------------------------------------------------

    def _handle(self, msg: can.Message) -> bool:
        """Process one received frame; True when it was an accepted motor command."""
        clients = getattr(self.bus, "clients_served", None)
        if clients != self._clients_seen:
            # a new socketcand client is a new sender: its alive counter starts afresh
            self._clients_seen = clients
            self._command_check.reset()
        if msg.is_error_frame or self._codec.name_of(msg.arbitration_id) != MOTOR_TORQUE_CMD:
            self.counters["other_frames"] += 1
            return False
        try:
            frame = self._codec.decode(msg)
        except FrameError:
            self.counters["bad_checksum"] += 1
            self._last_command_invalid = True
            return False
        if not self._command_check.check(frame.counter):
            self.counters["bad_counter"] += 1
            self._last_command_invalid = True
            return False
        self._last_command_invalid = False
        self.counters["commands_rx"] += 1
        torque = float(frame.signals["TorqueCmd"]) if frame.signals["Enable"] else 0.0
        self._command_nm, self._command_at = torque, self._clock()
        if self.pacing == "command":
            self._step(torque)
        return True

    def poll(self, timeout_s: float = 0.0) -> int:
        """Handle every waiting frame (wait up to timeout_s for the first); returns commands accepted."""
        self.start_cycle()
        accepted = 0
        timeout = timeout_s
        while True:
            try:
                msg = self.bus.recv(timeout=timeout)
            except Exception:
                self.counters["recv_errors"] += 1
                return accepted
            if msg is None:
                return accepted
            accepted += int(self._handle(msg))
            timeout = 0.0

    @property
    def command_timed_out(self) -> bool:
        """The drive's command timeout fired: no command for command_timeout_s, 0 N·m applied."""
        return self._command_timed_out

    def clock_tick(self) -> None:
        """One period of the clock-paced drive: hold the last command, or zero after a timeout."""
        self.start_cycle()
        fresh = self._command_at is not None and self._clock() - self._command_at <= self.command_timeout_s
        self._command_timed_out = self._command_at is not None and not fresh
        self._step(self._command_nm if fresh else 0.0)

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Serve until `stop` is set or `duration_s` (wall time) has passed."""
        stop = stop or self._stop
        self.start_cycle()
        period = self.sim.sim_config.dt_s
        start = time.perf_counter()
        next_tick = start + period
        while not stop.is_set() and (duration_s is None or time.perf_counter() - start < duration_s):
            if self.pacing == "command":
                self.poll(timeout_s=0.05)
                continue
            self.poll(timeout_s=max(0.0, next_tick - time.perf_counter()))
            if time.perf_counter() >= next_tick:
                self.clock_tick()
                next_tick += period
                if time.perf_counter() - next_tick > 0.1:  # far behind (machine stalled): resynchronise
                    next_tick = time.perf_counter() + period

    # --- background thread ---------------------------------------------------------------

    def start(self) -> "BikeEmulator":
        """Run `run()` in a daemon thread until `stop()`."""
        self.start_cycle()
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="bike-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> "BikeEmulator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _parse_host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def main(argv: list[str] | None = None) -> None:
    from hwio.socketcand_server import SocketcandServerBus

    parser = argparse.ArgumentParser(
        prog="python -m hwio.emulator", description="Emulate the power-steering bike (SimBike) on a CAN bus"
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--socketcand", type=_parse_host_port, metavar="HOST:PORT", help="serve the socketcand protocol on TCP (default 127.0.0.1:29536)")
    where.add_argument("--interface", help="use a python-can interface instead (socketcan, virtual, slcan …)")
    parser.add_argument("--channel", default="can0", help="channel of --interface (or the socketcand bus name)")
    parser.add_argument("--bitrate", type=int, default=1_000_000)
    parser.add_argument("--pacing", choices=("command", "clock"), default="command")
    parser.add_argument("--mass-kg", type=float, default=10.0, help="front-seat load, kg")
    parser.add_argument("--spring", choices=("A", "B"), default="B")
    parser.add_argument("--profile", default="alternating_30deg", help="rider profile (hwio.rider.PROFILES)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds (wall time)")
    parser.add_argument("--command-timeout-s", type=float, default=0.02, help="clock pacing: the drive zeroes a command this old, s")
    parser.add_argument("--rt-priority", type=int, default=None, help="SCHED_FIFO priority 1-99 where permitted")
    parser.add_argument("--status-file", type=Path, default=None, help="keep a JSON view of the drive here (every 20 ms)")
    args = parser.parse_args(argv)

    if args.rt_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except OSError as exc:
            print(f"emulator: SCHED_FIFO {args.rt_priority} refused ({exc}); normal scheduling", flush=True)
    sim = SimBike(mass_kg=args.mass_kg, spring=args.spring, rider_profile=args.profile)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if args.interface:
        bus: can.BusABC = can.Bus(interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    else:
        host, port = args.socketcand or ("127.0.0.1", 29536)
        bus = SocketcandServerBus(host=host, port=port, channel=args.channel)
        print(f"emulator: socketcand on {host}:{bus.port} bus {args.channel}, pacing {args.pacing}", flush=True)
    emulator = BikeEmulator(bus, sim, pacing=args.pacing, command_timeout_s=args.command_timeout_s)
    signal.signal(signal.SIGUSR1, lambda *_: _toggle(emulator.fault_injection, "drive_fault", "FaultOverTemp"))
    signal.signal(signal.SIGUSR2, lambda *_: _toggle(emulator.fault_injection, "drop", {ENCODERS, RIDER_TORQUE}))
    writer = None
    if args.status_file is not None:
        writer = threading.Thread(target=_write_status, args=(emulator, args.status_file, stop), daemon=True)
        writer.start()
    try:
        emulator.run(duration_s=args.duration, stop=stop)
        print(f"emulator: stopped at t = {sim.truth.t_s:.3f} s, {emulator.counters}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        if writer is not None:
            writer.join(1.0)
        bus.shutdown()


def _toggle(injection: dict[str, Any], key: str, value: Any) -> None:
    if key in injection:
        del injection[key]
    else:
        injection[key] = value


def _write_status(emulator: BikeEmulator, path: Path, stop: threading.Event) -> None:
    """The drive as a test sees it, rewritten atomically every 20 ms until stopped."""
    tmp = path.with_suffix(".tmp")
    while not stop.wait(0.02):
        truth = emulator.sim.truth
        body = {"wall_time_s": time.time(), "t_s": truth.t_s, "applied_torque_nm": truth.motor_torque_nm,
                "command_timed_out": emulator.command_timed_out, "fault_injection": sorted(emulator.fault_injection),
                **emulator.counters}
        tmp.write_text(json.dumps(body))
        tmp.replace(path)


if __name__ == "__main__":
    main()
