"""A configuration change as the server judges it, before the loop sees it.

`build_config` turns a request's fields into an `AssistConfig` and `LimiterConfig` (or
`Invalid`); `guard` is the stability guard's analysis (served cached and off the server's GIL by
`server.loop.stability_guard`); `config_dict` is the GET /api/config
body. The same functions serve PATCH /api/config, the experiment engine and the live view's
preview, so they cannot disagree.

The guard accepts a configuration only if its discrete loop is stable on the free handlebar
(the paper's loop, `controller.analysis.discrete_stability`) and everywhere in the declared
envelope of the bike (`controller.robustness.robust_guard`: mass on the seat, tyre contact,
the rider's arms or hands off, both springs, a sample of delay), and — for the bicycle law, the
law meant for the road — everywhere in the rolling envelope (`controller.rolling_robustness`:
speed, load, arms, the load estimate's error, a sample of delay); otherwise `Unstable` names
the least-stable pole, and the envelope point where it was found, unless forced.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Callable

from controller.analysis import PoleReport, discrete_stability
from controller.robustness import DEFAULT_ENVELOPE, Envelope, RobustReport, robust_guard
from controller.rolling_robustness import RollingReport, rolling_guard
from controller.assist import AssistConfig, AssistMode
from controller.conditions import TUNING_FIELDS
from controller.limiter import LimiterConfig
from controller.parameter_sets import BUILTIN, ParameterSet
from controller.params import PlantParams, SpringType
from controller.qfilter import QVariant
from server.errors import Invalid, NotAvailable, Unstable

LAW_FIELDS: tuple[str, ...] = ("omega_c_hz", "proportional_gain", *TUNING_FIELDS)
"""Numeric fields of `AssistConfig` a change may set by name (their ranges: AssistConfig)."""

CONFIG_FIELDS: tuple[str, ...] = (
    *LAW_FIELDS,
    "spring",
    "assist_mode",
    "standstill_mode",
    "estimate_load",
    "q_variant",
    "torque_limit_nm",
    "torque_slew_nm_per_s",
    "safe_ramp_s",
    "sample_hz",
)
"""Fields a change may carry (sample_hz only if unchanged: it is fixed while running)."""

PARAMETER_SET = "parameter_set"
"""A change may also carry this: the parameter set (`controller.parameter_sets`) the controller's
model switches to, as a name (resolved by `build_config`'s `resolve_set`, i.e. the server's
parameter-set store) or as a `ParameterSet` already resolved; or, from the server's own code only, a
`PlantParams`: a model taken as it is (a run putting back the model of before it, named or edited:
its values, its name if it had one, the target untouched). Not in CONFIG_FIELDS: a name means
nothing without the store, so it is not a field that can be sent back from the GET body as is."""

SetResolver = Callable[[str], ParameterSet]
"""A set's name → the set; raises NotAvailable for an unknown name (server.parameter_store)."""


@dataclass(frozen=True)
class SetPlant(PlantParams):
    """The controller's model as taken from a named parameter set: a `PlantParams` that remembers
    the set's name and its seven values (`plant_values`) as applied. `running_set_name` claims the
    name only while the model still has those values (`with_spring` keeps the class, not the values)."""

    parameter_set: str
    set_values: tuple[tuple[str, float], ...]


def plant_values(plant: PlantParams) -> dict[str, float]:
    """The model's seven values by `controller.identification.PARAMETER_NAMES` name (k in N·m/rad,
    J in kg·m², C in N·m·s/rad, f in N·m; the handlebar with its load, and the motor side)."""
    return {
        "k_nm_per_rad": plant.spring_stiffness_nm_per_rad,
        "J_H_kgm2": plant.loaded.inertia_kgm2,
        "C_H_nms_per_rad": plant.loaded.viscous_nms_per_rad,
        "f_H_nm": plant.loaded.coulomb_nm,
        "J_M_kgm2": plant.motor.inertia_kgm2,
        "C_M_nms_per_rad": plant.motor.viscous_nms_per_rad,
        "f_M_nm": plant.motor.coulomb_nm,
    }


