"""The stability guard's verdict on one configuration: the analysis, and the refusal it gives.

The guard accepts a configuration only if its discrete loop is stable on the free handlebar
(the paper's loop, `controller.analysis.discrete_stability`) and everywhere in the declared
envelope of the bike (`controller.robustness.robust_guard`: mass on the seat, tyre contact,
the rider's arms or hands off, both springs, a sample of delay), and — for the bicycle law, the
law meant for the road — everywhere in the rolling envelope (`controller.rolling_robustness`:
speed, load, arms, the load estimate's error, a sample of delay); otherwise `refusal` names the
least-stable pole, and the envelope point where it was found, unless forced. `guard` is the
analysis itself (`judge`); server/loop/stability_guard.py serves it cached and off the server's GIL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from controller.analysis import PoleReport, discrete_stability
from controller.assist import AssistConfig, AssistMode
from controller.robustness import DEFAULT_ENVELOPE, Envelope, RobustReport, robust_guard
from controller.rolling_robustness import RollingReport, rolling_guard
from server.errors import Unstable


def pole_detail(report: PoleReport, sample_hz: float | None) -> dict[str, Any]:
    """The least-stable pole of a report as plain data (z-plane or s-plane, and as Hz/damping)."""
    re, im = report.least_stable
    return {
        "pole": [re, im],
        "abs": math.hypot(re, im),
        "freq_hz": report.least_stable_freq_hz,
        "damping": report.least_stable_damping,
        "stability_margin": report.stability_margin,
        "plane": "z" if sample_hz else "s",
    }


@dataclass(frozen=True)
class GuardVerdict:
    """The guard's analysis of one configuration: the free handlebar and the envelope."""

    free: PoleReport
    robust: RobustReport
    rolling: RollingReport | None = None
    """The rolling envelope's verdict, for the bicycle law (None for the standstill laws)."""

    @property
    def stable(self) -> bool:
        return self.free.stable and self.robust.stable_everywhere and (self.rolling is None or self.rolling.stable_everywhere)

    def describe(self) -> str:
        """One line for a person: the least stable of the free handlebar and the envelope's worst point."""
        re, im = self.free.least_stable
        free = f"free handlebar |z| = {math.hypot(re, im):.6f} at {self.free.least_stable_freq_hz:.2f} Hz"
        worst = self.robust.worst
        text = f"{free}; envelope worst margin ρ = {worst.margin:.3f} at {worst.point.as_dict()}"
        if self.rolling is not None:
            rolling = self.rolling.worst
            text += (f"; rolling envelope worst margin {rolling.margin_per_s:+.3f} 1/s at {rolling.speed_m_s:g} m/s, "
                     f"{rolling.load_kg:g} kg, {'hands off' if rolling.hands_off else 'arms on'}")
        return text


def refusal(verdict: GuardVerdict, sample_hz: float, what: str, **context: Any) -> Unstable:
    """The guard's 409 detail: which loop failed, its least-stable pole, and how to apply it anyway."""
    rolling_failed = verdict.rolling is not None and not verdict.rolling.stable_everywhere
    if not verdict.free.stable:
        least = pole_detail(verdict.free, sample_hz)
        where = "on the free handlebar"
        pole_text = (f"z = {least['pole'][0]:.6f}{least['pole'][1]:+.6f}j, |z| = {least['abs']:.6f}, "
                     f"{least['freq_hz']:.2f} Hz, damping {least['damping']:.4f}")
        envelope_point = None
    elif verdict.robust.stable_everywhere and rolling_failed:
        assert verdict.rolling is not None
        point = verdict.rolling.worst.as_dict()
        least = {"sigma_per_s": point["sigma_assisted_per_s"], "freq_hz": point["worst_mode_hz"],
                 "sigma_off_per_s": point["sigma_off_per_s"], "sigma_fast_per_s": point["sigma_fast_per_s"]}
        envelope_point = point
        where = (f"on the rolling bike at {point['speed_m_s']:g} m/s, {point['load_kg']:g} kg "
                 f"({'hands off' if verdict.rolling.worst.hands_off else 'arms on'}, the observer at "
                 f"{point['observer_load_kg']} kg, {point['delay_samples']} sample(s) of delay)")
        pole_text = f"margin {point['margin_per_s']:+.3f} 1/s"
    else:
        worst = verdict.robust.worst.as_dict()
        pole, worst_point = worst["pole"], worst["point"]
        assert isinstance(pole, dict) and isinstance(worst_point, dict)  # as PointMargin.as_dict builds them
        least = dict(pole)
        envelope_point = worst_point
        where = f"on the bike's envelope at {envelope_point}"
        pole_text = f"{least}"
    return Unstable({
        "message": (f"refused: {what} would be unstable {where} (least-stable pole {pole_text}); "
                    'send "force": true to apply anyway'),
        "least_stable_pole": least,
        "envelope_point": envelope_point,
        "robust": verdict.robust.as_dict(with_grid=False),
        "rolling": verdict.rolling.as_dict() if verdict.rolling is not None else None,
        **context,
    })


def judge(cfg: AssistConfig, envelope: Envelope = DEFAULT_ENVELOPE) -> GuardVerdict:
    """The guard's analysis (≈ 0.1 s with one BLAS thread; the bicycle law's rolling envelope ≈ 1 s
    more): the free handlebar, the envelope, and the rolling envelope for the bicycle law."""
    rolling = rolling_guard(cfg) if cfg.mode is AssistMode.BICYCLE else None
    return GuardVerdict(discrete_stability(cfg), robust_guard(cfg, envelope), rolling)
