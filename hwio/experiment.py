"""The paper's Section VI experiment on any backend: a rider, a load, the assist on or off.

    condition 1: no mass,  assist off      (paper: rider torque within −3 … 4 N·m)
    condition 2: 10 kg,    assist off      (paper: −3 … 6 N·m)
    condition 3: 10 kg,    assist on (DOB) (paper: back within condition 1's range)

`run_closed_loop` is the tick contract of controller.assist — read → compute → clip →
commit → write — with a plain ±`clip_nm` clip standing in for the safety limiter, so the
experiment measures the controller and the bike, not the limiter's slew shaping; given a
`controller.limiter.TorqueLimiter` it runs the loop's own limiter instead (magnitude and slew)
and counts the ticks it saturated.
`python -m hwio.experiment` prints the table docs/hwio.md quotes.
"""

from __future__ import annotations

import argparse
import itertools
import math
from dataclasses import dataclass, replace
from typing import Any
from collections.abc import Callable, Iterable

import numpy as np

from controller.analysis import closed_loop
from controller.assist import AssistConfig, AssistController, AssistMode
from controller.limiter import LimiterConfig, TorqueLimiter
from controller.robustness import DEFAULT_ENVELOPE, Envelope, robust_stability
from controller.sample import SensorSample
from hwio.base import BikeIO
from hwio.sim import SimBike

CONDITIONS: dict[int, tuple[float, bool]] = {1: (0.0, False), 2: (10.0, False), 3: (10.0, True)}
"""condition → (front-seat mass kg, assist on)."""

PAPER_RANGES_NM: dict[int, tuple[float, float]] = {1: (-3.0, 4.0), 2: (-3.0, 6.0), 3: (-3.0, 4.0)}

SATURATION_TOL_NM = 1e-6
"""A tick counts as saturated when the limiter moved the command by more than this, N·m
(TorqueLimiter's own flag also fires when `last + (command − last)` differs from the command
by a rounding error)."""


@dataclass(frozen=True)
class RunRecord:
    """Per-tick series of one closed-loop run (SI units)."""

    t_s: list[float]
    theta_h_rad: list[float]
    rider_torque_measured_nm: list[float]
    motor_torque_nm: list[float]
    rider_torque_est_nm: list[float]
    saturated: list[bool]


def run_closed_loop(
    bike: BikeIO,
    controller: AssistController | None,
    ticks: int,
    clip_nm: float = 10.0,
    on_tick: Callable[[int, SensorSample], None] | None = None,
    limiter: TorqueLimiter | None = None,
) -> RunRecord:
    """Run `ticks` controller periods; with no controller the motor is commanded 0 N·m.

    With `limiter` the command goes through it (period = the controller's) instead of the clip.
    """
    record = RunRecord([], [], [], [], [], [])
    for tick in range(ticks):
        sample = bike.read()
        torque_sensor = sample.rider_torque_nm if sample.rider_torque_nm is not None else 0.0
        saturated = False
        if controller is None:
            applied, estimate = 0.0, math.nan
        else:
            out = controller.compute(sample.theta_h_rad, torque_sensor)
            command = out.motor_torque_cmd_nm
            if limiter is not None:
                applied = limiter.step(command, controller.config.dt_s).applied_nm
            else:
                applied = min(max(command, -clip_nm), clip_nm) if math.isfinite(command) else 0.0
            saturated = not (abs(applied - command) <= SATURATION_TOL_NM)  # NaN counts as saturated
            controller.commit(applied)
            estimate = out.rider_torque_est_nm
        bike.write(applied)
        record.t_s.append(sample.t_s)
        record.theta_h_rad.append(sample.theta_h_rad)
        record.rider_torque_measured_nm.append(torque_sensor)
        record.motor_torque_nm.append(applied)
        record.rider_torque_est_nm.append(estimate)
        record.saturated.append(saturated)
        if on_tick is not None:
            on_tick(tick, sample)
    return record


@dataclass(frozen=True)
class ConditionResult:
    """Rider-torque range of one condition after the start-up transient, N·m."""

    condition: int
    min_nm: float
    max_nm: float
    p01_nm: float
    p99_nm: float
    motor_peak_nm: float
    theta_peak_deg: float
    finite: bool
    saturation_fraction: float = 0.0
    """Share of the analysed ticks at which the clip or limiter changed the command."""

    @property
    def range_nm(self) -> float:
        return self.max_nm - self.min_nm


def _percentile(sorted_values: list[float], q: float) -> float:
    index = min(len(sorted_values) - 1, max(0, int(round(q * (len(sorted_values) - 1)))))
    return sorted_values[index]


