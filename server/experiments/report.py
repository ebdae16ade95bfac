"""`powersteer report`: the paper's conditions 1–3 on the simulated bike, no server needed.

Runs the batch engine (server/experiments/pooled.py) exactly as `POST /api/experiments` does
with "realtime": false, from the server's start-up configuration (its defaults, or the settings
in the environment): each condition on a fresh simulated bike at rest, a pure function of its
spec, so the rows equal those of the same request over REST. Five rows:

    1, 2                       assist off, no load and 10 kg
    3, default tuning          the shipped DOB (target J_T = J_H + J_M, ω_c 3 Hz): stable over the
                               whole envelope, and it barely assists
    3, the paper's DOB         ω_c 8 Hz, target Table I's empty handlebar: the guard refuses it (it
                               is unstable on the empty seat); run forced, it limit-cycles against
                               the sticking tyre until the loop's oscillation monitor ends it
    3, torque-sensor K_p = 1   Section III's law: it brings condition 3 back on this bike

It prints the paper's ranges beside the simulated ones with a verdict per condition, the guard's
verdict and how each run ended, and writes the run (MCAP, CSV, comparison.png, experiment.json)
under --out/<run id>/. Then the slalom at 3 and 5 m/s with 10 kg (`server.experiments.slalom_study`):
the unloaded and the loaded bike with the assist off, the bicycle law without a torque sensor, the
torque-sensor law K_p = 1, and the share of the toddler's extra rider torque each law removes.
"""

from __future__ import annotations

import argparse
import dataclasses
import secrets
from datetime import datetime, UTC
from pathlib import Path
from typing import Any

from controller.conditions import PAPER_RANGES_NM, ConditionSpec, named_condition, within
from server.experiments.analysis import WITHIN_TOL_NM

DEFAULT_OUT = Path("out/report")
PAPER_OMEGA_C_HZ = 8.0
"""The paper's cut-off (its Section VI experiments)."""


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = subparsers.add_parser("report", help="run conditions 1-3 in the simulator and compare with the paper")
    p.add_argument("--duration-s", type=float, default=12.0, help="simulated seconds per condition (first 2 s not analysed)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (run data + comparison.png)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: one per CPU)")
    return p


def report_conditions(duration_s: float) -> list[ConditionSpec]:
    """The report's rows (module docstring)."""
    from controller.assist import AssistConfig

    paper = AssistConfig().with_paper_target()
    paper_law = {"target_inertia_kgm2": paper.target_inertia_kgm2, "target_damping_nms_per_rad": paper.target_damping_nms_per_rad,
                 "q_lead": paper.q_lead, "injected_damping_nms_per_rad": paper.injected_damping_nms_per_rad}
    return [
        named_condition("1", duration_s=duration_s),
        named_condition("2", duration_s=duration_s),
        named_condition("3", duration_s=duration_s),
        named_condition("3", duration_s=duration_s, omega_c_hz=PAPER_OMEGA_C_HZ, law=paper_law),
        named_condition("3", duration_s=duration_s, assist_mode="proportional", proportional_gain=1.0),
    ]


def run_report(duration_s: float = 12.0, out: Path = DEFAULT_OUT, seed: int = 0, workers: int | None = None) -> dict[str, Any]:
    """Run the report's conditions in worker processes; the run's status body (as GET /api/experiments/{id})
    with `guard`: the stability guard's verdict per condition."""
    from server.api.lifespan import initial_configs
    from server.api.settings import Settings
    from server.experiments.offline import resolve
    from server.experiments.pool import SimPool
    from server.experiments.pooled import PooledRunner
    from server.experiments.runs import ExperimentRun, iso, software
    from server.loop.changes import config_dict
    from server.loop.verdict import judge

    base, limits = initial_configs(Settings())
    specs = report_conditions(duration_s)
    conditions = [resolve(spec, base, limits, seed) for spec in specs]
    run_id = f"{datetime.now(UTC):%Y%m%d-%H%M%S}-{secrets.token_hex(3)}"
    run = ExperimentRun(run_id=run_id, run_dir=Path(out) / run_id, specs=specs, kind="report", realtime=False,
                        force=True, request={"command": "powersteer report", "duration_s": duration_s, "seed": seed},
                        seed=seed, engine="batch")
    run.resolved = [c.as_dict() for c in conditions]
    verdicts = [judge(c.config) for c in conditions]  # the rows are run whatever it says: the report shows it
    metadata = {"run_id": run_id, "kind": "report", "engine": "batch", "conditions": [s.as_dict() for s in specs],
                "request": run.request, "backend": "sim", "mass_is_label": False, "sample_hz": base.sample_hz,
                "software": software(), "start_time_utc": iso(run.started_wall),
                "config_before": config_dict(base, limits, None, False), "sim_before": None}
    pool = SimPool(workers)
    try:
        run.status = "running"
        PooledRunner(pool).run(run, metadata, conditions)
    finally:
        pool.close()
    body = run.status_dict()
    body["guard"] = [{"stable": v.stable, "describe": v.describe()} for v in verdicts]
    body["slalom"] = [_slalom_row(speed) for speed in SLALOM_SPEEDS_M_S]
    if body["status"] == "done":
        png = run.run_dir / "comparison.png"
        (Path(out) / "comparison.png").write_bytes(png.read_bytes())
    return body


