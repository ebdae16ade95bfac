"""Smoke runs of the controller-step, loop-under-load, recording and experiment-overhead benchmarks.

Structure and invariants only (orderings, counts that must add up, causality); no timing bar is judged.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from controller.assist import AssistMode
from tests.benchmarks.smoke import finite, finite_positive, run_smoke


def test_controller_tick_smoke(tmp_path: Path) -> None:
    result = run_smoke("controller_tick", tmp_path)
    figures = result["figures"]
    assert set(figures["step_us"]) == {mode.value for mode in AssistMode}
    for mode, step in figures["step_us"].items():
        assert 0 < step["p50"] <= step["p99"] <= step["p999"] <= step["max"], mode
        # the whole tick contains the step, so its median cannot be smaller
        assert figures["tick_us"][mode]["p50"] >= 0.5 * step["p50"], mode
    assert finite_positive(figures["stability_guard_ms"]) and finite_positive(figures["prepare_ms"])
    names = [b["name"] for b in result["bars"]]
    assert any(n.startswith("control step p99, worst mode") for n in names)
    assert all(b["limit"] == 50.0 and b["op"] == "<=" for b in result["bars"])


def _ordered(d: dict[str, Any], keys: tuple[str, ...] = ("p50", "p99", "p999", "max")) -> bool:
    values = [d[k] for k in keys]
    return all(finite(v) for v in values) and all(a <= b * 1.01 + 1e-9 for a, b in zip(values, values[1:]))


def _check_probe(probe: dict[str, Any], ticks: int) -> None:
    assert probe["ticks"] == ticks, probe
    assert _ordered(probe), probe
    assert 0 <= probe["late_ticks"] <= probe["over_100us"] <= probe["ticks"], probe  # a late tick is > 1 ms late
    assert 0 <= probe["overrun_ticks"] <= probe["missed_cycles"], probe  # each overrun skips at least one cycle


def _check_window(run: dict[str, Any]) -> None:
    assert run["ticks"] > 500, run["ticks"]  # ~2 s at 1 kHz, afresh from the timing reset
    assert _ordered(run["lateness_us"]) and _ordered(run["compute_us"])
    assert 0 <= run["overrun_ticks"] <= run["missed_cycles"]
    assert 0 <= run["late_ticks"] <= run["ticks"]
    # the deadline grid is absolute: ticks + missed cycles account for the elapsed time
    assert abs(run["grid_drift_fraction"]) < 0.01
    # the sim advances one period per tick, never more than the wall clock allows
    assert 0.5 < run["sim_over_wall"] <= 1.01
    # the load was offered and answered; a server too slow for it times requests out (a figure), but none is refused
    assert sum(run["requests"].values()) >= 80
    # a PATCH may be refused 503 (busy: every PATCH's ω_c is new, so each is a fresh stability
    # analysis in the guard's worker, and more than it can judge queue up); nothing else may fail
    assert not [kind for kind in run["request_errors"] if kind.split()[-1].isdigit() and kind != "patch 503"], run["request_errors"]
    assert len(run["view_bytes_per_s"]) == 2 and all(b > 0 for b in run["view_bytes_per_s"])
    loop = run["loop"]
    assert isinstance(loop["pid"], int) and isinstance(loop["memory_locked"], bool)
    assert len(run["gc"]["generations"]) == 3
    assert all(isinstance(n, int) and n > 0 for n in run["safe_state_entries"].values())


def test_loop_under_load_smoke(tmp_path: Path) -> None:
    result = run_smoke("loop_under_load", tmp_path, 600.0)
    figures = result["figures"]

    probes = figures["probes"]
    assert set(probes) == {"normal_before", "fifo_before", "normal_after", "fifo_after"}
    for name, probe in probes.items():
        _check_probe(probe, 1000)  # 1 s at 1 kHz
        if name.startswith("fifo"):
            assert probe["fifo_asked"] == 50 and (probe["fifo_granted"] == 50) != bool(probe["refused"]), probe
        else:
            assert probe["fifo_asked"] is None and probe["fifo_granted"] is None
    pooled = figures["probe_pooled"]["normal"]
    _check_probe(pooled, 2000)
    for key in ("late_ticks", "overrun_ticks", "missed_cycles", "over_100us"):  # pooling adds the two runs up
        assert pooled[key] == probes["normal_before"][key] + probes["normal_after"][key], key
    assert math.isclose(pooled["max"], max(probes["normal_before"]["max"], probes["normal_after"]["max"]))

    default = figures["variants"]["default"]
    _check_window(default)
    assert default["loop"]["gc_mode"] == "freeze" and default["args"] == []
    if default["loop"]["rt_priority"] is None:  # SCHED_FIFO asked for by default: refused, and said so
        assert default["loop"]["scheduling_refused"]
    high = figures["rate_high"]
    _check_window(high)
    assert sum(high["requests"].values()) > sum(default["requests"].values())  # 150 requests/s against 50

    for key in ("estop", "estop_rest"):  # to the e-stop port, and through the REST server
        estop = figures[key]
        assert estop["count"] == 3 and not estop["failures"] and estop["all_under_load"], key
        per = estop["per_estop"]
        for sent, applied, answer, ticks in zip(per["sent_ms"], per["applied_ms"], per["answer_ms"], per["ticks"]):
            assert 0 < sent <= applied < answer, (key, sent, applied, answer)  # handed on, written, then answered
            assert isinstance(ticks, int) and ticks >= 0
        assert sum(estop["safe_cause_in_answer"].values()) == estop["count"]
        assert 0 <= estop["rows_not_the_applying_tick"] <= estop["count"]
    channel = figures["estop_channel"]  # the same through LoopClient directly, without HTTP
    assert channel["count"] == 3 and channel["request_to_applied_ms"]["n"] == 3
    assert channel["request_to_applied_ms"]["min"] > 0 and channel["ticks_request_to_applied"]["min"] >= 0
    assert channel["request_to_applied_ms"]["max"] <= channel["request_to_answer_ms"]["max"]

    for stopped in figures["server_stopped"]:
        # a hung server: the loop ramped its assist to 0 N·m, and latched in the end
        assert 0 < stopped["ramp_start_seen_s"] <= stopped["assist_zero_seen_s"], stopped
        assert stopped["safe_cause"] == "supervisor" and stopped["safe_entry_s"] > 0, stopped
    for killed in figures["loop_killed"]:
        assert killed["healthz_503_s"] > 0 and killed["new_pid"] and killed["restart_latched"], killed
    assert [k["restarts"] for k in figures["loop_killed"]] == list(range(1, len(figures["loop_killed"]) + 1))
    for killed in figures["server_killed"]:
        # the loop noticed, then ramped down and exited on its own, and removed the segment its server could not
        assert killed["safe_cause"] == "supervisor", killed
        assert 0 < killed["safe_entry_s"] <= killed["loop_exit_s"], killed
        assert killed["loop_exit_code"] in (0, None) and killed["segment_unlinked"], killed

    rule = figures["rule"]
    assert rule["quiet_day"] == (rule["probe_p99_us"] <= 200.0) and rule["probe_p99_us"] == pooled["p99"]
    bars = {b["name"]: b for b in result["bars"]}
    quiet_bars = {"lateness p99 (default, under load)", "overruns, fraction of ticks (default, under load)"}
    noisy_bar = "late ticks (default, under load) vs 1.5 × the probe's"
    if rule["quiet_day"]:
        assert quiet_bars <= set(bars) and noisy_bar not in bars
    else:
        assert noisy_bar in bars and not quiet_bars & set(bars)
        assert math.isclose(bars[noisy_bar]["limit"], 150.0 * pooled["late_fraction"])
    for name in ("|sim/wall − 1| at 150 requests/s", "e-stop (e-stop port) request → 0 N·m written, p99", "e-stop (e-stop port) request → first safe tick, ticks p99",
                 "server SIGKILL → loop safe state, worst", "server SIGSTOP → loop ramps the assist down, worst", "loop SIGKILL → /healthz 503, worst"):
        assert name in bars and finite(bars[name]["measured"]), name


def test_recording_cost_smoke(tmp_path: Path) -> None:
    figures = run_smoke("recording_cost", tmp_path)["figures"]
    assert finite_positive(figures["writer_throughput"]["rows_per_s"])
    assert figures["writer_throughput"]["rows"] == 5_000
    pump = figures["pump_recording"]
    assert pump["rows"] == 1_000 and pump["rows_written"] + pump["overflow_count"] == pump["rows"]
    assert pump["rows_lost_by_pump"] == 0 and _ordered(pump["pump_call_us"], ("p50", "p99", "p99.9", "max"))
    assert figures["capture"]["files"] == 1 and figures["capture"]["bytes"] > 0


def test_experiment_overhead_smoke(tmp_path: Path) -> None:
    figures = run_smoke("experiment_overhead", tmp_path)["figures"]
    assert len(figures) == 6
    for key, run in figures.items():
        assert run["rows"] == 5_000 and run["rows_lost_by_pump"] == 0, key  # every row reached the sinks
        assert finite_positive(run["rows_per_s"]) and math.isclose(run["core_share_at_1kHz"] * run["rows_per_s"], 1000.0)
        if key.startswith("recorder"):
            assert run["recorder_overflow"] == 0, key
