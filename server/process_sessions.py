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
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import time
from pathlib import Path

PR_SET_PDEATHSIG, PR_SET_CHILD_SUBREAPER = 1, 36
"""prctl(2) options."""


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
