"""`python -m hwio`: close the assist loop on a backend for a while and print what happened.

A bench tool, not the product loop (that is controller/loop.py with the safety limiter and
the safe state): it runs read → AssistController → ±clip → write as fast as the backend
answers, which for `sim` and for the command-paced emulator is as fast as the CPU allows.

    python -m hwio --backend sim --mass-kg 10 --seconds 10
    python -m hwio --backend can --interface socketcand --channel can0 --host 127.0.0.1 --port 29536
"""

from __future__ import annotations

import argparse
import logging
import math
from typing import Any

from controller.assist import AssistConfig, AssistController, AssistMode
from controller.sample import Health
from hwio.experiment import run_closed_loop
from hwio.registry import open_backend


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m hwio", description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=("sim", "can"), default="sim")
    parser.add_argument("--seconds", type=float, default=10.0, help="control periods to run, in seconds of 1 kHz ticks")
    parser.add_argument("--mode", choices=[m.value for m in AssistMode], default="dob")
    parser.add_argument("--omega-c", type=float, default=8.0, help="DOB cut-off, Hz")
    parser.add_argument("--clip", type=float, default=10.0, help="|T_M| clip, N·m")
    parser.add_argument("--mass-kg", type=float, default=10.0, help="sim: front-seat load, kg")
    parser.add_argument("--interface", default="socketcand", help="can: python-can interface")
    parser.add_argument("--channel", default="can0", help="can: channel")
    parser.add_argument("--bitrate", type=int, default=1_000_000, help="can: bit/s")
    parser.add_argument("--host", default="127.0.0.1", help="can/socketcand: host")
    parser.add_argument("--port", type=int, default=29536, help="can/socketcand: port")
    args = parser.parse_args(argv)
    # python-can's socketcand client warns whenever a TCP read splits a frame's text; harmless here
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)

    can_options: dict[str, Any] = {"interface": args.interface, "channel": args.channel, "bitrate": args.bitrate, "rx_wait_s": 0.05}
    if args.interface == "socketcand":
        can_options.update(host=args.host, port=args.port)
    options: dict[str, Any] = {"sim": {"mass_kg": args.mass_kg}, "can": can_options}[args.backend]  # the options of each choice
    config = AssistConfig(omega_c_hz=args.omega_c, mode=AssistMode(args.mode))
    unusable = 0
    seen = Health.OK

    def count(_: int, sample: Any) -> None:
        nonlocal unusable, seen
        unusable += not sample.usable
        seen |= sample.health

    with open_backend(args.backend, **options) as bike:
        ticks = int(round(args.seconds * config.sample_hz))
        record = run_closed_loop(bike, AssistController(config), ticks, clip_nm=args.clip, on_tick=count)
        counters = bike.counters
    torque = [v for v in record.rider_torque_measured_nm if math.isfinite(v)]
    print(f"{ticks} ticks on {args.backend}, mode {args.mode}, ω_c {args.omega_c} Hz")
    print(f"rider torque {min(torque):.2f} … {max(torque):.2f} N·m, |T_M| ≤ {max(map(abs, record.motor_torque_nm)):.2f} N·m")
    print(f"handlebar {math.degrees(min(record.theta_h_rad)):.1f} … {math.degrees(max(record.theta_h_rad)):.1f}°")
    print(f"unusable samples {unusable}, health flags seen: {seen!r}")
    print(f"counters {counters}")


if __name__ == "__main__":
    main()
