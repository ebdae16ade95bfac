"""The oscillation monitor's rules at their bounds, through its public interface (whatever computes
it: Python or a compiled kernel): thresholds validated, the high-pass against scipy's Butterworth,
half-cycles timed strictly, non-finite input ignored, the trip latched until reset."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from controller import oscillation
from controller.oscillation import OscillationConfig, OscillationMonitor, OscillationReason

FS = 1000.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"sample_hz": 99.0}, {"sample_hz": 10_001.0}, {"sample_hz": math.nan},
        {"steering_band_hz": 0.09}, {"steering_band_hz": 200.1}, {"limiter_band_hz": math.inf},
        {"theta_amplitude_rad": 0.0}, {"torque_amplitude_nm": -1.0}, {"torque_amplitude_nm": math.nan},
        {"half_cycles": 1}, {"half_cycles": 1001}, {"half_cycles": 6.0}, {"limiter_reversals": 1},
    ],
)
def test_bad_thresholds_are_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        OscillationConfig(**kwargs)


def test_the_bounds_themselves_are_accepted() -> None:
    for kwargs in ({"sample_hz": 100.0, "steering_band_hz": 20.0, "limiter_band_hz": 0.1}, {"sample_hz": 10_000.0},
                   {"half_cycles": 2, "limiter_reversals": 1000}):
        OscillationConfig(**kwargs)


def test_the_half_period_bounds_in_ticks() -> None:
    cfg = OscillationConfig()
    assert cfg.max_half_period_ticks == int(FS / (2 * 2.0)) == 250
    assert cfg.max_reversal_ticks == int(FS / (2 * 1.2)) == 416
    assert OscillationConfig(sample_hz=500.0, steering_band_hz=3.0).max_half_period_ticks == 83


@pytest.mark.parametrize("freq_hz", [0.5, 2.0, 8.0, 40.0])
def test_the_high_pass_is_the_second_order_butterworth_at_the_steering_band(freq_hz: float) -> None:
    """The peak of the high-passed θ_H of a sine, after settling, is |H(f)|·A of scipy's digital
    Butterworth (bilinear, prewarped at the corner) — an independent design of the same filter."""
    b, a = signal.butter(2, 2.0, btype="highpass", fs=FS)
    _, h = signal.freqz(b, a, worN=[freq_hz], fs=FS)
    amplitude = math.radians(0.5)  # below the 1° threshold: it never trips
    t = np.arange(int(6 * FS)) / FS
    theta = amplitude * np.sin(2 * math.pi * freq_hz * t)
    monitor = OscillationMonitor()
    for x in theta[: int(3 * FS)]:
        monitor.update(float(x), 0.0, False)
    # the filter's own output over the same samples, from scipy, for the transient's peak
    y = signal.lfilter(b, a, theta - theta[0])
    assert monitor.peak_highpassed[0] == pytest.approx(np.max(np.abs(y[: int(3 * FS)])), rel=1e-6, abs=1e-12)
    assert np.max(np.abs(y[int(4 * FS):])) == pytest.approx(abs(h[0]) * amplitude, rel=0.01)
    assert not monitor.tripped


def test_six_fast_half_cycles_trip_five_do_not() -> None:
    """Square half-cycles 100 ms long (5 Hz) of ±2° in θ_H: the high-passed signal alternates once per half-cycle."""
    def feed(n_half_cycles: int) -> OscillationMonitor:
        monitor = OscillationMonitor()
        for _ in range(500):
            monitor.update(0.0, 0.0, False)
        level = 0.0
        for k in range(n_half_cycles + 1):
            level = math.radians(2.0) * (1 if k % 2 else -1)
            for _ in range(100):
                if monitor.update(level, 0.0, False) is not OscillationReason.NONE:
                    return monitor
        for _ in range(2000):  # held where it ended: no further step
            monitor.update(level, 0.0, False)
        return monitor

    assert feed(6).reason is OscillationReason.HANDLEBAR_OSCILLATION
    five = feed(5)
    assert not five.tripped and five.longest_runs["handlebar"] == 5


def test_six_saturated_reversals_trip_five_do_not() -> None:
    """The limiter limit cycle: the applied torque pinned at ±2 N·m (saturated), its sign reversed
    every 0.3 s — slower than the handlebar and torque counters count (a half-cycle under 0.25 s),
    within the limiter's 1/(2·1.2 Hz) — trips on the sixth reversal with the default thresholds."""
    def feed(reversals: int) -> OscillationMonitor:
        monitor = OscillationMonitor()
        torque = 0.0
        for k in range(reversals + 1):
            torque = 2.0 * (1 if k % 2 else -1)
            for _ in range(300):
                if monitor.update(0.0, torque, True) is not OscillationReason.NONE:
                    return monitor
        for _ in range(2000):
            monitor.update(0.0, torque, True)
        return monitor

    assert feed(6).reason is OscillationReason.LIMITER_ALTERNATION
    five = feed(5)
    assert not five.tripped and five.longest_runs["limiter"] == 5
    assert five.longest_runs["torque"] < 5  # the slow reversals are not a torque oscillation