def run_condition(
    condition: int,
    duration_s: float = 12.0,
    settle_s: float = 2.0,
    omega_c_hz: float = 8.0,
    mode: AssistMode | str = AssistMode.DOB,
    clip_nm: float = 10.0,
    proportional_gain: float = 1.0,
    config: AssistConfig | None = None,
    limits: LimiterConfig | None = None,
    **sim_knobs: Any,
) -> ConditionResult:
    """Run one of the paper's conditions on SimBike with the calibrated rider; see the module docstring.

    `config` (a whole tuning) replaces omega_c_hz/mode/proportional_gain, which otherwise give
    the paper's law (target J_R, C_R: `AssistConfig.with_paper_target`); `limits` runs the loop's
    TorqueLimiter (e.g. LimiterConfig(): 5 N·m, 200 N·m/s) instead of the ±clip_nm clip.
    """
    mass_kg, assist_on = CONDITIONS[condition]
    bike = SimBike(mass_kg=mass_kg, rider_profile="alternating_30deg", **sim_knobs)
    if config is None:
        config = AssistConfig(omega_c_hz=omega_c_hz, mode=AssistMode(mode), proportional_gain=proportional_gain).with_paper_target()
    controller = AssistController(config) if assist_on else None
    limiter = TorqueLimiter(limits) if limits is not None else None
    ticks = int(round(duration_s * config.sample_hz))
    with bike:
        record = run_closed_loop(bike, controller, ticks, clip_nm=clip_nm, limiter=limiter)
    start = int(round(settle_s * config.sample_hz))
    torques = sorted(record.rider_torque_measured_nm[start:])
    finite = all(math.isfinite(v) for v in torques) and all(math.isfinite(v) for v in record.theta_h_rad)
    return ConditionResult(
        condition=condition,
        min_nm=torques[0],
        max_nm=torques[-1],
        p01_nm=_percentile(torques, 0.01),
        p99_nm=_percentile(torques, 0.99),
        motor_peak_nm=max(abs(v) for v in record.motor_torque_nm[start:]),
        theta_peak_deg=math.degrees(max(abs(v) for v in record.theta_h_rad[start:])),
        finite=finite,
        saturation_fraction=sum(record.saturated[start:]) / max(1, len(record.saturated) - start),
    )


def coupled_loop_pole_radius(config: AssistConfig, stiffness_nm_per_rad: float, damping_nms_per_rad: float) -> float:
    """Largest |z| of the linearised loop: controller + loaded plant + a spring–damper on θ_H.

    The spring–damper is the rider's impedance plus, while the contact patch sticks, the
    tyre's torsional stiffness (T_H′ = −K·θ_H − B·θ̇_H). Above 1 the loop is unstable.
    The plant is ZOH-discretised at the controller period; no friction, no saturation.
    """
    loop = closed_loop(config, discrete=True, environment=(stiffness_nm_per_rad, damping_nms_per_rad))
    return float(max(abs(np.linalg.eigvals(loop.A))))


@dataclass(frozen=True)
class TradeOffPoint:
    """One tuning on the trade-off between what the assist removes and how robust it is.

    Attributes:
        config: the tuning.
        margin: its worst case over the envelope (`PointMargin.severity`): ρ, the decay rate
            relative to the assist-off loop's, where it is stable everywhere; else the fastest
            growth found, as a negative decay rate in 1/s.
        worst: the envelope point where that is (`EnvelopePoint.as_dict()`).
        range_nm: condition 3's rider-torque range with this tuning, N·m (the loop's limiter).
        reduction: how much of the load's extra torque it removes, (range₂ − range₃)/(range₂ − range₁):
            1 = back to condition 1, 0 = condition 2, < 0 = worse than no assist.
        saturation_fraction: share of condition 3's ticks at the limiter.
    """

    config: AssistConfig
    margin: float
    worst: dict[str, object]
    range_nm: float
    reduction: float
    saturation_fraction: float


TRADE_OFF_GRID: dict[str, tuple[float, ...]] = {
    "target_inertia_kgm2": (0.1, 0.2, 0.3, 0.45, 0.6, 0.7, 0.784),
    "target_damping_nms_per_rad": (0.007, 0.1, 0.34, 1.0),
    "omega_c_hz": (2.0, 4.0, 8.0, 12.0),
    "injected_damping_nms_per_rad": (0.0, 1.0),
}
"""The sweep of the trade-off front: 224 tunings, felt inertia from 0.1 kg·m² to J_H, the
paper's damping to well above C_H (≈ 3–5 min on the 2-core machine)."""


