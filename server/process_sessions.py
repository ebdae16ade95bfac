"""Processes started in a session of their own and ended by PID, read from /proc (Linux).

A real `powersteer serve` (or an emulator) that a test or a benchmark starts runs in a new session
(`start_new_session=True`), so a signal meant for it reaches nothing else, and its whole session
(the loop process, pool workers, the resource tracker) is ended after it. The fault tests
(tests/server/processes.py), the browser tests' server (server/live_server.py) and the server
benchmarks (benchmarks/serve_load.py and those built on it) launch and end their processes with
these; they live here, in the package, so that neither tests nor benchmarks import the other.

    free_port          an unused loopback TCP port
    alive              the process exists and is not a zombie
    process_state      its /proc state letter (R, S, Z, …), None when gone
    session_pids       the live processes of a session
    end_session        let a session end by itself, then SIGKILL what is left
    become_subreaper   orphans of our children are re-parented to us (then `reap` them)
    reap               collect an exited child
    die_with_parent    (preexec_fn) the child gets SIGTERM when its parent dies
    ServerProcess      `powersteer serve` on loopback with a token, in a session of its own (the
                       server benchmarks and the fault campaign, server/fault_campaign.py)

`ServerProcess` needs httpx (the test extra), imported when one is made.
"""

from __future__ import annotations

import ctypes
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from server.loop.shm import SHM_DIR, SHM_PREFIX, LoopShm, ShmLayout

PR_SET_PDEATHSIG, PR_SET_CHILD_SUBREAPER = 1, 36
"""prctl(2) options."""
REPO = Path(__file__).resolve().parents[1]
"""The checkout a server is started from."""
PERIOD_S = 1e-3
"""The loop period the servers started here run at (the default 1 kHz), s."""


def free_port() -> int:
    """An unused loopback TCP port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stat_fields(stat: Path) -> list[str] | None:
    """The fields of a /proc/PID/stat after the command name (state, ppid, pgrp, session, …); None when gone."""
    try:
        return stat.read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None


def process_state(pid: int) -> str | None:
    """The /proc state letter of `pid` (R, S, Z, …), None when there is no such process."""
    fields = _stat_fields(Path(f"/proc/{pid}/stat"))
    return fields[0] if fields else None


def alive(pid: int) -> bool:
    """True while `pid` exists and is not a zombie."""
    return process_state(pid) not in (None, "Z")


def session_pids(sid: int) -> list[int]:
    """Live (not zombie) processes of session `sid`, from /proc."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        fields = _stat_fields(stat)
        if fields and int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


def end_session(sid: int, grace_s: float = 3.0) -> None:
    """Let what is left of session `sid` end by itself, then SIGKILL the rest.

    After its server, a pool worker exits within a second (server/worker_exit.py) and the
    multiprocessing resource tracker then unlinks the server's semaphores. Killing the session at
    once killed the tracker first: each SIGKILLed server left five `sem.mp-*` files in /dev/shm.
    """
    deadline = time.monotonic() + grace_s
    while session_pids(sid) and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        os.killpg(sid, signal.SIGKILL)  # e.g. a loop process the server left behind
    except ProcessLookupError:
        pass


def become_subreaper(on: bool = True) -> None:
    """Orphans of our children (a SIGKILLed server's loop process) are re-parented to this process.

    On this machine PID 1 does not reap orphans: without this, each loop process of a killed
    server stays a zombie after it exits. Reap them with `reap(pid)`; `on=False` turns it off.
    """
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, int(on))


def reap(pid: int) -> int | None:
    """Collect `pid` if it is an exited child of ours: its exit code (None: still running, or not ours)."""
    try:
        done, status = os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return None
    return os.waitstatus_to_exitcode(status) if done else None


