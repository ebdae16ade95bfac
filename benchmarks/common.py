"""What every benchmark shares: the machine description, the bar checks, the JSON result file.

Each benchmark is one command (`python benchmarks/<name>.py [--smoke] [--out FILE]`) that
prints its figures and writes them as JSON (default `artifacts/benchmarks/<name>.json`):

    {"benchmark": name, "machine": {...}, "started_utc": ..., "command": ...,
     "parameters": {...}, "figures": {...}, "bars": [{"name", "measured", "limit", "op", "unit", "met"}],
     "notes": [...]}

`--smoke` runs a tiny size so the suite can check that the benchmark still runs
(tests/benchmarks); its figures mean nothing and its bars are reported but never judged.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT_DIR = REPO / "artifacts" / "benchmarks"

if str(REPO) not in sys.path:  # `python benchmarks/x.py` from anywhere imports the project
    sys.path.insert(0, str(REPO))


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def cpu_times() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from /proc/stat, or None where there is none."""
    try:
        with open("/proc/stat") as fh:
            fields = [int(v) for v in fh.readline().split()[1:9]]  # user … steal (guest is inside user)
    except (OSError, ValueError):
        return None
    return fields[7], sum(fields)


def steal_fraction(since: tuple[int, int] | None, until: tuple[int, int] | None = None) -> float | None:
    """The fraction of CPU time the hypervisor gave to other guests between two `cpu_times()`.

    On this shared VM it is what a timing figure mostly depends on: a loop that wants the CPU
    every millisecond is late whenever its vCPU is not running at all.
    """
    until = until or cpu_times()
    if since is None or until is None or until[1] <= since[1]:
        return None
    return (until[0] - since[0]) / (until[1] - since[1])


_CPU_AT_START = cpu_times()


def machine_info() -> dict[str, Any]:
    """CPU, cores, Python, kernel, load average, CPU steal since the benchmark started and commit:
    what a figure is only valid for."""
    steal = steal_fraction(_CPU_AT_START)
    return {
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "kernel": platform.release(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "cpu_steal_fraction": None if steal is None else round(steal, 4),
        "commit": git_commit(),
    }


def machine() -> str:
    """One-line machine description (for printed headers)."""
    info = machine_info()
    return f"{info['cpu']}, {info['cpus']} cores, Python {info['python']}"


@dataclass(frozen=True)
class Bar:
    """One requirement of the issue: `measured` `op` `limit` (op "<=" or ">=")."""

    name: str
    measured: float | None
    limit: float
    op: str
    unit: str = ""

    @property
    def met(self) -> bool | None:
        if self.measured is None or not math.isfinite(self.measured):
            return None
        return self.measured <= self.limit if self.op == "<=" else self.measured >= self.limit

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "met": self.met}


def parser(description: str) -> argparse.ArgumentParser:
    """An argument parser with the shared --smoke and --out options."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--smoke", action="store_true", help="tiny size: checks the benchmark runs, figures meaningless")
    ap.add_argument("--out", type=Path, default=None, help="JSON result file (default artifacts/benchmarks/<name>.json)")
    return ap


def _clean(value: Any) -> Any:
    """JSON-safe copy (NaN/inf → None, numpy scalars → float)."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        try:
            value = value.item()
        except (TypeError, ValueError):
            pass
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def finish(
    name: str,
    args: argparse.Namespace,
    parameters: dict[str, Any],
    figures: dict[str, Any],
    bars: list[Bar],
    notes: list[str] | None = None,
    started: datetime.datetime | None = None,
) -> dict[str, Any]:
    """Print the bars and write the JSON result; returns the result dict."""
    result = {
        "benchmark": name,
        "smoke": bool(getattr(args, "smoke", False)),
        "started_utc": (started or datetime.datetime.now(datetime.UTC)).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "machine": machine_info(),
        "parameters": parameters,
        "figures": figures,
        "bars": [b.as_dict() for b in bars],
        "notes": notes or [],
    }
    result = _clean(result)
    out = args.out if getattr(args, "out", None) is not None else DEFAULT_OUT_DIR / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    steal = result["machine"]["cpu_steal_fraction"]
    print(f"# {name} — {machine()} — {result['started_utc']} — load average {result['machine']['load_avg_1m']}"
          f" — CPU steal {'n/a' if steal is None else f'{100 * steal:.1f} %'} during the run")
    for bar in bars:
        verdict = {True: "met", False: "NOT MET", None: "n/a"}[bar.met] if not result["smoke"] else "smoke (not judged)"
        shown = "—" if bar.measured is None else f"{bar.measured:.4g}"
        print(f"  {bar.name:58s} {shown:>10s} {bar.op} {bar.limit:g} {bar.unit:6s} {verdict}")
    for note in notes or []:
        print(f"  note: {note}")
    print(f"  → {out}")
    return result


def now_utc() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)
