"""`powersteer reproduce`: regenerate the paper's Fig 13 (Bode) and Figs 14–15 (50 s simulation).

Writes PNG figures and the CSV data behind them, plus `summary.json` with the stability
verdicts of the configuration used, into `--out`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Any, cast

import numpy as np

from controller.analysis import frequency_response, highest_stable_omega_c_hz, margins, matching_band_hz, stability
from dataclasses import replace
from controller.assist import AssistConfig, AssistMode
from controller.linear_sim import simulate, sine_torque
from controller.params import SpringType, default_params
from controller.qfilter import QVariant


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    parser = subparsers.add_parser("reproduce", help="regenerate the paper's Figs 13-15 (PNG + CSV)")
    parser.add_argument("--out", type=Path, default=Path("out/reproduce"), help="output directory")
    parser.add_argument("--omega-c-hz", type=float, default=AssistConfig().omega_c_hz, help="cut-off of Q(s), Hz")
    parser.add_argument("--spring", choices=[s.value for s in SpringType], default="B")
    parser.add_argument("--q-variant", choices=[v.value for v in QVariant], default=QVariant.BUTTERWORTH.value)
    parser.add_argument("--duration-s", type=float, default=50.0)
    parser.add_argument("--torque-amplitude-nm", type=float, default=0.02)
    parser.add_argument("--torque-freq-hz", type=float, default=0.2)
    return parser


def run(args: argparse.Namespace) -> int:
    config = AssistConfig(
        plant=default_params(args.spring),
        omega_c_hz=args.omega_c_hz,
        q_variant=args.q_variant,
        mode=AssistMode.DOB,
    )
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f_hz = np.logspace(-2, 2, 400)
    # declared dict[str, object]: "f_hz" holds the frequencies, every other key a Bode curve's dict of lists
    bode = cast(dict[str, Any], frequency_response(config, f_hz))
    with open(out / "fig13_bode.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        keys = ["ideal", "with_mass", "closed_loop", "closed_loop_discrete"]
        writer.writerow(["f_hz"] + [f"{k}_{q}" for k in keys for q in ("mag_db", "phase_deg")])
        for i, f in enumerate(bode["f_hz"]):
            writer.writerow([f] + [bode[k][q][i] for k in keys for q in ("mag_db", "phase_deg")])
    fig, (ax_mag, ax_ph) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    styles = {"ideal": ("G_R (no mass)", "-"), "with_mass": ("G_H (10 kg)", ":"), "closed_loop": ("closed loop (8)", "--"),
              "closed_loop_discrete": ("closed loop, discrete as run", "-.")}
    for key, (label, ls) in styles.items():
        ax_mag.semilogx(f_hz, bode[key]["mag_db"], ls, label=label)
        ax_ph.semilogx(f_hz, bode[key]["phase_deg"], ls, label=label)
    ax_mag.set_ylabel("gain [dB]")
    ax_ph.set_ylabel("phase [deg]")
    ax_ph.set_xlabel("frequency [Hz]")
    ax_mag.set_title(f"Fig 13: θ_H/T_H′, ω_c = {config.omega_c_hz:g} Hz, spring {args.spring}")
    ax_mag.legend(fontsize=8)
    for ax in (ax_mag, ax_ph):
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fig13_bode.png", dpi=120)
    plt.close(fig)

    run_ = simulate(config, args.duration_s, sine_torque(args.torque_amplitude_nm, args.torque_freq_hz))
    columns = {
        "t_s": run_.t_s,
        "rider_torque_nm": run_.rider_torque_nm,
        "theta_ideal_rad": run_.theta_ideal_rad,
        "theta_loaded_rad": run_.theta_loaded_rad,
        "theta_assisted_rad": run_.theta_assisted_rad,
        "motor_torque_nm": run_.motor_torque_nm,
        "rider_torque_est_nm": run_.rider_torque_est_nm,
    }
    with open(out / "fig14_15_simulation.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(list(columns))
        writer.writerows(np.column_stack(list(columns.values())).tolist())
    _time_plot(out / "fig14_angle.png", "Fig 14: steering angle", "θ_H [deg]", run_.t_s, [
        (np.degrees(run_.theta_ideal_rad), "-", "no toddler (G_R)"),
        (np.degrees(run_.theta_loaded_rad), "-", "with toddler, no assist (G_H)"),
        (np.degrees(run_.theta_assisted_rad), "-", "with toddler, DOB assist"),
    ])
    _time_plot(out / "fig15_torque.png", "Fig 15: torques", "torque [N·m]", run_.t_s, [
        (run_.motor_torque_nm, "-", "assist motor torque T_M"),
        (run_.rider_torque_nm, ":", "rider torque T_H"),
        (run_.rider_torque_est_nm, "--", "estimated T̂_H"),
    ])

    sweep_rows = []
    for spring in ("A", "B"):
        for fc in (2.0, 5.0, 8.0, 10.0, 15.0, 20.0, 25.0, 50.0, 100.0):
            cfg = replace(config, omega_c_hz=fc).with_spring(spring)
            rep = stability(cfg)
            sweep_rows.append({
                "spring": spring, "omega_c_hz": fc,
                "continuous_stable": rep["continuous"].stable, "discrete_stable": rep["discrete"].stable,
                "discrete_max_abs_z": 1.0 - rep["discrete"].stability_margin,
                "least_stable_freq_hz": rep["discrete"].least_stable_freq_hz,
                "match_band_1db_10deg_hz": matching_band_hz(cfg),
            })
    with open(out / "stability_sweep.csv", "w", newline="") as fh:
        sweep_writer = csv.DictWriter(fh, fieldnames=list(sweep_rows[0]))
        sweep_writer.writeheader()
        sweep_writer.writerows(sweep_rows)
    thresholds = {
        spring: {
            "continuous": highest_stable_omega_c_hz(config.with_spring(spring), discrete=False),
            "discrete": highest_stable_omega_c_hz(config.with_spring(spring), discrete=True),
        }
        for spring in ("A", "B")
    }
    reports = stability(config)
    mg = margins(config, discrete=True)
    settle_s = min(10.0, 0.5 * args.duration_s)
    settled = run_.t_s > settle_s
    summary = {
        "config": {"omega_c_hz": config.omega_c_hz, "spring": args.spring, "q_variant": config.q_variant.value,
                   "sample_hz": config.sample_hz, "discretization": config.discretization},
        "stability": {name: {"stable": r.stable, "least_stable": r.least_stable, "stability_margin": r.stability_margin,
                             "least_stable_freq_hz": r.least_stable_freq_hz} for name, r in reports.items()},
        "margins_discrete": mg.__dict__,
        "highest_stable_omega_c_hz": thresholds,
        "match_band_1db_10deg_hz": matching_band_hz(config),
        "simulation": {
            "theta_assisted_peak_deg": float(np.degrees(np.max(np.abs(run_.theta_assisted_rad)))),
            "theta_ideal_peak_deg": float(np.degrees(np.max(np.abs(run_.theta_ideal_rad)))),
            "theta_loaded_peak_deg": float(np.degrees(np.max(np.abs(run_.theta_loaded_rad)))),
            "estimate_rms_error_nm_after_settling": float(np.sqrt(np.mean((run_.rider_torque_est_nm - run_.rider_torque_nm)[settled] ** 2))),
            "finite": bool(np.all(np.isfinite(run_.theta_assisted_rad))),
        },
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    print(json.dumps(summary, indent=2, default=_json_default))
    print(f"wrote {sorted(p.name for p in out.iterdir())} to {out}")
    return 0


def _time_plot(path: Path, title: str, ylabel: str, t_s: np.ndarray, series: list[tuple[np.ndarray, str, str]]) -> None:
    """One time-series figure (x: time in s) saved as PNG; series are (values, line style, label)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for values, style, label in series:
        ax.plot(t_s, values, style, label=label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _json_default(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    raise TypeError(type(value))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="powersteer")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
