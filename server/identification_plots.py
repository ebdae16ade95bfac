"""PNG figures of an identification run: the paper's Fig 7 (spring twist against torque) and a
measured frequency response against the identified model.

Rendering only: the data come from `controller.identification` (a fit's diagnostics). The
figures are drawn on a `matplotlib.figure.Figure` with the Agg canvas, not through pyplot, so
they can be rendered from any thread without matplotlib's global state.
"""

from __future__ import annotations

import io
from typing import Any
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

COHERENCE_TRUSTED = 0.9
"""Measured points at or above this coherence are drawn solid, the others faded."""


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    return buffer.getvalue()


def twist_plot_png(spring_diagnostics: Mapping[str, Any], k: Mapping[str, Any]) -> bytes:
    """Fig 7: spring torque against twist θ_M − θ_H, with the two fitted lines (one per ramp
    direction, 2·f_M apart) and the residual below.

    Args:
        spring_diagnostics: `fit_spring(...).diagnostics` (its "plot" arrays: torque_nm, twist_rad,
            fitted_twist_rad, used, direction).
        k: the identified stiffness, {"value", "ci95"} in N·m/rad.
    """
    plot = spring_diagnostics["plot"]
    torque = np.asarray(plot["torque_nm"], dtype=float)
    twist_deg = np.degrees(np.asarray(plot["twist_rad"], dtype=float))
    fitted_deg = np.degrees(np.asarray(plot["fitted_twist_rad"], dtype=float))
    used = np.asarray(plot["used"], dtype=bool)
    fig = Figure(figsize=(7.5, 6.5))
    ax, ax_res = fig.subplots(2, 1, gridspec_kw={"height_ratios": [3, 1]})
    ax.plot(twist_deg[~used], torque[~used], ".", ms=2, color="0.7", label="motor stuck after a reversal (not fitted)")
    ax.plot(twist_deg[used], torque[used], ".", ms=2, color="tab:blue", label="measured")
    direction = np.asarray(plot["direction"], dtype=float)
    for sign, label in ((1.0, "fit (one line per ramp direction)"), (-1.0, None)):
        sel = np.nonzero(used & (direction == sign))[0]
        sel = sel[np.argsort(torque[sel])]
        if sel.size:
            ax.plot(fitted_deg[sel], torque[sel], "-", color="tab:red", lw=1.2, label=label)
    lo, hi = k["ci95"]
    ax.set_title(f"Spring: k = {k['value']:.4g} N·m/rad (95 %: {lo:.4g} … {hi:.4g}), "
                 f"R² = {spring_diagnostics['r_squared']:.5f}")
    ax.set_xlabel("twist angle θ_M − θ_H (deg)")
    ax.set_ylabel("motor torque T_M (N·m)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    residual_mrad = 1000.0 * np.radians(twist_deg - fitted_deg)
    ax_res.plot(torque[used], residual_mrad[used], ".", ms=2, color="tab:blue")
    ax_res.axhline(0.0, color="k", lw=0.8)
    ax_res.set_xlabel("motor torque T_M (N·m)")
    ax_res.set_ylabel("residual (mrad)")
    ax_res.grid(True, alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def frequency_response_png(responses: Sequence[Mapping[str, Any]], title: str = "Measured frequency response against the identified model") -> bytes:
    """Bode magnitude, phase and coherence of one or more measured responses (markers, faded where
    the coherence is below `COHERENCE_TRUSTED`) beside their models (lines).

    Args:
        responses: dicts as `controller.identification` builds them (label, f_hz, measured
            {mag_db, phase_deg}, coherence, model {mag_db, phase_deg}), e.g. the handlebar fit's
            "frequency_response" and `motor_to_handlebar_response(...)` for the running and the
            identified parameter set.
    """
    fig = Figure(figsize=(8.0, 7.5))
    ax_mag, ax_phase, ax_coh = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [3, 3, 1.2]})
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:purple")
    for response, colour in zip(responses, colours):
        f = np.asarray(response["f_hz"], dtype=float)
        coherence = np.asarray(response["coherence"], dtype=float)
        trusted = coherence >= COHERENCE_TRUSTED
        label = response.get("label", "")
        for ax, key in ((ax_mag, "mag_db"), (ax_phase, "phase_deg")):
            measured = np.asarray(response["measured"][key], dtype=float)
            model = np.asarray(response["model"][key], dtype=float)
            if key == "phase_deg":  # both on the same branch (unwrapping may differ by 360°)
                measured = measured - 360.0 * np.round((measured - model) / 360.0)
            ax.plot(f[trusted], measured[trusted], "o", ms=3, color=colour, label=f"{label} measured" if key == "mag_db" else None)
            ax.plot(f[~trusted], measured[~trusted], "o", ms=3, color=colour, alpha=0.25)
            ax.plot(f, model, "-", color=colour, lw=1.3, label=f"{label} model" if key == "mag_db" else None)
        ax_coh.plot(f, coherence, "-", color=colour, lw=1.0)
    ax_mag.set_xscale("log")
    ax_mag.set_ylabel("magnitude (dB rad/N·m)")
    ax_phase.set_ylabel("phase (deg)")
    ax_coh.set_ylabel("coherence")
    ax_coh.set_ylim(0.0, 1.05)
    ax_coh.axhline(COHERENCE_TRUSTED, color="0.5", lw=0.8, ls="--")
    ax_coh.set_xlabel("frequency (Hz)")
    for ax in (ax_mag, ax_phase, ax_coh):
        ax.grid(True, which="both", alpha=0.3)
    ax_mag.legend(fontsize=8)
    ax_mag.set_title(title)
    fig.tight_layout()
    return _png(fig)
