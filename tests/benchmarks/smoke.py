"""Run a benchmark with --smoke in a fresh interpreter and return its JSON result.

These tests check that every benchmark still runs and writes a well-formed result; they never
judge a figure against its bar (timing is measured by the benchmarks, not asserted by tests).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]


def run_smoke(name: str, tmp_path: Path, timeout_s: float = 180.0, *extra: str) -> dict[str, Any]:
    """benchmarks/<name>.py --smoke --out tmp_path/<name>.json; fails the test on a non-zero exit.

    The benchmark runs in its own session: several start children (a server, an emulator), and on
    a timeout the whole group is killed, so no process outlives the test.
    """
    out = tmp_path / f"{name}.json"
    process = subprocess.Popen(
        [sys.executable, str(REPO / "benchmarks" / f"{name}.py"), "--smoke", "--out", str(out), *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    try:
        stdout, stderr = process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        stdout, stderr = "", f"timed out after {timeout_s} s"
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.communicate()
    assert process.returncode == 0, f"{name} failed (exit {process.returncode}):\n{stdout[-3000:]}\n{stderr[-3000:]}"
    result = json.loads(out.read_text())
    assert result["benchmark"] == name and result["smoke"] is True
    assert result["machine"]["cpus"] >= 1 and result["machine"]["cpu"]
    return result


def finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def finite_positive(value: Any) -> bool:
    return finite(value) and value > 0
