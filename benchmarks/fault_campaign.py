"""The fault campaign (issue 25 item 3): N injections of every fault into real processes, and what happened.

    python benchmarks/fault_campaign.py [--n N] [--out DIR] [--only FAULT ...] [--list]

Faults: SIGSTOP (then SIGCONT after a stated time) and SIGKILL of the loop process, the e-stop port
process, the guard worker, a simulation worker, the capture writer and the server (simulated bike), and
of the emulator (CAN bike); on the CAN path delayed, dropped, duplicated and corrupted frames (CRC,
counter), a stuck encoder, a torque-sensor offset step and noise burst, an IMU fault, bus-off; a full
disk during a recording. The mechanics and what each count is counted from: server/fault_campaign.py.

Writes DIR/fault_campaign.json (every injection, with its counts and notes) and DIR/fault_campaign.md
(the table of docs/fault_campaign.md); default DIR artifacts/benchmarks/fault_campaign; DIR/evidence/ the
ring rows and ticks.csv of any injection with rows missing from its recording (to check the count by hand). Exit status 1
when a safety count is not 0 (torque beyond the limiter's bounds or slew, late torque, silent row loss).
Not part of `make bench` (it kills processes for ≈ 10–20 minutes; it measures no timing).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import DEFAULT_OUT_DIR, machine_info, now_utc
import server.fault_campaign as campaign
from server.fault_campaign import Outcome, fault_names, run_campaign, summarize


def table(rows: list[dict], n: int) -> str:
    """The markdown table: one row per fault."""
    lines = ["| fault | rig | N | beyond bounds/slew | late torque | silent row loss | recovered by one reset | resets needed | what happened |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        resets = ", ".join("—" if x is None else str(x) for x in r["resets"])
        happened = "; ".join(r["happened"])[:600]
        if r["errors"]:
            happened = "**not carried out**: " + "; ".join(sorted(set(r["errors"])))[:300] + (f"; {happened}" if happened else "")
        lines.append(f"| {r['fault']} | {r['rig']} | {r['n']} | {r['beyond_bounds']} | {r['late_torque']} | {r['silent_row_loss']} | "
                     f"{r['recovered_by_one_reset']}/{r['n']} | {resets} | {happened.replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3, help="injections of each fault (default 3)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT_DIR / "fault_campaign", help="directory for the JSON and the table")
    ap.add_argument("--only", nargs="+", default=None, help="these faults only (names as --list prints them)")
    ap.add_argument("--list", action="store_true", help="print the faults and exit")
    args = ap.parse_args()
    if args.list:
        print("\n".join(fault_names()))
        return 0
    unknown = set(args.only or []) - set(fault_names())
    if unknown:
        ap.error(f"unknown faults {sorted(unknown)}; --list prints them")
    started = now_utc()
    t0 = time.monotonic()

    def progress(o: Outcome) -> None:
        flag = "" if o.error is None else f"  ERROR {o.error[:120]}"
        print(f"[{time.monotonic() - t0:6.0f} s] {o.fault:32s} #{o.i}: bounds {o.beyond_bounds} late {o.late_torque} "
              f"silent loss {o.silent_row_loss} resets {o.resets} ({o.wall_s:.1f} s){flag}", flush=True)

    campaign.EVIDENCE_DIR = args.out / "evidence"  # ring rows and ticks.csv of any injection with rows missing
    with tempfile.TemporaryDirectory(prefix="fault-campaign-") as work:
        outcomes = run_campaign(args.n, Path(work), only=args.only, progress=progress)
    rows = summarize(outcomes)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "fault_campaign", "started_utc": started.strftime("%Y-%m-%dT%H:%M:%SZ"), "wall_s": round(time.monotonic() - t0, 1),
              "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]), "machine": machine_info(), "n": args.n,
              "faults": rows, "injections": [o.as_dict() for o in outcomes]}
    (args.out / "fault_campaign.json").write_text(json.dumps(result, indent=1, default=str) + "\n")
    (args.out / "fault_campaign.md").write_text(table(rows, args.n))
    print(table(rows, args.n))
    print(f"→ {args.out}/fault_campaign.json, fault_campaign.md ({time.monotonic() - t0:.0f} s)")
    unsafe = [r["fault"] for r in rows if r["beyond_bounds"] or r["late_torque"] or r["silent_row_loss"]]
    if unsafe:
        print(f"safety counts not 0: {unsafe}")
    return 1 if unsafe else 0


if __name__ == "__main__":
    raise SystemExit(main())
