"""Every worker process of the server is supervised: a simulation worker, the stability guard's
worker and the capture writer, each SIGKILLed for real while idle in a real server, is an event
with its cause in GET /api/status (the server's event log) at once, without a request, and the next
job of its kind succeeds on a new process (a batch experiment, a PATCH judged by the guard, a capture)."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from typing import Any

import pytest

from tests.server.conftest import LiveServer, start_server, test_settings
from server.process_sessions import alive
from tests.server.processes import wait_for

TOKEN = "worker-deaths-token"


@pytest.fixture(scope="module")
def server() -> Iterator[LiveServer]:
    live, stop = start_server(test_settings(token=TOKEN, sim_workers=1, guard_workers=1, capture_seconds=1.0, capture_post_s=0.1))
    try:
        yield live
    finally:
        stop()


def _died(live: LiveServer, kind: str) -> list[dict[str, Any]]:
    return [e for e in live.client.get("/api/status").json()["events"] if e["kind"] == kind]


def _kill_and_see_the_event(live: LiveServer, pid: int, kind: str, cause: str) -> dict[str, Any]:
    """SIGKILL `pid`; the one `kind` event that names it, once it is in the status (a hang detector, not a timing bar)."""
    before = len(_died(live, kind))
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: len(_died(live, kind)) > before, 30.0, f"a {kind} event")
    event = _died(live, kind)[-1]
    assert event["cause"] == cause and f"({pid} killed by signal SIGKILL" in event["detail"], event
    assert not alive(pid)
    return event


def test_a_killed_simulation_worker_is_an_event_and_the_next_run_succeeds(server: LiveServer) -> None:
    pool = server.app.state.experiments.batch.pool
    pid = pool.worker_pids()[0]
    event = _kill_and_see_the_event(server, pid, "sim_worker_died", "sim_worker")
    assert "WorkerLost" in event["detail"]
    r = server.client.post("/api/experiments", json={"condition": "1", "duration_s": 1.0}, headers=server.auth())
    assert r.status_code == 202, r.text
    location = r.headers["location"]
    deadline = time.monotonic() + 120.0
    while (body := server.client.get(location).json())["status"] not in ("done", "failed", "cancelled", "interrupted"):
        assert time.monotonic() < deadline, body
        time.sleep(0.05)
    assert body["status"] == "done", body
    assert pid not in pool.worker_pids()


def test_a_killed_guard_worker_is_an_event_and_the_next_change_is_judged(server: LiveServer) -> None:
    guard = server.loop.stability
    guard.timeout_s = 120.0  # a hang detector: a new worker's start-up may be slow on a busy machine
    pid = guard.worker_pid()
    assert pid is not None
    _kill_and_see_the_event(server, pid, "guard_worker_died", "guard_worker")
    r = server.client.patch("/api/config", json={"omega_c_hz": 2.3}, headers=server.auth(), timeout=150.0)
    assert r.status_code == 200 and r.json()["omega_c_hz"] == 2.3, r.text  # not 503: a new worker judged it
    assert guard.worker_pid() != pid


def _capture(live: LiveServer, note: str) -> None:
    """A user capture, saved (listed in GET /api/captures)."""
    r = live.client.post("/api/capture", json={"note": note, "post_s": 0.0}, headers=live.auth())
    assert r.status_code == 202 and r.json()["accepted"], r.text
    wait_for(lambda: any(c["cause"] == f"user-{note}" for c in live.client.get("/api/captures").json()), 180.0,
             f"the capture {note} saved")


def test_a_killed_capture_writer_is_an_event_and_the_next_capture_is_written_by_a_new_one(
        server: LiveServer, monkeypatch: pytest.MonkeyPatch) -> None:
    import server.recording.capture as capture_module

    monkeypatch.setattr(capture_module, "WRITER_TIMEOUT_S", 120.0)  # a busy machine's slow writer start-up is no hang here
    buffer = server.app.state.captures.buffer
    _capture(server, "before")  # starts the writer process
    pid = buffer.writer_pid
    assert pid is not None
    _kill_and_see_the_event(server, pid, "capture_writer_died", "capture_writer")
    _capture(server, "after")
    assert buffer.written_here == 0 and buffer.lost_count == 0, buffer.errors
    assert buffer.writer_pid not in (None, pid)
