"""A test campaign over REST: sweep the DOB cut-off ω_c, run condition 3 for each, print a table.

    python examples/campaign.py --url http://127.0.0.1:8000 --omega-c 2 4 8 12 --duration-s 12
    python examples/campaign.py --token "$TOKEN" --realtime      # paced: watch it in the live view

Each run: POST /api/experiments {"condition": "3", "omega_c_hz": …} → 202 + Location; poll the
Location until the status is final; read the summary. An ω_c the stability guard refuses (409)
is reported as such, not forced. The server restores its configuration after every run.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import httpx

FINAL = {"done", "failed", "cancelled", "interrupted"}


def run_condition_3(client: httpx.Client, omega_c_hz: float, duration_s: float, realtime: bool) -> dict[str, Any]:
    """One condition-3 run at ω_c (Hz); returns the final status body (or the refusal)."""
    r = client.post("/api/experiments", json={"condition": "3", "omega_c_hz": omega_c_hz,
                                              "duration_s": duration_s, "realtime": realtime})
    if r.status_code == 409:
        return {"status": "refused", "error": r.json()["detail"]}
    r.raise_for_status()
    location = r.headers["Location"]
    while True:
        body: dict[str, Any] = client.get(location).json()
        if body["status"] in FINAL:
            return body
        time.sleep(0.2)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--token", default=None, help="bearer token, if the server needs one for writes")
    p.add_argument("--omega-c", type=float, nargs="+", default=[2.0, 4.0, 8.0, 12.0], help="ω_c values, Hz")
    p.add_argument("--duration-s", type=float, default=12.0, help="seconds per run")
    p.add_argument("--realtime", action="store_true", help="paced runs (default: free-running, sim only)")
    args = p.parse_args(argv)
    headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
    print(f"{'ω_c Hz':>7} {'status':>9} {'T_H min':>8} {'T_H max':>8} {'T_H rms':>8} {'|T_M| pk':>9}  verdict")
    with httpx.Client(base_url=args.url, headers=headers, timeout=30.0) as client:
        for omega in args.omega_c:
            body = run_condition_3(client, omega, args.duration_s, args.realtime)
            summary = body.get("summary") or {}
            cond = (summary.get("conditions") or [{}])[0]
            rider = cond.get("rider_torque_nm") or {}
            assist = cond.get("assist_torque_nm") or {}
            verdict = (summary.get("verdicts") or [{}])[0].get("verdict") or body.get("error") or ""
            cells = [rider.get("min"), rider.get("max"), rider.get("rms"), assist.get("peak")]
            text = " ".join(f"{v:8.2f}" if isinstance(v, float) else f"{'—':>8}" for v in cells)
            print(f"{omega:7.1f} {body['status']:>9} {text}  {str(verdict)[:60]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
