"""Real processes for fault tests: `powersteer serve` in its own session, and the socketcand emulator.

Each is started in a session of its own (so a signal meant for it reaches nothing else) and ended
by PID and session (server/process_sessions.py: `alive(pid)` tells whether a process, e.g. the
server's loop process, still exists).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from server.process_sessions import end_session, free_port

REPO = Path(__file__).resolve().parents[2]


def wait_for(predicate: Any, timeout_s: float, what: str, poll_s: float = 0.01) -> float:
    """Poll until predicate() is true; returns the time it took, s (AssertionError on timeout)."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"{what}: not within {timeout_s} s")
        time.sleep(poll_s)
    return time.monotonic() - start


class ServerProcess:
    """`python -m server.cli serve` on a loopback port, in its own session.

    Args:
        *args: extra `serve` options.
        env: extra environment variables.
    """

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        self.port = free_port()
        self.data_dir = Path(tempfile.mkdtemp(prefix="powersteer-proc-"))
        self.log_path = self.data_dir / "server.log"
        cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(self.port), "--viser-port", "0", "--estop-port", "0",
               "--data-dir", str(self.data_dir), "--log-level", "warning", *args]
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True, env={**os.environ, **(env or {})})
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=10.0)
        try:
            wait_for(self._up, 60.0, "server start")
        except AssertionError:
            self.stop()
            raise AssertionError(f"server did not start; log:\n{self.log_path.read_text()[-3000:]}") from None

    def _up(self) -> bool:
        if self.proc.poll() is not None:
            raise AssertionError(f"server exited ({self.proc.returncode}); log:\n{self.log_path.read_text()[-3000:]}")
        try:
            return self.http.get("/api/status").status_code == 200
        except httpx.HTTPError:
            return False

    @property
    def loop_pid(self) -> int:
        pid = self.http.get("/api/status").json()["loop"]["pid"]
        assert isinstance(pid, int)
        return pid

    def signal(self, sig: signal.Signals) -> None:
        os.kill(self.proc.pid, sig)

    def stop(self) -> None:
        """End the server (SIGINT: uvicorn's graceful shutdown; then SIGKILL) and anything left of its session."""
        self.http.close()
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGCONT)
                self.proc.send_signal(signal.SIGINT)
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        end_session(self.proc.pid)  # the session: workers, resource tracker, a loop process left behind
        self._log.close()


class EmulatorProcess:
    """`python -m hwio.emulator --socketcand 127.0.0.1:0` in its own session: the bike's electronics.

    Args:
        pacing: "clock" (its own 1 kHz, with the drive's command timeout) or "command".
        rt_priority: SCHED_FIFO for the emulator where permitted (None: normal scheduling).
    """

    def __init__(self, pacing: str = "clock", mass_kg: float = 10.0, rt_priority: int | None = 60) -> None:
        import json
        import re

        self._json = json
        self.status_path = Path(tempfile.mkdtemp(prefix="powersteer-emu-")) / "status.json"
        cmd = [sys.executable, "-m", "hwio.emulator", "--socketcand", "127.0.0.1:0", "--pacing", pacing,
               "--mass-kg", str(mass_kg), "--status-file", str(self.status_path)]
        if rt_priority is not None:
            cmd += ["--rt-priority", str(rt_priority)]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True)
        assert self.proc.stdout is not None
        found = None
        for _ in range(3):  # a refused SCHED_FIFO is reported on a line before the banner
            line = self.proc.stdout.readline()
            found = re.search(r"socketcand on [\d.]+:(\d+)", line)
            if found:
                break
        if not found:
            self.stop()
            raise AssertionError("emulator did not start")
        self.port = int(found.group(1))

    def backend_options(self) -> dict[str, Any]:
        """The server's backend options to reach this emulator."""
        return {"host": "127.0.0.1", "port": self.port}

    def status(self) -> dict[str, Any]:
        """The drive as the emulator last wrote it ({} before the first write)."""
        try:
            return dict(self._json.loads(self.status_path.read_text()))
        except (FileNotFoundError, ValueError):
            return {}

    def toggle_drive_fault(self) -> None:
        os.kill(self.proc.pid, signal.SIGUSR1)

    def toggle_sensor_frames(self) -> None:
        os.kill(self.proc.pid, signal.SIGUSR2)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if self.proc.stdout is not None:
            self.proc.stdout.close()
