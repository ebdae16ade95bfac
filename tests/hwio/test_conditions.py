"""The paper's Section VI experiment on SimBike (calibration in docs/hwio.md).

Paper: condition 1 (0 kg, off) −3…4 N·m; condition 2 (10 kg, off) −3…6 N·m; condition 3
(10 kg, DOB on) back within condition 1. The model reproduces 1 and 2. Condition 3 with the DOB
is not reproduced: the paper's law (target J_R, ω_c 8 Hz) limit-cycles against the stuck tyre
patch; the default tuning, the only one the robust analysis accepts over the envelope, removes
nothing. Its test is a strict xfail that turns red the day a tuning does both (the trade-off
front: `python -m hwio.experiment --trade-off`, README).
"""

from __future__ import annotations

import functools

import pytest

from controller.assist import AssistConfig
from controller.limiter import LimiterConfig
from controller.robustness import robust_guard
from hwio.experiment import ConditionResult, TradeOffPoint, pareto_front, run_condition

DURATION_S = 12.0  # two full alternation cycles after the 2 s settle


@functools.cache
def condition(number: int, mode: str = "dob", omega_c_hz: float = 8.0) -> ConditionResult:
    """Condition `number`; condition 3 with the paper's law (`mode` at `omega_c_hz`) and a ±10 N·m clip."""
    return run_condition(number, duration_s=DURATION_S, mode=mode, omega_c_hz=omega_c_hz)


@functools.cache
def limited(number: int) -> ConditionResult:
    """Condition `number` through the loop's TorqueLimiter (5 N·m, 200 N·m/s), condition 3 with the default tuning."""
    return run_condition(number, duration_s=DURATION_S, config=AssistConfig(), limits=LimiterConfig())


def test_condition_1_no_mass_assist_off_is_about_minus3_to_4() -> None:
    r = condition(1)
    assert -3.5 <= r.min_nm <= -2.5
    assert 3.5 <= r.max_nm <= 4.5


def test_condition_2_ten_kg_assist_off_is_about_minus3_to_6_and_heavier_than_1() -> None:
    one, two = condition(1), condition(2)
    assert -4.5 <= two.min_nm <= -3.0
    assert 5.5 <= two.max_nm <= 6.5
    assert two.max_nm - one.max_nm > 1.5  # the load is felt, mostly on the quick CCW strokes


def test_condition_3_with_the_torque_sensor_proportional_law_is_back_within_condition_1() -> None:
    one, three = condition(1), condition(3, mode="proportional")
    assert three.finite
    assert one.min_nm - 0.3 <= three.min_nm and three.max_nm <= one.max_nm + 0.3


def test_the_papers_dob_limit_cycles_against_the_sticking_patch() -> None:
    """The paper's law at 8 Hz through the loop's limiter: it bangs between the limits (the robust
    analysis: unstable with the patch stuck) and the rider works harder than with no assist."""
    two = limited(2)
    paper = run_condition(3, duration_s=DURATION_S, config=AssistConfig(omega_c_hz=8.0).with_paper_target(), limits=LimiterConfig())
    assert paper.saturation_fraction > 0.01 and paper.motor_peak_nm == pytest.approx(5.0)
    assert paper.range_nm > two.range_nm


def test_the_default_tuning_rides_like_no_assist_without_touching_the_limiter() -> None:
    """What the robust default buys: nothing is made worse (condition 3 ≈ condition 2), nothing saturates."""
    two, three = limited(2), limited(3)
    assert three.finite and three.saturation_fraction == 0.0
    assert abs(three.range_nm - two.range_nm) < 0.05 * two.range_nm


@pytest.mark.xfail(
    strict=True,
    reason="No DOB tuning the robust analysis accepts over the envelope reduces condition 3: with 0 kg in the "
    "envelope a 10 kg model may remove no inertia or damping (target_floor), and the best of the law family on "
    "this bike even ignoring robustness reaches 8.24 N·m against 7.80 (python -m hwio.experiment --trade-off)",
)
def test_condition_3_with_the_default_dob_is_back_within_condition_1() -> None:
    """The issue's bar: condition 3 with the default tuning (the DOB, no torque sensor, the loop's
    limiter) within condition 1's range + 15 %, the limiter saturated < 1 % of the time, and the
    tuning stable over the whole envelope."""
    one, three = limited(1), limited(3)
    assert robust_guard(AssistConfig()).stable_everywhere
    assert three.range_nm <= 1.15 * one.range_nm and three.saturation_fraction < 0.01


def test_the_pareto_front_keeps_exactly_the_undominated_tunings() -> None:
    def point(reduction: float, margin: float) -> TradeOffPoint:
        return TradeOffPoint(AssistConfig(), margin, {}, 0.0, reduction, 0.0)

    a, b, c, d = point(0.5, -2.0), point(0.1, 0.2), point(0.3, -0.5), point(0.2, -1.0)  # d is beaten by c
    assert pareto_front([a, b, c, d]) == [a, c, b]
