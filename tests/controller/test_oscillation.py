"""The run-time oscillation monitor: trips on sustained limit cycles above the steering band and
on the assist banging between its limits, not on riding; a forced unstable setting on the
simulated bike trips it, normal riding does not (the same through the batch engine, in simulated
time: tests/controller/test_oscillation_batch.py)."""

from __future__ import annotations

import math

import pytest

from controller.assist import AssistConfig, AssistController
from controller.limiter import LimiterConfig, TorqueLimiter
from controller.oscillation import OscillationConfig, OscillationMonitor, OscillationReason
from hwio.experiment import RunRecord, run_closed_loop
from hwio.sim import SimBike

DT = 1e-3


def _feed(monitor: OscillationMonitor, theta, torque=lambda t: 0.0, saturated=lambda t: False, seconds: float = 10.0) -> float | None:
    """Feed signals of t (s); returns the time of the trip, or None."""
    for k in range(int(seconds / DT)):
        t = k * DT
        if monitor.update(theta(t), torque(t), saturated(t)) is not OscillationReason.NONE:
            return t
    return None


def _monitor_run(record: RunRecord, config: OscillationConfig = OscillationConfig()) -> tuple[OscillationMonitor, float | None]:
    monitor = OscillationMonitor(config)
    for k, (theta, torque, sat) in enumerate(zip(record.theta_h_rad, record.motor_torque_nm, record.saturated)):
        if monitor.update(theta, torque, sat) is not OscillationReason.NONE:
            return monitor, k * DT
    return monitor, None


def _sim(config: AssistConfig | None, seconds: float, **knobs) -> RunRecord:
    bike = SimBike(**knobs)
    controller = AssistController(config) if config is not None else None
    with bike:
        return run_closed_loop(bike, controller, int(seconds / DT), limiter=TorqueLimiter(LimiterConfig()))


@pytest.mark.parametrize("freq_hz", [3.0, 6.0, 17.0])
def test_a_sustained_handlebar_oscillation_above_the_band_trips_with_its_frequency(freq_hz: float) -> None:
    monitor = OscillationMonitor()
    amplitude = math.radians(3.0)
    t_trip = _feed(monitor, lambda t: amplitude * math.sin(2 * math.pi * freq_hz * t), seconds=3.0)
    assert monitor.reason is OscillationReason.HANDLEBAR_OSCILLATION
    # six half-cycles, plus the high-pass's settling: within a few periods
    assert t_trip is not None and t_trip < 4.5 / freq_hz + 0.1
    assert monitor.frequency_hz == pytest.approx(freq_hz, rel=0.1)
    assert "oscillation" in monitor.detail
    # latched until reset
    assert monitor.update(0.0, 0.0, False) is OscillationReason.HANDLEBAR_OSCILLATION
    monitor.reset()
    assert not monitor.tripped and monitor.update(0.0, 0.0, False) is OscillationReason.NONE


def test_a_torque_oscillation_trips_and_a_small_one_does_not() -> None:
    big = OscillationMonitor()
    _feed(big, lambda t: 0.0, torque=lambda t: 2.0 * math.sin(2 * math.pi * 5.0 * t), seconds=2.0)
    assert big.reason is OscillationReason.TORQUE_OSCILLATION
    small = OscillationMonitor()  # 0.3 N·m ripple: below the 1 N·m threshold
    assert _feed(small, lambda t: 0.0, torque=lambda t: 0.3 * math.sin(2 * math.pi * 5.0 * t), seconds=5.0) is None


@pytest.mark.parametrize(("freq_hz", "amplitude_deg"), [(0.2, 30.0), (0.5, 30.0), (1.0, 30.0), (1.8, 20.0)])
def test_steering_below_the_band_does_not_trip_however_large(freq_hz: float, amplitude_deg: float) -> None:
    monitor = OscillationMonitor()
    theta = lambda t: math.radians(amplitude_deg) * math.sin(2 * math.pi * freq_hz * t)  # noqa: E731
    assert _feed(monitor, theta, torque=lambda t: 4.0 * math.sin(2 * math.pi * freq_hz * t), seconds=20.0) is None
    assert max(monitor.longest_runs.values()) <= 1


def test_limiter_alternation_trips_and_slow_saturated_strokes_do_not() -> None:
    """A bang–bang at ±5 N·m at 2 Hz trips; the same at the strokes' 0.5 Hz does not, nor a
    rounding-size 'saturation' alternating in sign."""
    square = lambda f: (lambda t: 5.0 if math.sin(2 * math.pi * f * t) >= 0 else -5.0)  # noqa: E731
    fast = OscillationMonitor()
    t_trip = _feed(fast, lambda t: 0.0, torque=square(2.0), saturated=lambda t: True, seconds=5.0)
    assert fast.reason in (OscillationReason.LIMITER_ALTERNATION, OscillationReason.TORQUE_OSCILLATION)
    assert t_trip is not None and t_trip < 3.5
    slow = OscillationMonitor()
    assert _feed(slow, lambda t: 0.0, torque=square(0.5), saturated=lambda t: True, seconds=20.0) is None
    crumbs = OscillationMonitor()
    tiny = lambda t: 1e-9 if int(t * 20) % 2 else -1e-9  # noqa: E731
    assert _feed(crumbs, lambda t: 0.0, torque=tiny, saturated=lambda t: True, seconds=5.0) is None


