"""Recording: MCAP/CSV round trip, overflow accounting, kill -9 recovery, capture buffer, CAN log."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from controller.telemetry import FIELDS, TelemetryRing
from server.recording.can_log import open_can_logger
from server.recording.capture import CaptureBuffer
from server.recording.csv_file import export_csv, read_csv_rows
from server.recording.mcap import CONFIG_TOPIC, EVENT_TOPIC, TICK_TOPIC, read_mcap, read_mcap_rows
from server.recording.recorder import Recorder, RecorderError
from server.process_sessions import alive

REPO = Path(__file__).resolve().parents[3]

# Shared by this process and the killed child: the i-th row is a pure function of i, with
# awkward floats (1/3, tiny, negative zero, NaN = absent sensor).
ROW_SRC = """
import math
from controller.telemetry import FIELDS
def make_row(i):
    nan = float("nan")
    by_name = {"t_s": i * 1e-3, "theta_h_rad": math.sin(i * 0.01), "theta_m_rad": 1.0 / 3.0 + i,
               "rider_torque_nm": nan if i % 7 == 0 else -2.5e-300 * i, "rider_torque_est_nm": 0.1 * i,
               "assist_cmd_nm": -0.0, "assist_torque_nm": math.pi * i, "roll_rad": nan,
               "roll_rate_rad_s": 1e300 / (i + 1), "safe_state": float(i % 2)}
    return tuple(by_name.get(name, -1.5e-3 * i) for name in FIELDS)  # any other column: still a function of i