def trade_off(
    configs: Iterable[AssistConfig],
    envelope: Envelope = DEFAULT_ENVELOPE,
    limits: LimiterConfig = LimiterConfig(),
    duration_s: float = 12.0,
) -> list[TradeOffPoint]:
    """Condition 3 on the sticking-tyre bike and the robust margin over `envelope`, per tuning."""
    one = run_condition(1, duration_s=duration_s, limits=limits).range_nm
    two = run_condition(2, duration_s=duration_s, limits=limits).range_nm
    points = []
    for config in configs:
        three = run_condition(3, duration_s=duration_s, config=config, limits=limits)
        worst = robust_stability(config, envelope).worst
        points.append(TradeOffPoint(config, worst.severity, worst.point.as_dict(), three.range_nm,
                                    (two - three.range_nm) / (two - one), three.saturation_fraction))
    return points


def pareto_front(points: Iterable[TradeOffPoint]) -> list[TradeOffPoint]:
    """The points no other beats on both reduction and margin, by increasing margin."""
    pts = list(points)
    front = [
        p for p in pts
        if not any(q.reduction >= p.reduction and q.margin >= p.margin
                   and (q.reduction > p.reduction or q.margin > p.margin) for q in pts)
    ]
    return sorted(front, key=lambda p: p.margin)


def trade_off_grid(base: AssistConfig = AssistConfig(), grid: dict[str, tuple[float, ...]] = TRADE_OFF_GRID) -> list[AssistConfig]:
    """Every combination of `grid`'s values applied to `base`."""
    names = list(grid)
    overrides: list[dict[str, Any]] = [dict(zip(names, values)) for values in itertools.product(*(grid[n] for n in names))]
    return [replace(base, **o) for o in overrides]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Reproduce the paper's three conditions on SimBike")
    parser.add_argument("--duration", type=float, default=12.0, help="simulated seconds per condition")
    parser.add_argument("--omega-c", type=float, nargs="+", default=[8.0], help="DOB cut-off(s), Hz")
    parser.add_argument("--mode", default="dob", choices=[m.value for m in AssistMode])
    parser.add_argument("--rider-stability", action="store_true", help="print the linearised rider/tyre-coupled pole radii instead")
    parser.add_argument("--trade-off", action="store_true", help="sweep TRADE_OFF_GRID: condition 3 against the robust margin, and the front")
    parser.add_argument("--envelope-mass", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                        help="front-seat mass range of the envelope for --trade-off, kg (default 0 15)")
    args = parser.parse_args(argv)
    if args.trade_off:
        envelope = DEFAULT_ENVELOPE if args.envelope_mass is None else replace(DEFAULT_ENVELOPE, mass_kg=tuple(args.envelope_mass))
        points = trade_off([*trade_off_grid(), AssistConfig()], envelope, duration_s=args.duration)  # the grid and the default
        print(f"envelope {envelope}\n  J_T    C_T  ω_c  B_inj   range  reduction  sat    margin     worst point")
        for p in pareto_front(points):
            c = p.config
            print(f"{c.target_inertia_kgm2:5.3f} {c.target_damping_nms_per_rad:5.3f} {c.omega_c_hz:4.0f} {c.injected_damping_nms_per_rad:5.1f}"
                  f"  {p.range_nm:6.2f}  {100 * p.reduction:7.0f} %  {p.saturation_fraction:5.3f}  {p.margin:9.3f}  {p.worst}")
        return
    if args.rider_stability:
        couplings = [(20.0, 6.0, "rider alone (patch sliding)"), (60.0, 6.0, "rider + stuck tyre k_t 40"), (60.0, 4.0, "stiffer rider"), (60.0, 15.0, "very damped")]
        print("ω_c Hz  " + "  ".join(f"K{k:.0f} B{b:.0f}" for k, b, _ in couplings))
        for omega_c in args.omega_c:
            config = AssistConfig(omega_c_hz=omega_c, mode=AssistMode(args.mode)).with_paper_target()
            radii = [coupled_loop_pole_radius(config, k, b) for k, b, _ in couplings]
            print(f"{omega_c:6.1f}  " + "  ".join(f"{r:.5f}" for r in radii))
        return
    print("cond  ω_c Hz  mode      min     max    p01    p99   |T_M|max  |θ|max°   paper")
    for omega_c in args.omega_c:
        for condition in CONDITIONS:
            r = run_condition(condition, duration_s=args.duration, omega_c_hz=omega_c, mode=args.mode)
            low, high = PAPER_RANGES_NM[condition]
            print(
                f"{condition:>4}  {omega_c:6.1f}  {args.mode:8s} {r.min_nm:6.2f}  {r.max_nm:6.2f} {r.p01_nm:6.2f} "
                f"{r.p99_nm:6.2f}  {r.motor_peak_nm:7.2f}  {r.theta_peak_deg:6.1f}   {low:+.0f}…{high:+.0f}"
            )


if __name__ == "__main__":
    main()