def test_the_paper_dob_on_the_sticking_tyre_trips_the_monitor() -> None:
    """Forced unstable setting: the paper's DOB (target J_R, ω_c 8 Hz), which the robust analysis
    calls unstable against the stuck patch, limit-cycles on the simulated bike at the limiter;
    the monitor catches it within 1.5 s, with the rider steering and with the hands off."""
    paper = AssistConfig(omega_c_hz=8.0).with_paper_target()
    riding = _sim(paper, 6.0, mass_kg=10.0)
    monitor, t_trip = _monitor_run(riding)
    assert t_trip is not None and t_trip < 1.5, monitor.longest_runs
    assert monitor.reason is OscillationReason.LIMITER_BANG_BANG
    assert 1.2 < monitor.frequency_hz < 4.0
    hands_off = _sim(paper, 6.0, mass_kg=10.0, rider_profile="torque_sine", rider_params={"amplitude_nm": 0.0}, grab_torque_nm=2.0)
    monitor, t_trip = _monitor_run(hands_off)
    assert t_trip is not None and t_trip < 2.5 and monitor.reason is OscillationReason.LIMITER_BANG_BANG
    # without the bang-bang detector the alternation detector catches them, later
    slow = OscillationConfig(bang_bang_reversals=1000)
    monitor, t_slow = _monitor_run(riding, slow)
    assert monitor.reason is OscillationReason.LIMITER_ALTERNATION and t_slow is not None and t_slow > 2.0
    monitor, t_slow = _monitor_run(hands_off, slow)
    assert monitor.reason is OscillationReason.LIMITER_ALTERNATION and t_slow is not None and t_slow > 3.0


RIDING = {
    "cond1": dict(mass_kg=0.0),
    "cond3": dict(mass_kg=10.0),
    "sine_1hz_30deg": dict(mass_kg=10.0, rider_profile="sine", rider_params={"amplitude_deg": 30.0, "freq_hz": 1.0}),
    "chirp_to_2hz": dict(mass_kg=10.0, rider_profile="chirp", rider_params={"amplitude_deg": 10.0, "f0_hz": 0.1, "f1_hz": 2.0, "duration_s": 8.0}),
    "step_20deg": dict(mass_kg=10.0, rider_profile="step", rider_params={"step_deg": 20.0, "at_s": 1.0}),
}
LIGHT_TARGET = AssistConfig(omega_c_hz=3.0, target_inertia_kgm2=0.3, target_damping_nms_per_rad=0.007)
"""A lively assist (target 0.3 kg·m², ω_c 3 Hz) that works the limiter and the high-passes; stable
against the rider and the stuck patch at 10 kg (robust analysis: σ 0.42 1/s at K 60, B 6), not
at 0 kg (its 10 kg model then renders a negative inertia), so it rides only with the load."""


@pytest.mark.parametrize(
    ("law", "case"),
    [("off", c) for c in RIDING]
    + [("default", c) for c in RIDING]
    + [("light_target", c) for c in ("cond3", "sine_1hz_30deg", "step_20deg")],
)
def test_normal_riding_does_not_trip_with_margin(law: str, case: str) -> None:
    """Riding below the band: no trip, and the longest run of fast alternations stays at most
    a third of what trips (the margin the thresholds leave)."""
    config = {"off": None, "default": AssistConfig(), "light_target": LIGHT_TARGET}[law]
    monitor, t_trip = _monitor_run(_sim(config, 8.0, **RIDING[case]))
    assert t_trip is None, (monitor.reason, monitor.frequency_hz)
    cfg = monitor.config
    assert max(monitor.longest_runs.values()) <= min(cfg.half_cycles, cfg.limiter_reversals) // 3
    assert monitor.longest_runs["bang_bang"] < cfg.bang_bang_reversals  # at most the quick first stroke


@pytest.mark.parametrize(
    "kwargs",
    [{"sample_hz": 50.0}, {"steering_band_hz": 0.0}, {"theta_amplitude_rad": -1.0}, {"torque_amplitude_nm": math.nan},
     {"half_cycles": 1}, {"limiter_reversals": 2.5}, {"limiter_band_hz": 1e6}],
)
def test_bad_thresholds_are_rejected(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        OscillationConfig(**kwargs)
