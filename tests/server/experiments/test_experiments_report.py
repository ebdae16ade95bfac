"""`powersteer report` (short) and the raw-CAN log of CAN-backend experiments (from the loop's frame ring)."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np

import can
import pytest

from controller.conditions import PAPER_RANGES_NM
from server.cli import build_parser
from server.experiments.analysis import WITHIN_TOL_NM
from server.experiments.analysis import verdicts as verdicts_of
from server.experiments.can_log import CanFrameLog
from server.experiments.report import format_report, run_report
from server.loop.shm import FRAME_EXTENDED, FRAME_TX, FrameRing
from server.recording.csv_file import read_csv_rows
from tests.server.conftest import start_server, test_settings


def _verdict_of(text: str, label: str) -> str:
    """The verdict column of the main-table row labelled `label` (the text after the |T_M| column)."""
    rows = [line for line in text.splitlines() if line.startswith(label)]
    assert len(rows) == 1, (label, rows)
    match = re.search(r"\s((?:NOT )?(?:reproduced|REPRODUCED)\b.*)$", rows[0])
    assert match, rows[0]
    return match.group(1)


def _expected(name: str, rng: list[float], cond1: list[float] | None) -> bool:
    """The report's rules, restated: 1 and 2 within ±1 N·m of the paper's min and max; 3 inside
    condition 1's simulated range (the paper's without one) widened by WITHIN_TOL_NM."""
    if name in ("1", "2"):
        lo, hi = PAPER_RANGES_NM[name]
        return abs(rng[0] - lo) <= 1.0 and abs(rng[1] - hi) <= 1.0
    ref = cond1 or list(PAPER_RANGES_NM["1"])
    return ref[0] - WITHIN_TOL_NM <= rng[0] and rng[1] <= ref[1] + WITHIN_TOL_NM


def _body(rows: list[tuple[str, str, list[float] | None]]) -> dict:
    return {"id": "synthetic", "status": "done", "summary": {"conditions": [
        {"name": name, "label": label, "rider_torque_range_nm": rng, "assist_torque_nm": {"peak": 1.0}} for name, label, rng in rows]}}


P1, P2 = PAPER_RANGES_NM["1"], PAPER_RANGES_NM["2"]


@pytest.mark.parametrize(
    "rows, verdicts",
    [
        # exactly the paper's: reproduced; 1.5 N·m off at one end: not
        ([("1", "c1", [P1[0], P1[1]]), ("2", "c2", [P2[0] - 1.5, P2[1]])], ["reproduced (", "NOT reproduced ("]),
        # the ±1 N·m rule is inclusive, and either end counts
        ([("1", "c1", [P1[0] + 1.0, P1[1] - 1.0]), ("2", "c2", [P2[0], P2[1] + 1.01])], ["reproduced (", "NOT reproduced ("]),
        # condition 3 against the simulated condition 1 of the same run, not the paper's
        ([("1", "c1", [-2.0, 2.0]), ("3", "c3 in", [-2.2, 2.2]), ("3", "c3 out", [-2.5, 3.5])],
         ["NOT reproduced (", "REPRODUCED: inside", "NOT reproduced: outside"]),
        # without a condition 1, against the paper's
        ([("3", "c3 alone", [P1[0], P1[1]]), ("3", "c3 wide", [P1[0] - 0.3, P1[1]])], ["REPRODUCED: inside", "NOT reproduced: outside"]),
    ],
)
def test_the_report_states_the_verdict_the_rule_gives(rows: list, verdicts: list[str]) -> None:
    text = format_report(_body(rows))
    for (_name, label, _rng), verdict in zip(rows, verdicts):
        assert _verdict_of(text, label).startswith(verdict), (label, _verdict_of(text, label))
    # and the other implementation of the same rules (the run summary's verdicts) agrees row by row
    summary_verdicts = verdicts_of([{"name": n, "rider_torque_range_nm": r} for n, _, r in rows])
    assert [v["ok"] for v in summary_verdicts] == [not verdict.startswith("NOT") for verdict in verdicts]


def test_the_report_shows_the_differences_and_the_reference_it_used() -> None:
    text = format_report(_body([("1", "c1", [-2.5, 3.25]), ("2", "c2", [-4.25, 6.5]), ("3", "c3", [-2.0, 3.0])]))
    assert _verdict_of(text, "c1") == f"reproduced (min {-2.5 - P1[0]:+.2f}, max {3.25 - P1[1]:+.2f} N·m from the paper's; rule ±1 N·m)"
    assert "min -1.25" in _verdict_of(text, "c2") and "max +0.50" in _verdict_of(text, "c2")
    assert _verdict_of(text, "c3") == f"REPRODUCED: inside condition 1's -2.50 … +3.25 (± {WITHIN_TOL_NM})"
    assert "within cond 1" in [line for line in text.splitlines() if line.startswith("c3")][0]


def test_a_row_without_data_has_no_verdict() -> None:
    text = format_report(_body([("1", "c1", None), ("3", "c3", None)]))
    assert "reproduced" not in text.lower()


def test_report_runs_conditions_and_prints_verdicts(tmp_path: Path) -> None:
    assert build_parser().parse_args(["report", "--duration-s", "3", "--out", str(tmp_path)]).command == "report"
    body = run_report(duration_s=3.0, out=tmp_path)
    assert body["status"] == "done", body
    assert body["engine"] == "batch"
    text = format_report(body)
    conds = body["summary"]["conditions"]
    assert [c["name"] for c in conds] == ["1", "2", "3", "3", "3"]
    cond1 = conds[0]["rider_torque_range_nm"]
    for c in conds:  # each row's verdict is the one its own numbers give
        expected = _expected(c["name"], c["rider_torque_range_nm"], cond1)
        assert _verdict_of(text, c["label"]).startswith("NOT") is (not expected), (c["label"], c["rider_torque_range_nm"])
    default, paper, sensor = conds[2], conds[3], conds[4]
    # the shipped tuning: stable everywhere the guard looks, and it barely assists
    assert body["guard"][2]["stable"] is True and default["assist_torque_nm"]["peak"] < 0.05
    # the paper's DOB: refused by the guard; forced, the run's loop ends its limit cycle in the safe state
    assert body["guard"][3]["stable"] is False
    assert paper["safe_state_entered"] is True and paper["safe_state_cause"] == "oscillation"
    assert "REFUSED" in [line for line in text.splitlines() if line.startswith(paper["label"])][0]
    # the torque-sensor law assists within the limits and stays up
    assert body["guard"][4]["stable"] is True and sensor["assist_torque_nm"]["peak"] > 1.0 and not sensor["safe_state_entered"]
    assert "condition 1: no mass, assist off" in text and "within cond 1" in text
    assert (tmp_path / "comparison.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / body["id"] / "run.mcap").is_file()


def test_the_report_gives_the_rows_the_rest_api_gives(tmp_path: Path) -> None:
    """One engine: condition 3 of `powersteer report` equals POST /api/experiments {"condition": "3"}, bit for bit."""
    body = run_report(duration_s=2.0, out=tmp_path / "report")
    assert body["status"] == "done", body
    report_rows = read_csv_rows(tmp_path / "report" / body["id"] / "ticks.csv")
    n = report_rows.shape[0] // 5  # five conditions of equal length
    report_3 = report_rows[2 * n:3 * n]
    live, stop = start_server(test_settings(data_dir=tmp_path / "server"))
    try:
        r = live.client.post("/api/experiments", json={"condition": "3", "duration_s": 2.0})
        assert r.status_code == 202, r.text
        deadline = time.monotonic() + 60
        while live.client.get(r.headers["Location"]).json()["status"] not in ("done", "failed"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        rest = read_csv_rows(live.app.state.experiments.run_dir(r.json()["id"]) / "ticks.csv")
    finally:
        stop()
    assert rest.shape == report_3.shape
    assert np.array_equal(rest[:, 1:], report_3[:, 1:], equal_nan=True)
    assert np.allclose(rest[:, 0], report_3[:, 0] - report_3[0, 0], atol=1e-9)


def test_can_frame_log_writes_both_directions_and_counts_what_it_lost(tmp_path: Path) -> None:
    ring = FrameRing(bytearray(FrameRing.nbytes(16)), 16)
    ring.append(1.0, 0x7FF, b"\x00", 0)  # before the log starts: not in the file
    log = CanFrameLog(ring, tmp_path, channel="can0", poll_s=3600.0)  # copies only when asked
    for i in range(5):
        ring.append(100.0 + i, 0x100 + i, bytes([i] * 8), FRAME_TX if i % 2 else 0)
    ring.append(106.0, 0x18FF50E5, b"\x01\x02\x03", FRAME_EXTENDED)
    assert log.copy() == 6
    for i in range(40):  # more than the ring holds before the next copy: the oldest are lost
        ring.append(200.0 + i, 0x200, bytes([i % 256]), 0)
    counts = log.stop()
    assert counts["lost"] == 40 - 15 and counts["written"] == 6 + 15
    frames = list(can.LogReader(tmp_path / "can.asc"))
    assert [f.arbitration_id for f in frames[:6]] == [0x100, 0x101, 0x102, 0x103, 0x104, 0x18FF50E5]
    assert [f.is_rx for f in frames[:5]] == [True, False, True, False, True]
    assert frames[5].is_extended_id and bytes(frames[5].data) == b"\x01\x02\x03"
    assert bytes(frames[2].data) == bytes([2] * 8)


def test_the_report_adds_the_slalom_table() -> None:
    from server.experiments.report import SLALOM_LOAD_KG, _slalom_row, format_slalom

    row = _slalom_row(3.0)
    assert row["mass_kg"] == SLALOM_LOAD_KG and row["bicycle"]["rider_torque_source"] != "torque sensor"
    extra = row["loaded"]["rider_torque_rms_nm"] - row["unloaded"]["rider_torque_rms_nm"]
    assert row["bicycle_removed"] == pytest.approx((row["loaded"]["rider_torque_rms_nm"] - row["bicycle"]["rider_torque_rms_nm"]) / extra)
    lines = format_slalom([row])
    assert any("3 m/s" in line and "% removed" in line for line in lines)