def test_non_finite_input_is_ignored() -> None:
    clean, dirty = OscillationMonitor(), OscillationMonitor()
    for k in range(3000):
        theta = math.radians(3.0) * math.sin(2 * math.pi * 6.0 * k / FS)
        r1 = clean.update(theta, 0.0, False)
        dirty.update(math.nan, 0.0, False)
        dirty.update(theta, math.inf, True)
        r2 = dirty.update(theta, 0.0, False)
        assert r1 is r2
    assert clean.reason is OscillationReason.HANDLEBAR_OSCILLATION and clean.frequency_hz == dirty.frequency_hz


def test_a_trip_is_latched_reported_once_and_forgotten_by_reset() -> None:
    monitor = OscillationMonitor()
    assert monitor.detail == "" and monitor.frequency_hz == 0.0 and monitor.peak_highpassed == (0.0, 0.0)
    k = 0
    while monitor.update(0.0, 3.0 * math.sin(2 * math.pi * 5.0 * k / FS), False) is OscillationReason.NONE:
        k += 1
        assert k < 5000
    assert monitor.reason is OscillationReason.TORQUE_OSCILLATION and monitor.tripped
    assert monitor.frequency_hz == pytest.approx(5.0, rel=0.05)
    assert monitor.detail == f"torque_oscillation: sustained oscillation at ≈ {monitor.frequency_hz:.1f} Hz (above the 2 Hz steering band)"
    for _ in range(100):
        assert monitor.update(0.0, 0.0, False) is OscillationReason.TORQUE_OSCILLATION
    monitor.reset()
    assert not monitor.tripped and monitor.frequency_hz == 0.0 and max(monitor.longest_runs.values()) == 0
    assert monitor.peak_highpassed == (0.0, 0.0)


def test_the_state_layout_gives_every_field_its_own_slot() -> None:
    """The monitor's state array: the scalar fields and the three alternation counters (five fields
    each) occupy distinct slots and fill ST_SIZE exactly, so no counter writes another's field."""
    scalars = [v for k, v in vars(oscillation).items() if k.startswith("ST_") and k not in (
        "ST_SIZE", "ST_THETA_COUNTER", "ST_TORQUE_COUNTER", "ST_LIMITER_COUNTER")]
    fields = [v for k, v in vars(oscillation).items() if k.startswith("C_")]
    counters = [oscillation.ST_THETA_COUNTER, oscillation.ST_TORQUE_COUNTER, oscillation.ST_LIMITER_COUNTER]
    slots = scalars + [base + f for base in counters for f in fields]
    assert len(fields) == 5 and len(scalars) == 14
    assert sorted(slots) == list(range(oscillation.ST_SIZE))


def test_the_thresholds_cannot_be_changed_under_a_running_monitor() -> None:
    cfg = OscillationConfig()
    with pytest.raises(AttributeError):
        cfg.half_cycles = 100  # type: ignore[misc]
    monitor = OscillationMonitor(cfg)
    assert monitor.config is cfg
    thresholds, state = monitor.arrays
    assert thresholds.shape == (12,) and state.shape == (oscillation.ST_SIZE,)
    monitor.update(0.1, 0.0, False)
    assert state[oscillation.ST_TICK] == 1.0  # the array the monitor steps, not a copy
