"""`powersteer` CLI: serve in a subprocess on a loopback port; delegation of reproduce/emulator."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from controller.assist import DEFAULT_OMEGA_C_HZ

from server.cli import build_parser

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_parser_options() -> None:
    args = build_parser().parse_args(
        ["serve", "--backend", "can", "--can-interface", "virtual", "--can-channel", "x", "--can-bitrate", "250000",
         "--host", "127.0.0.1", "--port", "9001", "--viser-port", "0", "--token", "t", "--free-run"]
    )
    assert (args.backend, args.can_interface, args.can_channel, args.can_bitrate) == ("can", "virtual", "x", 250000)
    assert args.port == 9001 and args.viser_port == 0 and args.token == "t" and args.free_run


def test_serve_subprocess_demo() -> None:
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--viser-port", "0", "--log-level", "warning"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        # a hang detector, not a timing check: with two CPU hogs beside it the start (imports, the
        # kernels' cache, the view, the loop process) took longer than the 20 s this once allowed
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.communicate()
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1)
                if r.status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "server did not come up"
            time.sleep(0.1)
        assert r.json()["running"] is True
        cfg = httpx.get(f"http://127.0.0.1:{port}/api/config").json()
        assert cfg["omega_c_hz"] == DEFAULT_OMEGA_C_HZ and cfg["stable"] is True and cfg["assist_mode"] == "dob"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0


def test_reproduce_and_emulator_delegation() -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "server.cli", "reproduce", "--help"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "usage: powersteer reproduce" in r.stdout and "--omega-c-hz" in r.stdout
    r = subprocess.run([sys.executable, "-m", "server.cli", "emulator", "--help"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr  # hwio/emulator.py is part of the package: always delegated
    assert "--socketcand" in r.stdout  # the emulator's own help, not the CLI's


def test_backend_options_parse_json_values_and_reject_bad_items() -> None:
    from server.cli import parse_backend_options

    assert parse_backend_options(["host=127.0.0.1", "port=29536", "imu=false"]) == {
        "host": "127.0.0.1",
        "port": 29536,
        "imu": False,
    }
    with pytest.raises(SystemExit):
        parse_backend_options(["no-equals-sign"])