def die_with_parent() -> None:
    """In the child (a `preexec_fn`): SIGTERM when the parent dies, so no server outlives an aborted run."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux
        pass


class ServerProcess:
    """`python -m server.cli serve` on loopback ports in a session of its own, with a token; ended by PID.

    Writes carry the token (`headers`): the CAN backend requires one even on loopback.

    Args:
        serve_args: extra `serve` options (e.g. ["--no-rt"]).
        data_dir: its --data-dir.
        view: run the live view on a free port (False: --viser-port 0).
        start_timeout_s: how long start-up may take (this 2-core machine, busy: ~15 s).
        env: extra environment variables of the server.
        log_path: where its output goes (default data_dir/server.log).
    """

    def __init__(self, serve_args: list[str], data_dir: Path, view: bool = True, start_timeout_s: float = 120.0,
                 env: dict[str, str] | None = None, log_path: Path | None = None) -> None:
        import httpx

        self.serve_args = list(serve_args)
        self.port = free_port()
        self.view_port = free_port() if view else None
        self.url = f"http://127.0.0.1:{self.port}"
        self.token = secrets.token_urlsafe(24)
        self.headers = {"Authorization": f"Bearer {self.token}"}
        self.log_path = log_path or data_dir / "server.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(self.port), "--viser-port", str(self.view_port or 0),
               "--estop-port", "0", "--data-dir", str(data_dir), "--log-level", "warning", f"--token={self.token}",
               *self.serve_args]
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True,
                                     preexec_fn=die_with_parent, env={**os.environ, **(env or {})})
        self.http = httpx.Client(base_url=self.url, timeout=10.0, headers=self.headers)
        self.loop_pids: set[int] = set()
        """Every loop process this server has had (orphans of a killed server are reaped at `stop`)."""
        self._shm: LoopShm | None = None
        try:
            self._wait_ready(start_timeout_s)
        except BaseException:
            self.stop()
            raise

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _wait_ready(self, timeout_s: float) -> None:
        """Until GET /api/status answers with its loop process (and the view's port takes a connection)."""
        import httpx

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}): {self.log_path.read_text()[-3000:]}")
            try:
                if self.http.get("/api/status").status_code == 200:
                    if self.view_port is not None:
                        with socket.create_connection(("127.0.0.1", self.view_port), timeout=1.0):
                            pass
                    self.loop_pids.add(int(self.status()["loop"]["pid"]))
                    return
            except (httpx.HTTPError, OSError, KeyError, TypeError):
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server did not become ready in {timeout_s} s: {self.log_path.read_text()[-3000:]}")

    def status(self) -> dict[str, Any]:
        response = self.http.get("/api/status")
        response.raise_for_status()
        return dict(response.json())

    def loop_pid(self) -> int:
        pid = int(self.status()["loop"]["pid"])
        self.loop_pids.add(pid)
        return pid

    def assist(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """POST /api/reset until the loop is out of the safe state; the safety state before the first reset."""
        before = dict(self.status()["safety"])
        deadline = time.monotonic() + timeout_s
        while True:
            response = self.http.post("/api/reset")
            response.raise_for_status()
            safety = response.json()
            if not safety.get("safe_state", True):
                return before
            if time.monotonic() > deadline:
                raise RuntimeError(f"the loop stays in the safe state: {safety}")
            time.sleep(0.1)

    def shm(self) -> LoopShm:
        """The loop's shared memory (kept across loop restarts), attached read-only in spirit (never written here)."""
        if self._shm is None:
            found = sorted(SHM_DIR.glob(f"{SHM_PREFIX}{self.pid}-*"))
            if len(found) != 1:
                raise RuntimeError(f"expected one shared-memory segment of server {self.pid}, found {[p.name for p in found]}")
            self._shm = LoopShm.attach(found[0].name, ShmLayout(), PERIOD_S)
        return self._shm

    def stop(self) -> None:
        """End the server (SIGINT: uvicorn's graceful shutdown, the loop ramps to 0), then its whole session."""
        self.http.close()
        if self._shm is not None:
            self._shm.close()
            self._shm = None
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGCONT)
                self.proc.send_signal(signal.SIGINT)
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        end_session(self.proc.pid)
        deadline = time.monotonic() + 5.0
        for pid in self.loop_pids:  # orphaned loop processes re-parented to us (become_subreaper)
            while process_state(pid) not in (None, "Z") and time.monotonic() < deadline:
                time.sleep(0.01)
            reap(pid)
        self._log.close()
