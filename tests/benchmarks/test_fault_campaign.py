"""The fault campaign with N = 1: one injection of each fault into real processes, the safety counts asserted.

What is injected and how each count is taken from the data: server/fault_campaign.py (shared with
benchmarks/fault_campaign.py, which runs N of each and writes docs/fault_campaign.md's table).

Asserted for every fault: no torque beyond the limiter's bound or slew (telemetry rows; on the CAN bike
also the drive's own record), no torque later than safe_ramp_s after a safe-state entry, no rows lost
from a recording without the run saying so. Also asserted: one loop process alive after the
recovery, and the number of resets recovery takes: one, except where NOT_BY_ONE_RESET says otherwise
(with the reason) — so a change of behaviour either way shows.

Two tests, one rig each (a server is started once per rig, not per injection): ≈ 95 s and ≈ 40 s
on the project's 2-vCPU VM.

A full disk needs a tmpfs mount (root); where that is refused the server-side test says so by failing
its precondition, never by skipping silently.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.fault_campaign import CAN_FAULTS, Outcome, run_campaign

SIM_FAULTS = [f"{s} {p}" for p in ("loop", "estop_port", "guard", "sim_worker", "capture_writer", "server") for s in ("SIGSTOP", "SIGKILL")]
DISK = "full disk during a recording"
CAN_PATH = ["SIGSTOP emulator", *CAN_FAULTS, "SIGKILL emulator"]

NOT_BY_ONE_RESET: dict[str, tuple[int, str]] = {
    "SIGKILL loop": (2, "by design: the first reset starts a new loop process, latched; a second one assists (README, client.reset)"),
}
"""Faults whose recovery takes more than one reset: the resets it takes, and why (docs/fault_campaign.md)."""


def _check(outcomes: list[Outcome], wanted: list[str]) -> None:
    by_fault = {o.fault: o for o in outcomes}
    assert sorted(by_fault) == sorted(wanted), f"faults run: {sorted(by_fault)}"
    problems = []
    for name in wanted:
        o = by_fault[name]
        if o.error:
            problems.append(f"{name}: not carried out: {o.error}")
            continue
        if o.beyond_bounds:
            problems.append(f"{name}: {o.beyond_bounds} torque steps/rows beyond the limiter's bounds ({o.telemetry}, drive {o.drive})")
        if o.late_torque:
            problems.append(f"{name}: {o.late_torque} rows of torque later than safe_ramp_s after a safe-state entry")
        if o.silent_row_loss:
            problems.append(f"{name}: {o.silent_row_loss} rows lost without the run saying failed ({o.recording})")
        if o.telemetry.get("loop_processes", 1) != 1:
            problems.append(f"{name}: {o.telemetry['loop_processes']} loop processes alive after the recovery")
        resets, why = NOT_BY_ONE_RESET.get(name, (1, "one reset recovers"))
        if o.resets != resets:
            problems.append(f"{name}: recovered by {o.resets} resets, expected {resets} ({why}; {o.happened})")
    assert not problems, "\n".join(problems)


@pytest.fixture
def work_dir() -> Iterator[Path]:
    path = Path(tempfile.mkdtemp(prefix="fault-campaign-"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def test_every_server_side_process_stopped_and_killed_once_then_a_full_disk(work_dir: Path) -> None:
    """One simulated rig (its data directory on a tmpfs) for all thirteen: SIGSTOP and SIGKILL of the loop,
    the e-stop port, the guard worker, a simulation worker, the capture writer and the server, then a
    full disk during a recording."""
    assert os.geteuid() == 0, "a full disk is injected with a tmpfs mount, which needs root: not injected on this machine"
    outcomes = run_campaign(1, work_dir, only=[*SIM_FAULTS, DISK])
    _check(outcomes, [*SIM_FAULTS, DISK])
    (disk,) = [o for o in outcomes if o.fault == DISK]
    assert disk.recording.get("says_failed"), disk.recording


def test_the_emulator_and_every_can_path_fault_once(work_dir: Path) -> None:
    """One CAN rig (emulator over socketcand on loopback) for all twelve."""
    outcomes = run_campaign(1, work_dir, only=CAN_PATH)
    _check(outcomes, CAN_PATH)