SLALOM_SPEEDS_M_S = (3.0, 5.0)
SLALOM_LOAD_KG = 10.0


def _slalom_row(speed_m_s: float) -> dict[str, Any]:
    """One speed of the report's slalom table (plain data for the JSON body)."""
    from server.experiments.slalom_study import study_row

    row = study_row(speed_m_s, SLALOM_LOAD_KG)
    bikes = {name: dataclasses.asdict(row[name]) for name in ("unloaded", "loaded", "bicycle", "sensor")}
    return {"speed_m_s": speed_m_s, "mass_kg": SLALOM_LOAD_KG, **bikes,
            "bicycle_removed": row["bicycle_removed"], "sensor_removed": row["sensor_removed"]}


def format_slalom(rows: list[dict[str, Any]]) -> list[str]:
    """The slalom table's lines: rider-torque RMS (N·m) of the four bikes and the share each law removes."""
    lines = ["", f"slalom, {SLALOM_LOAD_KG:g} kg, rider torque RMS N·m: {'speed':>6} {'unloaded':>9} {'loaded':>8} "
             f"{'bicycle law (no sensor)':>24} {'torque sensor K_p 1':>20}"]
    for r in rows:
        def cell(bike: dict[str, Any], removed: float | None = None) -> str:
            text = f"{bike['rider_torque_rms_nm']:.2f}" + (" safe state" if bike["safe_state_entered"] else "")
            return text + (f" ({100 * removed:.0f} % removed)" if removed is not None else "")
        lines.append(f"{'':<41}{r['speed_m_s']:>4g} m/s {cell(r['unloaded']):>9} {cell(r['loaded']):>8} "
                     f"{cell(r['bicycle'], r['bicycle_removed']):>24} {cell(r['sensor'], r['sensor_removed']):>20}")
    lines.append("(each a fresh rolling bike through the batch engine; 'removed': of the toddler's extra torque, loaded − unloaded)")
    return lines


def _ended(c: dict[str, Any]) -> str:
    if c.get("safe_state_entered"):
        return f"safe state: {c.get('safe_state_cause')}"
    return "ran through"


def format_report(body: dict[str, Any]) -> str:
    """The table: paper range, simulated range, assist peak, guard, how it ended, verdict per condition."""
    summary = body.get("summary") or {}
    conds = summary.get("conditions") or []
    guards = body.get("guard") or []
    lines = [f"run {body.get('id')}: status {body.get('status')}" + (f" ({body.get('error')})" if body.get("error") else ""),
             "", f"{'condition':<58} {'paper N·m':>13} {'simulated N·m':>16} {'|T_M| pk':>8}  {'guard':<8} {'ended':<22} verdict"]
    ref1 = None
    for i, c in enumerate(conds):
        rng = c.get("rider_torque_range_nm")
        name = c.get("name")
        label = c.get("label", name)
        paper = PAPER_RANGES_NM.get(name)
        paper_s = f"{paper[0]:+.0f} … {paper[1]:+.0f}" if paper else "—"
        if name == "3":
            paper_s = "within cond 1"
        sim_s = f"{rng[0]:+.2f} … {rng[1]:+.2f}" if rng else "—"
        peak = (c.get("assist_torque_nm") or {}).get("peak")
        if name == "1" and rng:
            ref1 = (rng[0], rng[1])
        verdict = ""
        if rng and name in ("1", "2") and paper:
            d_lo, d_hi = rng[0] - paper[0], rng[1] - paper[1]
            ok = abs(d_lo) <= 1.0 and abs(d_hi) <= 1.0
            verdict = f"{'reproduced' if ok else 'NOT reproduced'} (min {d_lo:+.2f}, max {d_hi:+.2f} N·m from the paper's; rule ±1 N·m)"
        elif rng and name == "3":
            ref = ref1 or PAPER_RANGES_NM["1"]
            ok = within((rng[0], rng[1]), ref, WITHIN_TOL_NM)
            verdict = (f"{'REPRODUCED' if ok else 'NOT reproduced'}: {'inside' if ok else 'outside'} condition 1's "
                       f"{ref[0]:+.2f} … {ref[1]:+.2f} (± {WITHIN_TOL_NM})")
        guard_s = ("stable" if guards[i]["stable"] else "REFUSED") if i < len(guards) else "—"
        peak_s = "—" if peak is None else f"{peak:.2f}"
        lines.append(f"{label:<58} {paper_s:>13} {sim_s:>16} {peak_s:>8}  {guard_s:<8} {_ended(c):<22} {verdict}")
    lines += ["", "Each row: a fresh simulated bike at rest (a pure function of the condition, the configuration and the",
              "seed), the rider holding the bar 1.5 s, the law on 0.4 s before the rider starts, 2 s settle not analysed;",
              "limiter |T_M| ≤ 5 N·m, 200 N·m/s (server defaults). guard: the stability guard of PATCH /api/config",
              "(REFUSED rows are run anyway, forced, to show what the guard protects from)."]
    if body.get("slalom"):
        lines += format_slalom(body["slalom"])
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    body = run_report(args.duration_s, args.out, args.seed, args.workers)
    print(format_report(body))
    print(f"\ncomparison figure: {Path(args.out) / 'comparison.png'}; run data (MCAP, CSV, experiment.json) in {Path(args.out)}/{body.get('id')}/")
    return 0 if body.get("status") == "done" else 1
