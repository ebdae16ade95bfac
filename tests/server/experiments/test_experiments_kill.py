"""A server SIGKILLed mid-experiment leaves a readable recording, and a restarted server lists the
run as interrupted. Real `powersteer serve` subprocesses on loopback ports."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from server.process_sessions import alive, free_port
from server.recording.csv_file import read_csv_rows
from server.recording.mcap import read_mcap

ROOT = Path(__file__).resolve().parents[3]


def _serve(data_dir: Path) -> tuple[subprocess.Popen[str], str]:
    port = free_port()
    exe = shutil.which("powersteer")
    cmd = [exe] if exe else [sys.executable, "-m", "server.cli"]
    proc = subprocess.Popen(
        [*cmd, "serve", "--data-dir", str(data_dir), "--viser-port", "0", "--estop-port", "0", "--port", str(port), "--log-level", "warning"],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        start_new_session=True,  # its loop, e-stop port and workers are ended with it on a failed start
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    try:
        while True:
            assert proc.poll() is None, proc.communicate()
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    return proc, url
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "server did not come up"
            time.sleep(0.1)
    except BaseException:
        with contextlib.suppress(ProcessLookupError):  # a server that did not come up leaves nothing behind
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise


def _children(pid: int) -> list[int]:
    """PIDs whose parent is `pid` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.slow
def test_sigkill_mid_run_leaves_a_readable_recording(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    proc, url = _serve(data_dir)
    try:
        r = httpx.post(f"{url}/api/experiments", json={"condition": "3", "duration_s": 60.0, "realtime": True}, timeout=10)
        assert r.status_code == 202, r.text
        run_id = r.json()["id"]
        csv_path = data_dir / run_id / "ticks.csv"
        deadline = time.monotonic() + 30
        # wait until a few flushes (every 0.5 s) have reached the OS
        while not (csv_path.exists() and csv_path.stat().st_size > 150_000):
            assert time.monotonic() < deadline, "nothing recorded"
            time.sleep(0.1)
        assert httpx.get(f"{url}/api/experiments/{run_id}", timeout=10).json()["status"] == "running"
        children = _children(proc.pid)  # the loop process and the worker processes (guard, simulations)
        assert children
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    # none of them outlives the killed server (each watches its parent)
    deadline = time.monotonic() + 15.0
    while (left := [pid for pid in children if alive(pid)]):
        assert time.monotonic() < deadline, f"processes of the killed server still running: {left}"
        time.sleep(0.1)
    rec = read_mcap(data_dir / run_id / "run.mcap")
    assert not rec.complete  # no footer: the process died
    rows = read_csv_rows(csv_path)
    assert rec.rows.shape[0] > 500 and rows.shape[0] > 500
    for block in (rec.rows, rows):
        assert np.all(np.diff(block[:, 0]) > 0), "t_s strictly increasing, no torn rows"
    n = min(rec.rows.shape[0], rows.shape[0])
    assert np.array_equal(rec.rows[:n], rows[:n], equal_nan=True)  # the same ticks in both files
    assert rec.metadata["powersteer.run"]["run_id"] == run_id  # metadata is written first
    # a restarted server finds the run on disk and says it was interrupted
    proc, url = _serve(data_dir)
    try:
        body = httpx.get(f"{url}/api/experiments/{run_id}", timeout=10).json()
        assert body["status"] == "interrupted" and body["files"]["data.mcap"]
        # a summary recovered from what the MCAP kept (the part of condition 3 recorded before the kill)
        recovered = body["summary"]
        assert recovered["recovered_from"].startswith("run.mcap") and recovered["rows_recovered"] == rec.rows.shape[0]
        cond = recovered["conditions"][0]
        assert cond["name"] == "3" and cond["partial"] is True
        assert httpx.get(f"{url}/api/experiments/{run_id}", timeout=10).json()["summary"] == recovered  # cached
        assert any(e["id"] == run_id for e in httpx.get(f"{url}/api/experiments", timeout=10).json())
        assert httpx.get(f"{url}/api/experiments/{run_id}/data.csv", timeout=10).status_code == 200
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
