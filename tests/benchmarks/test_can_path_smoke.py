"""`python benchmarks/can_path.py --smoke` runs end to end over the cross-process emulator.

Checks that the figures are there, finite and plausible; never judges a timing bar.
"""

from __future__ import annotations

import math
from pathlib import Path

from tests.benchmarks.smoke import finite, run_smoke

TIMEOUT_S = 120


def test_can_path_smoke(tmp_path: Path) -> None:
    result = run_smoke("can_path", tmp_path, TIMEOUT_S)  # its own session: the emulator child dies with it
    figures = result["figures"]

    # computed from the DBC: loads in (0, 100) %, 500 kbit/s exactly twice 1 Mbit/s, worst case ≥ nominal
    total = figures["computed"]["total"]
    assert total["frames_per_s"] > 0
    for kind in ("nominal", "worst_case", "measured_stuffing"):
        fast, slow = total[f"load_pct_1000k_{kind}"], total[f"load_pct_500k_{kind}"]
        assert finite(fast) and 0 < fast < 100, (kind, fast)
        assert finite(slow) and 0 < slow <= 200 and math.isclose(slow, 2 * fast, rel_tol=1e-9), (kind, fast, slow)
    assert total["load_pct_1000k_nominal"] <= total["load_pct_1000k_measured_stuffing"] <= total["load_pct_1000k_worst_case"]
    for name, frame in figures["computed"]["per_frame"].items():
        assert frame["frames_per_s"] > 0 and frame["bits_nominal"] < frame["bits_worst_case"], name
        assert 0 < frame["load_pct_1000k_worst_case"] < 100, name
        assert math.isclose(frame["load_pct_500k_worst_case"], 2 * frame["load_pct_1000k_worst_case"], rel_tol=1e-9), name

    # measured over the cross-process emulator, both pacings
    for key in ("measured", "measured_clock_paced"):
        measured = figures[key]
        assert measured is not None, key
        per_id = measured["per_id"]
        assert {"MotorTorqueCmd", "Encoders", "RiderTorque"} <= set(per_id), (key, per_id.keys())
        directions = {entry["direction"] for entry in per_id.values()}
        assert directions == {"controller→bike", "bike→controller"}, key
        for name, entry in per_id.items():
            assert finite(entry["frames_per_s"]) and entry["frames_per_s"] > 0, (key, name)
            assert 111 <= entry["mean_stuffed_bits"] <= 135, (key, name, entry["mean_stuffed_bits"])
        load = measured["bus_load"]
        for kind in ("actual_stuffing", "nominal", "worst_case"):
            fast, slow = load[f"load_pct_1000k_{kind}"], load[f"load_pct_500k_{kind}"]
            assert finite(fast) and 0 < fast < 100, (key, kind, fast)
            assert math.isclose(slow, 2 * fast, rel_tol=1e-9), (key, kind)
        assert load["load_pct_1000k_nominal"] <= load["load_pct_1000k_actual_stuffing"] <= load["load_pct_1000k_worst_case"]
        latency = measured["latency"]
        for name in ("encoders_sent_to_command_sent_us", "encoders_sent_to_command_received_at_emulator_us"):
            dist = latency[name]
            assert dist["n"] > 0, (key, name)
            for stat in ("p50", "p99", "max"):
                assert finite(dist[stat]) and dist[stat] > 0, (key, name, stat, dist)
            assert dist["p50"] <= dist["p99"] <= dist["max"], (key, name, dist)
        assert latency["emulator_counter_mismatches"] == 0, key
        loop = measured["loop"]
        assert loop["ticks"] > 0 and loop["overruns"] >= 0, key
        assert finite(loop["period_us"]["p99"]) and loop["period_us"]["p99"] > 0, key
        errors = measured["errors"]
        for name in ("stale_samples", "bad_checksum", "bad_counter", "emulator_bad_checksum", "emulator_bad_counter"):
            assert isinstance(errors[name], int) and errors[name] >= 0, (key, name)
        # the TCP link corrupts nothing: CRC and counter errors would be a bug, not load
        assert errors["bad_checksum"] == errors["bad_counter"] == 0, (key, errors)

    # the two bars are reported (never judged here: timing depends on the machine)
    bars = {bar["name"]: bar for bar in result["bars"]}
    assert set(bars) == {"bus load at 1 Mbit/s (worst-case stuffing)", "sensor→command latency p99"}
    for bar in bars.values():
        assert finite(bar["measured"]) and bar["measured"] > 0 and finite(bar["limit"]), bar
    assert bars["bus load at 1 Mbit/s (worst-case stuffing)"]["limit"] == 50.0
    assert bars["sensor→command latency p99"]["limit"] == 1000.0
    assert result["machine"]["load_avg_1m"] is not None