"""
_ns: dict[str, Any] = {}
exec(ROW_SRC, _ns)
make_row = _ns["make_row"]


def _expected(n: int) -> np.ndarray:
    return np.array([make_row(i) for i in range(n)], dtype=np.float64).reshape(n, len(FIELDS))


def _wait(predicate: Any, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.005)


def _walk_objects(schema: dict[str, Any]) -> list[dict[str, Any]]:
    out = [schema]
    for sub in schema.get("properties", {}).values():
        if sub.get("type") == "object":
            out.extend(_walk_objects(sub))
    return out


# --- round trip ----------------------------------------------------------------------------


def test_round_trip_mcap_and_csv(tmp_path: Path) -> None:
    epoch = 1_700_000_000_000_000_000
    meta = {"conditions": {"rider_mass_kg": 72.5, "child_seat": True}, "software": "0.1.0+abc", "note": "1.0"}
    rec = Recorder(tmp_path / "run", meta, start_epoch_ns=epoch)
    rec.start()
    cfg = {"omega_c_hz": 4.0, "assist_mode": "dob", "stable": None, "nested": {"k": 1.5}}
    rec.config(0.0, cfg)
    n = 1500
    accepted = [rec.offer(make_row(i)) for i in range(n)]
    rec.event(0.75, "safe_state_entered", "estop", "operator pressed stop", wall_time_s=123.5)
    rec.event(None, "fault", "can_stale", {"age_ms": 12.0, "bad": math.nan})
    rec.config(1.0, dict(cfg))  # unchanged: written once
    rec.config(1.2, {**cfg, "omega_c_hz": 6.0})
    stats = rec.close()
    assert all(accepted)
    assert (stats.rows_offered, stats.rows_written, stats.overflow_count) == (n, n, 0)
    assert stats.bytes == stats.mcap_path.stat().st_size + stats.csv_path.stat().st_size  # type: ignore[union-attr]

    got = read_mcap(stats.mcap_path)
    assert got.complete and not got.notes
    np.testing.assert_array_equal(got.rows, _expected(n))  # exact floats; NaN ↔ null ↔ NaN
    assert np.signbit(got.rows[:, FIELDS.index("assist_cmd_nm")]).all()  # -0.0 survives
    np.testing.assert_array_equal(read_csv_rows(stats.csv_path), _expected(n))  # type: ignore[arg-type]

    kinds = [e["kind"] for e in got.events]
    assert kinds == ["safe_state_entered", "fault", "recorder_closed"]
    assert got.events[0] == {"t_s": 0.75, "wall_time_s": 123.5, "kind": "safe_state_entered", "cause": "estop", "detail": "operator pressed stop"}
    assert got.events[1]["t_s"] == make_row(n - 1)[0]  # None → time of the newest offered row
    assert json.loads(got.events[1]["detail"]) == {"age_ms": 12.0, "bad": None}
    assert json.loads(got.events[2]["detail"])["rows_written"] == n
    assert [c["t_s"] for c in got.configs] == [0.0, 1.2]
    assert got.configs[0]["config"] == cfg and got.configs[1]["config"]["omega_c_hz"] == 6.0

    run_meta = got.metadata["powersteer.run"]
    assert run_meta["conditions"] == meta["conditions"] and run_meta["note"] == "1.0"
    assert run_meta["start_epoch_ns"] == epoch and run_meta["fields"] == list(FIELDS)
    assert got.metadata["powersteer.summary"]["rows_written"] == n

    # What viewers see: jsonschema + json, log_time = epoch + t_s, no type unions (Foxglove).
    with open(stats.mcap_path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        topics = {ch.topic: ch for ch in summary.channels.values()}
        assert set(topics) == {TICK_TOPIC, EVENT_TOPIC, CONFIG_TOPIC}
        for ch in topics.values():
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            for obj in _walk_objects(json.loads(schema.data)):
                assert obj["type"] == "object" and isinstance(obj["properties"], dict)
                assert all(isinstance(p.get("type"), str) for p in obj["properties"].values())
        times = [m.log_time for _s, ch, m in reader.iter_messages(topics=[TICK_TOPIC], log_time_order=False)]
        assert times == [epoch + round(make_row(i)[0] * 1e9) for i in range(n)]
        assert summary.statistics is not None and summary.statistics.channel_message_counts[topics[TICK_TOPIC].id] == n

    rows, events, configs, metadata = read_mcap_rows(stats.mcap_path)
    assert rows.shape == (n, len(FIELDS)) and len(events) == 3 and len(configs) == 2 and "powersteer.run" in metadata

    out_csv = tmp_path / "again.csv"
    assert export_csv(stats.mcap_path, out_csv) == n
    np.testing.assert_array_equal(read_csv_rows(out_csv), _expected(n))


def test_none_and_inf_handling(tmp_path: Path) -> None:
    """None → NaN in both files; ±inf has no JSON form, so MCAP gives NaN while the CSV keeps inf."""
    rec = Recorder(tmp_path, {})
    rec.start()
    row = (0.0, None, math.inf, -math.inf, 1.0, 2.0, 3.0, 4.0, 5.0, True)
    rec.offer(row)  # type: ignore[arg-type]
    rec.close()
    mc = read_mcap(tmp_path / "run.mcap").rows[0]
    cs = read_csv_rows(tmp_path / "ticks.csv")[0]
    assert math.isnan(mc[1]) and math.isnan(mc[2]) and math.isnan(mc[3]) and mc[9] == 1.0
    assert math.isnan(cs[1]) and cs[2] == math.inf and cs[3] == -math.inf and cs[9] == 1.0


def test_caller_mistakes_do_not_stop_the_recording(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, {})
    rec.start()
    rec.event(None, "early", "test", "before any row")  # no row yet: t_s NaN
    rec.offer((0.0, 1.0))  # too short: padded with NaN, counted
    rec.event("not a time", "bad", "test", "")  # type: ignore[arg-type]
    rec.offer(make_row(1))
    stats = rec.close()
    got = read_mcap(stats.mcap_path)
    assert stats.bad_rows == 1 and stats.rows_written == 2
    np.testing.assert_array_equal(got.rows[0], (0.0, 1.0) + (math.nan,) * (len(FIELDS) - 2))
    np.testing.assert_array_equal(got.rows[1], make_row(1))
    kinds = [e["kind"] for e in got.events]
    assert kinds == ["early", "recorder_bad_event", "recorder_closed"] and math.isnan(got.events[0]["t_s"])


# --- overflow ------------------------------------------------------------------------------


def _overflow_events(path: Path) -> list[dict[str, Any]]:
    return [json.loads(e["detail"]) for e in read_mcap(path).events if e["kind"] == "recorder_overflow"]


def test_overflow_before_start_is_counted_and_recorded(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, {}, queue_rows=10)
    accepted = [rec.offer(make_row(i)) for i in range(100)]  # writer not running yet = paused
    assert accepted == [True] * 10 + [False] * 90
    assert rec.overflow_count == 90
    rec.start()
    stats = rec.close()
    assert stats.rows_written == 10 and stats.overflow_count == stats.rows_offered - stats.rows_written == 90
    got = read_mcap(stats.mcap_path)
    np.testing.assert_array_equal(got.rows, _expected(10))  # the first 10 kept, the rest dropped
    assert sum(e["dropped"] for e in _overflow_events(stats.mcap_path)) == 90
    closed = [json.loads(e["detail"]) for e in got.events if e["kind"] == "recorder_closed"]
    assert closed == [{"bad_rows": 0, "events_dropped": 0, "overflow_count": 90, "rows_lost": 0, "rows_offered": 100, "rows_written": 10}]


def test_rows_lost_from_the_ring_are_counted_and_marked(tmp_path: Path) -> None:
    """The pump reports ticks the loop's ring overwrote (Sink.lost): counted, an event where the hole
    is, and in the closing totals — a live run fails on them (server.experiments.live.close_recorder)."""
    rec = Recorder(tmp_path, {})
    rec.start()
    for i in range(5):
        rec.offer(make_row(i))
    rec.lost(7, 12)
    for i in range(12, 15):
        rec.offer(make_row(i))
    stats = rec.close()
    assert stats.rows_lost == 7 and stats.rows_written == 8 and stats.overflow_count == 0
    got = read_mcap(stats.mcap_path)
    lost = [e for e in got.events if e["kind"] == "telemetry_lost"]
    assert len(lost) == 1 and lost[0]["detail"].startswith("7 ticks (from tick 5)")
    closed = [json.loads(e["detail"]) for e in got.events if e["kind"] == "recorder_closed"]
    assert closed[0]["rows_lost"] == 7 and got.metadata["powersteer.summary"]["rows_lost"] == 7


def test_overflow_with_a_stalled_writer(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, {}, queue_rows=5, poll_s=0.001, flush_interval_s=0.01)
    gate = threading.Event()
    real_write = rec._write_rows

    def stalled(limit: int) -> int:
        gate.wait()  # the disk "hangs"
        return real_write(limit)

    rec._write_rows = stalled  # type: ignore[method-assign]
    rec.start()
    first = [rec.offer(make_row(i)) for i in range(40)]
    assert sum(first) == 5 and rec.overflow_count == 35  # nothing drained while stalled
    gate.set()
    _wait(lambda: rec.stats.rows_written == 5 and rec.stats.rows_flushed == 5)
    second = [rec.offer(make_row(i)) for i in range(40, 43)]
    stats = rec.close()
    assert all(second)
    assert stats.overflow_count == 35 == stats.rows_offered - stats.rows_written
    events = _overflow_events(stats.mcap_path)
    assert sum(e["dropped"] for e in events) == 35 and events[-1]["total"] == 35
    rows = read_mcap(stats.mcap_path).rows
    np.testing.assert_array_equal(rows, _expected(43)[[0, 1, 2, 3, 4, 40, 41, 42]])


def test_writer_failure_is_reported_not_raised_in_the_loop(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, {}, queue_rows=50, poll_s=0.001)
    rec.start()
    assert rec._mcap is not None

    def disk_full(row: Any) -> None:
        raise OSError(28, "No space left on device")

    rec._mcap.tick = disk_full  # type: ignore[method-assign]
    for i in range(200):
        rec.offer(make_row(i))  # must keep returning, never raise
    _wait(lambda: rec.stats.error is not None)
    assert "No space left" in (rec.stats.error or "")
    with pytest.raises(RecorderError):
        rec.close()
    assert rec.offer(make_row(0)) is False  # closed


# --- crash safety --------------------------------------------------------------------------

CHILD = ROW_SRC + """
import sys, time
from pathlib import Path
from server.recording.recorder import Recorder
rec = Recorder(Path(sys.argv[1]), {"test": "kill -9"}, flush_interval_s=0.1)
rec.start()
rec.config(0.0, {"omega_c_hz": 4.0})
rec.event(0.0, "run_started", "test", "")
for i in range(3000):
    rec.offer(make_row(i))
