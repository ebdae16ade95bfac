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

Fault injection (`fault_injection`, the fault campaign's and the tests' hook). Counts are sensor
cycles (1 ms each at 1 kHz) unless named otherwise; each injection ends by itself when its count
is used up (the toggles of SIGUSR1/SIGUSR2 stay until toggled again):

    "drop": {names}                   never send these frames (SIGUSR2 toggles {Encoders, RiderTorque})
    "drop_cycles": n                  send no sensor frame at all for n cycles (a sensor gap that ends)
    "corrupt_checksum": n             the next n Encoders frames with a wrong CRC-8
    "repeat_counter": n               the next n Encoders frames all carry the alive counter of the frame
                                      before them (valid CRC, fresh data): a frozen counter
    "delay": {"cycles": d, "for_cycles": n}   the frames of the next n cycles go out d cycles late
                                      (queued in order: a transport delay; each arrives stamped on arrival)
    "duplicate": n                    every frame of the next n cycles is sent twice (same counter and CRC)
    "stuck_encoder": n                the handlebar encoder's counts frozen at their value for n cycles,
                                      counter and CRC still valid (a stuck sensor, not a dead one)
    "torque_offset": {"nm": x, "cycles": n}           the rider-torque sensor reads x N·m more for n cycles
    "torque_noise": {"nm": s, "cycles": n, "seed": k}  Gaussian noise of s N·m (seeded) on it for n cycles
    "imu_fault": n                    the IMU frames of the next n cycles carry ImuFault = 1
    "bus_off": n                      one error frame (bus-off), then nothing sent and no command taken
                                      for n cycles (the node is off the bus); then it rejoins
    "drive_fault": "FaultOverTemp"    a drive fault bit set in DriveStatus (SIGUSR1 toggles it)

