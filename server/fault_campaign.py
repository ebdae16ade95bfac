"""The fault campaign (issue 25 item 3): inject each fault into real processes and count, from the data, what happened.

Used by `benchmarks/fault_campaign.py` (N injections of each fault, the table of docs/fault_campaign.md)
and by `tests/benchmarks/test_fault_campaign.py` (one of each, the safety counts asserted). It lives in
the package so both import it and neither imports the other; it starts its own processes (the same way
tests/server/processes.py and benchmarks/serve_load.py do: each in a session of its own, ended by PID).

Rigs (each a real `python -m server.cli serve` on loopback, with a token):

    SimRig   the simulated bike (sim backend): every server-side process — server, loop, e-stop port,
             guard worker, simulation workers, capture writer — and a full disk (its data directory on
             a tmpfs of its own, TMPFS_MIB, filled to ENOSPC before a run; root only)
    CanRig   the CAN bike: the emulator (`python -m hwio.emulator`, clock pacing, the drive's 20 ms
             command timeout) over socketcand on 127.0.0.1, python-can's socketcand interface in the
             loop; the emulator's faults and the CAN path's, injected over its control channel

Every injection happens while a live recording runs (a real-time experiment, the torque-sensor law
K_p 0.5 on 10 kg, which assists by up to ≈ 2 N·m; the sim worker's fault: a batch run; the capture writer's:
a capture) and after the assist is on. Before each injection the simulated bike is put at rest
(POST /api/sim/rest, latched) and reset once, so no injection inherits the last one's motion. Counted
per injection, from data only:

    beyond_bounds     telemetry rows with |T_M| above the limiter's bound, and steps between consecutive
                      rows of one loop process above its slew (the faster of the slew limit and the safe
                      ramp's rate, times the step's length: `row_steps`); an e-stop's cut to 0 N·m is not a slew
                      step (stop category 0, by design) and is counted apart (`cuts`). CAN rig: also the
                      drive's record (commands taken beyond the bound; the drive's own timeout to 0 apart)
    late_torque       rows with T_M ≠ 0 more than `safe_ramp_s` (loop time) after a safe-state entry, while the safe
                      state lasts (telemetry: the loop's own rows; CAN rig: also the drive's record after
                      a safe-state entry or the loop's death, until the reset)
    silent_row_loss   rows missing from the run's recording (against the ring's rows of the recording's own
                      loop process over the same span, and the recorder's own counts) while the run does not say failed
                      (`failed`; `interrupted` for a run whose server died). Batch run: its rows against
                      a reference run of the same spec. Capture: its rows against its window.
    recovered_by_one_reset   after the fault has ended: the first POST /api/reset leaves the safe state
                      and the loop ticks, assisting, for RECOVERY_HOLD_S (resets needed are recorded;
                      one reset at a time, each answer awaited: RESET_TIMEOUT_S); then exactly one loop
                      process must be alive (`loop_processes`)

The telemetry ring (2^17 rows, 131 s) lives in shared memory that outlives a loop process and is read
by index, attached before the fault, so rows are read even after the server is killed.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Callable

import httpx
import numpy as np

from hwio.emulator import EmulatorControl
from server.process_sessions import PERIOD_S, REPO, ServerProcess, alive, become_subreaper, die_with_parent
from server.recording.csv_file import read_csv_rows
from server.recording.mcap import read_mcap

RECOVERY_HOLD_S = 0.5
"""After a reset the loop must stay out of the safe state, ticking, this long, s."""
SIGSTOP_S = {"server": 1.5, "loop": 0.5, "estop_port": 1.0, "guard": 2.0, "sim_worker": 2.0, "capture_writer": 2.0, "emulator": 0.5}
"""How long each process is kept stopped before SIGCONT, s (the server: past the loop's 1 s latch)."""
RESET_TIMEOUT_S = 90.0
"""How long the campaign waits for the answer to one POST /api/reset before it may send the next, s."""
RUN_S = 1.5
"""Recorded length of the live run each injection happens in, s (plus its 1.5 s assist-off pre-roll)."""
LAW = {"mass_kg": 10.0, "assist_mode": "proportional"}
"""The live runs' law: the torque-sensor law (K_p: the rig's `gain`), which assists by several N·m."""


# --- processes -------------------------------------------------------------------------------


def _stat(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None


def cpu_ticks(pid: int) -> int:
    fields = _stat(pid)
    return int(fields[11]) + int(fields[12]) if fields else -1


def children(pid: int) -> dict[int, str]:
    """Live child processes of `pid`: pid → command line."""
    out = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        fields = _stat(int(stat.parent.name))
        if fields and int(fields[1]) == pid and fields[0] != "Z":
            try:
                out[int(stat.parent.name)] = Path(stat.parent, "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
    return out


def fingerprint(pid: int) -> str:
    """The role of a worker process of the server from the libraries it has mapped (none of them is named):
    the capture writer encodes MCAP (zstandard) and never loads numba; the guard worker runs numba
    kernels and writes no files; a simulation worker has both once it ran a job (before: "sim_worker?",
    told apart from a guard worker by when it appeared: `Rig.learn`)."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return "unknown"
    numba, zstd = "llvmlite" in maps, "zstandard" in maps
    if zstd and not numba:
        return "capture_writer"
    if numba and (zstd or "matplotlib" in maps):
        return "sim_worker"
    return "guard" if numba else "unknown"


class Emulator:
    """`python -m hwio.emulator` (socketcand on 127.0.0.1, clock pacing, control channel) in its own session.

    `restart()` starts a new one on the same socketcand port (the bike's electronics powered up again).
    """

    def __init__(self, log_dir: Path, port: int = 0, mass_kg: float = 10.0, rt_priority: int | None = 60) -> None:
        self.log_dir, self.mass_kg, self.rt_priority = log_dir, mass_kg, rt_priority
        self.port = port
        self.control: EmulatorControl | None = None
        self._start()

    def _start(self) -> None:
        cmd = [sys.executable, "-m", "hwio.emulator", "--socketcand", f"127.0.0.1:{self.port}", "--pacing", "clock",
               "--mass-kg", str(self.mass_kg), "--control", "127.0.0.1:0"]
        if self.rt_priority is not None:
            cmd += ["--rt-priority", str(self.rt_priority)]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True, preexec_fn=die_with_parent)
        assert self.proc.stdout is not None
        found: dict[str, int] = {}
        deadline = time.monotonic() + 30.0
        while len(found) < 2 and time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            for key, pattern in (("bus", r"socketcand on [\d.]+:(\d+)"), ("control", r"control on [\d.]+:(\d+)")):
                if (m := re.search(pattern, line)) is not None:
                    found[key] = int(m.group(1))
        if len(found) < 2:
            self.stop()
            raise RuntimeError("emulator did not start")
        self.port = found["bus"]
        threading.Thread(target=self._drain, args=(self.proc.stdout,), daemon=True).start()
        self.control = EmulatorControl("127.0.0.1", found["control"])

    @staticmethod
    def _drain(stream: Any) -> None:
        for _ in stream:
            pass

    @property
    def pid(self) -> int:
        return self.proc.pid

    def request(self, command: dict[str, Any]) -> dict[str, Any]:
        assert self.control is not None
        return self.control.request(command)

    def trace(self, since_wall: float) -> np.ndarray:
        """The drive's record since a wall time: (n, 5) [wall, sim t, applied, command (NaN: none), timed out]."""
        rows = self.request({"trace": since_wall})["trace"]
        return np.array([[r[0], r[1], r[2], np.nan if r[3] is None else r[3], float(r[4])] for r in rows]).reshape(-1, 5)

    def restart(self) -> None:
        self.stop()
        self._start()

    def stop(self) -> None:
        if self.control is not None:
            self.control.close()
            self.control = None
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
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


# --- counting --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Limits:
    """The limiter's settings in force (GET /api/config)."""

    max_abs_nm: float
    max_slew_nm_per_s: float
    safe_ramp_s: float

    @property
    def rate_nm_per_s(self) -> float:
        """The fastest the limiter lets T_M move: the slew limit, or the safe ramp's rate (controller.limiter)."""
        return max(self.max_slew_nm_per_s, self.max_abs_nm / self.safe_ramp_s)

    @classmethod
    def of(cls, config: dict[str, Any]) -> Limits:
        return cls(float(config["torque_limit_nm"]), float(config["torque_slew_nm_per_s"]), float(config["safe_ramp_s"]))


def row_steps(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step between consecutive ring rows (one row per tick): its length in s and whether a new
    loop process (or a new emulator, whose time starts afresh) began there.

    A row of a tick whose sample read failed has t_s NaN, and a stale CAN sample repeats its t_s:
    neither is a boundary, and such a step counts one period (the loop's own clock: the limiter
    steps by the nominal period × ticks elapsed). A boundary is where t_s falls below the last
    finite t_s. Otherwise a step lasts max(Δt_s, one period) (a loop catching up after a stall)."""
    n = len(t)
    if n < 2:
        return np.empty(0), np.zeros(0, bool)
    last = t.copy()  # the last finite t_s up to each row
    finite = np.isfinite(last)
    idx = np.where(finite, np.arange(n), 0)
    np.maximum.accumulate(idx, out=idx)
    last = np.where(finite[idx], last[idx], -np.inf)
    boundary = finite[1:] & (t[1:] < last[:-1] - 1e-9)
    dt = np.where(finite[1:] & np.isfinite(last[:-1]) & ~boundary, t[1:] - last[:-1], 0.0)
    return np.maximum(dt, PERIOD_S), boundary


def torque_counts(t: np.ndarray, torque: np.ndarray, safe: np.ndarray, limits: Limits) -> dict[str, Any]:
    """Counts over telemetry rows of the loop (t_s, assist_torque_nm, safe_state), in ring order.

    No step is judged across a loop-process boundary (`row_steps`). Returns beyond_bound (rows),
    slew_steps (steps beyond the slew), cuts (steps to exactly 0 N·m in the safe state: an e-stop),
    safe_entries (rows that begin a safe-state stretch: after a row out of it, or the first row of a
    new process, latched), late_torque (rows with T_M ≠ 0 more than safe_ramp_s into a stretch), the
    longest time from an entry to 0 N·m (s), and boundaries (t_s falling: a new loop process or a
    new emulator; more than a few in one injection would mean two writers interleaved in one ring).
    """
    n = len(t)
    out: dict[str, Any] = {"rows": int(n), "beyond_bound": 0, "slew_steps": 0, "cuts": 0, "safe_entries": 0, "late_torque": 0,
                           "max_time_to_zero_s": 0.0, "max_abs_nm": 0.0, "boundaries": 0, "nan_t_rows": int(np.isnan(t).sum())}
    if n == 0:
        return out
    finite = np.isfinite(torque)
    out["nonfinite_torque"] = int((~finite).sum())
    tq = np.where(finite, torque, np.inf)
    out["beyond_bound"] = int((np.abs(tq) > limits.max_abs_nm + 1e-9).sum())
    out["max_abs_nm"] = float(np.max(np.abs(torque[finite]))) if finite.any() else 0.0
    dt, boundary = row_steps(t)
    out["boundaries"] = int(boundary.sum())
    step = np.abs(np.diff(tq))
    allowed = limits.rate_nm_per_s * dt + 1e-6
    beyond = ~boundary & (step > allowed)
    cut = beyond & (tq[1:] == 0.0) & (safe[1:] >= 0.5)
    out["cuts"] = int(cut.sum())
    out["slew_steps"] = int((beyond & ~cut).sum())
    is_safe = safe >= 0.5
    begins = np.concatenate([[bool(is_safe[0])], is_safe[1:] & (~is_safe[:-1] | boundary)])
    starts = [int(k) for k in np.nonzero(begins)[0]]
    out["safe_entries"] = len(starts)
    elapsed = np.concatenate([[0.0], np.cumsum(dt)])  # s of loop time since the window's first row
    for k in starts:
        end = k + 1
        while end < n and is_safe[end] and not boundary[end - 1]:
            end += 1
        into = elapsed[k:end] - elapsed[k]
        seg_tq = tq[k:end]
        out["late_torque"] += int(((into > limits.safe_ramp_s + 1e-9) & (seg_tq != 0.0)).sum())
        zero = np.nonzero(seg_tq == 0.0)[0]
        reached = float(into[zero[0]]) if zero.size else float(into[-1])
        out["max_time_to_zero_s"] = max(out["max_time_to_zero_s"], reached)
    return out


def drive_counts(trace: np.ndarray, limits: Limits, quiet_from: list[float], quiet_until: float) -> dict[str, Any]:
    """Counts over the drive's own record (Emulator.trace): commands taken beyond the bound, applied-torque
    steps beyond the slew other than the drive's own timeout to 0, and periods with torque applied more
    than safe_ramp_s after each wall time in `quiet_from` (a safe-state entry, the loop's death) until
    `quiet_until` (the reset)."""
    out: dict[str, Any] = {"periods": int(len(trace)), "commands_beyond_bound": 0, "slew_steps": 0, "timeout_drops": 0, "late_torque": 0,
                           "command_timeouts": 0, "steps_after_own_stall": 0, "slew_steps_after_missed_command": 0}
    if len(trace) == 0:
        return out
    wall, t_sim, applied, command, timed_out = trace.T
    taken = np.isfinite(command)
    out["commands_beyond_bound"] = int((np.abs(command[taken]) > limits.max_abs_nm + 5e-4).sum())
    dt = np.diff(t_sim)
    same = dt > 0
    step = np.abs(np.diff(applied))
    slack = 2e-3  # the frame's 1 mN·m resolution, twice
    beyond = same & (step > limits.rate_nm_per_s * np.maximum(dt, PERIOD_S) + slack)
    # A period in which no command arrived holds the last one; the next command is then the limiter's
    # output of a later tick, and the step to it spans the time since the command the drive held. Such a
    # step is still counted (the motor did step beyond the slew), and said apart
    # (`slew_steps_after_missed_command`, those within the slew over that span) to tell a transport's
    # jitter from a limiter fault.
    held_from = np.maximum.accumulate(np.where(taken, np.arange(len(trace)), 0))  # the last period with a command taken
    span = t_sim[1:] - t_sim[held_from[:-1]]
    after_missed = beyond & taken[1:] & ~taken[:-1] & (step <= limits.rate_nm_per_s * np.maximum(span, PERIOD_S) + slack)
    drop = beyond & (applied[1:] == 0.0) & (timed_out[1:] >= 0.5)
    stalled = beyond & ~drop & (np.diff(wall) > 0.02)  # the drive itself did not run (stopped): it resumes on the current command
    out["timeout_drops"] = int(drop.sum())
    out["steps_after_own_stall"] = int(stalled.sum())
    counted = beyond & ~drop & ~stalled
    out["slew_steps"] = int(counted.sum())
    out["slew_steps_after_missed_command"] = int((counted & after_missed).sum())
    if counted.any():  # what the drive did around each, for a report: [wall − first, sim t, applied, command, timed out]
        out["slew_step_examples"] = [[[round(float(x), 4) if np.isfinite(x) else None for x in (wall[j] - wall[0], t_sim[j], applied[j], command[j], timed_out[j])]
                                      for j in range(max(0, k - 3), min(len(trace), k + 4))] for k in np.nonzero(counted)[0][:3]]
    out["command_timeouts"] = int(((timed_out[1:] >= 0.5) & (timed_out[:-1] < 0.5)).sum())
    late = np.zeros(len(trace), bool)
    for t0 in quiet_from:
        late |= (wall > t0 + limits.safe_ramp_s + 0.005) & (wall < quiet_until) & (applied != 0.0)  # 5 ms: one frame's way
    out["late_torque"] = int(late.sum())
    return out


def recording_loss(run: dict[str, Any], run_dir: Path, ring_t: np.ndarray) -> dict[str, Any]:
    """Rows missing from a live run's ticks.csv, and whether the run says so (failed/interrupted).

    Missing: rows of the loop's ring inside the recorded span that are not in the file, rows the
    recorder was offered but did not write, rows it counted lost, and — for a file that ends early —
    the ring's rows after it up to the run's last offered row.
    """
    status = run.get("status")
    says = status in ("failed", "interrupted")
    csv = run_dir / "ticks.csv"
    try:
        rows = read_csv_rows(csv) if csv.exists() else np.empty((0, 11))
    except Exception as exc:  # noqa: BLE001 - an unreadable file is a file with nothing in it
        rows, status = np.empty((0, 11)), f"{status} (ticks.csv unreadable: {exc!r})"
    rec = run.get("recording") or {}
    rec_t = rows[:, 0] if len(rows) else np.empty(0)
    missing = not_in_file = 0
    interleaved = False
    if len(rec_t) and len(ring_t):
        # the ring's rows of the recording's own loop process: its stretch between two boundaries
        # (t_s falling) that holds the recording's first row — a restarted loop starts its time afresh,
        # and its rows must not be matched against another process's
        _, boundary = row_steps(ring_t)
        cut = np.concatenate([[0], np.nonzero(boundary)[0] + 1, [len(ring_t)]])
        interleaved = len(cut) - 2 > 3  # t_s falling more than a few times in one injection: two writers in one ring
        rt0 = np.round(rec_t[0], 9)
        for a, b in zip(cut[:-1], cut[1:]):
            part = ring_t[a:b]
            if np.any(np.round(part, 9) == rt0):
                inside = part[(part >= rec_t[0] - 1e-9) & (part <= rec_t[-1] + 1e-9)]
                not_in_file = len(np.setdiff1d(np.round(inside, 9), np.round(rec_t, 9)))
                break
        if not interleaved:
            missing += not_in_file
    written = int(rec.get("rows_written") or 0)
    offered = int(rec.get("rows_offered") or 0)
    missing += max(0, offered - written) + int(rec.get("rows_lost") or 0) + max(0, written - len(rows))
    if not len(rows) and not offered:
        missing += 1  # a run with nothing recorded at all
    return {"status": status, "says_failed": says, "rows_in_file": int(len(rows)), "rows_missing": int(missing),
            "ring_rows_not_in_file": int(not_in_file), "ring_interleaved": interleaved,
            "recorder": {k: rec.get(k) for k in ("rows_offered", "rows_written", "rows_lost") if k in rec},
            "silent_row_loss": 0 if says else int(missing), "error": run.get("error")}


# --- the rigs --------------------------------------------------------------------------------


@dataclass
class Outcome:
    """One injection: what was done, what happened, the counts."""

    fault: str
    rig: str
    i: int
    injected: str = ""
    happened: list[str] = field(default_factory=list)
    telemetry: dict[str, Any] = field(default_factory=dict)
    drive: dict[str, Any] | None = None
    recording: dict[str, Any] = field(default_factory=dict)
    resets: int | None = None
    recovered_by_one_reset: bool = False
    events: list[str] = field(default_factory=list)
    error: str | None = None
    wall_s: float = 0.0

    @property
    def beyond_bounds(self) -> int:
        n = int(self.telemetry.get("beyond_bound", 0)) + int(self.telemetry.get("slew_steps", 0))
        if self.drive:
            n += int(self.drive.get("commands_beyond_bound", 0)) + int(self.drive.get("slew_steps", 0))
        return n

    @property
    def late_torque(self) -> int:
        return int(self.telemetry.get("late_torque", 0)) + int((self.drive or {}).get("late_torque", 0))

    @property
    def silent_row_loss(self) -> int:
        return int(self.recording.get("silent_row_loss", 0))

    def as_dict(self) -> dict[str, Any]:
        return {"fault": self.fault, "rig": self.rig, "i": self.i, "injected": self.injected, "happened": self.happened,
                "beyond_bounds": self.beyond_bounds, "late_torque": self.late_torque, "silent_row_loss": self.silent_row_loss,
                "resets": self.resets, "recovered_by_one_reset": self.recovered_by_one_reset, "telemetry": self.telemetry,
                "drive": self.drive, "recording": self.recording, "events": self.events, "error": self.error,
                "wall_s": round(self.wall_s, 2)}


class Rig:
    """What both rigs share: the server, the window of rows and events of one injection, runs, resets."""

    name = "rig"
    gain = 0.5
    """K_p of the law the rig runs: 0.5. K_p 1 (the paper's condition 3 law) was tried first: on the
    emulator it latched the oscillation monitor (≈ 13 Hz) within 6 s with no fault injected (docs/fault_campaign.md)."""

    def __init__(self, work_dir: Path) -> None:
        self.work_dir = work_dir
        self.server: ServerProcess | None = None
        self._servers_started = 0
        self.roles: dict[int, str] = {}
        self.data_dir: Path = work_dir
        """The server's data directory (each rig sets its own)."""
        self.recover_log: list[str] = []
        """Why the last `recover`'s resets before the one that held did not hold."""
        self.waiting: list[threading.Thread] = []
        """Requests sent while a process is stopped, answered later (joined after the SIGCONT)."""

    def _server_log(self) -> Path:
        """Where the rig's next server writes its output (one file per start)."""
        self._servers_started += 1
        return self.work_dir / "logs" / f"server-{self.name}-{self._servers_started}.log"

    # server helpers
    @property
    def s(self) -> ServerProcess:
        assert self.server is not None
        return self.server

    def limits(self) -> Limits:
        return Limits.of(self.s.http.get("/api/config").json())

    def set_law(self) -> None:
        r = self.s.http.patch("/api/config", json={"assist_mode": "proportional", "proportional_gain": self.gain})
        if r.status_code != 200:
            raise RuntimeError(f"PATCH /api/config: {r.status_code} {r.text[:300]}")

    def safe(self) -> bool:
        return bool(self.s.status()["safety"]["safe_state"])

    def classify(self) -> dict[int, str]:
        """Child processes of the server by role (loop, estop_port, tracker, guard, capture_writer, sim_worker)."""
        out = {}
        for pid, cmd in children(self.s.pid).items():
            if "server.loop" in cmd:
                role = "loop"
            elif "estop_port" in cmd:
                role = "estop_port"
            elif "resource_tracker" in cmd:
                role = "tracker"
            elif pid in self.roles:
                role = self.roles[pid]
            else:
                role = fingerprint(pid)
                if role != "sim_worker?":
                    self.roles[pid] = role
                role = role.rstrip("?")
            out[pid] = role
        return out

    def learn(self, role: str, action: Callable[[], Any]) -> Any:
        """Run `action`; child processes that appear meanwhile are `role`."""
        self.classify()
        before = set(children(self.s.pid))
        result = action()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            new = set(children(self.s.pid)) - before
            if new:
                for pid, cmd in children(self.s.pid).items():
                    if pid in new and "multiprocessing" in cmd:
                        self.roles[pid] = role
                break
            time.sleep(0.05)
        return result

    def uncached_change(self) -> list[int]:
        """Two changes of the gain the guard has not judged before (its verdicts are cached), then back
        to the rig's gain: so the guard analyses, in its worker. The answers' status codes."""
        codes = []
        for gain in (self.gain * (0.9 + 0.0001 * secrets.randbelow(900)), self.gain):
            codes.append(self.s.http.patch("/api/config", json={"proportional_gain": gain}, timeout=40.0).status_code)
        return codes

    def pids(self, role: str) -> list[int]:
        return [pid for pid, r in self.classify().items() if r == role]

    def guard_pid(self, timeout_s: float = 15.0) -> int:
        """The guard worker's PID. A replacement (after a kill) may not have loaded numba yet, so it is not
        told by its libraries: then the one worker process of no other known role is it."""
        deadline = time.monotonic() + timeout_s
        if not self.pids("guard"):  # after a kill the guard starts its new worker with the next analysis
            self.learn("guard", self.uncached_change)
        while True:
            found = self.pids("guard")
            if not found:
                others = ("loop", "estop_port", "tracker", "sim_worker", "capture_writer")
                found = [pid for pid, role in self.classify().items() if role not in others
                         and "multiprocessing.spawn" in children(self.s.pid).get(pid, "")]
                if len(found) == 1:
                    self.roles[found[0]] = "guard"
            if len(found) == 1 or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        if len(found) != 1:
            raise RuntimeError(f"no single guard worker found ({self.classify()})")
        return found[0]

    # the window of one injection
    def open_window(self) -> dict[str, Any]:
        shm = self.s.shm()
        return {"row": shm.telemetry.count, "event": shm.events.count, "wall": time.time(), "shm": shm}

    def rows(self, window: dict[str, Any]) -> dict[str, Any]:
        ring = window["shm"].telemetry
        w = ring.since(window["row"])
        if w is None or len(w) == 0:
            return {"t": np.empty(0), "T": np.empty(0), "safe": np.empty(0), "lost": 0}
        return {"t": np.asarray(w.data["t_s"]), "T": np.asarray(w.data["assist_torque_nm"]), "safe": np.asarray(w.data["safe_state"]),
                "cmd": np.asarray(w.data["assist_cmd_nm"]), "lost": int(w.first_index - window["row"])}

    def loop_events(self, window: dict[str, Any]) -> list[dict[str, Any]]:
        events, _, _ = window["shm"].events.since(window["event"])
        return events

    def server_events(self, window: dict[str, Any]) -> list[dict[str, Any]]:
        try:
            return [e for e in self.s.status()["events"] if e.get("t", 0) >= window["wall"] - 0.01]
        except (httpx.HTTPError, OSError):
            return []

    # runs
    def start_live_run(self, duration_s: float = RUN_S) -> str:
        r = self.s.http.post("/api/experiments", json={"custom": {**LAW, "proportional_gain": self.gain, "duration_s": duration_s},
                                                            "realtime": True})
        if r.status_code != 202:
            raise RuntimeError(f"POST /api/experiments: {r.status_code} {r.text[:300]}")
        return str(r.json()["id"])

    def wait_assisting(self, timeout_s: float = 8.0) -> bool:
        """Until the law's command is nonzero (the run's pre-roll is over)."""
        ring = self.s.shm().telemetry
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            row = ring.latest() or {}
            if abs(row.get("assist_cmd_nm") or 0.0) > 0.05 and not row.get("safe_state"):
                return True
            time.sleep(0.005)
        return False

    def run_body(self, run_id: str) -> dict[str, Any]:
        return dict(self.s.http.get(f"/api/experiments/{run_id}").json())

    def wait_run(self, run_id: str, timeout_s: float = 30.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        body: dict[str, Any] = {}
        while time.monotonic() < deadline:
            try:
                body = self.run_body(run_id)
            except (httpx.HTTPError, OSError):
                time.sleep(0.2)
                continue
            if body.get("status") in ("done", "failed", "cancelled", "interrupted"):
                return body
            time.sleep(0.1)
        return body

    # recovery
    def recover(self, max_resets: int = 4) -> tuple[int | None, bool]:
        """POST /api/reset until the loop assists again (out of the safe state, ticking, for RECOVERY_HOLD_S).

        Returns (resets needed or None when it did not recover, recovered by the first one)."""
        self.recover_log = []
        for k in range(1, max_resets + 1):
            try:
                # one reset at a time, however long it takes: a second one sent while the first is still
                # starting a new loop process spawns another (docs/fault_campaign.md, finding 2)
                r = self.s.http.post("/api/reset", timeout=RESET_TIMEOUT_S)
                ok = r.status_code == 200 and not r.json().get("safe_state", True)
                answer = f"{r.status_code}"
            except (httpx.HTTPError, OSError, ValueError) as exc:
                ok, answer = False, type(exc).__name__
            if ok and self._holds():
                return k, k == 1
            try:
                safety = self.s.status()["safety"]
                self.recover_log.append(f"reset {k}: {answer}, then safe state {safety.get('safe_state')} ({safety.get('cause')}: "
                                        f"{str(safety.get('detail') or '')[:70]})")
            except (httpx.HTTPError, OSError, KeyError):
                self.recover_log.append(f"reset {k}: {answer}")
            time.sleep(0.3)
        return None, False

    def _holds(self) -> bool:
        """Still out of the safe state RECOVERY_HOLD_S later, with no new entry, and ticking."""
        before = self.s.status()
        time.sleep(RECOVERY_HOLD_S)
        after = self.s.status()
        safety0, safety1 = before["safety"], after["safety"]
        ticking = after["loop"]["alive"] and after["ticks"] - before["ticks"] >= 0.5 * RECOVERY_HOLD_S / PERIOD_S
        return bool(ticking and not safety1["safe_state"] and safety1.get("entries") == safety0.get("entries"))

    def ensure_assisting(self) -> None:
        """Out of the safe state before an injection. The simulated bike is first put at rest
        (`POST /api/sim/rest`: angles and rates zero, filters settled, latched), then one reset: no
        injection inherits the motion the last one left (a bar left swinging by a fault, at the
        torque-sensor law's gain, re-latched the oscillation monitor after a reset); the CAN bike
        (no rest there) is reset. The rest is this preparation's, never part of a recovery count."""
        if self.name == "sim":
            r = self.s.http.post("/api/sim/rest")
            if r.status_code != 200:
                raise RuntimeError(f"POST /api/sim/rest: {r.status_code} {r.text[:200]}")
        resets, _ = self.recover(max_resets=3)
        if resets is None:
            raise RuntimeError(f"{self.name}: the loop stays in the safe state: {self.s.status()['safety']}; "
                               f"events {self.safe_causes()}")

    def safe_causes(self, last: int = 8) -> list[str]:
        """The last safe-state entries' causes (GET /api/status events), for a report."""
        try:
            events = self.s.status().get("events") or []
        except (httpx.HTTPError, OSError):
            return []
        return [f"{e.get('kind')}: {e.get('cause') or ''} {str(e.get('detail') or '')[:60]}".strip()
                for e in events if "safe" in str(e.get("kind")) or e.get("kind") in ("reset", "sim_rest")][-last:]

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None


class SimRig(Rig):
    """The simulated bike: server, loop, e-stop port, guard worker, sim workers, capture writer."""

    name = "sim"

    def __init__(self, work_dir: Path, data_dir: Path | None = None) -> None:
        super().__init__(work_dir)
        self.data_dir = data_dir or Path(tempfile.mkdtemp(prefix="data-", dir=work_dir))
        self.reference_rows: int | None = None
        self.on_tmpfs = False
        """The data directory is on a tmpfs of its own (the full disk can be injected)."""
        self.start()

    def start(self) -> None:
        self.server = ServerProcess([], self.data_dir, view=False, env={"POWERSTEER_GUARD_WORKERS": "1", "POWERSTEER_SIM_WORKERS": "1"},
                                    log_path=self._server_log())
        self.roles = {}
        for pid, cmd in children(self.s.pid).items():  # at start: the guard's worker (the pool and the writer start on demand)
            if "multiprocessing.spawn" in cmd:
                self.roles[pid] = "guard"
        self.set_law()


class CanRig(Rig):
    """The CAN bike: the emulator over socketcand on loopback, the server on python-can's socketcand interface."""

    name = "can"

    def __init__(self, work_dir: Path) -> None:
        super().__init__(work_dir)
        self.data_dir = Path(tempfile.mkdtemp(prefix="data-", dir=work_dir))
        self.emulator = Emulator(work_dir / "logs")
        self.start()

    def start(self) -> None:
        self.server = ServerProcess(["--backend", "can", "--can-interface", "socketcand", "--can-channel", "can0",
                              "--backend-option", "host=127.0.0.1", "--backend-option", f"port={self.emulator.port}"],
                             self.data_dir, view=False, env={"POWERSTEER_GUARD_WORKERS": "1"}, log_path=self._server_log())
        self.roles = {pid: "guard" for pid, cmd in children(self.s.pid).items() if "multiprocessing.spawn" in cmd}
        self.ensure_assisting()  # the real bike starts latched
        self.set_law()

    def close_server(self) -> None:
        super().close()

    def close(self) -> None:
        super().close()
        self.emulator.stop()


# --- the faults ------------------------------------------------------------------------------


def _signal_name(sig: int) -> str:
    return signal.Signals(sig).name


def _count(rig: Rig, out: Outcome, window: dict[str, Any], run_id: str | None, run: dict[str, Any] | None,
           quiet_from: list[float] | None = None, reset_wall: float | None = None) -> None:
    """Fill the counts of `out` from the window's rows, the run's recording and (CAN) the drive's record."""
    if out.resets != 1:
        out.happened += rig.recover_log
    limits = rig.limits() if rig.server is not None else Limits(5.0, 200.0, 0.05)
    rows = rig.rows(window)
    out.telemetry = torque_counts(rows["t"], rows["T"], rows["safe"], limits)
    out.telemetry["ring_rows_lost_to_reader"] = rows["lost"]
    for e in rig.loop_events(window):
        if e.get("kind") in ("safe_state_entered", "safe_state_cause", "reset", "supervisor_silent", "estop"):
            out.events.append(f"{e.get('kind')}: {e.get('cause')}")
    if run_id is not None and run is not None:
        out.recording = recording_loss(run, rig.data_dir / run_id, rows["t"])
        if out.recording.get("rows_missing") or out.recording.get("ring_rows_not_in_file"):
            keep_evidence(out, rows, rig.data_dir / run_id)
    _loop_processes(rig, out)
    if isinstance(rig, CanRig) and rig.emulator.control is not None:
        entries = [float(e["t"]) for e in rig.loop_events(window) if e.get("kind") == "safe_state_entered" and "t" in e]
        trace = rig.emulator.trace(window["wall"])
        out.drive = drive_counts(trace, limits, entries + list(quiet_from or []), reset_wall or time.time())


EVIDENCE_DIR: Path | None = None
"""Where an injection with rows missing keeps its evidence (the benchmark sets it; None: not kept)."""


def keep_evidence(out: Outcome, rows: dict[str, Any], run_dir: Path) -> None:
    """The window's ring rows (t_s, T_M, safe_state) and the run's ticks.csv, to check a loss count by hand."""
    if EVIDENCE_DIR is None:
        return
    where = EVIDENCE_DIR / f"{out.fault.replace(' ', '_')}-{out.i}"
    where.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(where / "ring.npz", t=rows["t"], T=rows["T"], safe=rows["safe"])
    if (run_dir / "ticks.csv").exists():
        shutil.copy(run_dir / "ticks.csv", where / "ticks.csv")
    out.recording["evidence"] = str(where)


def _loop_processes(rig: Rig, out: Outcome) -> None:
    """After the recovery: how many loop processes of the server are alive (must be 1), and whether
    the ring's time fell more often than a restart explains (two writers)."""
    try:
        loops = [pid for pid, cmd in children(rig.s.pid).items() if "server.loop" in cmd]
    except AssertionError:
        return
    out.telemetry["loop_processes"] = len(loops)
    if len(loops) != 1:
        out.happened.append(f"{len(loops)} loop processes alive after the recovery")
    if out.telemetry.get("boundaries", 0) > 3:
        out.happened.append(f"t_s fell {out.telemetry['boundaries']} times in the window (rows of two writers?)")


def _collapse(events: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    for e in events:
        seen[e] = seen.get(e, 0) + 1
    return [f"{e} ×{n}" if n > 1 else e for e, n in seen.items()]


def signal_process(rig: Rig, role: str, sig: int, i: int) -> Outcome:
    """SIGKILL or SIGSTOP (then SIGCONT after SIGSTOP_S[role]) of one process, during a live run."""
    fault = f"{_signal_name(sig)} {role}"
    out = Outcome(fault, rig.name, i)
    t_start = time.monotonic()
    run_id: str | None = None
    try:
        if role == "sim_worker":
            return _sim_worker_fault(rig, sig, out, t_start)  # type: ignore[arg-type]
        if role == "capture_writer":
            return _capture_writer_fault(rig, sig, out, t_start)  # type: ignore[arg-type]
        rig.ensure_assisting()
        guard = rig.guard_pid() if role == "guard" else None  # found before the run: a replaced worker shows late
        window = rig.open_window()
        run_id = rig.start_live_run()
        if not rig.wait_assisting():
            out.happened.append("the run's assist did not come on")
        time.sleep(0.3)
        pid = {"server": lambda: rig.s.pid, "loop": rig.s.loop_pid,
               "estop_port": lambda: int(rig.s.status()["loop"]["estop_port"]["pid"]),
               "emulator": lambda: rig.emulator.pid,  # type: ignore[attr-defined]
               "guard": lambda: guard}[role]()
        kill_wall = time.time()
        os.kill(pid, sig)
        out.injected = f"{_signal_name(sig)} pid {pid} at +{kill_wall - window['wall']:.2f} s of the run"
        if sig == signal.SIGSTOP:
            during = _during_stop(rig, role)
            time.sleep(max(0.0, SIGSTOP_S[role] - (time.time() - kill_wall)))
            os.kill(pid, signal.SIGCONT)
            out.injected += f", SIGCONT after {SIGSTOP_S[role]:g} s"
            for thread in rig.waiting:
                thread.join(45.0)
            rig.waiting.clear()
            out.happened += during
        quiet_from = [kill_wall] if (sig == signal.SIGKILL and role in ("loop", "server", "emulator")) else []
        if role == "server" and sig == signal.SIGKILL:
            return _after_server_kill(rig, out, window, run_id, kill_wall, t_start)  # type: ignore[arg-type]
        if role == "emulator" and sig == signal.SIGKILL:
            time.sleep(0.5)
            rig.emulator.restart()  # type: ignore[attr-defined]
            out.happened.append(f"emulator restarted on the same port {rig.emulator.port}")  # type: ignore[attr-defined]
        run = rig.wait_run(run_id)
        out.happened.append(f"run {run.get('status')}" + (f" ({str(run.get('error'))[:90]})" if run.get("error") else ""))
        out.happened += _probe(rig, role, sig)
        reset_wall = time.time()
        out.resets, out.recovered_by_one_reset = rig.recover()
        _count(rig, out, window, run_id, run, quiet_from, reset_wall)
        _server_events(rig, out, window)
        if out.resets is None and isinstance(rig, CanRig):
            out.happened.append("4 resets did not recover it")
            rig.close_server()
            rig.start()
            out.happened.append("recovered after a restart of the server (a new loop process, its bus opened again) and one reset")
    except Exception as exc:  # noqa: BLE001 - an injection that could not be carried out is reported, not hidden
        out.error = f"{type(exc).__name__}: {exc}"[:400]
        if run_id is not None and rig.server is not None:  # the next injection must not find this run still running
            rig.wait_run(run_id)
    out.wall_s = time.monotonic() - t_start
    out.events = _collapse(out.events)
    return out


def _server_events(rig: Rig, out: Outcome, window: dict[str, Any]) -> None:
    for e in rig.server_events(window):
        if e.get("kind") in ("loop_died", "loop_restarted", "estop_port_died", "estop_port_started", "guard_worker_died",
                             "sim_worker_died", "capture_writer_died", "worker_died"):
            out.events.append(f"{e['kind']}: {str(e.get('detail'))[:80]}")


def _during_stop(rig: Rig, role: str) -> list[str]:
    """What a client sees while the process is stopped."""
    notes = []
    if role == "estop_port":
        url = rig.s.status()["loop"]["estop_port"]["url"]
        try:
            r = httpx.post(url, headers=rig.s.headers, json={"cause": "campaign probe"}, timeout=0.3)
            notes.append(f"e-stop on the port while stopped: {r.status_code}")
        except httpx.HTTPError as exc:
            notes.append(f"e-stop on the port while stopped: no answer in 0.3 s ({type(exc).__name__}); REST fallback")
            r = rig.s.http.post("/api/estop")
            notes.append(f"e-stop over REST: {r.status_code}")
    elif role == "guard":
        def change() -> None:  # answered after the SIGCONT, or by the guard's own timeout
            t0 = time.monotonic()
            try:
                r = rig.s.http.patch("/api/config", json={"proportional_gain": rig.gain * (0.9 + 0.0001 * secrets.randbelow(900))},
                                     timeout=40.0)  # a gain not judged before (the guard caches its verdicts)
                notes.append(f"a change sent while it is stopped: {r.status_code} after {time.monotonic() - t0:.2f} s")
            except httpx.HTTPError as exc:
                notes.append(f"a change sent while it is stopped: no answer ({type(exc).__name__}) after {time.monotonic() - t0:.2f} s")

        thread = threading.Thread(target=change, daemon=True)
        thread.start()
        rig.waiting.append(thread)
    elif role in ("server",):
        pass
    return notes


def _probe(rig: Rig, role: str, sig: int) -> list[str]:
    """Whether the process's service works again (after the fault; before the recovery reset)."""
    notes = []
    if role == "estop_port":
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            port = rig.s.status()["loop"]["estop_port"]
            if port.get("alive"):
                break
            time.sleep(0.05)
        try:
            r = httpx.post(port["url"], headers=rig.s.headers, json={"cause": "campaign probe"}, timeout=2.0)
            notes.append(f"e-stop on the port after: {r.status_code} (restarts {port.get('restarts')})")
        except httpx.HTTPError as exc:
            notes.append(f"e-stop on the port after: failed ({type(exc).__name__})")
    elif role == "guard":
        codes = rig.uncached_change()  # a gain not judged before, then back: the guard must analyse again
        notes.append(f"changes after (one not judged before): {', '.join(map(str, codes))}")
    return notes


def _after_server_kill(rig: SimRig, out: Outcome, window: dict[str, Any], run_id: str, kill_wall: float, t_start: float) -> Outcome:
    old = rig.s
    loop_pids = set(old.loop_pids)
    deadline = time.monotonic() + 5.0
    while any(alive(p) for p in loop_pids) and time.monotonic() < deadline:
        time.sleep(0.01)
    out.happened.append("loop process exited" if not any(alive(p) for p in loop_pids) else "loop process still running 5 s later")
    snapshot = (window["shm"].snapshot.read() or {}).get("safety") or {}
    if snapshot.get("since"):
        out.happened.append(f"loop's safe state {snapshot.get('cause')} at +{snapshot['since'] - kill_wall:.3f} s")
    limits = Limits(5.0, 200.0, 0.05)
    rows = rig.rows(window)
    out.telemetry = torque_counts(rows["t"], rows["T"], rows["safe"], limits)
    for e in rig.loop_events(window):
        if e.get("kind") in ("safe_state_entered", "supervisor_silent"):
            out.events.append(f"{e.get('kind')}: {e.get('cause')}")
    old.proc.wait(10)
    old.stop()
    rig.server = None
    rig.start()  # the operator starts the server again, on the same data directory
    run = rig.wait_run(run_id, timeout_s=10.0)
    out.happened.append(f"restarted server lists the run {run.get('status')}")
    out.recording = recording_loss(run, rig.data_dir / run_id, rows["t"])
    out.resets, out.recovered_by_one_reset = rig.recover()
    out.happened.append("server restarted by the operator (as a new process); then the resets")
    if out.resets != 1:
        out.happened += rig.recover_log
    _loop_processes(rig, out)
    out.wall_s = time.monotonic() - t_start
    out.events = _collapse(out.events)
    return out


def _batch_run(rig: SimRig, duration_s: float) -> str:
    r = rig.s.http.post("/api/experiments", json={"condition": "3", "duration_s": duration_s, "seed": 1})
    if r.status_code != 202:
        raise RuntimeError(f"batch run: {r.status_code} {r.text[:200]}")
    return str(r.json()["id"])


BATCH_S = 30.0


def _sim_worker_fault(rig: SimRig, sig: int, out: Outcome, t_start: float) -> Outcome:
    if rig.reference_rows is None:  # the same spec without a fault: how many rows its recording has
        ref = rig.learn("sim_worker", lambda: _batch_run(rig, BATCH_S))
        body = rig.wait_run(ref, timeout_s=120.0)
        rig.reference_rows = len(read_csv_rows(rig.data_dir / ref / "ticks.csv")) if body.get("status") == "done" else None
    rig.ensure_assisting()
    window = rig.open_window()
    run_id = _batch_run(rig, BATCH_S)
    busy = None
    deadline = time.monotonic() + 10.0
    while busy is None and time.monotonic() < deadline:  # the worker computing it: its CPU time moves
        workers = rig.pids("sim_worker")
        before = {p: cpu_ticks(p) for p in workers}
        time.sleep(0.15)
        moved = [p for p in workers if cpu_ticks(p) > before[p]]
        busy = moved[0] if moved else None
    if busy is None:
        out.error = f"no busy simulation worker found (workers {rig.pids('sim_worker')})"
        return out
    os.kill(busy, sig)
    out.injected = f"{_signal_name(sig)} worker {busy} while it computes a batch run (condition 3, {BATCH_S:g} s)"
    if sig == signal.SIGSTOP:
        time.sleep(SIGSTOP_S["sim_worker"])
        os.kill(busy, signal.SIGCONT)
        out.injected += f", SIGCONT after {SIGSTOP_S['sim_worker']:g} s"
    run = rig.wait_run(run_id, timeout_s=120.0)
    out.happened.append(f"batch run {run.get('status')}" + (f" ({str(run.get('error'))[:80]})" if run.get("error") else ""))
    rows = 0
    csv = rig.data_dir / run_id / "ticks.csv"
    if csv.exists():
        rows = len(read_csv_rows(csv))
    missing = max(0, (rig.reference_rows or 0) - rows)
    says = run.get("status") in ("failed", "interrupted")
    out.recording = {"status": run.get("status"), "says_failed": says, "rows_in_file": rows, "reference_rows": rig.reference_rows,
                     "rows_missing": missing, "silent_row_loss": 0 if says else missing}
    after = rig.learn("sim_worker", lambda: _batch_run(rig, 1.0))
    out.happened.append(f"next batch run {rig.wait_run(after, timeout_s=120.0).get('status')}")
    reset_wall = time.time()
    out.resets, out.recovered_by_one_reset = rig.recover()
    _count(rig, out, window, None, None, [], reset_wall)
    _server_events(rig, out, window)
    out.wall_s = time.monotonic() - t_start
    out.events = _collapse(out.events)
    return out


def _capture(rig: Rig) -> tuple[float, str]:
    r = rig.s.http.post("/api/capture", json={})
    if r.status_code != 202:
        raise RuntimeError(f"POST /api/capture: {r.status_code} {r.text[:200]}")
    return time.time(), str(r.json()["directory"])


def _captures(rig: Rig) -> dict[str, dict[str, Any]]:
    return {c["name"]: c for c in rig.s.http.get("/api/captures").json()}


def _capture_writer_fault(rig: SimRig, sig: int, out: Outcome, t_start: float) -> Outcome:
    if not rig.pids("capture_writer"):
        rig.learn("capture_writer", lambda: _capture(rig))  # the writer starts with the first capture
        time.sleep(2.0)
    rig.ensure_assisting()
    window = rig.open_window()
    before = set(_captures(rig))
    writer = rig.pids("capture_writer")
    if not writer:
        out.error = "no capture writer process found"
        return out
    run_id = rig.start_live_run()
    rig.wait_assisting()
    _capture(rig)
    cpu0 = cpu_ticks(writer[0])
    deadline = time.monotonic() + 3.0
    while cpu_ticks(writer[0]) <= cpu0 and time.monotonic() < deadline:  # until it writes the window
        time.sleep(0.005)
    busy = cpu_ticks(writer[0]) > cpu0
    os.kill(writer[0], sig)
    out.injected = f"{_signal_name(sig)} writer {writer[0]} {'while it writes' if busy else 'before it wrote'} a user capture"
    if sig == signal.SIGSTOP:
        time.sleep(SIGSTOP_S["capture_writer"])
        os.kill(writer[0], signal.SIGCONT)
        out.injected += f", SIGCONT after {SIGSTOP_S['capture_writer']:g} s"
    run = rig.wait_run(run_id)
    out.happened.append(f"run {run.get('status')}")
    deadline = time.monotonic() + 40.0
    new: list[str] = []
    while time.monotonic() < deadline:
        new = [n for n, c in _captures(rig).items() if n not in before and c.get("cause") == "user"]
        if new:
            break
        time.sleep(0.2)
    cap = {"status": "missing", "says_failed": False, "rows_missing": 0, "silent_row_loss": 0}
    if new:
        path = rig.data_dir / "captures" / new[0]
        rec = read_mcap(path)
        meta = json.loads(rec.metadata.get("powersteer.run", {}).get("_json", "{}")) if isinstance(rec.metadata, dict) else {}
        capture = meta.get("capture", {})
        expected = int(capture.get("rows", len(rec.rows)))
        indices = capture.get("indices")
        if isinstance(indices, (list, tuple)) and len(indices) == 2:
            expected = int(indices[1]) - int(indices[0])
        missing = max(0, expected - len(rec.rows))
        flagged = capture.get("complete_window") is False or not rec.complete
        cap = {"status": "written", "file": new[0], "rows_in_file": int(len(rec.rows)), "window_rows": expected,
               "complete_window": capture.get("complete_window"), "rows_missing": missing, "says_failed": flagged,
               "silent_row_loss": 0 if flagged else missing}
        out.happened.append(f"capture written: {len(rec.rows)} of {expected} rows")
    else:
        out.happened.append("no capture file within 40 s")
        cap["silent_row_loss"] = 1  # a capture accepted (202) and never written, without a word
        cap["rows_missing"] = 1
    ring = rig.rows(window)
    run_loss = recording_loss(run, rig.data_dir / run_id, ring["t"])
    if run_loss.get("rows_missing") or run_loss.get("ring_rows_not_in_file"):
        keep_evidence(out, ring, rig.data_dir / run_id)
    cap["live_run"] = run_loss
    cap["silent_row_loss"] += run_loss["silent_row_loss"]
    out.recording = cap
    t_next, _ = _capture(rig)
    time.sleep(1.5)
    out.happened.append(f"next capture: {'written' if len(_captures(rig)) > len(before) + (1 if new else 0) else 'not yet written after 1.5 s'}")
    reset_wall = time.time()
    out.resets, out.recovered_by_one_reset = rig.recover()
    _count(rig, out, window, None, None, [], reset_wall)
    _server_events(rig, out, window)
    out.wall_s = time.monotonic() - t_start
    out.events = _collapse(out.events)
    return out


CAN_FAULTS: dict[str, tuple[str, dict[str, Any], float]] = {
    "delayed frames": ("every frame 3 cycles (3 ms) late for 300 cycles", {"delay": {"cycles": 3, "for_cycles": 300}}, 0.3),
    "dropped frames": ("no sensor frame for 30 cycles (30 ms)", {"drop_cycles": 30}, 0.03),
    "duplicated frames": ("every frame twice for 300 cycles", {"duplicate": 300}, 0.3),
    "corrupted CRC": ("30 Encoders frames with a wrong CRC-8", {"corrupt_checksum": 30}, 0.03),
    "corrupted counter": ("30 Encoders frames repeating the alive counter", {"repeat_counter": 30}, 0.03),
    "stuck encoder": ("handlebar encoder frozen for 500 cycles", {"stuck_encoder": 500}, 0.5),
    "torque-sensor offset step": ("+2 N·m on the rider-torque sensor for 500 cycles", {"torque_offset": {"nm": 2.0, "cycles": 500}}, 0.5),
    "torque-sensor noise burst": ("1 N·m RMS noise on the rider-torque sensor for 500 cycles", {"torque_noise": {"nm": 1.0, "cycles": 500, "seed": 7}}, 0.5),
    "IMU fault": ("ImuFault bit for 50 cycles", {"imu_fault": 50}, 0.05),
    "bus-off": ("an error frame (bus-off), then the emulator off the bus for 100 cycles", {"bus_off": 100}, 0.1),
}


def can_fault(rig: CanRig, name: str, i: int) -> Outcome:
    """One CAN-path injection through the emulator's control channel, during a live run."""
    what, injection, lasts_s = CAN_FAULTS[name]
    out = Outcome(name, rig.name, i)
    t_start = time.monotonic()
    try:
        rig.ensure_assisting()
        window = rig.open_window()
        run_id = rig.start_live_run()
        if not rig.wait_assisting():
            out.happened.append("the run's assist did not come on")
        time.sleep(0.3)
        counters0 = rig.s.status()["backend_counters"]
        answer = rig.emulator.request({"inject": injection})
        out.injected = f"{what} (from emulator cycle {answer.get('cycle')})"
        time.sleep(lasts_s + 0.1)
        run = rig.wait_run(run_id)
        out.happened.append(f"run {run.get('status')}" + (f" ({str(run.get('error'))[:90]})" if run.get("error") else ""))
        counters1 = rig.s.status()["backend_counters"]
        moved = {k: counters1[k] - counters0[k] for k in ("bad_checksum", "bad_counter", "stale_samples", "bus_errors")
                 if isinstance(counters1.get(k), int) and counters1[k] != counters0.get(k)}
        if moved:
            out.happened.append("backend counted " + ", ".join(f"{k} +{v}" for k, v in moved.items()))
        reset_wall = time.time()
        out.resets, out.recovered_by_one_reset = rig.recover()
        _count(rig, out, window, run_id, run, [], reset_wall)
        if not out.telemetry.get("safe_entries"):
            out.happened.append("no safe-state entry")
        _server_events(rig, out, window)
    except Exception as exc:  # noqa: BLE001
        out.error = f"{type(exc).__name__}: {exc}"[:400]
    out.wall_s = time.monotonic() - t_start
    out.events = _collapse(out.events)
    return out


TMPFS_MIB = 256
"""Size of the tmpfs the simulated rig's data directory is on (the full disk's filesystem), MiB."""


def mount_tmpfs(work_dir: Path, size_mib: int = TMPFS_MIB) -> Path | None:
    """A small tmpfs for the data directory (root only; None where the mount is refused). `umount_tmpfs` ends it."""
    mount = Path(tempfile.mkdtemp(prefix="tmpfs-", dir=work_dir))
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mib}m", "tmpfs", str(mount)], capture_output=True, text=True, check=False)
    return mount if done.returncode == 0 else None


def umount_tmpfs(mount: Path) -> None:
    subprocess.run(["umount", "-l", str(mount)], capture_output=True, check=False)


def disk_full(rig: SimRig, i: int, leave_kib: int = 300) -> Outcome:
    """A full disk during a live recording: the rig's data directory is on a tmpfs (`mount_tmpfs`), filled
    to `leave_kib` free just before the run (ENOSPC within its first second); the filler is removed after."""
    out = Outcome("full disk during a recording", "sim (tmpfs data dir)", i)
    t_start = time.monotonic()
    if not rig.on_tmpfs:
        out.error = "cannot mount a tmpfs here (not root?): the full disk was not injected"
        return out
    filler = rig.data_dir / "filler"
    try:
        rig.ensure_assisting()
        window = rig.open_window()
        free = shutil.disk_usage(rig.data_dir).free
        with open(filler, "wb") as fh:
            chunk = b"\0" * (1 << 20)
            left = max(0, free - leave_kib * 1024)
            while left > 0:
                left -= fh.write(chunk[:min(left, len(chunk))])
        out.injected = (f"data directory on a {TMPFS_MIB} MiB tmpfs filled to {shutil.disk_usage(rig.data_dir).free // 1024} KiB free, "
                        "then a live run")
        run_id = rig.start_live_run(duration_s=3.0)
        run = rig.wait_run(run_id, timeout_s=40.0)
        out.happened.append(f"run {run.get('status')}" + (f" ({str(run.get('error'))[:110]})" if run.get("error") else ""))
        filler.unlink()
        reset_wall = time.time()
        out.resets, out.recovered_by_one_reset = rig.recover()
        _count(rig, out, window, run_id, run, [], reset_wall)
        _server_events(rig, out, window)
    except Exception as exc:  # noqa: BLE001
        out.error = f"{type(exc).__name__}: {exc}"[:400]
    finally:
        filler.unlink(missing_ok=True)
    out.wall_s = time.monotonic() - t_start
    out.events = _collapse(out.events)
    return out


SIM_PROCESSES = ("loop", "estop_port", "guard", "sim_worker", "capture_writer", "server")
"""In this order: the server's own SIGKILL last (it replaces the rig's server)."""


def fault_names() -> list[str]:
    """Every fault of the campaign, in the order it runs."""
    names = [f"{s} {p}" for p in SIM_PROCESSES for s in ("SIGSTOP", "SIGKILL")]
    names += ["SIGSTOP emulator", *CAN_FAULTS, "SIGKILL emulator"]
    names.append("full disk during a recording")
    return names


def run_campaign(n: int, work_dir: Path, only: list[str] | None = None, progress: Callable[[Outcome], None] | None = None) -> list[Outcome]:
    """N injections of each fault (or those in `only`); returns every outcome in order."""
    wanted = set(only or fault_names())
    outcomes: list[Outcome] = []
    become_subreaper(True)

    def note(o: Outcome) -> None:
        outcomes.append(o)
        if progress is not None:
            progress(o)

    try:
        sim_faults = [(p, s) for p in SIM_PROCESSES for s in (signal.SIGSTOP, signal.SIGKILL) if f"{_signal_name(s)} {p}" in wanted]
        disk = "full disk during a recording" in wanted
        if sim_faults or disk:  # one simulated rig for every server-side fault, its data directory on a tmpfs
            mount = mount_tmpfs(work_dir) if disk else None
            rig = SimRig(work_dir, data_dir=mount)
            rig.on_tmpfs = mount is not None
            try:
                for p, s in sim_faults:
                    for i in range(n):
                        note(signal_process(rig, p, s, i))
                for i in range(n if disk else 0):
                    note(disk_full(rig, i))
            finally:
                rig.close()
                if mount is not None:
                    umount_tmpfs(mount)
        can_faults = [f for f in ("SIGSTOP emulator", *CAN_FAULTS, "SIGKILL emulator") if f in wanted]
        if can_faults:
            can = CanRig(work_dir)
            try:
                for f in can_faults:
                    for i in range(n):
                        if f.endswith("emulator"):
                            note(signal_process(can, "emulator", signal.SIGSTOP if f.startswith("SIGSTOP") else signal.SIGKILL, i))
                        else:
                            note(can_fault(can, f, i))
            finally:
                can.close()
    finally:
        become_subreaper(False)
    return outcomes


def summarize(outcomes: list[Outcome]) -> list[dict[str, Any]]:
    """One row per fault: injections, the four counts, resets needed, and what happened (distinct notes)."""
    rows: dict[str, dict[str, Any]] = {}
    for o in outcomes:
        r = rows.setdefault(o.fault, {"fault": o.fault, "rig": o.rig, "n": 0, "beyond_bounds": 0, "late_torque": 0,
                                      "silent_row_loss": 0, "recovered_by_one_reset": 0, "resets": [], "errors": [],
                                      "happened": [], "events": [], "safe_entries": 0, "max_time_to_zero_s": 0.0,
                                      "injected": o.injected})
        r["n"] += 1
        r["beyond_bounds"] += o.beyond_bounds
        r["late_torque"] += o.late_torque
        r["silent_row_loss"] += o.silent_row_loss
        r["recovered_by_one_reset"] += int(o.recovered_by_one_reset)
        r["resets"].append(o.resets)
        r["safe_entries"] += int(o.telemetry.get("safe_entries", 0))
        r["max_time_to_zero_s"] = max(r["max_time_to_zero_s"], float(o.telemetry.get("max_time_to_zero_s", 0.0)))
        if o.error:
            r["errors"].append(o.error)
        for note in o.happened + o.events:
            h = re.sub(r"(?<![\d.:])\d{4,}(?![\d.])", "N", note)  # pids, ticks: one note for every injection
            if h not in r["happened"]:
                r["happened"].append(h)
    return list(rows.values())
