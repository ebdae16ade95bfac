"""The `powersteer` command: `serve` (REST + loop + live view), `reproduce …`, `emulator …`.

    powersteer serve                                  simulated demo on http://127.0.0.1:8000
    powersteer serve --backend can --can-interface socketcan --can-channel can0 --can-bitrate 500000
    powersteer serve --host 0.0.0.0                   prints a generated token (writes need it)
    powersteer reproduce …                            see server/reproduce.py
    powersteer report [--duration-s 12] [--out DIR]   conditions 1-3 in the simulator vs the paper (server/experiments/report.py)
    powersteer emulator …                             see hwio/emulator.py
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any
from collections.abc import Sequence


def _add_serve(sub: Any) -> None:
    p = sub.add_parser("serve", help="run the control loop, the REST API and the live view")
    p.add_argument("--backend", choices=("sim", "can"), default=None, help="hardware backend (default sim)")
    p.add_argument("--can-interface", default=None, help="python-can interface, e.g. socketcan, virtual, pcan")
    p.add_argument("--can-channel", default=None, help="python-can channel, e.g. can0")
    p.add_argument("--can-bitrate", type=int, default=None, help="CAN bitrate, bit/s")
    p.add_argument("--backend-option", action="append", default=[], metavar="KEY=VALUE", dest="backend_option_items",
                   help="extra backend option, repeatable; values parse as JSON when they can "
                        "(e.g. --backend-option host=127.0.0.1 --backend-option port=29536 for socketcand)")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1; off loopback a token is mandatory)")
    p.add_argument("--port", type=int, default=None, help="REST port (default 8000)")
    p.add_argument("--viser-port", type=int, default=None, help="live-view port (default 8080; 0 = no view)")
    p.add_argument("--estop-port", type=int, default=None,
                   help="e-stop port: POST /api/estop beside the loop, not through the server (default 8001; -1 = none)")
    p.add_argument("--token", default=None, help="bearer token for writes")
    p.add_argument("--data-dir", type=Path, default=None, help="directory for recordings")
    p.add_argument("--sample-hz", type=float, default=None, help="controller rate, Hz (default 1000)")
    p.add_argument("--free-run", action="store_true", default=None, help="sim only: run as fast as possible")
    p.add_argument("--heartbeat-timeout", type=float, default=None, dest="heartbeat_timeout_s",
                   help="require a client heartbeat (POST /api/heartbeat) at least this often, s")
    p.add_argument("--rt-priority", type=int, default=None,
                   help="SCHED_FIFO priority 1-99 of the loop process where permitted (default 50)")
    p.add_argument("--no-rt", action="store_true", help="normal scheduling for the loop process")
    p.add_argument("--loop-cpu", type=int, default=None, help="pin the loop process to this CPU")
    p.add_argument("--no-lock-memory", action="store_false", default=None, dest="lock_memory",
                   help="do not mlockall() the loop process")
    p.add_argument("--loop-gc", choices=("freeze", "off", "on"), default=None,
                   help="the loop process's garbage collector (default freeze)")
    p.add_argument("--loop-spin-us", type=float, default=None, help="busy-wait before each deadline, µs (default 200)")
    p.add_argument("--no-gc-freeze", action="store_false", default=None, dest="gc_freeze",
                   help="do not gc.freeze() the server's startup heap (for measuring its effect)")
    p.add_argument("--log-level", default="info", help="uvicorn log level")


def parse_backend_options(items: list[str]) -> dict[str, Any]:
    """["host=127.0.0.1", "port=29536"] → {"host": "127.0.0.1", "port": 29536} (JSON values when valid)."""
    import json

    options: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"powersteer: --backend-option needs KEY=VALUE, got {item!r}")
        try:
            options[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            options[key.strip()] = raw
    return options


SERVE_OPTIONS_NOT_SETTINGS = frozenset({"no_rt", "backend_option_items", "log_level"})
"""`serve` options that are not a field of `Settings` under their own name (each read in `serve_settings`
or `serve`); every other option's dest is the field's name."""


def serve_settings(args: argparse.Namespace) -> Any:
    """The `Settings` a `serve` with these options runs with: the environment's, overridden by each
    option given."""
    from server.api.settings import Settings

    # the options' dests are the settings' field names: one name per setting, no copy by hand
    overrides = {name: value for name, value in vars(args).items() if name in Settings.model_fields and value is not None}
    if args.no_rt:
        overrides["rt_priority"] = None
    if overrides.get("viser_port") == 0:
        overrides["viser_port"] = None
    if overrides.get("estop_port") == -1:
        overrides["estop_port"] = None
    if args.backend_option_items:
        overrides["backend_options"] = parse_backend_options(args.backend_option_items)
    return Settings(**overrides)


def serve(args: argparse.Namespace) -> int:
    """Build the settings from the environment and the options, and run uvicorn."""
    import uvicorn

    from server.api.app import create_app

    app = create_app(serve_settings(args))
    settings = app.state.settings
    print(f"powersteer: {settings.backend} backend, REST on http://{settings.host}:{settings.port} (docs at /docs)"
          + (f", e-stop port {settings.estop_port}" if settings.estop_port else ""), file=sys.stderr, flush=True)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level)
    return 0


def build_parser(with_reproduce: bool = False) -> argparse.ArgumentParser:
    """The parser; `with_reproduce` imports server.reproduce for its real sub-parser (heavy: plotting)."""
    parser = argparse.ArgumentParser(prog="powersteer", description="Power-steering assist for a toddler-carrying e-bike")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_serve(sub)
    if with_reproduce:
        from server import reproduce

        reproduce.add_parser(sub)
    else:
        sub.add_parser("reproduce", help="regenerate the paper's figures (see `powersteer reproduce --help`)", add_help=False)
    from server.experiments import report  # light: heavy imports happen inside run()

    report.add_parser(sub)
    emu = sub.add_parser("emulator", help="run the CAN bike emulator (arguments passed to hwio.emulator)", add_help=False)
    emu.add_argument("emulator_args", nargs=argparse.REMAINDER)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "emulator":  # everything after is the emulator's own command line
        from hwio.emulator import main as emulator_main

        emulator_main(argv[1:])
        return 0
    parser = build_parser(with_reproduce=bool(argv) and argv[0] == "reproduce")
    args = parser.parse_args(argv)
    if args.command == "serve":
        return serve(args)
    if args.command == "reproduce":
        from server import reproduce

        return int(reproduce.run(args) or 0)
    if args.command == "report":
        from server.experiments import report

        return int(report.run(args) or 0)
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