while rec.stats.rows_flushed < 3000:
    time.sleep(0.005)
print("READY", flush=True)
i = 3000
while True:  # keep recording at ~1 kHz until killed
    rec.offer(make_row(i))
    i += 1
    time.sleep(0.001)
"""


def test_kill_9_mid_run_leaves_readable_files(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(run_dir)], stdout=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        timer = threading.Timer(30.0, proc.kill)  # never hang the suite
        timer.start()
        line = proc.stdout.readline() if proc.stdout else ""
        timer.cancel()
        assert line.strip() == "READY"
        time.sleep(0.35)  # a few more flushes, and the kill lands somewhere in between
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL

    got = read_mcap(run_dir / "run.mcap")
    assert not got.complete  # no footer: read by the stream fallback
    n = len(got.rows)
    assert n >= 3000  # everything flushed before READY is there…
    np.testing.assert_array_equal(got.rows, _expected(n))  # …and equal, with no gap or garbage
    assert got.metadata["powersteer.run"]["test"] == "kill -9"
    assert got.configs == [{"t_s": 0.0, "config": {"omega_c_hz": 4.0}}]
    assert [e["kind"] for e in got.events] == ["run_started"]

    csv_rows = read_csv_rows(run_dir / "ticks.csv")
    assert len(csv_rows) >= 3000
    np.testing.assert_array_equal(csv_rows, _expected(len(csv_rows)))

    rows, *_ = read_mcap_rows(run_dir / "run.mcap")
    assert export_csv(run_dir / "run.mcap", tmp_path / "recovered.csv") == len(rows) == n


def test_truncated_at_any_byte_reads_a_clean_prefix(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "src", {"x": 1}, flush_interval_s=0.02, poll_s=0.001)
    rec.start()
    for i in range(2000):
        rec.offer(make_row(i))
        if i % 250 == 0:
            _wait(lambda: rec.stats.rows_flushed == rec.stats.rows_offered)  # force several chunks
    stats = rec.close()
    data = stats.mcap_path.read_bytes()
    seen = set()
    for cut in list(range(0, len(data), 997)) + [len(data) - 1, len(data) - 8]:
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[:cut])
        got = read_mcap(path)  # must not raise
        assert not got.complete
        n = len(got.rows)
        np.testing.assert_array_equal(got.rows, _expected(n))
        seen.add(n)
    assert len(seen) >= 5 and max(seen) == 2000  # several chunk boundaries were crossed
    # Zero-filled tail (what a filesystem may leave after a power cut): also a clean stop.
    path = tmp_path / "zeros.mcap"
    path.write_bytes(data[: len(data) // 2] + bytes(4096))
    got = read_mcap(path)
    np.testing.assert_array_equal(got.rows, _expected(len(got.rows)))


# --- capture buffer ------------------------------------------------------------------------


def test_capture_buffer_saves_the_window_after_the_post_time(tmp_path: Path) -> None:
    hz = 1000.0
    ring = TelemetryRing(4096)
    buf = CaptureBuffer(ring, 0.5, hz, tmp_path / "captures", metadata={"run": "r1"}, max_post_s=1.0, poll_s=0.005)
    buf.start()
    try:
        for i in range(1500):
            ring.append(make_row(i))
        assert buf.trigger(make_row(1499)[0], "safe state: estop", post_s=0.2)
        for i in range(1500, 1650):  # 150 of the 200 post rows
            ring.append(make_row(i))
        time.sleep(0.05)  # ten worker polls
        assert buf.saved == []  # post window not complete: nothing saved yet
        for i in range(1650, 3000):
            ring.append(make_row(i))
        assert buf.wait_idle(5.0)
        early_ok = buf.trigger(0.0, "late window", post_s=0.1)  # count=3000: pre from 2500
    finally:
        saved = buf.close()
    assert early_ok and buf.lost_count == 0 and len(saved) == 2
    first = read_mcap(saved[0])
    assert first.complete
    np.testing.assert_array_equal(first.rows, _expected(1700)[1000:1700])  # 500 pre, 200 post
    info = first.metadata["powersteer.run"]["capture"]
    assert info["complete_window"] and info["first_index"] == 1000 and first.metadata["powersteer.run"]["run"] == "r1"
    assert [(e["kind"], e["cause"]) for e in first.events] == [("capture_trigger", "safe state: estop")]
    # Closed before its post window: saved with what existed, flagged incomplete.
    second = read_mcap(saved[1])
    np.testing.assert_array_equal(second.rows, _expected(3000)[2500:3000])
    assert second.metadata["powersteer.run"]["capture"]["complete_window"] is False


def _filled_ring(n: int) -> TelemetryRing:
    ring = TelemetryRing(4096)
    for i in range(n):
        ring.append(make_row(i))
    return ring


def test_capture_writer_process_writes_the_same_window(tmp_path: Path) -> None:
    """The server's setting: a real worker process encodes the file; the rows are the ring's, exactly,
    and no `.part` file is left."""
    ring = _filled_ring(1500)
    buf = CaptureBuffer(ring, 0.5, 1000.0, tmp_path, max_post_s=1.0, poll_s=0.005, writer_process=True)
    buf.start()
    try:
        assert buf.trigger(1.499, "estop", post_s=0.2)
        for i in range(1500, 1700):
            ring.append(make_row(i))
        assert buf.wait_idle(60.0)
        pid = buf.writer_pid
        assert pid is not None and pid != os.getpid()
    finally:
        saved = buf.close()
    assert buf.written_here == 0 and buf.lost_count == 0 and buf.errors == []
    got = read_mcap(saved[0])
    assert got.complete and got.metadata["powersteer.run"]["capture"]["complete_window"]
    np.testing.assert_array_equal(got.rows, _expected(1700)[1000:1700])
    assert [p.name for p in tmp_path.iterdir()] == [saved[0].name]
    _wait(lambda: not alive(pid), 10.0)  # close() ended the writer


def test_a_killed_capture_writer_is_an_event_and_the_next_capture_has_a_new_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The idle writer process SIGKILLed: its death is an event with its cause at once, and the next
    capture is written by a new writer process, nothing lost."""
    import server.recording.capture as capture_module

    monkeypatch.setattr(capture_module, "WRITER_TIMEOUT_S", 120.0)  # a busy machine's slow writer start-up is no hang here
    events: list[tuple[str, str, str]] = []
    ring = _filled_ring(1200)
    buf = CaptureBuffer(ring, 0.5, 1000.0, tmp_path, max_post_s=1.0, poll_s=0.005, writer_process=True,
                        on_event=lambda *e: events.append(e))
    buf.start()
    try:
        assert buf.trigger(1.199, "first", post_s=0.0)
        assert buf.wait_idle(180.0)
        pid = buf.writer_pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        _wait(lambda: events, 30.0)
        assert buf.writer_pid is None  # until the next capture starts one
        assert buf.trigger(1.199, "second", post_s=0.0)
        assert buf.wait_idle(180.0)
        new_pid = buf.writer_pid
    finally:
        saved = buf.close()
    assert [(kind, cause) for kind, cause, _ in events] == [("capture_writer_died", "capture_writer")]
    assert events[0][2].startswith(f"capture writer process ended ({pid} killed by signal SIGKILL)")
    assert len(saved) == 2 and buf.lost_count == 0 and buf.written_here == 0 and buf.errors == []
    assert new_pid is not None and new_pid != pid
    for path in saved:
        np.testing.assert_array_equal(read_mcap(path).rows, _expected(1200)[700:1200])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in saved)


