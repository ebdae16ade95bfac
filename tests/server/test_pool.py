"""The simulation pool's workers: real spawned processes below the server's CPU priority, ended by close()."""

from __future__ import annotations

import os

from server.experiments.pool import SimPool
from server.worker_exit import WORKER_NICE
from tests.server.processes import alive, wait_for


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
