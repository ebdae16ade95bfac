"""The oscillation monitor inside the loop, on the batch engine (the live loop's tick, simulated time,
deterministic — no wall-clock timing is asserted): the paper's DOB forced on the standstill bike is
caught within 0.65 s of the assist first reaching the limiter (issue 22 item 6); the stable DOBs the
server tests run on the live loop, the shipped default and K_p 1 in condition 3, a step, a toddler's
shove and the slalom do not trip.

Kept apart from test_oscillation*.py, the module's mutation tests (tests/mutation/modules.toml):
under the mutation harness's NUMBA_DISABLE_JIT this file takes ≈ 30 s, which every mutant would pay;
the unit tests take each rule of the detector at its bound instead.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controller.assist import AssistConfig
from controller.conditions import named_condition
from controller.limiter import LimiterConfig
from controller.oscillation import OscillationConfig, OscillationMonitor
from controller.telemetry import COLUMN
from hwio import batch
from hwio.batch import RunSpec, Segment
from hwio.sim import SimConfig, apply_knobs

CONDITION_3 = apply_knobs(SimConfig(), named_condition("3").sim_changes())  # 10 kg, the calibrated rider
LIVE_BIKE = SimConfig(mass_kg=10.0)  # the simulated demo's bike (server/api/lifespan.py), the calibrated rider


def _first_at_limit_s(run: batch.BatchRun, limits: LimiterConfig = LimiterConfig()) -> float | None:
    """Simulated time of the first row whose applied T_M sits at the limiter's magnitude bound, s."""
    applied = run.rows[:, COLUMN["assist_torque_nm"]]
    at = np.flatnonzero(np.abs(applied) >= limits.max_abs_nm)
    return float(run.rows[at[0], COLUMN["t_s"]]) if at.size else None


def _entered(run: batch.BatchRun) -> list:  # type: ignore[type-arg]
    return [e for e in run.events if e.kind == "safe_state_entered"]


@pytest.mark.parametrize(("omega_c_hz", "alternation_s"), [(8.0, 1.5), (25.0, 1.1)])
def test_the_forced_paper_dob_at_standstill_is_caught_within_0_65_s_of_the_limiter(omega_c_hz: float, alternation_s: float) -> None:
    """Issue 22 item 6 on the batch engine (the live loop's tick, simulated time, deterministic): the
    paper's DOB forced on the standstill bike at 10 kg with the calibrated rider enters the safe
    state with cause "oscillation" 0.61–0.62 s after the assist first reaches the limiter (the
    alternation detector alone: 1.13–1.52 s), and the torque is 0 N·m 50 ms later.

    Not 0.5 s (the issue's aim): until the third limit this cycle is a stroke assisted into one
    limit and braked into the other, which the stable DOBs of the next test do too, within a few
    per cent tick for tick (they never reach a third limit): tripping earlier trips them."""
    spec = RunSpec(sim=CONDITION_3, config=AssistConfig(omega_c_hz=omega_c_hz).with_paper_target(), segments=(Segment(4000),))
    result = batch.run(spec)
    first = _first_at_limit_s(result)
    entered = _entered(result)
    assert first is not None and entered and entered[0].cause == "oscillation"
    assert entered[0].detail.startswith("limiter_bang_bang: sustained oscillation")
    assert 0.0 < entered[0].t - first <= 0.65
    rows, t = result.rows, result.rows[:, COLUMN["t_s"]]
    after = rows[t >= entered[0].t + LimiterConfig().safe_ramp_s, COLUMN["assist_torque_nm"]]
    assert after.size and np.all(after == 0.0)
    slow = _entered(batch.run(replace(spec, oscillation=OscillationConfig(bang_bang_reversals=1000))))
    assert slow and slow[0].t - first > alternation_s


def _monitor_rows(run: batch.BatchRun) -> OscillationMonitor:
    """A fresh monitor fed the run's rows as the loop fed its own (saturated: the limiter changed the command)."""
    monitor = OscillationMonitor()
    for theta, command, applied in run.rows[:, [COLUMN["theta_h_rad"], COLUMN["assist_cmd_nm"], COLUMN["assist_torque_nm"]]]:
        monitor.update(float(theta), float(applied), bool(applied != command))
    return monitor


