"""A simulated condition as a pure function of its spec: resolved, run by the batch engine, summarised.

The live demo's bike has a history (its mass, its rider's stroke, its filters' state); a condition
run on it depended on that (issue 12: condition 3 twice on fresh servers gave −6.42 and −7.37 N·m).
Here a condition is first *resolved* into everything the run depends on — the whole controller
configuration, the whole simulated bike (SimConfig defaults overlaid with the condition's knobs, never
the live demo's), the noise seed — and `run_condition` is a function of that `OfflineCondition` alone:
a fresh `SimBike` at rest, a fresh `LoopCore`, `hwio.batch.run`. The same resolved condition gives
the same rows, bit for bit, in any process and any order; it is written into every recording, so a
run can be repeated from its file.

The protocol is the live engine's (controller.conditions.HOLD_S, LAW_LEAD_S): the rider holds the bar
still at the profile's start with the assist off, the law switches on LAW_LEAD_S before the rider
starts at t0 = HOLD_S, and the condition lasts duration_s from t0 (its first settle_s not analysed).

Runs in the worker processes of `server.experiments.pool` (everything here is picklable and free of
server state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from controller.assist import AssistConfig, AssistMode
from controller.conditions import HOLD_S, LAW_LEAD_S, ConditionSpec
from controller.limiter import LimiterConfig
from controller.telemetry import FIELDS
from hwio.batch import BatchRun, Excitation, RunSpec, Segment, run
from hwio.sim import SimConfig, apply_knobs
from server.errors import Invalid
from server.experiments.analysis import analysed_rows, condition_summary, frequency_response_result
from server.loop.changes import build_config, config_dict

MAX_SEED = 2**32 - 1
_CMD, _APPLIED = FIELDS.index("assist_cmd_nm"), FIELDS.index("assist_torque_nm")
_RIDER = FIELDS.index("rider_torque_nm")
TRUE_RIDER_TORQUE_SOURCE = "simulation truth (no torque sensor)"
"""`rider_torque_source` of a condition on a bike without a torque sensor (else "torque sensor")."""


@dataclass(frozen=True)
class OfflineCondition:
    """Everything one simulated condition depends on.

    Attributes:
        spec: the condition as asked for (its name, load, rider, law overrides, duration).
        config: the whole controller configuration in force from LAW_LEAD_S before t0.
        limits: the torque limiter.
        sim: the whole simulated bike (its sensors' noise seeded by `seed`).
        seed: the sensor-noise seed (also in sim.sensors.seed).
    """

    spec: ConditionSpec
    config: AssistConfig
    limits: LimiterConfig
    sim: SimConfig
    seed: int

    @property
    def t0_s(self) -> float:
        """Simulated time at which the rider starts, s (rows start at 0)."""
        return HOLD_S

    def run_spec(self) -> RunSpec:
        """The batch engine's spec: assist off while the rider holds the bar, then the law."""
        hz = self.config.sample_hz
        hold = int(round((HOLD_S - LAW_LEAD_S) * hz))
        law = int(round((LAW_LEAD_S + self.spec.duration_s) * hz))
        excitation: Any = "keep"
        if self.spec.excitation is not None and self.spec.injection == "assist":
            excitation = Excitation(self.spec.excitation, HOLD_S)
        off = replace(self.config, mode=AssistMode.OFF)
        return RunSpec(sim=self.sim, config=off, limits=self.limits,
                       segments=(Segment(hold), Segment(law, config=self.config, excitation=excitation)))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: what the run was (for the recording's metadata and the status)."""
        return {"condition": self.spec.as_dict(), "config": config_dict(self.config, self.limits, None, False),
                "sim": self.sim.as_dict(), "seed": self.seed,
                "protocol": {"hold_s": HOLD_S, "law_lead_s": LAW_LEAD_S, "t0_s": HOLD_S}}


def resolve(spec: ConditionSpec, config: AssistConfig, limits: LimiterConfig, seed: int = 0) -> OfflineCondition:
    """The condition with everything filled in: `config`/`limits` overlaid with the condition's law,
    a default SimConfig overlaid with the condition's knobs and `seed`. Invalid for a bad value."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise Invalid(f"seed must be an integer within 0…{MAX_SEED}, got {seed!r}")
    cfg, lim = build_config(config, limits, spec.config_changes())
    knobs = spec.sim_changes()
    knobs["rider_params"] = {**dict(knobs.get("rider_params", {})), "t0_s": HOLD_S}
    # the simulated bike carries the spring the controller's model assumes unless the condition says otherwise
    fitted = cfg.spring if cfg.spring in ("A", "B") else "B"
    try:
        sim = apply_knobs(SimConfig(spring=fitted, sample_hz=cfg.sample_hz), knobs)
        sim = apply_knobs(sim, {"sensors": {"seed": seed}})
    except (ValueError, TypeError) as exc:
        raise Invalid(f"condition {spec.name}: {exc}") from None
    return OfflineCondition(spec, cfg, lim, sim, seed)


@dataclass(frozen=True)
class ConditionResult:
    """What a worker sends back for one condition.

    Attributes:
        rows: every tick (FIELDS columns), t from 0 (None when not asked for).
        summary: `condition_summary` of the analysed part, plus the run's safety outcome.
        frequency_response: the measured-vs-model response of an "frf" condition, else None.
        events: the loop's events (t = simulated time, s) as plain dicts.
    """

    rows: np.ndarray | None
    summary: dict[str, Any]
    frequency_response: dict[str, Any] | None
    events: list[dict[str, Any]]


def analysis_rows(cond: OfflineCondition, batch: BatchRun) -> tuple[np.ndarray, str]:
    """The rows the metrics are computed from, and where their rider torque comes from.

    With a torque sensor: the telemetry rows (the measured T_H, offset and noise included, as on
    the real bike). Without one (`sim.torque_sensor` False) the telemetry's rider_torque_nm is NaN,
    so a copy with the simulation's true T_H in that column (`BatchRun.rider_torque_true_nm`):
    the rider-torque range and RMS, and the estimate's error, against what the rider really did.
    The recorded rows stay the telemetry, NaN included (what such a bike can record).
    """
    if cond.sim.torque_sensor:
        return batch.rows, "torque sensor"
    rows = batch.rows.copy()
    rows[:, _RIDER] = batch.rider_torque_true_nm
    return rows, TRUE_RIDER_TORQUE_SOURCE


def run_condition(cond: OfflineCondition, keep_rows: bool = True) -> ConditionResult:
    """Run one resolved condition (a pure function of `cond`; in a worker process)."""
    batch = run(cond.run_spec())
    rows, source = analysis_rows(cond, batch)
    summary = condition_summary(cond.spec, rows, cond.t0_s, simulated=True)
    summary["rider_torque_source"] = source
    part = analysed_rows(cond.spec, rows, cond.t0_s)
    limited = np.abs(part[:, _CMD] - part[:, _APPLIED]) > 1e-9  # the limiter changed the command (NaN: no)
    summary.update(t0_s=cond.t0_s, mass_applied=True, late_start_s=0.0, seed=cond.seed,
                   limiter_saturated_fraction=float(limited.mean()) if part.shape[0] else None,
                   safe_state_entered=bool(batch.safety.get("safe_state")),
                   safe_state_cause=batch.safety.get("cause"))
    frf = None
    if cond.spec.excitation is not None:
        frf = frequency_response_result(cond.spec, rows, cond.t0_s, cond.config)
        if not cond.sim.torque_sensor and frf["injection"] == "rider":
            frf["input"] = f"rider torque T_H ({TRUE_RIDER_TORQUE_SOURCE})"
        summary["frequency_response_band"] = frf["band"] | {"f_hz": None}
    events = [e.as_dict() for e in batch.events]
    return ConditionResult(batch.rows if keep_rows else None, summary, frf, events)


def point_metrics(summary: dict[str, Any]) -> dict[str, Any]:
    """The sweep table's columns from a condition summary (N·m, fractions)."""
    rider = summary.get("rider_torque_nm") or {}
    assist = summary.get("assist_torque_nm") or {}
    def num(v: Any) -> float | None:
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None
    return {
        "rider_torque_min_nm": num(rider.get("min")), "rider_torque_max_nm": num(rider.get("max")),
        "rider_torque_rms_nm": num(rider.get("rms")), "assist_torque_rms_nm": num(assist.get("rms")),
        "assist_torque_peak_nm": num(assist.get("peak")),
        "limiter_saturated_fraction": num(summary.get("limiter_saturated_fraction")),
        "roll_rms_deg": num(summary.get("roll_rms_deg")),
        "safe_state_entered": bool(summary.get("safe_state_entered")),
        "safe_state_cause": summary.get("safe_state_cause"),
    }
