"""Run every benchmark one after the other (never two at once: they would measure each other).

    python benchmarks/run_all.py [--smoke] [--only NAME ...]

Each writes artifacts/benchmarks/<name>.json; at the end a table of every bar (met / NOT MET).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import DEFAULT_OUT_DIR, REPO, parser

BENCHMARKS: dict[str, list[str]] = {
    "controller_tick": [],
    "batch_sim": [],
    "sweep_throughput": [],
    "loop_under_load": [],
    "can_path": [],
    "view_traffic": [],
    "recording_cost": [],
    "experiment_overhead": [],
}
"""Name → extra arguments of the full run (the issue's sizes are each benchmark's defaults)."""


def main() -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=None, choices=list(BENCHMARKS))
    args = ap.parse_args()
    out_dir = args.out or DEFAULT_OUT_DIR
    failed: list[str] = []
    rows: list[str] = []
    for name in args.only or BENCHMARKS:
        out = out_dir / f"{name}.json"
        cmd = [sys.executable, str(REPO / "benchmarks" / f"{name}.py"), "--out", str(out)]
        cmd += ["--smoke"] if args.smoke else BENCHMARKS[name]
        print(f"$ {' '.join(cmd[1:])}", flush=True)
        t0 = time.monotonic()
        if subprocess.run(cmd, cwd=REPO).returncode != 0:
            failed.append(name)
            continue
        result = json.loads(out.read_text())
        for bar in result["bars"]:
            verdict = "not judged" if result["smoke"] else {True: "met", False: "NOT MET", None: "n/a"}[bar["met"]]
            measured = "—" if bar["measured"] is None else f"{bar['measured']:.4g}"
            rows.append(f"{name:20s} {bar['name']:58s} {measured:>10s} {bar['op']} {bar['limit']:g} {bar['unit']:5s} {verdict}")
        print(f"  ({time.monotonic() - t0:.0f} s)", flush=True)
    print("\n# bars" + (" (smoke: not judged)" if args.smoke else ""))
    print("\n".join(rows))
    if failed:
        print(f"failed: {failed}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
