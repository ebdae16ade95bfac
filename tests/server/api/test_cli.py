"""`powersteer` CLI: serve in a subprocess on a loopback port; delegation of reproduce/emulator."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from controller.assist import DEFAULT_OMEGA_C_HZ

from server.api.settings import Settings
from server.cli import SERVE_OPTIONS_NOT_SETTINGS, build_parser, serve_settings

ROOT = Path(__file__).resolve().parents[3]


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


def _serve_actions() -> list[Any]:
    sub = next(a for a in build_parser()._subparsers._group_actions if a.dest == "command")  # type: ignore[union-attr]
    return [a for a in sub.choices["serve"]._actions if a.dest != "help"]


def test_every_serve_option_is_a_setting_by_its_own_name() -> None:
    """A serve option whose dest is not a field of Settings would be dropped without a word (the
    settings are built from the dests by name): each is one, or one of the few read by hand."""
    dests = {a.dest for a in _serve_actions()}
    assert dests - SERVE_OPTIONS_NOT_SETTINGS <= set(Settings.model_fields), sorted(dests - SERVE_OPTIONS_NOT_SETTINGS - set(Settings.model_fields))
    assert dests >= SERVE_OPTIONS_NOT_SETTINGS


def test_each_serve_option_reaches_the_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in Settings.model_fields:  # the environment of the test run must not decide
        monkeypatch.delenv(f"POWERSTEER_{name.upper()}", raising=False)
    args = build_parser().parse_args(
        ["serve", "--backend", "can", "--can-interface", "virtual", "--can-channel", "x", "--can-bitrate", "250000",
         "--host", "127.0.0.2", "--port", "9001", "--viser-port", "0", "--estop-port", "-1", "--token", "t",
         "--data-dir", "/tmp/x", "--sample-hz", "500", "--free-run", "--heartbeat-timeout", "0.5", "--no-rt",
         "--loop-cpu", "1", "--no-lock-memory", "--loop-gc", "off", "--loop-spin-us", "50", "--no-gc-freeze",
         "--backend-option", "port=29536"])
    s = serve_settings(args)
    assert (s.backend, s.can_interface, s.can_channel, s.can_bitrate) == ("can", "virtual", "x", 250000)
    assert (s.host, s.port, s.viser_port, s.estop_port, s.token) == ("127.0.0.2", 9001, None, None, "t")
    assert (s.data_dir, s.sample_hz, s.free_run, s.heartbeat_timeout_s) == (Path("/tmp/x"), 500.0, True, 0.5)
    assert (s.rt_priority, s.loop_cpu, s.lock_memory, s.loop_gc, s.loop_spin_us, s.gc_freeze) == (None, 1, False, "off", 50.0, False)
    assert s.backend_options == {"port": 29536}
    given = {a.dest for a in _serve_actions()} - SERVE_OPTIONS_NOT_SETTINGS
    defaults = serve_settings(build_parser().parse_args(["serve"]))
    assert all(getattr(s, name) != getattr(defaults, name) for name in given), \
        [name for name in given if getattr(s, name) == getattr(defaults, name)]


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
