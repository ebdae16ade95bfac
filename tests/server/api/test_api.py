"""The REST API against a real uvicorn server on a loopback port, with a real httpx client and the real SimBike."""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.params import TABLE_I_IDEAL
from tests.server.conftest import LiveServer

CONFIG_KEYS = {
    "omega_c_hz", "spring", "assist_mode", "proportional_gain", "torque_limit_nm",
    "torque_slew_nm_per_s", "sample_hz", "q_variant",
}
STATE_KEYS = {
    "t_s", "theta_h_rad", "theta_m_rad", "rider_torque_nm", "rider_torque_est_nm",
    "assist_torque_nm", "roll_rad", "roll_rate_rad_s", "speed_m_s", "safe_state",
}


def _wait_ticks(live: LiveServer, n: int, timeout_s: float = 10.0) -> None:
    target = live.loop.telemetry.count + n
    deadline = time.monotonic() + timeout_s
    while live.loop.telemetry.count < target:
        assert time.monotonic() < deadline, "loop did not progress"
        time.sleep(0.01)


ASSISTING = {"omega_c_hz": 8.0, "spring": "B", "assist_mode": "dob", "proportional_gain": 1.0,
             "torque_limit_nm": 5.0, "torque_slew_nm_per_s": 200.0,
             "target_inertia_kgm2": 0.2, "target_damping_nms_per_rad": 0.05}
"""An assisting configuration for these mechanics tests: the DOB at 8 Hz with a 0.2 kg·m² felt bar —
stable on the free handlebar and against the simulated bike's stuck tyre, refused by the envelope
guard (the empty seat): applied with force. The shipped default barely assists."""
PAPER_DOB = {**ASSISTING, "target_inertia_kgm2": TABLE_I_IDEAL.inertia_kgm2, "target_damping_nms_per_rad": TABLE_I_IDEAL.viscous_nms_per_rad}
"""The paper's DOB at 8 Hz (its G_R): unstable against the stuck tyre."""


@pytest.fixture(autouse=True)
def _restore(sim_server: LiveServer) -> Any:
    """Each test starts from the assisting configuration, out of the safe state, the bike at rest
    (no test inherits another's motion)."""
    c = sim_server.client
    assert c.post("/api/sim/rest").status_code == 200
    assert c.patch("/api/config", json={**ASSISTING, "force": True}).status_code == 200
    r = c.post("/api/reset")
    assert r.status_code == 200 and r.json()["safe_state"] is False, r.text
    yield


def test_health_docs_and_openapi(sim_server: LiveServer) -> None:
    c = sim_server.client
    assert c.get("/healthz").json() == {"ok": True, "running": True, "safe_state": False}
    assert c.get("/docs").status_code == 200
    spec = c.get("/openapi.json").json()
    for path in ("/api/config", "/api/sim", "/api/state", "/api/status", "/api/estop", "/api/reset",
                 "/api/heartbeat", "/api/analysis/frequency-response", "/api/analysis/stability", "/healthz"):
        assert path in spec["paths"], path
    patch = spec["paths"]["/api/config"]["patch"]
    assert "409" in patch["responses"] and "422" in patch["responses"]
    assert "ConfigOut" in spec["components"]["schemas"]