@pytest.mark.parametrize(("omega_c_hz", "torque_limit_nm"), [(8.0, 4.0), (8.0, 4.5), (8.0, 5.0), (10.0, 4.0)])
def test_the_stable_dobs_the_server_tests_run_do_not_trip(omega_c_hz: float, torque_limit_nm: float) -> None:
    """The DOB with a 0.2 kg·m² felt bar (tests/server/api/test_api.py's ASSISTING, its limits 4–5 N·m,
    and ω_c 10 Hz at 4 N·m) on the simulated demo's bike, switched on at rest: the stroke is assisted
    into one limit and braked into the other — the paper's DOB's first 0.5 s — and rings down below
    the limits: a chain of one reversal, where two trip."""
    config = AssistConfig(omega_c_hz=omega_c_hz, target_inertia_kgm2=0.2, target_damping_nms_per_rad=0.05)
    limits = LimiterConfig(max_abs_nm=torque_limit_nm)
    result = batch.run(RunSpec(sim=LIVE_BIKE, config=config, limits=limits, segments=(Segment(12_000),)))
    assert not _entered(result), result.events
    assert _first_at_limit_s(result, limits) is not None  # it does work the limiter
    assert _monitor_rows(result).longest_runs["bang_bang"] <= 1


NO_TRIP = {
    "cond3": named_condition("3").sim_changes(),
    "step_20deg": {"mass_kg": 10.0, "rider_profile": "step", "rider_params": {"step_deg": 20.0, "at_s": 1.0}},
    "toddler_shove": {**named_condition("3").sim_changes(), "grab_torque_nm": 8.0, "grab_start_s": 2.0, "grab_duration_s": 0.4},
    **{f"slalom_{v:g}ms_{m:g}kg": {"mass_kg": m, "speed_m_s": v, "rider_profile": "slalom"} for v in (3.0, 5.0) for m in (0.0, 10.0, 15.0)},
}


@pytest.mark.parametrize(
    ("law", "case"),
    [("default", c) for c in NO_TRIP] + [("proportional", c) for c in NO_TRIP if c != "step_20deg"],
)
def test_the_shipped_default_and_k_p_1_never_reach_the_limiter(law: str, case: str) -> None:
    """The shipped DOB and the torque-sensor law at K_p 1 in condition 3, a toddler's shove and the
    slalom at 3 and 5 m/s with 0–15 kg (the shipped DOB also a 20° step; K_p 1 with the step rider
    limit-cycles at ≈ 17 Hz on the motor side, which the torque detector rightly ends): no trip, the
    applied torque never reaches the limiter's bound (the bang–bang detector has nothing to count),
    no alternation run beyond 1 of the 6 that trip."""
    config = AssistConfig() if law == "default" else AssistConfig(mode="proportional", proportional_gain=1.0)
    result = batch.run(RunSpec(sim=apply_knobs(SimConfig(), NO_TRIP[case]), config=config, segments=(Segment(12_000),)))
    assert not _entered(result), result.events
    assert _first_at_limit_s(result) is None
    assert max(_monitor_rows(result).longest_runs.values()) <= 1


@pytest.mark.parametrize("freq_hz", [1.0, 1.1])
@pytest.mark.parametrize(("target_inertia_kgm2", "target_damping", "omega_c_hz"), [(0.3, 0.007, 3.0), (0.2, 0.05, 8.0)], ids=["light", "assisting"])
def test_a_vigorous_rider_driving_a_strong_assist_into_both_limits_does_not_trip(
        freq_hz: float, target_inertia_kgm2: float, target_damping: float, omega_c_hz: float) -> None:
    """A 30° sine rider at 1–1.1 Hz with a light felt bar (0.3 kg·m², ω_c 3 Hz; or the server tests'
    0.2 kg·m² at 8 Hz) drives the assist into both limits on every swing: its first interval (the
    stroke that starts the motion) is quick, the next ≥ 1.6 times longer, then half a period
    (0.45–0.5 s) each — never two fast ones in a row. (At 1.2 Hz the intervals are 0.41 s, 4 %
    above the bound; from 1.25 Hz on such riding trips, as the alternation detector trips it too.)"""
    config = AssistConfig(omega_c_hz=omega_c_hz, target_inertia_kgm2=target_inertia_kgm2, target_damping_nms_per_rad=target_damping)
    sim = SimConfig(mass_kg=10.0, rider_profile="sine", rider_params={"amplitude_deg": 30.0, "freq_hz": freq_hz})
    result = batch.run(RunSpec(sim=sim, config=config, segments=(Segment(8000),)))
    assert not _entered(result), result.events
    assert _first_at_limit_s(result) is not None
    assert _monitor_rows(result).longest_runs["bang_bang"] == 1
