"""The stability guard service: cached verdicts, a bounded queue, a worker process that can die.

Real worker processes (spawned), killed for real; the REST test runs a real uvicorn server.
"""

from __future__ import annotations

import os
import signal
import threading
from dataclasses import replace
from typing import Any

import pytest

from controller.assist import AssistConfig, AssistMode
from server.errors import Busy, Unstable
from server.loop import stability_guard as sg
from server.loop.verdict import judge
from server.worker_exit import WORKER_NICE
from tests.server.conftest import start_server, test_settings
from server.process_sessions import alive
from tests.server.processes import wait_for

STABLE = AssistConfig()
UNSTABLE = AssistConfig(omega_c_hz=8.0).with_paper_target()  # the paper's DOB: unstable on the empty seat


def test_in_process_verdicts_are_cached_and_equal_the_guard() -> None:
    service = sg.StabilityGuard(workers=0)
    first = service.verdict(STABLE)
    again = service.verdict(STABLE)
    assert again is first and service.computed == 1 and service.hits == 1
    direct = judge(STABLE)
    assert first.stable == direct.stable and first.robust.worst.margin == direct.robust.worst.margin
    assert service.verdict(UNSTABLE).stable is False and service.computed == 2
    with pytest.raises(Unstable) as refused:
        service.check(UNSTABLE, force=False, what="the test change")
    assert "the test change" in refused.value.detail["message"]
    assert service.check(UNSTABLE, force=True).stable is False  # forced: the verdict, no refusal


def test_cache_is_bounded_least_recently_used_first() -> None:
    service = sg.StabilityGuard(workers=0, cache_size=2)
    a, b, c = (replace(STABLE, omega_c_hz=f) for f in (2.0, 2.5, 3.5))
    service.verdict(a)
    service.verdict(b)
    service.verdict(a)  # a is now the most recent
    service.verdict(c)  # drops b
    computed = service.computed
    service.verdict(a)
    assert service.computed == computed  # still cached
    service.verdict(b)
    assert service.computed == computed + 1  # was dropped


def test_too_many_pending_analyses_are_refused_busy(monkeypatch: pytest.MonkeyPatch) -> None:
    release = threading.Event()
    entered = threading.Event()
    real_judge = sg.judge

    def slow_judge(cfg: AssistConfig, envelope: Any) -> Any:
        entered.set()
        release.wait(10.0)
        return real_judge(cfg, envelope)

    monkeypatch.setattr(sg, "judge", slow_judge)
    service = sg.StabilityGuard(workers=0, max_pending=1)
    results: list[Any] = []
    worker = threading.Thread(target=lambda: results.append(service.verdict(STABLE)))
    worker.start()
    assert entered.wait(10.0)
    with pytest.raises(Busy):
        service.verdict(replace(STABLE, omega_c_hz=2.0))  # another configuration while one is judged
    release.set()
    worker.join(10.0)
    assert results and results[0].stable
    assert service.verdict(replace(STABLE, omega_c_hz=2.0)).stable  # the slot is free again


def test_worker_process_judges_and_a_killed_worker_is_replaced() -> None:
    events: list[tuple[str, str, str]] = []
    service = sg.StabilityGuard(workers=1, on_event=lambda *e: events.append(e))
    try:
        verdict = service.verdict(STABLE)
        assert verdict.stable and service.computed == 1
        pid = service.worker_pid()
        assert pid is not None and pid != os.getpid() and alive(pid)
        # below the server's priority: its verdicts must not take the core from the request path
        assert os.getpriority(os.PRIO_PROCESS, pid) == min(19, os.getpriority(os.PRIO_PROCESS, 0) + WORKER_NICE)
        os.kill(pid, signal.SIGKILL)
        # the death of the idle worker is an event with its cause, once, found without a request
        wait_for(lambda: events, 30.0, "the death event")
        assert [(kind, cause) for kind, cause, _ in events] == [("guard_worker_died", "guard_worker")]
        assert f"({pid} killed by signal SIGKILL)" in events[0][2] and service.replaced == 1
        assert service.verdict(replace(STABLE, omega_c_hz=2.0)).stable  # the next analysis: a new worker, not Busy
        new_pid = service.worker_pid()
        assert new_pid is not None and new_pid != pid
        assert service.verdict(STABLE) is verdict  # the cache survived the worker
        assert len(events) == 1
    finally:
        service.close()
    wait_for(lambda: not alive(new_pid), 5.0, "the worker ended by close()")


def test_patch_while_the_guard_worker_dies_is_503_and_changes_nothing() -> None:
    live, stop = start_server(test_settings(guard_workers=1))
    try:
        c = live.client
        before = c.get("/api/config").json()
        service = live.app.state.loop.stability
        service.timeout_s = 120.0  # a hang detector: a new worker's start-up may be slow on a busy machine
        pid = service.worker_pid()
        os.kill(pid, signal.SIGSTOP)  # the worker takes the job and never answers …
        answer: list[Any] = []
        sender = threading.Thread(target=lambda: answer.append(c.patch("/api/config", json={"omega_c_hz": 2.2})))
        sender.start()
        wait_for(lambda: service._inflight, 20.0, "the PATCH's analysis submitted")
        os.kill(pid, signal.SIGKILL)  # … then dies
        sender.join(20.0)
        assert answer, "the PATCH did not return"
        r = answer[0]
        assert r.status_code == 503, r.text
        assert r.headers.get("retry-after") == "1"
        assert "nothing was changed" in r.json()["detail"]
        assert c.get("/api/config").json() == before
        again = c.patch("/api/config", json={"omega_c_hz": 2.2}, timeout=150.0)  # judged by the new worker
        assert again.status_code == 200, again.text
        assert again.json()["omega_c_hz"] == 2.2
        died = [e for e in c.get("/api/status").json()["events"] if e["kind"] == "guard_worker_died"]
        assert len(died) == 1 and f"{pid} killed by signal SIGKILL" in died[0]["detail"], died
    finally:
        stop()


def test_forced_unstable_law_is_still_judged_not_cached_as_stable() -> None:
    """A forced change is recorded unstable in GET /api/config even when its verdict came from the cache."""
    live, stop = start_server(test_settings(guard_workers=1, assist_mode="dob"))
    try:
        c = live.client
        paper = {"omega_c_hz": 8.0, "target_inertia_kgm2": UNSTABLE.target_inertia_kgm2,
                 "target_damping_nms_per_rad": UNSTABLE.target_damping_nms_per_rad}
        assert c.patch("/api/config", json=paper).status_code == 409
        computed = live.app.state.loop.stability.computed
        forced = c.patch("/api/config", json={**paper, "force": True})
        assert forced.status_code == 200
        assert forced.json()["stable"] is False and forced.json()["forced_unstable"] is True
        assert live.app.state.loop.stability.computed == computed  # the second look came from the cache
        assert AssistMode(forced.json()["assist_mode"]) is AssistMode.DOB
    finally:
        stop()