def test_config_round_trip(sim_server: LiveServer) -> None:
    c = sim_server.client
    cfg = c.get("/api/config").json()
    assert set(cfg) >= CONFIG_KEYS
    assert cfg["omega_c_hz"] == 8.0 and cfg["spring"] == "B" and cfg["assist_mode"] == "dob"  # as the fixture set it
    assert cfg["stable"] is False and cfg["forced_unstable"] is True  # refused by the envelope guard, forced
    # K_p = 0.5: with spring A and K_p·T̂_H (below) the sim runs this loop without a limit cycle; at
    # K_p = 2 it oscillates within ≈ 1 s, and the motion it leaves outlasts the next test's reset
    # (the oscillation monitor latched ASSISTING afterwards: a CI failure when this test ran slowly).
    r = c.patch("/api/config", json={"omega_c_hz": 10.0, "proportional_gain": 0.5, "torque_limit_nm": 4.0, "force": True})
    assert r.status_code == 200, r.text
    new = r.json()
    assert new["omega_c_hz"] == 10.0 and new["proportional_gain"] == 0.5 and new["torque_limit_nm"] == 4.0
    assert c.get("/api/config").json() == new
    assert sim_server.loop.config_snapshot() == new
    r = c.patch("/api/config", json={"spring": "A", "assist_mode": "proportional_estimated", "force": True})
    assert r.status_code == 200, r.text
    assert r.json()["spring"] == "A" and r.json()["assist_mode"] == "proportional_estimated"
    # the loop process really runs the new config (its own report, from shared memory)
    _wait_ticks(sim_server, 60)
    running = c.get("/api/status").json()["loop_config"]
    assert running["omega_c_hz"] == 10.0 and running["torque_limit_nm"] == 4.0
    assert running["assist_mode"] == "proportional_estimated" and running["spring_stiffness_nm_per_rad"] == pytest.approx(16.0711)


def _change_window(live: LiveServer, changes: dict[str, Any]) -> tuple[Any, int, int]:
    """Telemetry from 500 ticks before a PATCH to 300 after; (window, offset of the PATCH, ticks it took)."""
    runner = live.loop
    _wait_ticks(live, 1500)
    before = runner.telemetry.count
    r = live.client.patch("/api/config", json={**changes, "force": True})  # the paper's DOB: the envelope guard refuses it
    assert r.status_code == 200, r.text
    after = runner.telemetry.count
    _wait_ticks(live, 300)
    window = runner.telemetry.since(before - 500)
    assert window is not None
    return window, 500, after - before


def _safety_report(live: LiveServer) -> dict[str, Any]:
    """What a test failing on an unexpected safe state prints: the latch and the loop's last events."""
    status = live.client.get("/api/status").json()
    safety_events = [e for e in status["events"] if e["kind"].startswith("safe_state")]
    return {"safety": status["safety"], "safety_events": safety_events[-4:], "events": status["events"][-4:]}


def test_change_of_omega_c_keeps_assist_torque_continuous(sim_server: LiveServer) -> None:
    window, at, took = _change_window(sim_server, {"omega_c_hz": 6.0})
    applied = window.data["assist_torque_nm"]
    assert not np.any(window.data["safe_state"]), _safety_report(sim_server)
    # the applied torque never steps by more than the slew limit (200 N·m/s × 1 ms), across the change too
    assert np.abs(np.diff(applied)).max() <= 200.0 * 1e-3 + 1e-9


@pytest.mark.parametrize("changes", [{"omega_c_hz": 8.5}, {"spring": "A"}])
def test_change_is_bumpless_in_the_command(sim_server: LiveServer, changes: dict[str, Any]) -> None:
    """The law's own output (before the limiter) shows no step at a retune (the controller
    moves only its filters' quasi-static part; see controller.sections)."""
    window, at, took = _change_window(sim_server, changes)
    d_cmd = np.abs(np.diff(window.data["assist_cmd_nm"]))
    typical = np.percentile(d_cmd[: at - 100], 99)
    around = d_cmd[at - 5 : at + took + 20]  # at the switch (a model no longer matching the bike may drift later)
    assert around.max() <= max(2 * typical, 0.05), (around.max(), typical)