def running_set_name(plant: PlantParams) -> str | None:
    """The set the model is (GET /api/config `parameter_set`): the set last switched to while the
    model still has its values, else the built-in set it equals (Table I with spring A after a
    PATCH of "spring": "A" on Table I), else None (e.g. a spring change on an identified set)."""
    values = plant_values(plant)
    if isinstance(plant, SetPlant) and dict(plant.set_values) == values:
        return plant.parameter_set
    return next((name for name, builtin in BUILTIN.items() if builtin.values() == values), None)


def with_parameter_set(cfg: AssistConfig, parameter_set: ParameterSet) -> AssistConfig:
    """`cfg` with the model of `parameter_set` (`AssistConfig.with_model`: an unassisted target
    follows the model, a chosen one stays)."""
    plant = parameter_set.plant(cfg.plant.ideal)
    return cfg.with_model(SetPlant(plant.loaded, plant.ideal, plant.motor, plant.spring_stiffness_nm_per_rad,
                                   parameter_set.name, tuple(plant_values(plant).items())))


def resolve_parameter_set(value: Any, resolve_set: SetResolver | None) -> ParameterSet:
    """The set a change's `parameter_set` names; Invalid for an unknown name or no `resolve_set`."""
    if isinstance(value, ParameterSet):
        return value
    if not isinstance(value, str):
        raise Invalid(f"parameter_set must be the name of a parameter set, got {type(value).__name__}")
    if resolve_set is None:
        raise Invalid("parameter_set by name needs the parameter-set store, which this caller does not have")
    try:
        return resolve_set(value)
    except NotAvailable as exc:  # an unknown name is a bad value of this field
        raise Invalid(exc.detail) from None


def resolved_changes(changes: dict[str, Any], resolve_set: SetResolver | None) -> dict[str, Any]:
    """`changes` with a `parameter_set` name replaced by the set (for a caller of `build_config`
    that has no store, the loop client); Invalid as `resolve_parameter_set`."""
    if PARAMETER_SET not in changes:
        return changes
    return {**changes, PARAMETER_SET: resolve_parameter_set(changes[PARAMETER_SET], resolve_set)}

