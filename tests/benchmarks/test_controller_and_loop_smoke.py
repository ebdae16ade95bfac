"""Smoke runs of the controller-step, loop-under-load, recording and experiment-overhead benchmarks."""

from __future__ import annotations

from pathlib import Path

from tests.benchmarks.smoke import finite_positive, run_smoke


def test_controller_tick_smoke(tmp_path: Path) -> None:
    result = run_smoke("controller_tick", tmp_path)
    figures = result["figures"]
    assert set(figures["step_us"]) == {"off", "proportional", "proportional_estimated", "dob"}
    for mode, step in figures["step_us"].items():
        assert 0 < step["p50"] <= step["p99"] <= step["p999"] <= step["max"], mode
        # the whole tick contains the step, so its median cannot be smaller
        assert figures["tick_us"][mode]["p50"] >= 0.5 * step["p50"], mode
    assert finite_positive(figures["stability_guard_ms"]) and finite_positive(figures["prepare_ms"])
    names = [b["name"] for b in result["bars"]]
    assert any(n.startswith("control step p99, worst mode") for n in names)
    assert all(b["limit"] == 50.0 and b["op"] == "<=" for b in result["bars"])


def test_loop_under_load_smoke(tmp_path: Path) -> None:
    result = run_smoke("loop_under_load", tmp_path, 240.0)
    figures = result["figures"]
    probe = figures["machine_probe_lateness_us"]
    assert probe["ticks"] > 0 and probe["p50"] <= probe["p99"] <= probe["max"]
    run = figures["default"]
    assert run["ticks"] > 500  # ~2 s at 1 kHz, afresh from the timing reset
    late = run["lateness_us"]
    assert late["p50"] <= late["p99"] <= late["p999"] <= late["max"] * 1.01
    assert 0 <= run["overrun_ticks"] <= run["missed_cycles"]  # each overrun skips at least one cycle
    # the deadline grid is absolute: ticks + missed cycles account for the elapsed time
    assert abs(run["grid_drift_fraction"]) < 0.01
    # the load really was offered and answered, and both view clients received the stream
    assert sum(run["requests"].values()) >= 80 and not run["request_errors"]
    assert len(run["view_bytes_per_s"]) == 2 and all(b > 0 for b in run["view_bytes_per_s"])
    assert run["safe_state"] is False
    assert len(run["gc"]["generations"]) == 3
    names = [b["name"] for b in result["bars"]]
    assert any("lateness p99" in n for n in names) and any("overruns" in n for n in names)


def test_recording_cost_smoke(tmp_path: Path) -> None:
    figures = run_smoke("recording_cost", tmp_path)["figures"]
    assert finite_positive(figures["writer_throughput"]["rows_per_s"])
    assert figures["writer_throughput"]["rows"] == 5_000


def test_experiment_overhead_smoke(tmp_path: Path) -> None:
    figures = run_smoke("experiment_overhead", tmp_path)["figures"]
    for sinks in ("none", "capture", "all"):
        assert finite_positive(figures[f"ticks_per_s_{sinks}"])
