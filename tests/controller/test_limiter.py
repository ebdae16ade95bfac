"""The torque limiter: never exceeded whatever the law computes; slew; the safe-state ramp."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, note
from hypothesis import strategies as st

from controller import limiter as limiter_module
from controller.limiter import ST_LAST, TORQUE_LIMIT_CEILING_NM, LimiterConfig, TorqueLimiter, config_array

DT = 1e-3


@pytest.mark.parametrize("command", [1e12, -1e12, 1e308, -1e308, math.inf, -math.inf, math.nan, 5.0000001])
def test_magnitude_never_exceeded(command: float) -> None:
    lim = TorqueLimiter(LimiterConfig(max_abs_nm=3.0, max_slew_nm_per_s=1e5))
    for _ in range(100):
        out = lim.step(command, DT)
        assert math.isfinite(out.applied_nm)
        assert abs(out.applied_nm) <= 3.0


@pytest.mark.parametrize("target", [1e9, -1e9])
def test_slew_limit_per_tick_in_both_directions(target: float) -> None:
    """From the opposite limit to the commanded one: every step, up or down, is exactly slew·Δt."""
    lim = TorqueLimiter(LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=100.0))
    lim._last_nm = -math.copysign(5.0, target)  # at the opposite limit
    previous = lim.last_applied_nm
    direction = math.copysign(1.0, target)
    for _ in range(99):
        out = lim.step(target, DT)
        assert (out.applied_nm - previous) * direction == pytest.approx(100.0 * DT, abs=1e-12)
        assert out.saturated
        previous = out.applied_nm
    for _ in range(10):
        out = lim.step(target, DT)
        assert abs(out.applied_nm - previous) <= 100.0 * DT + 1e-12
        previous = out.applied_nm
    assert previous == pytest.approx(math.copysign(5.0, target))


def test_nonfinite_is_flagged_and_ramps_to_zero() -> None:
    cfg = LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=1000.0, safe_ramp_s=0.05)
    lim = TorqueLimiter(cfg)
    for _ in range(20):
        lim.step(5.0, DT)
    assert lim.last_applied_nm == pytest.approx(5.0)
    out = lim.step(math.nan, DT)
    assert out.nonfinite
    assert 0.0 <= out.applied_nm < 5.0
    for _ in range(60):
        out = lim.step(math.inf, DT)
    assert out.applied_nm == 0.0


@pytest.mark.parametrize("slew", [1.0, 50.0, 1e4])
def test_safe_ramp_reaches_zero_within_ramp_time(slew: float) -> None:
    cfg = LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=slew, safe_ramp_s=0.05)
    lim = TorqueLimiter(cfg)
    lim._last_nm = -5.0  # at the limit
    ticks = 0
    previous = 5.0
    while lim.step(-1e9, DT, safe=True).applied_nm != 0.0:
        ticks += 1
        assert abs(lim.last_applied_nm) <= previous  # monotone ramp, no overshoot through 0
        previous = abs(lim.last_applied_nm)
        assert ticks < 1000
    assert (ticks + 1) * DT <= cfg.safe_ramp_s + 1e-9


def test_lowering_the_limit_applies_at_once() -> None:
    lim = TorqueLimiter(LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=1e4))
    for _ in range(10):
        lim.step(5.0, DT)
    lim.reconfigure(LimiterConfig(max_abs_nm=1.0, max_slew_nm_per_s=1e4))
    assert abs(lim.step(5.0, DT).applied_nm) <= 1.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_abs_nm": 0.0},
        {"max_abs_nm": math.nan},
        {"max_abs_nm": 1e6},
        {"max_slew_nm_per_s": -1.0},
        {"max_slew_nm_per_s": math.inf},
        {"safe_ramp_s": 0.5},
    ],
)
def test_bad_limits_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        LimiterConfig(**kwargs)


def test_the_shipped_limits_and_the_ceiling() -> None:
    """The defaults are the reviewed limits the docs state (docs/experiments.md: 5 N·m, 200 N·m/s;
    the safe ramp 50 ms), and no configuration gets past the drive's 20 N·m ceiling, not even by
    the smallest step above it."""
    assert LimiterConfig() == LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=200.0, safe_ramp_s=0.05)
    assert TORQUE_LIMIT_CEILING_NM == 20.0
    assert LimiterConfig(max_abs_nm=TORQUE_LIMIT_CEILING_NM).max_abs_nm == 20.0
    with pytest.raises(ValueError, match="max_abs_nm"):
        LimiterConfig(max_abs_nm=math.nextafter(TORQUE_LIMIT_CEILING_NM, math.inf))


def test_limits_cannot_be_changed_behind_the_limiters_back() -> None:
    """A LimiterConfig is immutable (the loop and the server share them); the limiter reports the
    config it runs and its arrays are the ones it steps (what the compiled loop is handed)."""
    cfg = LimiterConfig(max_abs_nm=3.0)
    with pytest.raises(AttributeError):
        cfg.max_abs_nm = 19.0  # type: ignore[misc]
    lim = TorqueLimiter(cfg)
    assert lim.config is cfg
    new = LimiterConfig(max_abs_nm=2.0, max_slew_nm_per_s=50.0)
    lim.reconfigure(new)
    assert lim.config is new
    limits, state = lim.arrays
    assert list(limits) == list(config_array(new))
    out = lim.step(2.0, DT)
    assert state[ST_LAST] == lim.last_applied_nm == pytest.approx(50.0 * DT)
    with pytest.raises(AttributeError):
        out.applied_nm = 19.0  # type: ignore[misc]  # what was written is what is recorded


@pytest.mark.parametrize("safe", [False, True])
def test_a_corrupted_state_still_gives_a_finite_zero(safe: bool) -> None:
    """Belt and braces: should the remembered torque ever be NaN (a corrupted state array, which
    no finite input produces), the limiter applies 0 N·m, not NaN, and goes on from there."""
    lim = TorqueLimiter(LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=100.0))
    lim._last_nm = math.nan
    assert lim.step(3.0, DT, safe=safe).applied_nm == 0.0
    assert lim.last_applied_nm == 0.0
    assert lim.step(3.0, DT).applied_nm == pytest.approx(100.0 * DT)


def test_the_array_layouts_give_every_field_its_own_slot() -> None:
    """The limits array is `config_array`'s (one slot per CFG_* field) and the state array has
    exactly the ST_* fields, each in its own slot."""
    cfg_fields = sorted(v for k, v in vars(limiter_module).items() if k.startswith("CFG_"))
    st_fields = sorted(v for k, v in vars(limiter_module).items() if k.startswith("ST_") and k != "ST_SIZE")
    assert cfg_fields == list(range(len(config_array(LimiterConfig()))))
    assert st_fields == list(range(limiter_module.ST_SIZE))
    assert TorqueLimiter(LimiterConfig()).arrays[1].shape == (limiter_module.ST_SIZE,)


def test_reset_forgets_the_last_torque() -> None:
    """After reset the slew limit starts from 0 N·m (the drive is known to be at zero) and a safe
    ramp has nothing left to ramp."""
    lim = TorqueLimiter(LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=100.0))
    for _ in range(40):
        lim.step(5.0, DT)
    assert lim.last_applied_nm == pytest.approx(4.0)
    lim.reset()
    assert lim.last_applied_nm == 0.0
    assert lim.step(5.0, DT).applied_nm == pytest.approx(100.0 * DT)  # one slew step from zero, not from 4 N·m
    lim.reset()
    assert lim.step(3.0, DT, safe=True).applied_nm == 0.0


@pytest.mark.parametrize("dt", [math.nan, math.inf, -math.inf, 0.0, -1e-3])
def test_bad_dt_holds(dt: float) -> None:
    """A period that is not a positive finite time holds the torque where it is (neither zero nor the command)."""
    lim = TorqueLimiter(LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=200.0))
    for _ in range(15):
        lim.step(3.0, DT)
    assert lim.last_applied_nm == pytest.approx(3.0)
    held = lim.last_applied_nm
    for command in (-5.0, 0.0, 5.0):
        out = lim.step(command, dt)
        assert out.applied_nm == held and lim.last_applied_nm == held
    assert lim.step(5.0, DT).applied_nm == pytest.approx(held + 0.2)  # a good period moves it again


@pytest.mark.parametrize("command", [3.0, -4.0, math.nan, math.inf])
def test_cut_applies_zero_at_once_whatever_the_command(command: float) -> None:
    lim = TorqueLimiter(LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=200.0, safe_ramp_s=0.05))
    for _ in range(100):
        lim.step(4.0, 1e-3)
    assert lim.last_applied_nm == pytest.approx(4.0)
    out = lim.step(command, 1e-3, safe=True, cut=True)
    assert out.applied_nm == 0.0 and lim.last_applied_nm == 0.0
    assert out.nonfinite is (not math.isfinite(command))
    # after a cut, leaving the safe state the slew starts from zero
    assert lim.step(4.0, 1e-3).applied_nm == pytest.approx(0.2)


# --- properties: the limiter against its specification, under any input sequence ---------------


WILD = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 5e-324, 1e300, -1e300, math.nan, math.inf, -math.inf]),
    st.floats(-30.0, 30.0),
)
"""A command: anything a law might produce, with the interesting values often."""
PERIOD = st.one_of(
    st.just(DT), st.floats(1e-6, 0.1), st.sampled_from([0.0, -DT, math.nan, math.inf, -math.inf, 1e300])
)
"""A period: mostly valid, sometimes not a positive finite time (the limiter must hold then)."""
LIMITS = st.builds(
    LimiterConfig,
    max_abs_nm=st.floats(0.01, 20.0),
    max_slew_nm_per_s=st.floats(0.1, 1e6),
    safe_ramp_s=st.floats(1e-3, 0.05),
)
STEP = st.tuples(WILD, PERIOD, st.booleans(), st.booleans(), st.one_of(st.none(), LIMITS))
"""(command, Δt, safe, cut, new limits before this step or None)."""


def _expected_step(last: float, cfg: LimiterConfig, command: float, dt: float, ramp_rate: float) -> float:
    """The specification of one normal step, written independently of the code: the torque moves
    towards the command clamped to ±max_abs by at most slew·Δt (nothing for a Δt that is not a
    positive finite time), from the last torque clamped to the current ±max_abs."""
    start = max(-cfg.max_abs_nm, min(cfg.max_abs_nm, last))
    if not (math.isfinite(dt) and dt > 0.0):
        return start
    target = max(-cfg.max_abs_nm, min(cfg.max_abs_nm, command))
    reach = cfg.max_slew_nm_per_s * dt
    if abs(target - start) <= reach:
        return target
    return start + math.copysign(reach, target - start)


@given(LIMITS, st.lists(STEP, min_size=1, max_size=60))
def test_any_input_sequence_keeps_bounds_slew_and_ramp(limits: LimiterConfig, steps: list) -> None:
    lim = TorqueLimiter(limits)
    cfg = limits
    for command, dt, safe, cut, new_limits in steps:
        if new_limits is not None:
            lim.reconfigure(new_limits)
            cfg = new_limits
        last = lim.last_applied_nm
        start = max(-cfg.max_abs_nm, min(cfg.max_abs_nm, last))
        out = lim.step(command, dt, safe=safe, cut=cut)
        note(f"{last=} {command=} {dt=} {safe=} {cut=} -> {out}")
        applied = out.applied_nm
        assert math.isfinite(applied) and abs(applied) <= cfg.max_abs_nm
        assert lim.last_applied_nm == applied
        assert out.nonfinite is (not math.isfinite(command))
        valid_dt = math.isfinite(dt) and dt > 0.0
        if cut:
            assert applied == 0.0 and not out.saturated
        elif safe or not math.isfinite(command):
            # towards zero, never through it, and at least at the safe-state rate
            assert abs(applied) <= abs(start) and applied * start >= 0.0
            if valid_dt:
                assert abs(start) - abs(applied) >= min(abs(start), cfg.safe_ramp_rate_nm_per_s * dt) * (1 - 1e-12) - 1e-12
            else:  # held (a torque within 1e-9 N·m of zero is zero)
                assert applied == (0.0 if abs(start) <= 1e-9 else start)
            assert not out.saturated
        else:
            expected = _expected_step(last, cfg, command, dt, cfg.safe_ramp_rate_nm_per_s)
            assert applied == pytest.approx(expected, rel=1e-12, abs=1e-12)
            if valid_dt:
                assert abs(applied - start) <= cfg.max_slew_nm_per_s * dt * (1 + 1e-12) + 1e-12
            assert out.saturated is (applied != command)


@given(LIMITS, st.floats(-20.0, 20.0), st.floats(-1e300, 1e300))
def test_the_safe_ramp_reaches_zero_within_safe_ramp_s_from_anywhere(limits: LimiterConfig, start: float, command: float) -> None:
    lim = TorqueLimiter(LimiterConfig(max_abs_nm=20.0, max_slew_nm_per_s=limits.max_slew_nm_per_s, safe_ramp_s=limits.safe_ramp_s))
    lim._last_nm = start
    lim.reconfigure(limits)  # a lower magnitude limit too: the ramp starts from the clamped torque
    dt = limits.safe_ramp_s / 50.0
    ticks = 0
    previous = min(abs(start), limits.max_abs_nm)
    while True:
        applied = lim.step(command, dt, safe=True).applied_nm
        ticks += 1
        assert abs(applied) <= previous and applied * start >= 0.0
        previous = abs(applied)
        if applied == 0.0:
            break
        assert ticks <= 50
    assert ticks * dt <= limits.safe_ramp_s * (1 + 1e-9)


@given(LIMITS, st.lists(st.tuples(st.floats(-30.0, 30.0), st.booleans()), min_size=1, max_size=40))
def test_leaving_the_safe_state_resumes_from_the_torque_where_the_ramp_left_it(limits: LimiterConfig, steps: list) -> None:
    """The slew bounds the way back: no jump to the command after a ramp or a cut."""
    lim = TorqueLimiter(limits)
    for command, safe in steps:
        before = lim.last_applied_nm
        applied = lim.step(command, DT, safe=safe).applied_nm
        if not safe:
            assert abs(applied - before) <= limits.max_slew_nm_per_s * DT * (1 + 1e-12) + 1e-12
