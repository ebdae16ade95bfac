"""The loop in a process of its own: real processes, real signals, real shared memory.

LoopClient starts `python -m server.loop` for each test (or a whole server in a process of its
own for the server's faults), so what is tested is the deployed process layout: commands over
the socket pair with their acknowledgements, telemetry/events/status from shared memory, and
the failure semantics of issue 11 — the loop dies (kill -9), the server dies (kill -9), the
server hangs (SIGSTOP). No timing figure is asserted: latencies are measured in
benchmarks/loop_under_load.py.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any
from collections.abc import Iterator

import numpy as np
import pytest

from controller.assist import AssistConfig, AssistMode
from controller.limiter import LimiterConfig
from server.errors import Invalid, LoopUnavailable, Unstable
from server.loop.changes import build_config
from server.loop.client import LoopClient
from server.loop.process import LoopOptions
from tests.server.conftest import start_server, test_settings
from tests.server.fake_backends import FAKE, HARDWARE, SLOW_SIM
from server.process_sessions import alive
from tests.server.processes import ServerProcess, wait_for

PERIOD_S = 1e-3


def _client(backend: str = "sim", backend_options: dict[str, Any] | None = None, config: AssistConfig | None = None,
            limits: LimiterConfig | None = None, **options: Any) -> LoopClient:
    opts = {"backend_options": {"mass_kg": 10.0} if backend == "sim" else {}, "rt_priority": None, **options}
    if backend_options is not None:
        opts["backend_options"] = backend_options
    client = LoopClient(LoopOptions(backend=backend, **opts), config or AssistConfig(), limits or LimiterConfig())
    client.start()
    return client


@pytest.fixture
def loop() -> Iterator[LoopClient]:
    client = _client()
    yield client
    client.stop()


def _ticks(client: LoopClient, n: int, timeout_s: float = 20.0) -> None:
    target = client.telemetry.count + n
    wait_for(lambda: client.telemetry.count >= target, timeout_s, f"{n} ticks")


def test_an_estop_is_answered_after_the_tick_that_applied_it(loop: LoopClient) -> None:
    """The answer names the tick that took the e-stop and comes once that tick has written: its
    telemetry row (row index = tick index for the loop's own ring) is already there, the first
    in the safe state; the moments are ordered sent ≤ applied ≤ answered."""
    for _ in range(5):
        _ticks(loop, 50)
        before = loop.telemetry.count
        answer = loop.estop("test")
        answered = time.monotonic()
        count = loop.telemetry.count
        tick = answer["applied_at_tick"]
        assert before <= tick < count  # that tick's row was written before the answer
        w = loop.telemetry.since(before)
        assert w is not None
        safe = w.data["safe_state"][: count - before]
        assert int(np.argmax(safe > 0.5)) + w.first_index == tick and safe[tick - w.first_index :].all()
        assert answer["sent_mono_s"] <= answer["applied_mono_s"] <= answered
        assert loop.reset()["safe_state"] is False


def test_free_run_and_paced_give_identical_numbers() -> None:
    """Paced, a tick that overran is caught up (the simulated bike's time keeps the wall
    clock's, one period per tick), a stall beyond the bound is skipped: the rows are the free
    run's, bit for bit, however late the ticks were, and each step of the bike's time is one
    period. The paced run is stopped for 30 ms (SIGSTOP) halfway: 4 periods caught up, the rest
    of the stall dropped."""
    n = 600
    data, late = {}, {}
    for free in (True, False):
        client = _client(free_run=free)
        try:
            _ticks(client, n // 2)
            if not free:
                assert client.pid is not None
                os.kill(client.pid, signal.SIGSTOP)
                time.sleep(0.03)
                os.kill(client.pid, signal.SIGCONT)
            _ticks(client, n // 2)
            w = client.telemetry.last(client.telemetry.count)
            wait_for(lambda: client.status_snapshot()["ticks"] >= w.first_index + len(w), 5.0, "status of those ticks")
            late[free] = client.status_snapshot()["sim_missed_periods"]
        finally:
            client.stop()
        assert w is not None and w.first_index == 0
        data[free] = np.column_stack([w.data[k][:n] for k in ("t_s", "theta_h_rad", "assist_cmd_nm", "assist_torque_nm")])
    assert late[True] == {"caught_up": 0, "dropped": 0}  # free-running: nothing is late
    assert late[False]["caught_up"] >= 4 and late[False]["dropped"] >= 20, late[False]
    np.testing.assert_allclose(np.diff(data[False][:, 0]), PERIOD_S, rtol=1e-9)
    np.testing.assert_array_equal(data[True], data[False])


def test_a_loop_that_overruns_every_period_steps_the_controller_once_per_period_of_the_bike() -> None:
    """Every read costs 1.3 ms (a machine too loaded for the loop): each tick overruns, the loop
    stays up to 4 periods behind, catching up, and drops the rest. The controller still sees a
    bike that advanced one period per tick, and the assisting configuration the API tests force
    (the DOB at 8 Hz, a 0.2 kg·m² felt bar; the envelope guard refuses it, so it starts latched
    and is reset) runs 3 s of the bike without entering the safe state. (When the bike lived
    through missed periods with the command held, the DOB stepped once for two periods of it,
    and this latched the oscillation monitor within ≈ 2.5 s.)"""
    base, limits = AssistConfig(mode=AssistMode.DOB), LimiterConfig()
    config, limits = build_config(base, limits, {"omega_c_hz": 8.0, "spring": "B", "proportional_gain": 1.0,
                                                 "torque_limit_nm": 5.0, "torque_slew_nm_per_s": 200.0,
                                                 "target_inertia_kgm2": 0.2, "target_damping_nms_per_rad": 0.05})
    client = _client(SLOW_SIM, {"mass_kg": 10.0, "read_cost_s": 0.0013}, config=config, limits=limits)
    try:
        assert client.reset()["safe_state"] is False
        start = client.telemetry.count
        _ticks(client, 3000, timeout_s=60.0)
        w = client.telemetry.since(start)
        wait_for(lambda: client.status_snapshot()["ticks"] >= w.first_index + len(w), 5.0, "status of those ticks")
        status = client.status_snapshot()
    finally:
        client.stop()
    assert w is not None and len(w) >= 3000
    assert status["safety"]["safe_state"] is False and status["safety"]["entries"] == {"startup": 1}, status["safety"]
    assert not w.data["safe_state"].any()
    late = status["sim_missed_periods"]
    assert late["caught_up"] > 0 and late["dropped"] > 300, late  # it really was behind
    np.testing.assert_allclose(np.diff(w.data["t_s"]), PERIOD_S, rtol=1e-9)
    assert np.abs(w.data["assist_torque_nm"]).max() > 0.05  # it assisted


def test_commands_are_acknowledged_and_notified(loop: LoopClient) -> None:
    seen: list[tuple[str, dict[str, Any]]] = []
    unsubscribe = loop.subscribe(lambda kind, payload: seen.append((kind, payload)))
    new = loop.request_config_change({"omega_c_hz": 4.0, "assist_mode": "dob"})
    assert new["omega_c_hz"] == 4.0 and loop.config_snapshot() == new
    assert loop.request_sim_change({"mass_kg": 5.0})["mass_kg"] == 5.0
    with pytest.raises(Invalid):
        loop.request_sim_change({"mass_kg": 500.0})  # refused by the backend in the loop process
    assert loop.sim_snapshot()["mass_kg"] == 5.0  # nothing changed
    with pytest.raises(Unstable):
        loop.request_config_change({"omega_c_hz": 30.0})
    with pytest.raises(Invalid):
        loop.request_config_change({"omega_c_hz": True})
    assert loop.estop("test")["safe_state"] is True
    assert loop.reset()["safe_state"] is False
    _ticks(loop, 60)  # the loop's status snapshot is rewritten at least every 50 ticks
    running = loop.status_snapshot()["loop_config"]
    assert running["omega_c_hz"] == 4.0  # what the loop process itself runs
    wait_for(lambda: any(k == "event" and p["kind"] == "safe_state_entered" for k, p in seen), 2.0, "event notified")
    kinds = {k for k, _ in seen}
    assert {"config", "sim", "event"} <= kinds
    unsubscribe()


def test_stop_ramps_the_torque_to_zero_and_closes_the_backend(tmp_path: Path) -> None:
    report = tmp_path / "report.json"
    client = _client(FAKE, {"report_path": str(report)}, AssistConfig(mode="proportional", proportional_gain=5.0))
    _ticks(client, 1200)
    state = client.state_snapshot()
    assert abs(state["assist_torque_nm"]) > 0.5
    pid = client.pid
    client.stop()
    assert pid is not None and not alive(pid)
    writes = np.abs(np.array(json.loads(report.read_text())["writes"]))
    assert writes[-1] == 0.0  # the close() command
    peak = int(np.argmax(writes))
    assert np.all(np.diff(writes[peak:]) <= 1e-12)  # a monotone ramp to zero (cause "shutdown"), not a cut
    assert len(writes) - peak <= 53  # within safe_ramp_s (50 ms at 1 kHz) + the final writes


def test_backend_exception_enters_safe_state_and_the_loop_survives() -> None:
    client = _client(FAKE)
    try:
        _ticks(client, 100)
        client.request_sim_change({"raise_on_read": True})
        _ticks(client, 60)
        safety = client.status_snapshot()["safety"]
        assert safety["safe_state"] is True and safety["cause"] == "backend_error" and "adapter gone" in safety["detail"]
        assert client.alive
        client.request_sim_change({"raise_on_read": False})
        assert client.reset()["safe_state"] is False
    finally:
        client.stop()


def test_heartbeat_required_over_http() -> None:
    live, stop = start_server(test_settings(heartbeat_timeout_s=0.8))
    try:
        c = live.client
        for _ in range(5):
            assert c.post("/api/heartbeat").status_code == 204
            time.sleep(0.1)
        assert c.get("/api/state").json()["safe_state"] is False
        wait_for(lambda: c.get("/api/status").json()["safety"]["cause"] == "heartbeat", 5.0, "heartbeat lapse")
        assert c.get("/api/status").json()["heartbeat"]["required"] is True
        # still latched after heartbeats resume; reset (which counts as a heartbeat) leaves it
        c.post("/api/heartbeat")
        time.sleep(0.05)
        assert c.get("/api/state").json()["safe_state"] is True
        assert c.post("/api/reset").json()["safe_state"] is False
    finally:
        stop()


def test_start_in_safe_state_needs_reset() -> None:
    client = _client(start_in_safe_state=True)
    try:
        _ticks(client, 10)
        state = client.state_snapshot()
        assert state["safe_state"] is True and state["assist_torque_nm"] == 0.0
        assert client.safety_snapshot()["cause"] == "startup"
        assert client.reset()["safe_state"] is False
    finally:
        client.stop()


def test_an_unstable_initial_config_starts_latched() -> None:
    client = _client(FAKE, config=AssistConfig(omega_c_hz=25.0))
    try:
        _ticks(client, 5)
        snap = client.safety_snapshot()
        assert snap["safe_state"] is True and snap["cause"] == "startup" and "unstable" in snap["detail"]
        assert client.config_snapshot()["forced_unstable"] is True
    finally:
        client.stop()


def test_a_stalled_loop_is_unhealthy_and_latches_when_it_resumes() -> None:
    client = _client(HARDWARE, watchdog_s=0.1)
    try:
        _ticks(client, 50)
        assert client.healthy()
        pid = client.pid
        assert pid is not None
        os.kill(pid, signal.SIGSTOP)  # the loop process hangs
        try:
            wait_for(lambda: not client.healthy(), 5.0, "stall seen")
            assert client.alive  # hung, not dead
        finally:
            os.kill(pid, signal.SIGCONT)
        wait_for(client.healthy, 5.0, "ticking again")
        # its own tick gap is a fault on real hardware: latched, waiting for an operator's reset
        wait_for(lambda: client.safety_snapshot()["cause"] == "watchdog", 2.0, "watchdog latch")
        assert client.reset()["safe_state"] is False
    finally:
        client.stop()


def test_an_estop_to_a_loop_stalled_until_its_channel_is_full_blocks_nothing() -> None:
    """The loop process stopped long enough for the command channel to fill up (≈ 3 s of
    heartbeats): a REST e-stop must not block the server (it did: the heartbeat thread blocked in
    its write holding the channel's lock, and the e-stop then blocked the event loop), a change
    is refused at once with nothing changed, and the e-stop is applied once the loop resumes."""
    import threading

    import httpx

    from server.loop.client import _has_room

    live, stop = start_server(test_settings())
    try:
        c = live.client
        assert c.post("/api/reset").json()["safe_state"] is False
        before = c.get("/api/config").json()
        pid = live.loop.pid
        assert pid is not None
        os.kill(pid, signal.SIGSTOP)
        answers: list[httpx.Response] = []
        try:
            wait_for(lambda: not _has_room(live.loop._conn), 60.0, "the command channel full", poll_s=0.05)
            sender = threading.Thread(target=lambda: answers.append(httpx.post(live.url + "/api/estop", timeout=30.0)))
            sender.start()
            wait_for(lambda: len(live.loop._late_estops) == 1, 10.0, "the e-stop queued for the loop")
            assert c.get("/healthz").status_code == 503  # the server answers meanwhile (stalled loop)
            r = c.patch("/api/config", json={"omega_c_hz": 2.5})
            assert r.status_code == 503 and "not reading its commands" in r.json()["detail"], r.text
            assert not answers  # the e-stop waits for the loop, not refused
        finally:
            os.kill(pid, signal.SIGCONT)
        sender.join(30.0)
        assert answers and answers[0].status_code == 200, answers
        assert answers[0].json()["safe_state"] is True and answers[0].json()["cause"] == "estop"
        assert c.get("/api/config").json() == before
    finally:
        stop()


def test_watchdog_on_a_hardware_backend_stall(tmp_path: Path) -> None:
    stall = tmp_path / "stall"
    client = _client(HARDWARE, {"stall_path": str(stall)}, watchdog_s=0.1)
    try:
        _ticks(client, 50)
        assert client.safety_snapshot()["safe_state"] is False
        t0 = time.time()
        stall.touch()  # the next read() hangs 0.3 s
        wait_for(lambda: client.safety_snapshot()["cause"] == "watchdog", 5.0, "watchdog")
        events = client.status_snapshot()["events"]
        assert any(e["kind"] == "safe_state_entered" and e["cause"] == "watchdog" and e["t"] >= t0 for e in events)
    finally:
        client.stop()


def test_the_loop_process_reports_its_collector_and_scheduling(loop: LoopClient) -> None:
    _ticks(loop, 60)
    status = loop.status_snapshot()
    gens = status["gc"]["generations"]
    assert [set(g) for g in gens] == [{"count", "total_s", "max_s", "slow"}] * 3
    assert status["gc"]["frozen_objects"] > 10_000  # loop_gc "freeze": the start-up heap left the collector
    info = status["loop"]
    assert info["pid"] == loop.pid and info["pid"] != os.getpid() and info["alive"] is True
    assert info["rt_priority"] is None  # this fixture asks for normal scheduling
    assert info["memory_locked"] in (True, False) and isinstance(info["scheduling_refused"], list)


def test_realtime_scheduling_where_permitted_or_an_event_saying_why_not() -> None:
    client = _client(rt_priority=10)
    try:
        _ticks(client, 20)
        info = client.loop_info()
        param = os.sched_getparam(info["pid"])
        policy = os.sched_getscheduler(info["pid"])
        if info["rt_priority"] == 10:
            assert policy == os.SCHED_FIFO and param.sched_priority == 10
        else:
            assert policy != os.SCHED_FIFO and info["scheduling_refused"]
            assert any(e["kind"] == "scheduling_refused" for e in client.status_snapshot()["events"])
        # free-running never spins a core at real-time priority; paced again, the priority is back
        assert client.set_free_run(True) is True
        wait_for(lambda: os.sched_getscheduler(info["pid"]) != os.SCHED_FIFO, 2.0, "normal scheduling while free")
        assert client.set_free_run(False) is False
        wait_for(lambda: os.sched_getscheduler(info["pid"]) == policy, 2.0, "priority restored")
    finally:
        client.stop()


def test_free_run_until_returns_to_pacing_at_that_sample(loop: LoopClient) -> None:
    _ticks(loop, 10)
    assert loop.set_free_run(True, until_t_s=2.0) is True
    wait_for(lambda: not loop.free_run, 20.0, "back to pacing")
    _ticks(loop, 60)
    # the loop itself stopped at the first sample at or after 2 s, not when this process looked
    stopped = loop.status_snapshot()["free_run_stopped_at_t_s"]
    assert stopped is not None and 2.0 <= stopped < 2.0 + 1.5e-3


# --- faults of the processes ----------------------------------------------------------------


def test_kill_9_of_the_loop_process() -> None:
    """The server notices (healthz 503, status, an event), refuses changes, and only a reset starts a
    new loop process, latched; a second reset leaves the safe state."""
    client = _client()
    try:
        _ticks(client, 100)
        pid = client.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: not client.alive, 2.0, "death noticed")
        assert not client.healthy()
        # not alive is the channel's end-of-file at once; the exit status follows once the kernel has
        # torn the process down (tens of ms on this VM)
        wait_for(lambda: client.status_snapshot()["loop"]["exit"] is not None, 5.0, "the exit status")
        status = client.status_snapshot()
        assert status["running"] is False and status["loop"]["alive"] is False
        assert status["loop"]["exit"]["how"] == "killed by signal SIGKILL"
        assert any(e["kind"] == "loop_died" for e in status["events"])
        before = client.config_snapshot()
        with pytest.raises(LoopUnavailable):
            client.request_config_change({"omega_c_hz": before["omega_c_hz"] + 1.0})
        assert client.config_snapshot() == before  # nothing changed
        ticks_before = client.telemetry.count
        safety = client.reset("test")
        assert client.alive and client.pid != pid and client.restarts == 1
        assert safety["safe_state"] is True and safety["cause"] == "startup"
        _ticks(client, 20)
        assert client.telemetry.count > ticks_before  # the new process continues the same ring
        assert client.state_snapshot()["assist_torque_nm"] == 0.0
        assert client.reset("test")["safe_state"] is False
    finally:
        client.stop()


def test_kill_9_of_the_server_leaves_no_loop_behind() -> None:
    server = ServerProcess()
    try:
        loop_pid = server.loop_pid
        assert alive(loop_pid)
        server.signal(signal.SIGKILL)
        wait_for(lambda: not alive(loop_pid), 5.0, "the orphaned loop process exits")
        segments = list(Path("/dev/shm").glob(f"powersteer-{server.proc.pid}-*"))
        assert segments == []  # the loop unlinked the shared memory the dead server could not
    finally:
        server.stop()


def test_a_hung_server_latches_the_loop_and_a_reset_after_it_recovers_clears_it() -> None:
    server = ServerProcess()
    try:
        loop_pid = server.loop_pid
        server.signal(signal.SIGSTOP)
        time.sleep(1.5)  # the loop hears nothing for longer than supervisor_latch_s (1 s): it latches
        server.signal(signal.SIGCONT)
        assert alive(loop_pid)  # hung supervisor: the loop stays, latched, for the server to recover
        wait_for(lambda: server.http.get("/api/status").status_code == 200, 10.0, "server answers")
        safety = server.http.get("/api/status").json()["safety"]
        assert safety["safe_state"] is True and safety["cause"] == "supervisor", safety
        assert server.http.post("/api/reset").json()["safe_state"] is False
    finally:
        server.stop()


def test_a_short_server_stall_ramps_the_assist_down_without_latching() -> None:
    """Graded supervision: silent longer than supervisor_ramp_s (90 ms) but shorter than
    supervisor_latch_s (1 s), the loop ramps the assist towards zero and resumes by itself."""
    server = ServerProcess()
    try:
        server.signal(signal.SIGSTOP)
        time.sleep(0.4)
        server.signal(signal.SIGCONT)
        wait_for(lambda: server.http.get("/api/status").status_code == 200, 10.0, "server answers")
        wait_for(lambda: any(e["kind"] == "supervisor_gap" for e in server.http.get("/api/status").json()["events"]),
                 5.0, "the gap reported when the server spoke again")
        status = server.http.get("/api/status").json()
        assert status["safety"]["safe_state"] is False, status["safety"]
        kinds = [e["kind"] for e in status["events"]]
        assert kinds.index("supervisor_silent") < kinds.index("supervisor_gap")
        assert status["supervisor_gaps"] >= 1
    finally:
        server.stop()


def test_a_forced_unstable_assist_on_the_simulated_bike_trips_the_oscillation_monitor() -> None:
    """Defence in depth behind the guard: the paper's DOB at 8 Hz, forced, limit-cycles against the sim's
    stuck tyre; the loop itself latches the safe state with cause "oscillation" and ramps the torque to zero."""
    client = _client()
    try:
        _ticks(client, 200)
        paper = {"assist_mode": "dob", "omega_c_hz": 8.0, "target_inertia_kgm2": 0.022394, "target_damping_nms_per_rad": 0.006992}
        with pytest.raises(Unstable):
            client.request_config_change(paper)
        client.request_config_change(paper, force=True)
        wait_for(lambda: client.safety_snapshot()["cause"] == "oscillation", 20.0, "oscillation detected", 0.05)
        detail = client.safety_snapshot()["detail"]
        assert "sustained oscillation" in detail
        wait_for(lambda: client.state_snapshot()["assist_torque_nm"] == 0.0, 2.0, "torque at zero")
        assert any(e["kind"] == "config_forced" for e in client.status_snapshot()["events"])
    finally:
        client.stop()


def _imported_modules(importtime_stderr: str) -> set[str]:
    """Module names from `-X importtime` lines ("import time: self | cumulative | name")."""
    return {line.rsplit("|", 1)[1].strip() for line in importtime_stderr.splitlines()
            if line.startswith("import time:") and line.count("|") == 2}


def _scipy_packages(modules: set[str]) -> set[str]:
    return {m.split(".")[1] for m in modules if m.startswith("scipy.") and not m.split(".")[1].startswith("_")}


def test_the_loop_process_imports_no_analysis_and_no_scipy_beyond_what_numba_loads(
        capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop process (README: "no scipy") imports none of the server's analysis (the guard,
    the envelopes, identification) and no scipy package of its own: numba, which the kernels need,
    imports scipy's root and its BLAS bindings (scipy.linalg) whenever scipy is installed, so that
    much is the floor — measured here from a bare `import numba` in the same environment.
    Read from the real process: it inherits this test's stderr, where PYTHONPROFILEIMPORTTIME makes
    the interpreter write every import."""
    import subprocess
    import sys

    floor = subprocess.run([sys.executable, "-X", "importtime", "-c", "import numba, numba.np.arraymath"],
                           capture_output=True, text=True, check=True).stderr
    numba_scipy = _scipy_packages(_imported_modules(floor))
    capfd.readouterr()
    monkeypatch.setenv("PYTHONPROFILEIMPORTTIME", "1")
    client = _client()  # no e-stop port: the only child is the loop process
    try:
        _ticks(client, 50)
    finally:
        client.stop()
    loop_modules = _imported_modules(capfd.readouterr().err)
    assert "server.loop.engine" in loop_modules, "the loop process's imports were not captured"
    heavy = {"controller.analysis", "controller.robustness", "controller.rolling_robustness",
             "controller.identification", "controller.run_analysis", "server.loop.verdict"}
    assert not heavy & loop_modules
    assert _scipy_packages(loop_modules) <= numba_scipy, sorted(_scipy_packages(loop_modules) - numba_scipy)
