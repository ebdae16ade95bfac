"""The bike emulator for benchmarks/can_path.py: `python -m hwio.emulator` plus a log of its frames.

    python -m benchmarks.can_emulator --log FILE.npz --seconds 600 [--pacing clock] [--rt-priority 60]

The same `hwio.emulator.BikeEmulator` on the same `hwio.socketcand_server.SocketcandServerBus`,
set up as `python -m hwio.emulator --socketcand 127.0.0.1:0 --pacing clock --rt-priority 60`
(SimBike 10 kg, spring B, alternating 30°; SCHED_FIFO where permitted), except that the bus
notes, in preallocated arrays (no allocation, nothing for the collector, while it runs):

    tx   every frame it writes to the socket: id and the stamp written into the frame text (its
         time.time() just before the write; the controller's python-can client reports it as the
         frame's timestamp)
    rx   every motor command it parses: its time.time() then, and the 8 payload bytes (uint64)

and the drive notes the clock ticks on which its own command timeout (20 ms) zeroed the torque.
SIGTERM (or the benchmark's death) ends it; the log is written then. Prints the port on a line
"emulator: socketcand on 127.0.0.1:PORT …" first.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hwio.emulator import BikeEmulator
from hwio.frames import MOTOR_TORQUE_CMD, load_database
from hwio.sim import SimBike
from hwio.socketcand_server import SocketcandServerBus

CMD_ID = load_database().get_message_by_name(MOTOR_TORQUE_CMD).frame_id
TX_FRAMES_PER_S = 2200  # Encoders + RiderTorque at 1 kHz, Imu + DriveStatus at 100 Hz
RX_FRAMES_PER_S = 1000


class LoggedBus(SocketcandServerBus):
    """The stock server bus, noting every frame out and every command in (see the module docstring)."""

    def __init__(self, seconds: float, **kwargs: Any) -> None:
        room = int((seconds + 120.0) * 1.2)
        self.tx_id = np.zeros(room * TX_FRAMES_PER_S, dtype=np.uint32)
        self.tx_t = np.zeros(room * TX_FRAMES_PER_S)
        self.rx_t = np.zeros(room * RX_FRAMES_PER_S)
        self.rx_data = np.zeros(room * RX_FRAMES_PER_S, dtype=np.uint64)
        self.n_tx = self.n_rx = 0
        self.overflow = 0
        super().__init__(**kwargs)

    def _transmit(self, msg: can.Message) -> None:
        msg.timestamp = time.time()  # the stamp the frame text carries
        super()._transmit(msg)
        n = self.n_tx
        if n < self.tx_t.size:
            self.tx_id[n], self.tx_t[n] = msg.arbitration_id, msg.timestamp
            self.n_tx = n + 1
        else:
            self.overflow += 1

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg, filtered = super()._recv_internal(timeout)
        if msg is not None and msg.arbitration_id == CMD_ID:
            n = self.n_rx
            if n < self.rx_t.size:
                self.rx_t[n] = msg.timestamp  # the server bus stamps a parsed frame with its time.time()
                self.rx_data[n] = int.from_bytes(bytes(msg.data[:8]).ljust(8, b"\0"), "little")
                self.n_rx = n + 1
            else:
                self.overflow += 1
        return msg, filtered


class CountingEmulator(BikeEmulator):
    """BikeEmulator that notes (time.time()) each clock tick on which the drive's command timeout held 0 N·m."""

    def __init__(self, *args: Any, room_ticks: int, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.timeout_t = np.zeros(room_ticks)
        self.n_timeouts = 0

    def clock_tick(self) -> None:
        super().clock_tick()
        if self.command_timed_out and self.n_timeouts < self.timeout_t.size:
            self.timeout_t[self.n_timeouts] = time.time()
            self.n_timeouts += 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, required=True)
    ap.add_argument("--seconds", type=float, required=True, help="the longest the run may last (sizes the log), s")
    ap.add_argument("--pacing", choices=("command", "clock"), default="clock")
    ap.add_argument("--rt-priority", type=int, default=60)
    args = ap.parse_args(argv)
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: never outlive the benchmark
    fifo = None
    if args.rt_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
            fifo = args.rt_priority
        except OSError as exc:
            print(f"emulator: SCHED_FIFO {args.rt_priority} refused ({exc}); normal scheduling", file=sys.stderr, flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    sim = SimBike(mass_kg=10.0, spring="B", rider_profile="alternating_30deg")
    bus = LoggedBus(args.seconds, host="127.0.0.1", port=0, channel="can0")
    emulator = CountingEmulator(bus, sim, pacing=args.pacing, room_ticks=bus.rx_t.size)
    print(f"emulator: socketcand on 127.0.0.1:{bus.port} bus can0, pacing {args.pacing}", flush=True)
    try:
        emulator.run(stop=stop)
    finally:
        bus.shutdown()
        np.savez(args.log, tx_id=bus.tx_id[:bus.n_tx], tx_t=bus.tx_t[:bus.n_tx], rx_t=bus.rx_t[:bus.n_rx],
                 rx_data=bus.rx_data[:bus.n_rx], overflow=bus.overflow, fifo=-1 if fifo is None else fifo,
                 timeout_t=emulator.timeout_t[:emulator.n_timeouts], sim_t_s=sim.truth.t_s,
                 counters=json.dumps(emulator.counters))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
