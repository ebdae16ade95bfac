"""`powersteer report` (short) and the raw-CAN logger of CAN-backend experiments (python-can virtual bus)."""

from __future__ import annotations

import time
from pathlib import Path

import can

from server.cli import build_parser
from server.experiments_can import can_logger_factory
from server.experiments_report import format_report, run_report
from server.settings import Settings


def test_report_runs_conditions_and_prints_verdicts(tmp_path: Path) -> None:
    assert build_parser().parse_args(["report", "--duration-s", "3", "--out", str(tmp_path)]).command == "report"
    body = run_report(duration_s=3.0, out=tmp_path)
    assert body["status"] == "done", body
    text = format_report(body)
    assert "condition 1: no mass, assist off" in text and "within cond 1" in text
    assert text.count("reproduced") + text.count("REPRODUCED") == 4  # a verdict on every row
    assert (tmp_path / "comparison.png").read_bytes()[:4] == b"\x89PNG"
    names = [c["name"] for c in body["summary"]["conditions"]]
    assert names == ["1", "2", "3", "3"]
    assert [c["name"] for c in body["sequence"]["summary"]["conditions"]] == ["2", "3"]
    assert "on ONE bike" in text


def test_can_logger_records_frames_of_the_channel(tmp_path: Path) -> None:
    settings = Settings(backend="can", can_interface="virtual", can_channel="exp-log-test", viser_port=None)
    stop = can_logger_factory(settings)(tmp_path)
    sender = can.Bus(interface="virtual", channel="exp-log-test")
    try:
        for i in range(5):
            sender.send(can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), is_extended_id=False))
        time.sleep(0.3)
    finally:
        stop()
        sender.shutdown()
    frames = list(can.LogReader(tmp_path / "can.asc"))
    assert [f.arbitration_id for f in frames] == [0x100 + i for i in range(5)]
