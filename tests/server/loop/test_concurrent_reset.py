"""Resets that reach a dead loop process at once start one new loop process, latched.

Found by the fault campaign (server/fault_campaign.py): two `POST /api/reset` while the loop was dead
both started a loop process — two controllers on one telemetry ring and one drive. A real loop process
is killed for real; the resets are real threads calling the client, as the router's thread pool does.
"""

from __future__ import annotations

import os
import signal
import threading
from pathlib import Path
from typing import Any

from controller.assist import AssistConfig
from controller.limiter import LimiterConfig
from server.loop.client import LoopClient
from server.loop.process import LoopOptions
from tests.server.processes import wait_for


def _loop_processes_of(parent: int) -> list[int]:
    """PIDs of `python -m server.loop` children of `parent` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == parent and b"server.loop" in cmdline:
            found.append(int(stat.parent.name))
    return found


def test_resets_of_a_dead_loop_at_once_start_one_loop_process_and_clear_nothing() -> None:
    client = LoopClient(LoopOptions(backend="sim", backend_options={"mass_kg": 10.0}, rt_priority=None),
                        AssistConfig(), LimiterConfig())
    client.start()
    try:
        wait_for(lambda: client.telemetry.count > 50, 20.0, "ticks")
        dead = client.pid
        assert dead is not None
        os.kill(dead, signal.SIGKILL)
        wait_for(lambda: not client.alive, 5.0, "death noticed")
        go = threading.Barrier(4)
        answers: list[dict[str, Any]] = []

        def reset() -> None:
            go.wait()
            answers.append(client.reset("test"))

        threads = [threading.Thread(target=reset) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60.0)
        assert len(answers) == 4
        assert client.alive and client.restarts == 1
        assert _loop_processes_of(os.getpid()) == [client.pid]
        assert all(a["safe_state"] is True for a in answers)  # latched: a further reset assists
        restarted = [e for e in client.events.recent(50) if e["kind"] == "loop_restarted"]
        assert len(restarted) == 1
        assert client.reset("test")["safe_state"] is False
    finally:
        client.stop()
