"""Helpers for the benchmark smoke tests: run a benchmark with --smoke in a fresh interpreter.

These tests check that every benchmark still runs and writes a well-formed result; they never
judge a figure against its bar (timing is measured by the benchmarks, not asserted by tests).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]


def run_smoke(name: str, tmp_path: Path, timeout_s: float = 180.0, *extra: str) -> dict[str, Any]:
    """Run benchmarks/<name>.py --smoke and return its JSON result (fails the test on a non-zero exit)."""
    out = tmp_path / f"{name}.json"
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / f"{name}.py"), "--smoke", "--out", str(out), *extra],
        cwd=REPO, capture_output=True, text=True, timeout=timeout_s,
    )
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    result = json.loads(out.read_text())
    assert result["benchmark"] == name and result["smoke"] is True
    assert result["machine"]["cpus"] >= 1 and result["machine"]["cpu"]
    return result


def finite_positive(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0
