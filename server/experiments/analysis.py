"""What an experiment run means: per-condition summaries, verdicts against the paper, the
comparison figure (the paper's Fig 21 layout) and the measured-vs-model frequency response.

Everything here works on recorded arrays (rows in `controller.telemetry.FIELDS` order) after the
run; nothing touches the loop. Units: angles rad in, degrees in the summaries where named
`_deg`; torques N·m; frequencies Hz.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from controller.analysis import frequency_response
from controller.assist import AssistConfig
from controller.conditions import PAPER_RANGES_NM, ConditionSpec, torque_chirp, within
from controller.run_analysis import measured_frequency_response, summarize_run
from controller.telemetry import FIELDS

Rows = NDArray[np.float64]

PAPER_TOL_NM = 1.0
"""Conditions 1 and 2 'match the paper' when the simulated min and max are within this of the paper's, N·m."""
WITHIN_TOL_NM = 0.25
"""Condition 3 is 'back within condition 1's range' when inside it widened by this, N·m."""
FRF_COHERENCE_MIN = 0.9
"""Points of the measured frequency response trusted for comparison (coherence above this)."""

_IDX = {name: i for i, name in enumerate(FIELDS)}


def columns(rows: Rows) -> dict[str, NDArray[np.float64]]:
    """The rows as one array per `FIELDS` name."""
    return {name: rows[:, i] for name, i in _IDX.items()}


def analysed_rows(spec: ConditionSpec, rows: Rows, t0_s: float) -> Rows:
    """Rows of a condition after its settle time (t_s ≥ t0 + settle_s, ≤ t0 + duration_s)."""
    t = rows[:, _IDX["t_s"]]
    keep = (t >= t0_s + spec.settle_s - 1e-9) & (t <= t0_s + spec.duration_s + 1e-9)
    return rows[keep]


def target_theta_rad(spec: ConditionSpec, t_s: NDArray[np.float64], t0_s: float) -> NDArray[np.float64] | None:
    """The simulated rider's aim at each t_s (rad) — the same function SimBike's rider tracks —
    or None for a rider who aims at no angle (an open-loop torque, the slalom's balancing rider)."""
    from hwio.rider import Rider, RiderImpedance

    rider = Rider(spec.rider_profile, {**dict(spec.rider_params), "t0_s": t0_s}, RiderImpedance())
    return rider.aims_rad(t_s)


def condition_summary(spec: ConditionSpec, rows: Rows, t0_s: float, *, simulated: bool) -> dict[str, Any]:
    """summarize_run of the analysed part of a condition, plus its ranges and the paper's.

    `simulated`: the rider is the simulated one (so its aim is known for angle tracking).
    """
    part = analysed_rows(spec, rows, t0_s)
    if part.shape[0] < 2:
        return {"name": spec.name, "label": spec.label, "n_samples": int(part.shape[0]), "error": "no samples recorded"}
    cols = columns(part)
    target = target_theta_rad(spec, cols["t_s"], t0_s) if simulated else None
    summary = summarize_run(cols, target)
    rider = summary["rider_torque_nm"]
    assert isinstance(rider, dict)
    out: dict[str, Any] = {"name": spec.name, "label": spec.label, "mass_kg": spec.mass_kg, "assist_mode": spec.assist_mode}
    out.update(summary)
    out.setdefault("tracking_error_deg", None)  # no known aim (a person, or an open-loop torque rider)
    out["rider_torque_range_nm"] = [rider["min"], rider["max"]] if rider["min"] is not None else None
    out["paper_range_nm"] = list(PAPER_RANGES_NM[spec.name]) if spec.name in PAPER_RANGES_NM else None
    return out


