"""Supervision both ways (issue 11's failure semantics), measured on a real server and loop process.

    server_killed    SIGKILL the server → when the loop took the safe state (its own entry time,
                     from the status snapshot it leaves in shared memory) and when its process
                     was gone (/proc polled every 0.2 ms; a zombie counts as gone)
    server_stopped   SIGSTOP the server (a hung server: no heartbeat) → the loop ramps the assist
                     down (found in the telemetry ring), the assist at 0 N·m, and the latched safe
                     state (its own entry time); then SIGCONT and a reset
    loop_killed      SIGKILL the loop process → GET /healthz answers 503 (polled back to back on a
                     connection opened before the signal), and the server's own "loop_died" event
                     time; then the restart (POST /api/reset, latched) and a second reset

Times are from just before the signal, on CLOCK_MONOTONIC where this process observes and on the
wall clock where the loop or server stamped the moment itself (both processes read the same
kernel clocks). The shared memory is attached before the signal, so it can be read after the
server is gone (a mapping outlives the segment's name).
"""

from __future__ import annotations

import os
import signal
import time
from typing import Any

import httpx
import numpy as np

from server.process_sessions import ServerProcess
from server.loop import shm as shm_words
from server.process_sessions import process_state, reap

POLL_S = 2e-4
TIMEOUT_S = 5.0


def _gone(pid: int) -> bool:
    return process_state(pid) in (None, "Z")


def server_killed(server: ServerProcess) -> dict[str, Any]:
    """One SIGKILL of the server (which is then dead: start a fresh one for the next)."""
    server.assist()
    loop_pid = server.loop_pid()
    shm = server.shm()
    wall0, mono0 = time.time(), time.monotonic()
    os.kill(server.pid, signal.SIGKILL)
    stopping_seen = exit_seen = None
    while time.monotonic() - mono0 < TIMEOUT_S and exit_seen is None:
        now = time.monotonic()
        if stopping_seen is None and shm.live[shm_words.W_STOPPING] >= 1.0:
            stopping_seen = now - mono0
        if _gone(loop_pid):
            exit_seen = now - mono0
        time.sleep(POLL_S)
    safety = (shm.snapshot.read() or {}).get("safety") or {}
    since = safety.get("since")
    server.proc.wait(5)
    return {
        "loop_pid": loop_pid,
        "safe_entry_s": (since - wall0) if since is not None else None,
        "safe_cause": safety.get("cause"),
        "safe_detail": safety.get("detail"),
        "stopping_seen_s": stopping_seen,
        "loop_exit_s": exit_seen,
        "loop_exit_code": reap(loop_pid),
        "segment_unlinked": not server.shm().path.exists(),
    }


def ramp_start(assist_nm: np.ndarray) -> tuple[int, int] | None:
    """(first row of the ramp to zero, the row where the torque is 0) in a block of applied torques.

    The safe-state ramp (controller.limiter, safe=True) lowers |T_M| by the same step every tick
    until it reaches 0 (the last step may be shorter); walking back from the first 0 N·m row while
    the step stays the same finds the tick that began it: the tick on which the loop noticed.
    """
    zeros = np.nonzero(assist_nm == 0.0)[0]
    if zeros.size == 0 or zeros[0] == 0:
        return None
    zero = int(zeros[0])
    first = zero  # a ramp of one tick: the torque was within one step of zero
    if zero >= 2:
        magnitude = np.abs(assist_nm)
        step = magnitude[zero - 2] - magnitude[zero - 1]
        k = zero - 1
        while step > 0 and k >= 1 and abs((magnitude[k - 1] - magnitude[k]) - step) < 1e-9:  # row k: one ramp step
            first = k
            k -= 1
    return first, zero