def test_mode_switch_steps_only_to_what_the_new_law_demands(sim_server: LiveServer) -> None:
    """DOB → K_p·T̂_H: the command may step (the laws differ), but to exactly K_p·T̂_H from the
    first tick on, with T̂_H itself continuous; the applied torque stays within the slew limit."""
    window, at, took = _change_window(sim_server, {"assist_mode": "proportional_estimated"})
    cmd, est = window.data["assist_cmd_nm"], window.data["rider_torque_est_nm"]
    switched = np.nonzero(np.abs(cmd - est) < 1e-12)[0]  # K_p = 1: command equals the estimate
    assert switched.size > 0
    first = int(switched[0])
    assert at - 5 <= first <= at + took + 5
    np.testing.assert_allclose(cmd[first:], est[first:], atol=1e-12)
    d_est = np.abs(np.diff(est))
    assert d_est[first - 2 : first + 2].max() <= max(3 * np.percentile(d_est[: at - 100], 99), 0.05)
    assert np.abs(np.diff(window.data["assist_torque_nm"])).max() <= 200.0 * 1e-3 + 1e-9


def test_mode_and_gain_changes_are_bumpless(sim_server: LiveServer) -> None:
    window, at, took = _change_window(sim_server, {"proportional_gain": 1.1})
    d_cmd = np.abs(np.diff(window.data["assist_cmd_nm"]))
    typical = np.percentile(d_cmd[: at - 100], 99)
    assert d_cmd[at - 5 : at + took + 5].max() <= max(5 * typical, 0.05)


def test_stability_guard_409_and_force(sim_server: LiveServer) -> None:
    c = sim_server.client
    before = c.get("/api/config").json()
    r = c.patch("/api/config", json={"omega_c_hz": 25.0})
    assert r.status_code == 409
    detail = r.json()["detail"]
    pole = detail["least_stable_pole"]
    assert pole["abs"] > 1.0 and pole["plane"] == "z"
    assert pole["freq_hz"] > 0 and pole["damping"] < 0
    assert "unstable" in detail["message"] and "force" in detail["message"]
    assert c.get("/api/config").json() == before
    # stable at 8 Hz in dob; 25 Hz is fine with assist off (the guard checks the resulting loop)
    r = c.patch("/api/config", json={"omega_c_hz": 25.0, "assist_mode": "off"})
    assert r.status_code == 200 and r.json()["stable"] is True
    r = c.patch("/api/config", json={"assist_mode": "dob"})
    assert r.status_code == 409
    # force: applied and recorded
    r = c.patch("/api/config", json={"assist_mode": "dob", "force": True})
    assert r.status_code == 200
    assert r.json()["forced_unstable"] is True and r.json()["stable"] is False
    events = c.get("/api/status").json()["events"]
    assert any(e["kind"] == "config_forced" for e in events)
    # stable on the free handlebar, unstable in the bike's envelope: refused too, naming the point
    r = c.patch("/api/config", json={**PAPER_DOB, "omega_c_hz": 8.0})
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert "envelope" in detail["message"] and detail["envelope_point"]["mass_kg"] < 10.0
    assert detail["robust"]["stable_everywhere"] is False and detail["robust"]["free_handlebar"]["stable"] is True
    # the limiter keeps the unstable loop's torque bounded
    _wait_ticks(sim_server, 300)
    w = sim_server.loop.telemetry.last(300)
    assert w is not None and np.nanmax(np.abs(w.data["assist_torque_nm"])) <= 5.0