_MODES: tuple[str, ...] = tuple(mode.value for mode in AssistMode)
_SPRINGS: tuple[str, ...] = tuple(spring.value for spring in SpringType)
_Q_VARIANTS: tuple[str, ...] = tuple(variant.value for variant in QVariant)


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise Invalid(f"{name} must be a number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise Invalid(f"{name} must be finite, got {value!r}")
    return v


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise Invalid(f"{name} must be one of {list(allowed)}, got {value!r}")
    return str(value)


def build_config(base: AssistConfig, limits: LimiterConfig, changes: dict[str, Any],
                 resolve_set: SetResolver | None = None) -> tuple[AssistConfig, LimiterConfig]:
    """`changes` (CONFIG_FIELDS keys and PARAMETER_SET) applied to a configuration; `Invalid` with a
    clear message otherwise.

    A parameter set replaces the whole model first, whatever the order of the keys; a `spring`
    sent with it then replaces the set's k (the set's bike with that spring fitted).
    """
    if not isinstance(changes, dict):
        raise Invalid("changes must be an object")
    unknown = sorted(set(changes) - set(CONFIG_FIELDS) - {PARAMETER_SET})
    if unknown:
        raise Invalid(f"unknown field(s) {unknown}; allowed: {[*CONFIG_FIELDS, PARAMETER_SET]}")
    cfg_kw: dict[str, Any] = {}
    lim_kw: dict[str, Any] = {}
    cfg = base
    if PARAMETER_SET in changes:
        model = changes[PARAMETER_SET]
        cfg = replace(cfg, plant=model) if isinstance(model, PlantParams) else \
            with_parameter_set(cfg, resolve_parameter_set(model, resolve_set))
    for key, value in changes.items():  # PARAMETER_SET is applied above and matches no branch here
        if key == "spring":
            cfg = cfg.with_spring(_choice(key, value, _SPRINGS))
        elif key == "assist_mode":
            cfg_kw["mode"] = AssistMode(_choice(key, value, _MODES))
        elif key == "standstill_mode":
            cfg_kw["standstill_mode"] = AssistMode(_choice(key, value, _MODES))
        elif key == "estimate_load":
            if not isinstance(value, bool):
                raise Invalid(f"estimate_load must be true or false, got {value!r}")
            cfg_kw["estimate_load"] = value
        elif key == "q_variant":
            cfg_kw["q_variant"] = QVariant(_choice(key, value, _Q_VARIANTS))
        elif key == "sample_hz":
            if _number(key, value) != base.sample_hz:
                raise Invalid(f"sample_hz is fixed while the loop runs ({base.sample_hz} Hz); restart the server to change it")
        elif key in LAW_FIELDS:
            cfg_kw[key] = _number(key, value)
        elif key == "torque_limit_nm":
            lim_kw["max_abs_nm"] = _number(key, value)
        elif key == "torque_slew_nm_per_s":
            lim_kw["max_slew_nm_per_s"] = _number(key, value)
        elif key == "safe_ramp_s":
            lim_kw["safe_ramp_s"] = _number(key, value)
    try:
        new_cfg = replace(cfg, **cfg_kw) if cfg_kw else cfg  # __post_init__ validates ranges
        new_lim = replace(limits, **lim_kw) if lim_kw else limits
    except ValueError as exc:
        raise Invalid(str(exc)) from None
    return new_cfg, new_lim


def config_dict(cfg: AssistConfig, limits: LimiterConfig, stable: bool | None, forced: bool) -> dict[str, Any]:
    """GET /api/config body."""
    return {
        "omega_c_hz": cfg.omega_c_hz,
        "spring": cfg.spring,
        "assist_mode": cfg.mode.value,
        "standstill_mode": cfg.standstill_mode.value,
        "estimate_load": cfg.estimate_load,
        "proportional_gain": cfg.proportional_gain,
        "torque_limit_nm": limits.max_abs_nm,
        "torque_slew_nm_per_s": limits.max_slew_nm_per_s,
        "safe_ramp_s": limits.safe_ramp_s,
        "sample_hz": cfg.sample_hz,
        "q_variant": cfg.q_variant.value,
        "discretization": cfg.discretization,
        "spring_stiffness_nm_per_rad": cfg.plant.spring_stiffness_nm_per_rad,
        "parameter_set": running_set_name(cfg.plant),
        "plant": plant_values(cfg.plant),
        **{name: getattr(cfg, name) for name in LAW_FIELDS if name not in ("omega_c_hz", "proportional_gain")},
        "stable": stable,
        "forced_unstable": forced,
    }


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


def pole_report_dict(report: PoleReport, sample_hz: float | None = None) -> dict[str, Any]:
    """GET /api/analysis/stability body for one loop (`sample_hz` given for the discrete loop)."""
    body: dict[str, Any] = {
        "poles": [[float(r), float(i)] for r, i in report.poles],
        "stable": report.stable,
        "least_stable": pole_detail(report, sample_hz),
        "stability_margin": report.stability_margin,
        "rigid_body_poles": report.rigid_body_poles,
    }
    if sample_hz is not None:
        body["sample_hz"] = sample_hz
        body["max_abs"] = max(math.hypot(r, i) for r, i in report.poles) if report.poles else 0.0
    return body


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
        least = dict(worst["pole"])
        envelope_point = worst["point"]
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


def guard(cfg: AssistConfig, envelope: Envelope = DEFAULT_ENVELOPE) -> GuardVerdict:
    """The guard's analysis (≈ 0.1 s with one BLAS thread; the bicycle law's rolling envelope ≈ 1 s
    more): the free handlebar, the envelope, and the rolling envelope for the bicycle law."""
    rolling = rolling_guard(cfg) if cfg.mode is AssistMode.BICYCLE else None
    return GuardVerdict(discrete_stability(cfg), robust_guard(cfg, envelope), rolling)