def test_a_hung_capture_writer_is_killed_its_capture_written_here(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The writer process stopped (it would never answer) before a capture: after the timeout it is
    killed (an event saying so), the capture thread writes that capture itself (counted), and the
    next capture has a new writer process."""
    import server.recording.capture as capture_module

    events: list[tuple[str, str, str]] = []
    ring = _filled_ring(1200)
    buf = CaptureBuffer(ring, 0.5, 1000.0, tmp_path, max_post_s=1.0, poll_s=0.005, writer_process=True,
                        on_event=lambda *e: events.append(e))
    buf.start()
    try:
        assert buf.trigger(1.199, "first", post_s=0.0)
        assert buf.wait_idle(180.0)
        pid = buf.writer_pid
        assert pid is not None
        monkeypatch.setattr(capture_module, "WRITER_TIMEOUT_S", 3.0)  # after the writer's start-up
        os.kill(pid, signal.SIGSTOP)
        assert buf.trigger(1.199, "second", post_s=0.0)
        assert buf.wait_idle(180.0)
        _wait(lambda: events, 30.0)
        assert buf.trigger(1.199, "third", post_s=0.0)
        assert buf.wait_idle(180.0)
        new_pid = buf.writer_pid
    finally:
        saved = buf.close()
    assert len(saved) == 3 and buf.lost_count == 0 and buf.written_here == 1, buf.errors
    assert [(kind, cause) for kind, cause, _ in events] == [("capture_writer_died", "capture_writer")]
    assert f"({pid} killed by signal SIGKILL by the server: no answer within 3 s)" in events[0][2]
    assert new_pid is not None and new_pid != pid
    _wait(lambda: not alive(pid), 5.0)  # the hung writer was killed, not left behind
    for path in saved:
        np.testing.assert_array_equal(read_mcap(path).rows, _expected(1200)[700:1200])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in saved)


def test_capture_buffer_clips_to_available_history(tmp_path: Path) -> None:
    ring = TelemetryRing(1024)
    buf = CaptureBuffer(ring, 1.0, 100.0, tmp_path, max_post_s=0.5)
    for i in range(30):
        ring.append(make_row(i))
    buf.trigger(0.29, "early", post_s=0.1)
    for i in range(30, 60):
        ring.append(make_row(i))
    saved = buf.close()  # no worker started: close saves in the caller's thread
    got = read_mcap(saved[0])
    np.testing.assert_array_equal(got.rows, _expected(40))
    with pytest.raises(ValueError):
        buf.trigger(0.0, "too long", post_s=0.6)
    with pytest.raises(ValueError):
        CaptureBuffer(TelemetryRing(100), 1.0, 100.0, tmp_path)  # a window longer than the ring holds


# --- CAN -----------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["asc", "blf"])
def test_can_logger_round_trip(tmp_path: Path, fmt: str) -> None:
    channel = f"rec-test-{fmt}-{os.getpid()}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    logger = open_can_logger(tmp_path, fmt=fmt)
    seen = can.BufferedReader()
    notifier = can.Notifier(rx, [logger, seen], timeout=0.05)
    sent = [
        can.Message(arbitration_id=0x100 + i, data=bytes([i, 255 - i, 7]), is_extended_id=False) for i in range(20)
    ] + [can.Message(arbitration_id=0x18FF50E5, data=b"\x01\x02\x03\x04\x05\x06\x07\x08", is_extended_id=True)]
    try:
        for msg in sent:
            tx.send(msg)
        got_live: list[can.Message] = []
        deadline = time.monotonic() + 5.0
        while len(got_live) < len(sent) and time.monotonic() < deadline:
            m = seen.get_message(0.1)
            if m is not None:
                got_live.append(m)
        assert len(got_live) == len(sent)
    finally:
        notifier.stop()  # also stops (flushes, closes) its listeners, the logger included
        tx.shutdown()
        rx.shutdown()
    path = tmp_path / f"can.{fmt}"
    back = list(can.LogReader(path))
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in back] == [
        (m.arbitration_id, bytes(m.data), m.is_extended_id) for m in sent
    ]
