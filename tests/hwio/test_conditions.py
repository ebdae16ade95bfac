"""The paper's Section VI experiment on SimBike (calibration in docs/hwio.md).

Paper: condition 1 (0 kg, off) −3…4 N·m; condition 2 (10 kg, off) −3…6 N·m; condition 3
(10 kg, DOB on) back within condition 1. The model reproduces 1 and 2; the DOB at its
default ω_c = 8 Hz does NOT reproduce 3 (the linearised loop with the stuck tyre patch is
unstable for ω_c ≳ 4 Hz) — that test is an xfail that turns red if the DOB ever succeeds.
"""

from __future__ import annotations

import functools

import pytest

from hwio.experiment import ConditionResult, run_condition

DURATION_S = 12.0  # two full alternation cycles after the 2 s settle


@functools.lru_cache(maxsize=None)
def condition(number: int, mode: str = "dob", omega_c_hz: float = 8.0) -> ConditionResult:
    return run_condition(number, duration_s=DURATION_S, mode=mode, omega_c_hz=omega_c_hz)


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


@pytest.mark.xfail(strict=True, reason="DOB at ω_c 8 Hz is unstable against the stuck tyre patch in this model (docs/hwio.md)")
def test_condition_3_with_the_default_dob_is_back_within_condition_1() -> None:
    one, three = condition(1), condition(3)
    assert one.min_nm - 0.3 <= three.min_nm and three.max_nm <= one.max_nm + 0.3