def server_stopped(server: ServerProcess, min_assist_nm: float = 0.5) -> dict[str, Any]:
    """One SIGSTOP … SIGCONT of the server (a hung server: no heartbeat); leaves it assisting again.

    Kept stopped until the loop latches its safe state (or TIMEOUT_S). Reported, from the signal:
    when the loop began ramping the assist down (its notice; the row found by `ramp_start`, at the
    time this process saw that row — polled every POLL_S), when the assist reached 0 N·m, and when
    it latched (its own entry time) with the cause.
    """
    server.assist()
    shm = server.shm()
    ring = shm.telemetry
    deadline = time.monotonic() + 3.0  # the rider's torque swings: stop while there is an assist to ramp down
    while abs((ring.latest() or {}).get("assist_torque_nm", 0.0)) < min_assist_nm and time.monotonic() < deadline:
        time.sleep(0.001)
    first_row = ring.count
    seen_rows: list[tuple[int, float]] = []  # (rows written, when this process saw that count)
    wall0, mono0 = time.time(), time.monotonic()
    os.kill(server.pid, signal.SIGSTOP)
    safety: dict[str, Any] = {}
    try:
        while time.monotonic() - mono0 < TIMEOUT_S:
            seen_rows.append((ring.count, time.monotonic() - mono0))
            if shm.live[shm_words.W_SAFE] >= 1.0:  # the status snapshot follows W_SAFE at the end of the same tick
                safety = (shm.snapshot.read() or {}).get("safety") or {}
                if safety.get("safe_state"):
                    break
            time.sleep(POLL_S)
    finally:
        os.kill(server.pid, signal.SIGCONT)
    window = ring.since(first_row)

    def seen_s(row: int) -> float | None:
        return next((t for count, t in seen_rows if count > row), None)

    found = ramp_start(window.data["assist_torque_nm"]) if window is not None and window.first_index == first_row else None
    since = safety.get("since")
    time.sleep(0.3)  # the server catches up (its heartbeats, the event pump)
    server.assist()
    return {
        "ramp_start_seen_s": seen_s(first_row + found[0]) if found else None,
        "assist_zero_seen_s": seen_s(first_row + found[1]) if found else None,
        "safe_entry_s": (since - wall0) if since is not None else None,
        "safe_cause": safety.get("cause"),
        "safe_detail": safety.get("detail"),
    }


def loop_killed(server: ServerProcess) -> dict[str, Any]:
    """One SIGKILL of the loop process; the server restarts it (two resets) and assists again."""
    server.assist()
    loop_pid = server.loop_pid()
    events_before = {(e["t"], e["kind"]) for e in server.status()["events"]}
    seen = None
    with httpx.Client(base_url=server.url, timeout=2.0) as http:
        http.get("/healthz").raise_for_status()  # connected before the kill: each poll is one request
        wall0, mono0 = time.time(), time.monotonic()
        os.kill(loop_pid, signal.SIGKILL)
        while time.monotonic() - mono0 < TIMEOUT_S:
            try:
                if http.get("/healthz").status_code == 503:
                    seen = time.monotonic() - mono0
                    break
            except httpx.HTTPError:
                pass
    died: list[dict[str, Any]] = []
    deadline = time.monotonic() + TIMEOUT_S
    while not died and time.monotonic() < deadline:  # the server records the event once it has reaped the process
        died = [e for e in server.status()["events"] if e["kind"] == "loop_died" and (e["t"], e["kind"]) not in events_before]
        time.sleep(0.01)
    t_restart = time.monotonic()
    first = server.http.post("/api/reset").json()  # a new loop process, latched
    restart_s = time.monotonic() - t_restart
    server.assist()
    after = server.status()["loop"]
    server.loop_pids.add(int(after["pid"]))
    return {
        "healthz_503_s": seen,
        "server_event_s": (died[0]["t"] - wall0) if died else None,
        "restart_reset_s": restart_s,
        "restart_latched": bool(first.get("safe_state")),
        "new_pid": after["pid"] != loop_pid,
        "restarts": after["restarts"],
    }
