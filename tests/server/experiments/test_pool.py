"""The simulation pool's workers: real spawned processes below the server's CPU priority, ended by
close(); one killed for real (SIGKILL) fails the jobs it held with WorkerLost, is an event with its
cause, and a new worker takes the next job."""

from __future__ import annotations

import os
import signal
import time

import pytest

from server.experiments.pool import SimPool, WorkerLost
from server.worker_exit import WORKER_NICE
from server.process_sessions import alive
from tests.server.processes import wait_for


def test_workers_run_below_the_server_and_end_with_close() -> None:
    pool = SimPool(workers=1)
    try:
        pids = pool.worker_pids()
        assert len(pids) == 1 and pids[0] != os.getpid() and alive(pids[0])
        # a sweep filling every core must leave the server's request path its share
        assert os.getpriority(os.PRIO_PROCESS, pids[0]) == min(19, os.getpriority(os.PRIO_PROCESS, 0) + WORKER_NICE)
    finally:
        pool.close()
    wait_for(lambda: not alive(pids[0]), 10.0, "the worker ended by close()")


def test_a_killed_worker_fails_its_jobs_is_an_event_and_the_next_job_runs_on_a_new_one() -> None:
    events: list[tuple[str, str, str]] = []
    pool = SimPool(workers=2, on_event=lambda *e: events.append(e))
    try:
        victim = pool.worker_pids()[0]
        held = pool.submit(time.sleep, 120.0)  # in the executor when the worker dies
        os.kill(victim, signal.SIGKILL)
        with pytest.raises(WorkerLost, match=f"{victim} killed by signal SIGKILL"):
            pool.result(held, timeout=60.0)
        wait_for(lambda: events, 30.0, "the death event")
        new = pool.worker_pids()
        assert victim not in new and all(alive(pid) for pid in new)
        # one event for the broken executor, though it ended its other worker too
        assert [(kind, cause) for kind, cause, _ in events] == [("sim_worker_died", "sim_worker")]
        assert events[0][2].startswith(f"simulation worker process ended ({victim} killed by signal SIGKILL")
        assert "WorkerLost" in events[0][2]
    finally:
        pool.close()
    wait_for(lambda: not any(alive(pid) for pid in new), 10.0, "the new workers ended by close()")


def test_an_idle_worker_killed_is_replaced_before_the_next_job() -> None:
    """Nothing waits on an idle worker, yet its death is found at once, and no job is lost to it."""
    events: list[tuple[str, str, str]] = []
    pool = SimPool(workers=1, on_event=lambda *e: events.append(e))
    try:
        victim = pool.worker_pids()[0]
        os.kill(victim, signal.SIGKILL)
        wait_for(lambda: events, 30.0, "the death event of an idle worker")
        assert f"({victim} killed by signal SIGKILL)" in events[0][2]
        assert pool.result(pool.submit(os.getpid), timeout=60.0) != victim  # not WorkerLost: a fresh worker
        assert len(events) == 1
    finally:
        pool.close()