def verdicts(summaries: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One verdict per named condition 1/2/3 of a run (others: none), with the rule applied.

    1, 2: the simulated range matches the paper's when min and max are both within PAPER_TOL_NM.
    3: reproduced when its range lies within condition 1's (the simulated condition 1 of the same
    run if there is one, else the paper's) widened by WITHIN_TOL_NM.
    """
    by_name = {s["name"]: s for s in summaries if s.get("rider_torque_range_nm")}
    out: list[dict[str, Any]] = []
    for s in summaries:
        rng = s.get("rider_torque_range_nm")
        name = s.get("name")
        if rng is None or name not in PAPER_RANGES_NM:
            out.append({"name": name, "verdict": None, "rule": None})
            continue
        if name in ("1", "2"):
            paper = PAPER_RANGES_NM[name]
            ok = abs(rng[0] - paper[0]) <= PAPER_TOL_NM and abs(rng[1] - paper[1]) <= PAPER_TOL_NM
            out.append({"name": name, "verdict": "matches the paper" if ok else "differs from the paper", "ok": ok,
                        "rule": f"min and max within ±{PAPER_TOL_NM} N·m of the paper's {paper[0]:+g}…{paper[1]:+g}"})
        else:
            ref = tuple(by_name["1"]["rider_torque_range_nm"]) if "1" in by_name else PAPER_RANGES_NM["1"]
            src = "simulated condition 1" if "1" in by_name else "the paper's condition 1"
            ok = within((rng[0], rng[1]), (ref[0], ref[1]), WITHIN_TOL_NM)
            out.append({"name": name, "verdict": "back within condition 1's range" if ok else "NOT back within condition 1's range",
                        "ok": ok, "rule": f"within {src} {ref[0]:+.2f}…{ref[1]:+.2f} N·m ± {WITHIN_TOL_NM}"})
    return out


def comparison_png(path: Path, segments: Sequence[tuple[str, Rows, float]]) -> Path:
    """The paper's Fig 21 layout: handlebar angle and rider torque of each condition overlaid
    against the time since the condition started. `segments` = (label, rows, t0_s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_a, ax_t) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for label, rows, t0 in segments:
        if rows.shape[0] == 0:
            continue
        t = rows[:, _IDX["t_s"]] - t0
        ax_a.plot(t, np.degrees(rows[:, _IDX["theta_h_rad"]]), lw=1.0, label=label)
        ax_t.plot(t, rows[:, _IDX["rider_torque_nm"]], lw=1.0, label=label)
    ax_a.set_ylabel("handlebar angle θ_H (deg)")
    ax_t.set_ylabel("rider torque T_H (N·m)")
    ax_t.set_xlabel("time since condition start (s)")
    for ax in (ax_a, ax_t):
        ax.grid(True, alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8, loc="upper right")
    ax_a.set_title("Conditions compared (cf. the paper's Fig 21)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _finite_list(values: Any) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in values]


def motor_disturbance_response(config: AssistConfig, f_hz: NDArray[np.float64], plant: Any) -> NDArray[np.complex128]:
    """θ_H/d of the discrete loop as run when a torque d is added to T_M after the law (the
    controller commits only its own command, so d reaches the plant alone), at f_hz (Hz)."""
    from controller.analysis import closed_loop
    from controller.models import plant_state_space, zoh

    loop = closed_loop(config, discrete=True, actual_plant=plant)
    ap, bp, _, _ = plant_state_space(plant)
    n = ap.shape[0]
    _, bd = zoh(ap, bp[:, 0:1], config.dt_s)  # the drive holds T_M over the period, as closed_loop's plant
    b = np.zeros(loop.A.shape[0])
    b[:n] = bd[:, 0]
    c = loop.C[0]
    eye = np.eye(loop.A.shape[0])
    z = np.exp(2j * np.pi * np.asarray(f_hz, dtype=float) * config.dt_s)
    return np.array([c @ np.linalg.solve(zk * eye - loop.A, b) for zk in z])


def frequency_response_result(
    spec: ConditionSpec, rows: Rows, t0_s: float, config: AssistConfig, f_max_hz: float | None = None
) -> dict[str, Any]:
    """Measured closed-loop θ_H/T_H (H1 from the torque-sensor channel to θ_H) beside the model's
    discrete loop as run, on the Welch frequency grid up to `f_max_hz` (default 2·f1).

    The model is `controller.analysis.frequency_response(config, f, actual_plant)` with the
    handlebar of the condition's mass (`closed_loop_discrete`). `band` lists the frequencies
    inside [f0, f1] with coherence > FRF_COHERENCE_MIN, and the largest deviations there.
    """
    assert spec.excitation is not None
    exc = spec.excitation
    part = analysed_rows(spec, rows, t0_s)
    assist_path = spec.injection == "assist"
    if assist_path:
        # the injected torque is known exactly: the chirp at each tick's time
        x = np.array([torque_chirp(float(t) - t0_s, **exc.params()) for t in part[:, _IDX["t_s"]]])
    else:
        x = part[:, _IDX["rider_torque_nm"]]
    y = part[:, _IDX["theta_h_rad"]]
    ok = np.isfinite(x) & np.isfinite(y)
    measured = measured_frequency_response(x[ok], y[ok], config.sample_hz, segment_s=exc.period_s)
    f = np.asarray(measured["f_hz"])
    top = f_max_hz if f_max_hz is not None else 2.0 * exc.f1_hz
    keep = f <= top
    f = f[keep]
    mag = np.asarray(measured["mag_db"])[keep]
    phase = np.asarray(measured["phase_deg"])[keep]
    coh = np.asarray(measured["coherence"])[keep]
    plant = config.plant.with_load_mass(spec.mass_kg) if hasattr(config.plant, "with_load_mass") else config.plant
    if assist_path:
        h = motor_disturbance_response(config, f, plant)
        model_mag = 20.0 * np.log10(np.abs(h))
        model_phase = np.degrees(np.unwrap(np.angle(h)))
        source = "θ_H / d of controller.analysis.closed_loop (discrete, ZOH plant) with d added to T_M after the law"
    else:
        model = frequency_response(config, f, actual_plant=plant)
        cl = model["closed_loop_discrete"]
        assert isinstance(cl, dict)
        model_mag = np.asarray(cl["mag_db"])
        model_phase = np.asarray(cl["phase_deg"])
        source = "controller.analysis.frequency_response closed_loop_discrete (loop as run, ZOH plant)"
    # The unwrapped phases may start a whole turn apart: compare modulo 360°.
    dphase = (phase - model_phase + 180.0) % 360.0 - 180.0
    phase_aligned = model_phase + dphase
    band = (f >= exc.f0_hz) & (f <= exc.f1_hz) & (coh > FRF_COHERENCE_MIN)
    dmag = mag - model_mag
    return {
        "f_hz": f.tolist(),
        "measured": {"mag_db": _finite_list(mag), "phase_deg": _finite_list(phase_aligned), "coherence": _finite_list(coh)},
        "model": {"mag_db": _finite_list(model_mag), "phase_deg": _finite_list(model_phase), "source": source},
        "excitation": exc.params(),
        "injection": spec.injection,
        "input": "injected motor torque d (the chirp)" if assist_path else "rider_torque_nm (torque sensor)",
        "output": "theta_h_rad",
        "band": {
            "f_hz": f[band].tolist(),
            "coherence_min": FRF_COHERENCE_MIN,
            "max_abs_mag_error_db": float(np.max(np.abs(dmag[band]))) if band.any() else None,
            "max_abs_phase_error_deg": float(np.max(np.abs(dphase[band]))) if band.any() else None,
        },
        "omega_c_hz": config.omega_c_hz,
        "assist_mode": config.mode.value,
        "mass_kg": spec.mass_kg,
    }
