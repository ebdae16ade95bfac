"""benchmarks/view_traffic.py still runs end to end (--smoke) and writes its JSON result.

Timing is for the benchmark itself: nothing here judges a bar.
"""

from __future__ import annotations

import math
from pathlib import Path

from tests.benchmarks.smoke import finite_positive
from tests.benchmarks.smoke import run_smoke
from server.live_server import CHROMIUM


def test_view_traffic_smoke_writes_figures_and_bars(tmp_path: Path) -> None:
    result = run_smoke("view_traffic", tmp_path, 120.0)
    figures = result["figures"]

    two = figures["raw_clients_2"]
    assert len(two["per_client_bytes_per_s"]) == 2
    assert all(finite_positive(b) for b in two["per_client_bytes_per_s"])
    assert finite_positive(two["max_bytes_per_s"])
    assert all(finite_positive(f) for f in two["per_client_frames_per_s"])
    by_message = two["client0_bytes_per_s_by_message"]
    assert by_message and all(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 for v in by_message.values())
    assert any(k.startswith("GuiUpdateMessage[data]") for k in by_message)  # the chart updates were decoded

    for key in ("loop_0_clients", "loop_2_clients"):
        loop = figures[key]
        assert finite_positive(loop["rate_hz"]), loop
        assert isinstance(loop["overruns"], int) and loop["overruns"] >= 0

    lag_p95 = figures["summary"]["lag_ms_p95"]
    if CHROMIUM.exists():
        live = figures["browser"]["charts_running"]
        for k in ("lag_ms_median", "lag_ms_p95", "lag_ms_max"):
            assert isinstance(live[k], (int, float)) and math.isfinite(live[k]), live
        assert live["samples"] >= 1
        assert lag_p95 == live["lag_ms_p95"]
    else:
        assert "skipped" in figures["browser"]

    bars = {b["name"]: b for b in result["bars"]}
    assert set(bars) == {"bytes/s per client (2 clients)", "sample-to-screen lag p95"}
    assert bars["bytes/s per client (2 clients)"]["measured"] == two["max_bytes_per_s"]
    assert bars["bytes/s per client (2 clients)"]["limit"] == 200_000 and bars["sample-to-screen lag p95"]["limit"] == 100
    assert all(b["op"] == "<=" for b in bars.values())