@pytest.mark.parametrize(
    "body",
    [
        {"omega_c_hz": "8"},
        {"omega_c_hz": None},
        {"omega_c_hz": 0.1},
        {"omega_c_hz": 250.0},
        {"omega_c_hz": -8},
        {"spring": "C"},
        {"spring": 1},
        {"assist_mode": "turbo"},
        {"unknown_field": 1},
        {"proportional_gain": 1e9},
        {"torque_limit_nm": 0.0},
        {"torque_limit_nm": 1e9},
        {"torque_slew_nm_per_s": -1.0},
        {"sample_hz": 2000.0},
        {"force": "yes"},
        [1, 2],
    ],
)
def test_config_422_leaves_state_unchanged(sim_server: LiveServer, body: Any) -> None:
    c = sim_server.client
    before = c.get("/api/config").json()
    r = c.patch("/api/config", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["detail"]
    assert c.get("/api/config").json() == before


@pytest.mark.parametrize("raw", ['{"omega_c_hz": NaN}', '{"omega_c_hz": Infinity}', '{"torque_limit_nm": -Infinity}', "{not json"])
def test_config_422_nonfinite_json(sim_server: LiveServer, raw: str) -> None:
    c = sim_server.client
    before = c.get("/api/config").json()
    r = c.patch("/api/config", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert c.get("/api/config").json() == before


def test_sim_get_patch_and_422(sim_server: LiveServer) -> None:
    c = sim_server.client
    sim = c.get("/api/sim").json()
    assert sim["mass_kg"] == 10.0 and "rider_profile" in sim
    r = c.patch("/api/sim", json={"mass_kg": 12.5})
    assert r.status_code == 200, r.text
    assert r.json()["mass_kg"] == 12.5
    assert c.get("/api/sim").json()["mass_kg"] == 12.5
    for bad in ({"mass_kg": 99.0}, {"mass_kg": "x"}, {"rider_profile": "moonwalk"}, {"no_such_knob": 1}):
        r = c.patch("/api/sim", json=bad)
        assert r.status_code == 422, (bad, r.text)
        assert c.get("/api/sim").json()["mass_kg"] == 12.5
    assert c.patch("/api/sim", json={"mass_kg": 10.0}).status_code == 200


def test_state_body(sim_server: LiveServer) -> None:
    state = sim_server.client.get("/api/state").json()
    assert set(state) >= STATE_KEYS
    assert state["safe_state"] is False
    assert isinstance(state["t_s"], float) and state["t_s"] > 0
    assert state["speed_m_s"] == 0.0  # the standstill rig's wheel speed


def test_the_torque_sensor_knob_through_patch_sim(sim_server: LiveServer) -> None:
    """PATCH /api/sim {"torque_sensor": false}: no torque reading in the state, the loop keeps
    running (NO_TORQUE_SENSOR is no fault); a wrong type is a 422 that changes nothing."""
    c = sim_server.client
    spec = c.get("/openapi.json").json()["components"]["schemas"]["SimPatch"]["properties"]
    assert spec["torque_sensor"]["type"] == "boolean" and "torque sensor" in spec["torque_sensor"]["description"]
    assert c.get("/api/sim").json()["torque_sensor"] is True
    try:
        for bad in ({"torque_sensor": "false"}, {"torque_sensor": 0}, {"torque_sensor": None}):
            r = c.patch("/api/sim", json=bad)
            assert r.status_code == 422, (bad, r.text)
            assert c.get("/api/sim").json()["torque_sensor"] is True
        r = c.patch("/api/sim", json={"torque_sensor": False})
        assert r.status_code == 200 and r.json()["torque_sensor"] is False, r.text
        _wait_ticks(sim_server, 50)
        state = c.get("/api/state").json()
        assert state["rider_torque_nm"] is None and state["safe_state"] is False
        assert isinstance(state["rider_torque_est_nm"], float)  # the estimator runs on without the sensor
    finally:
        assert c.patch("/api/sim", json={"torque_sensor": True}).status_code == 200
    _wait_ticks(sim_server, 50)
    assert isinstance(c.get("/api/state").json()["rider_torque_nm"], float)


def test_estop_cuts_to_zero_then_reset(sim_server: LiveServer) -> None:
    c = sim_server.client
    runner = sim_server.loop
    _wait_ticks(sim_server, 200)
    start = runner.telemetry.count
    t0 = time.monotonic()
    r = c.post("/api/estop", json={"cause": "test estop"})
    t1 = time.monotonic()
    assert r.status_code == 200
    assert r.json()["safe_state"] is True and r.json()["cause"] == "estop"
    # when, on this machine's monotonic clock: sent by the server, then taken by a loop tick, both
    # within the request (server, loop and this test share CLOCK_MONOTONIC)
    assert t0 <= r.json()["sent_mono_s"] <= r.json()["applied_mono_s"] <= t1
    _wait_ticks(sim_server, 120)
    w = runner.telemetry.since(start - 10)
    assert w is not None
    safe = w.data["safe_state"]
    first = int(np.argmax(safe > 0.5))
    torque = np.abs(w.data["assist_torque_nm"])
    assert first > 0 and torque[:first].max() > 0.0  # it was assisting
    assert np.all(torque[first:] == 0.0)  # an operator's e-stop: zero from the first safe tick (no ramp)
    state = c.get("/api/state").json()
    assert state["safe_state"] is True and state["assist_torque_nm"] == 0.0
    status = c.get("/api/status").json()
    assert status["safety"]["cause"] == "estop"
    entered = [e for e in status["events"] if e["kind"] == "safe_state_entered"]
    assert entered[-1]["detail"] == "test estop"
    audit = [e for e in status["events"] if e["kind"] == "write"]
    assert audit[-1]["cause"] == "POST /api/estop" and '"test estop"' in audit[-1]["detail"]  # who changed what
    # stays latched
    time.sleep(0.1)
    assert c.get("/api/state").json()["safe_state"] is True
    r = c.post("/api/reset")
    assert r.status_code == 200 and r.json()["safe_state"] is False
    _wait_ticks(sim_server, 5)
    assert c.get("/api/state").json()["safe_state"] is False


def test_status_body(sim_server: LiveServer) -> None:
    s = sim_server.client.get("/api/status").json()
    assert s["backend"] == "sim" and s["running"] is True
    t = s["timing"]
    for scope in ("since_start", "recent"):
        for q in ("period_s", "lateness_s", "compute_s"):
            assert set(t[scope][q]) == {"mean", "p50", "p99", "p999", "max"}
            d = t[scope][q]
            assert d["p50"] <= d["p99"] <= d["p999"] <= d["max"] * 1.01  # histogram bins: ~1 % resolution
    assert t["nominal_period_s"] == 1e-3
    assert 0 <= t["late_ticks"] <= t["ticks"] and t["first_tick_s"] <= t["last_tick_s"]
    # the loop process froze its start-up heap out of the collector (settings.loop_gc "freeze", the default)
    assert s["gc"]["frozen_objects"] > 10_000 and s["gc"]["enabled"] is True
    assert "overruns" in s and "fault_counts" in s and "backend_counters" in s
    assert s["heartbeat"]["required"] is False
    loop = s["loop"]
    assert loop["alive"] is True and loop["restarts"] == 0 and loop["pid"] != os.getpid()
    assert set(loop) >= {"pid", "alive", "restarts", "rt_priority", "cpu"}
    assert s["sensor_gaps"]["latched"] == 0


def _analyse_only(c: Any) -> None:
    """E-stop first: a test that only analyses the paper's DOB must not run it on the sim bike.
    Against the stuck tyre it oscillates, and the motion outlasts the next test's reset (the
    oscillation monitor latched the next test's configuration when a slow CI run gave it seconds)."""
    assert c.post("/api/estop", json={"cause": "analysis only"}).status_code == 200


def test_analysis_endpoints(sim_server: LiveServer) -> None:
    c = sim_server.client
    _analyse_only(c)
    assert c.patch("/api/config", json={**PAPER_DOB, "force": True}).status_code == 200
    fr = c.get("/api/analysis/frequency-response", params={"n": 50, "f_min_hz": 0.05, "f_max_hz": 50}).json()
    assert len(fr["f_hz"]) == 50
    for key in ("ideal", "with_mass", "closed_loop"):
        assert len(fr[key]["mag_db"]) == 50 and len(fr[key]["phase_deg"]) == 50
    assert fr["omega_c_hz"] == 8.0
    st = c.get("/api/analysis/stability").json()
    assert st["discrete"]["stable"] is True and st["discrete"]["sample_hz"] == 1000.0
    assert st["discrete"]["max_abs"] >= 0.99 and all(len(p) == 2 for p in st["discrete"]["poles"])
    assert st["continuous"]["stable"] is True
    # The free handlebar is stable at 8 Hz, but against the stuck-tyre contact it is not, and
    # with the contact removed (K = 0) the contact report is the free loop again.
    assert st["against_contact"]["stable"] is False and st["contact_stiffness_nm_per_rad"] == 60.0
    free = c.get("/api/analysis/stability", params={"contact_stiffness_nm_per_rad": 0,
                                                    "contact_damping_nms_per_rad": 0}).json()
    assert free["against_contact"]["max_abs"] == pytest.approx(free["discrete"]["max_abs"], abs=1e-12)
    off = c.get("/api/analysis/stability", params={"assist_mode": "off"}).json()
    assert off["against_contact"]["stable"] is True  # a passive contact cannot destabilise no assist
    st = c.get("/api/analysis/stability", params={"omega_c_hz": 25, "spring": "B"}).json()
    assert st["discrete"]["stable"] is False
    assert st["discrete"]["least_stable"]["abs"] > 1.0
    for params in ({"omega_c_hz": "nan"}, {"omega_c_hz": 0.1}, {"spring": "Z"}, {"n": 1}, {"n": 100000},
                   {"f_min_hz": 10, "f_max_hz": 1}, {"f_min_hz": -1}, {"contact_stiffness_nm_per_rad": -1}):
        path = "/api/analysis/frequency-response" if set(params) & {"n", "f_min_hz"} else "/api/analysis/stability"
        assert c.get(path, params=params).status_code == 422, params


def test_requests_are_served_while_the_loop_ticks_on(sim_server: LiveServer) -> None:
    """Requests in parallel with config changes: the loop process keeps ticking and never needs the
    safe state. (Its timing under load is measured in benchmarks/loop_under_load.py, not asserted.)"""
    c = sim_server.client
    stop = threading.Event()
    counts = {"n": 0}

    def hammer() -> None:
        import httpx

        with httpx.Client(base_url=sim_server.url, timeout=10) as client:
            while not stop.is_set():
                assert client.get("/api/status").status_code == 200
                assert client.get("/api/state").status_code == 200
                counts["n"] += 2

    ticks_before = sim_server.loop.telemetry.count
    entries_before = c.get("/api/status").json()["safety"]["entries"]
    threads = [threading.Thread(target=hammer) for _ in range(2)]
    for th in threads:
        th.start()
    for k in range(20):
        # changes through the whole path (validation, guard, the loop's ack) that leave the dynamics
        # alone: ω_c 8…10 Hz here once drove the forced configuration into a limit cycle (14 Hz),
        # which the oscillation monitor latched, as it should — not what this test is about
        assert c.patch("/api/config", json={"torque_limit_nm": 4.0 + 0.5 * (k % 3), "force": True}).status_code == 200
    stop.set()
    for th in threads:
        th.join()
    assert counts["n"] > 20
    _wait_ticks(sim_server, 10)
    assert sim_server.loop.telemetry.count > ticks_before
    report = _safety_report(sim_server)
    assert report["safety"]["safe_state"] is False, report
    assert report["safety"]["entries"] == entries_before, report


def test_target_handlebar_is_the_assist_level(sim_server: LiveServer) -> None:
    """A heavier felt handlebar (a milder assist) shows in the config and is what the analysis uses:
    the frequency response's "target" curve moves by its inertia ratio, and at J_T = 0.2 kg·m² the
    DOB is stable against the stuck tyre where the paper's J_R is not."""
    c = sim_server.client
    params = {"n": 20, "f_min_hz": 0.5, "f_max_hz": 5}
    _analyse_only(c)
    assert c.patch("/api/config", json={**PAPER_DOB, "force": True}).status_code == 200
    assert c.get("/api/config").json()["target_inertia_kgm2"] == TABLE_I_IDEAL.inertia_kgm2
    assert c.get("/api/analysis/stability").json()["against_contact"]["stable"] is False
    fr_light = c.get("/api/analysis/frequency-response", params=params).json()
    r = c.patch("/api/config", json={"target_inertia_kgm2": 0.2, "target_damping_nms_per_rad": 0.05, "force": True})
    assert r.status_code == 200, r.text
    assert r.json()["target_inertia_kgm2"] == 0.2 and r.json()["target_damping_nms_per_rad"] == 0.05
    assert c.get("/api/analysis/stability").json()["against_contact"]["stable"] is True
    fr = c.get("/api/analysis/frequency-response", params=params).json()
    # the felt bar is inertia-dominated at 5 Hz: 20·log10(0.2/0.0224) ≈ 19 dB less angle per N·m
    gap = fr_light["target"]["mag_db"][-1] - fr["target"]["mag_db"][-1]
    assert gap == pytest.approx(20 * math.log10(0.2 / TABLE_I_IDEAL.inertia_kgm2), abs=0.5)
    assert fr["ideal"] == fr_light["ideal"]  # the paper's G_R does not move
    for bad in ({"target_inertia_kgm2": 0.0}, {"target_inertia_kgm2": 12.0}, {"target_damping_nms_per_rad": -1},
                {"target_inertia_kgm2": "heavy"}, {"friction_compensation_nm": 2.0}, {"q_lead": 9.0}):
        assert c.patch("/api/config", json={**bad, "force": True}).status_code == 422, bad
    assert c.get("/api/config").json()["target_inertia_kgm2"] == 0.2


def test_timing_reset_starts_statistics_afresh(sim_server: LiveServer) -> None:
    c = sim_server.client
    _wait_ticks(sim_server, 200)
    before = c.get("/api/status").json()
    config_before = c.get("/api/config").json()
    r = c.post("/api/status/timing/reset")
    assert r.status_code == 200
    after = r.json()
    # afresh: fewer ticks than before, counted from a first tick after the reset request
    assert after["timing"]["ticks"] < before["timing"]["ticks"]
    assert after["timing"]["first_tick_s"] > before["timing"]["last_tick_s"]
    assert after["timing"]["overruns"] <= before["timing"]["overruns"]
    # nothing else changed: the loop keeps ticking with the same configuration and safety state
    assert c.get("/api/config").json() == config_before
    assert after["safety"]["safe_state"] == before["safety"]["safe_state"]
    _wait_ticks(sim_server, 50)
    assert c.get("/api/status").json()["timing"]["ticks"] > after["timing"]["ticks"]


def test_blas_pools_are_capped_while_serving(sim_server: LiveServer) -> None:
    from threadpoolctl import threadpool_info

    blas = [pool for pool in threadpool_info() if pool["user_api"] == "blas"]
    assert blas, "numpy's BLAS should be visible to threadpoolctl"
    # settings.blas_threads defaults to 1: small matrices, no spinning worker threads on the loop's cores
    assert all(pool["num_threads"] == 1 for pool in blas)


def test_a_recorded_profile_path_to_any_file_is_refused_without_its_contents(sim_server: LiveServer, tmp_path: Path) -> None:
    """A client names the recorded profile's file; one that is not a profile (a key, a password hash:
    any file the server can read) is a 422 that echoes none of it, and nothing changes."""
    c = sim_server.client
    secret = tmp_path / "not-a-profile"
    secret.write_text("root:$6$saltsalt$hashhashhash:19000:0:99999:7:::\nsecond line\n")
    before = c.get("/api/sim").json()
    r = c.patch("/api/sim", json={"rider_profile": "recorded", "rider_params": {"path": str(secret)}})
    assert r.status_code == 422, r.text
    assert "hashhash" not in r.text and "root:" not in r.text and "second line" not in r.text
    assert c.get("/api/sim").json() == before
    custom = {"custom": {"mass_kg": 1.0, "assist_mode": "off", "rider_profile": "recorded", "rider_params": {"path": str(secret)}}}
    r = c.post("/api/experiments", json=custom)  # a condition names one too
    assert r.status_code == 422, r.text
    assert "hashhash" not in r.text and "root:" not in r.text and "second line" not in r.text
