"""A configuration change's fields: their validation and the configuration's body.

`build_config` turns a request's fields into an `AssistConfig` and `LimiterConfig` (or
`Invalid`); `config_dict` is the GET /api/config body. The same functions serve PATCH
/api/config, the experiment engine, the live view's preview and the loop process's status, so
they cannot disagree. Whether a change is stable is the guard's (server/loop/verdict.py); which
parameter set a change names is the store's (server/parameter_store.py). Nothing here imports
an analysis: the loop process imports this module (README: no scipy in the loop process).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from controller.assist import AssistConfig, AssistMode
from controller.conditions import TUNING_FIELDS
from controller.limiter import LimiterConfig
from controller.params import PlantParams, SpringType
from controller.qfilter import QVariant
from server.errors import Invalid
from server.parameter_store import SetResolver, plant_values, resolve_parameter_set, running_set_name, with_parameter_set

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