Across processes `--control 127.0.0.1:PORT` (loopback only; port 0 picks one, printed as
"emulator: control on HOST:PORT") serves a line protocol on TCP: one JSON object per line, one
JSON answer per line. {"inject": {...}} adds injections (applied by the emulator's own thread
at the next sensor cycle; the answer says at which cycle), {"clear": true} ends them all,
{"status": true} answers the counters and the active injections, {"trace": WALL_S} answers the
drive's record since that wall time: one row per period, [wall time, sim time, torque applied,
command taken (null: none that period), command timed out] — what the motor did, whatever the
controller believed it sent.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import random
import signal
import socket
import socketserver
import threading
import time
from pathlib import Path
from typing import Any
from collections.abc import Callable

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
TRACE_PERIODS = 120_000
"""Periods of the drive's record kept (2 min at 1 kHz)."""
CAN_ERR_FLAG, CAN_ERR_BUSOFF = 0x20000000, 0x40
"""SocketCAN's error-frame flag and its bus-off error class (linux/can/error.h)."""
COUNTED_INJECTIONS = ("drop_cycles", "corrupt_checksum", "repeat_counter", "duplicate", "stuck_encoder", "imu_fault", "bus_off")
"""Injections whose value is a number of cycles (or frames) left."""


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
        """Test hook: what is sent is altered while a key is present (module docstring: the keys)."""
        self._control: collections.deque[tuple[dict[str, Any], threading.Event, dict[str, Any]]] = collections.deque()
        self._delayed: collections.deque[tuple[int, can.Message]] = collections.deque()
        self._frozen_counter: int | None = None
        """The alive counter a `repeat_counter` injection holds its frames at (None: none)."""
        self._stuck_counts: int | None = None
        self._noise_rng: random.Random | None = None
        self._command_this_period: float | None = None
        self.trace: collections.deque[tuple[float, float, float, float | None, bool]] = collections.deque(maxlen=TRACE_PERIODS)
        """The drive's record, one row per period: (wall s, sim s, applied N·m, command taken or None, timed out)."""

    # --- publishing ----------------------------------------------------------------------

    def start_cycle(self) -> None:
        """Publish the t = 0 sensor cycle (once; later calls do nothing)."""
        if not self._started:
            self._started = True
            self._publish(self.sim.read())

    def _send(self, name: str, signals: dict[str, Any]) -> None:
        if name in self.fault_injection.get("drop", set()) or self.fault_injection.get("drop_cycles", 0) > 0:
            return
        if self.fault_injection.get("bus_off", 0) > 0:
            return  # off the bus: nothing goes out
        msg = self._codec.encode(name, signals)
        data = bytearray(msg.data)
        if self.fault_injection.get("corrupt_checksum", 0) > 0 and name == ENCODERS:
            self.fault_injection["corrupt_checksum"] -= 1
            data[7] ^= 0x5A
        if self.fault_injection.get("repeat_counter", 0) > 0 and name == ENCODERS:
            # a frozen sender: every one of the n frames carries the counter of the last frame before
            # them (valid checksum), fresh data; then the counter goes on where it would have been
            self.fault_injection["repeat_counter"] -= 1
            if self._frozen_counter is None:
                self._frozen_counter = (data[6] - 1) & 0x0F
            data[6] = (data[6] & 0xF0) | self._frozen_counter
            data[7] = frame_checksum(msg.arbitration_id, data)
            if self.fault_injection["repeat_counter"] <= 0:
                self._frozen_counter = None
        msg = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False)
        delay = self.fault_injection.get("delay")
        if delay is not None or self._delayed:
            due = self._cycle + (int(delay["cycles"]) if delay is not None else 0)
            self._delayed.append((due, msg))  # behind every frame already waiting: the order is kept
            return
        copies = 2 if self.fault_injection.get("duplicate", 0) > 0 else 1
        for _ in range(copies):
            self._transmit(msg)

    def _transmit(self, msg: can.Message) -> None:
        msg.timestamp = 0.0  # stamped when it goes out (the socketcand server stamps a 0 with its clock)
        try:
            self.bus.send(msg)
        except Exception:  # noqa: BLE001 - the far end went away (any error of any bus); the emulator keeps its own state
            self.counters["send_errors"] += 1
            return
        self.counters["frames_tx"] += 1

    def _send_delayed(self) -> None:
        """Frames whose delay is over, in the order they were made."""
        while self._delayed and self._delayed[0][0] <= self._cycle:
            self._transmit(self._delayed.popleft()[1])

    def _publish(self, sample: SensorSample) -> None:
        self._apply_control()
        self._send_delayed()
        injection = self.fault_injection
        per_count = self._counts_per_rev / TWO_PI
        handlebar_counts = _counts(sample.theta_h_rad, per_count)
        motor_counts = _counts(sample.theta_m_rad, per_count)
        self._encoder_fault = handlebar_counts is None or motor_counts is None
        if injection.get("stuck_encoder", 0) > 0:
            if self._stuck_counts is None:
                self._stuck_counts = handlebar_counts
            handlebar_counts = self._stuck_counts
        else:
            self._stuck_counts = None
        if injection.get("bus_off", 0) > 0 and not injection.get("_bus_off_sent"):
            injection["_bus_off_sent"] = True
            self._transmit(can.Message(arbitration_id=CAN_ERR_FLAG | CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=True,
                                       data=bytes(8)))
        if sample.rider_torque_nm is not None:  # None: the simulated bike has no torque sensor, nothing to send
            torque = sample.rider_torque_nm + self._torque_error()
            self._send(RIDER_TORQUE, {"RiderTorque": round(_clamp(torque, 32.767), 3), "TorqueSensorFault": 0})
        if self._cycle % SLOW_FRAME_DIVIDER == 0:
            self._send(
                IMU,
                {
                    "Roll": round(_clamp(sample.roll_rad, 3.2767), 4),
                    "RollRate": round(_clamp(sample.roll_rate_rad_s, 32.767), 3),
                    "ImuFault": int(injection.get("imu_fault", 0) > 0),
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
        self._count_down()

    def _torque_error(self) -> float:
        """What an injected torque-sensor fault adds to the reading, N·m."""
        error = 0.0
        offset = self.fault_injection.get("torque_offset")
        if offset is not None:
            error += float(offset["nm"])
        noise = self.fault_injection.get("torque_noise")
        if noise is not None:
            if self._noise_rng is None:
                self._noise_rng = random.Random(int(noise.get("seed", 0)))
            error += self._noise_rng.gauss(0.0, float(noise["nm"]))
        else:
            self._noise_rng = None
        return error

    def _count_down(self) -> None:
        """One sensor cycle of every counted injection used up; those at zero end."""
        injection = self.fault_injection
        for key in ("drop_cycles", "duplicate", "stuck_encoder", "imu_fault", "bus_off"):
            if key in injection:
                injection[key] -= 1
                if injection[key] <= 0:
                    del injection[key]
                    if key == "bus_off":
                        injection.pop("_bus_off_sent", None)
        for key in ("corrupt_checksum", "repeat_counter"):  # counted in frames (Encoders), ended at 0
            if key in injection and injection[key] <= 0:
                del injection[key]
        for key, count_key in (("delay", "for_cycles"), ("torque_offset", "cycles"), ("torque_noise", "cycles")):
            if key in injection:
                injection[key][count_key] -= 1
                if injection[key][count_key] <= 0:
                    del injection[key]

    # --- control (the fault campaign's channel) -------------------------------------------

    def request(self, command: dict[str, Any], timeout_s: float = 1.0) -> dict[str, Any]:
        """Any thread: hand a control command to the emulator's thread (applied at its next sensor
        cycle); the answer (`{"ok": …, "cycle": …}`), or a timeout answer when no cycle ran."""
        if "status" in command or "trace" in command:
            return self._answer(command)
        done, answer = threading.Event(), dict[str, Any]()
        self._control.append((command, done, answer))
        if not done.wait(timeout_s):
            return {"ok": False, "error": f"no sensor cycle within {timeout_s} s (emulator stopped?)"}
        return answer

    def _apply_control(self) -> None:
        while self._control:
            command, done, answer = self._control.popleft()
            try:
                if command.get("clear"):
                    self.fault_injection.clear()
                    self._frozen_counter = None
                    self._stuck_counts = None
                for key, value in (command.get("inject") or {}).items():
                    self.fault_injection[key] = set(value) if key == "drop" else value
                answer.update({"ok": True, "cycle": self._cycle, "active": sorted(self.fault_injection)})
            except Exception as exc:  # noqa: BLE001 - a bad command is answered, never fatal
                answer.update({"ok": False, "error": repr(exc)})
            done.set()

    def _answer(self, command: dict[str, Any]) -> dict[str, Any]:
        if "trace" in command:
            since = float(command["trace"])
            return {"ok": True, "trace": [row for row in list(self.trace) if row[0] >= since]}
        truth = self.sim.truth
        return {"ok": True, "cycle": self._cycle, "t_s": truth.t_s, "applied_torque_nm": truth.motor_torque_nm,
                "command_timed_out": self._command_timed_out, "active": sorted(self.fault_injection),
                "counters": dict(self.counters)}

    def _step(self, torque_nm: float) -> None:
        self.sim.write(torque_nm)
        self.trace.append((time.time(), self.sim.truth.t_s, self.sim.truth.motor_torque_nm, self._command_this_period,
                           self._command_timed_out))
        self._command_this_period = None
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
        if self.fault_injection.get("bus_off", 0) > 0:
            self.counters["other_frames"] += 1  # off the bus: the command never arrives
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
        self._command_this_period = torque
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
            except Exception:  # noqa: BLE001 - any bus's receive error: counted, the cycle goes on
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

    def start(self) -> BikeEmulator:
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

    def __enter__(self) -> BikeEmulator:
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
    parser.add_argument("--control", type=_parse_host_port, default=None, metavar="HOST:PORT",
                        help="serve the fault-injection control channel here (loopback only; port 0: any)")
    args = parser.parse_args(argv)
    if args.control is not None and args.control[0] not in ("127.0.0.1", "localhost", "::1"):
        parser.error("--control serves on loopback only")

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
    control = _serve_control(emulator, *args.control) if args.control is not None else None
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
        if control is not None:
            control.shutdown()
            control.server_close()
        bus.shutdown()


def _toggle(injection: dict[str, Any], key: str, value: Any) -> None:
    if key in injection:
        del injection[key]
    else:
        injection[key] = value


def _serve_control(emulator: BikeEmulator, host: str, port: int) -> socketserver.ThreadingTCPServer:
    """The control channel (module docstring) on host:port in a daemon thread; prints where."""

    class Handler(socketserver.StreamRequestHandler):
        def handle(self) -> None:
            for line in self.rfile:
                try:
                    command = json.loads(line)
                    answer = emulator.request(command) if isinstance(command, dict) else {"ok": False, "error": "not an object"}
                except ValueError as exc:
                    answer = {"ok": False, "error": f"bad JSON: {exc}"}
                self.wfile.write(json.dumps(answer).encode() + b"\n")

    class Server(socketserver.ThreadingTCPServer):
        daemon_threads = True
        allow_reuse_address = True

    server = Server((host, port), Handler)
    threading.Thread(target=server.serve_forever, name="emulator-control", daemon=True).start()
    print(f"emulator: control on {host}:{server.server_address[1]}", flush=True)
    return server


class EmulatorControl:
    """The client of an emulator's control channel (`--control`): one TCP connection on loopback."""

    def __init__(self, host: str, port: int, timeout_s: float = 5.0) -> None:
        self._sock = socket.create_connection((host, port), timeout=timeout_s)
        self._file = self._sock.makefile("rwb")

    def request(self, command: dict[str, Any]) -> dict[str, Any]:
        self._file.write(json.dumps(command).encode() + b"\n")
        self._file.flush()
        line = self._file.readline()
        if not line:
            raise ConnectionError("the emulator closed its control channel")
        return dict(json.loads(line))

    def inject(self, **injection: Any) -> dict[str, Any]:
        return self.request({"inject": injection})

    def close(self) -> None:
        try:
            self._file.close()
            self._sock.close()
        except OSError:
            pass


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
