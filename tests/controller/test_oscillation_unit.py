"""The oscillation monitor's rules at their bounds, through its public interface (whatever computes
it: Python or a compiled kernel): thresholds validated, the high-pass against scipy's Butterworth,
half-cycles timed strictly, the limiter bang–bang's conditions one by one, non-finite input
ignored, the trip latched until reset, the compiled kernels equal to their Python form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from controller import oscillation
from controller.oscillation import OscillationConfig, OscillationMonitor, OscillationReason, oscillation_update

FS = 1000.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"sample_hz": 99.0}, {"sample_hz": 10_001.0}, {"sample_hz": math.nan},
        {"steering_band_hz": 0.09}, {"steering_band_hz": 200.1}, {"limiter_band_hz": math.inf},
        {"theta_amplitude_rad": 0.0}, {"torque_amplitude_nm": -1.0}, {"torque_amplitude_nm": math.nan},
        {"half_cycles": 1}, {"half_cycles": 1001}, {"half_cycles": 6.0}, {"limiter_reversals": 1},
        {"bang_bang_band_hz": 0.09}, {"bang_bang_band_hz": 200.1}, {"bang_bang_band_hz": math.nan},
        {"bang_bang_reversals": 1}, {"bang_bang_reversals": 1001}, {"bang_bang_reversals": 2.0},
        {"bang_bang_swing_rad": 0.0}, {"bang_bang_swing_rad": -0.01}, {"bang_bang_swing_rad": math.inf},
        {"bang_bang_growth": 0.999}, {"bang_bang_growth": 10.001}, {"bang_bang_growth": math.nan},
    ],
)
def test_bad_thresholds_are_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        OscillationConfig(**kwargs)


def test_the_bounds_themselves_are_accepted() -> None:
    for kwargs in ({"sample_hz": 100.0, "steering_band_hz": 20.0, "limiter_band_hz": 0.1, "bang_bang_band_hz": 20.0},
                   {"sample_hz": 10_000.0, "bang_bang_band_hz": 0.1},
                   {"half_cycles": 2, "limiter_reversals": 1000, "bang_bang_reversals": 1000, "bang_bang_growth": 1.0},
                   {"bang_bang_reversals": 2, "bang_bang_growth": 10.0, "bang_bang_swing_rad": 1e-9}):
        OscillationConfig(**kwargs)


def test_the_half_period_bounds_in_ticks() -> None:
    cfg = OscillationConfig()
    assert cfg.max_half_period_ticks == int(FS / (2 * 2.0)) == 250
    assert cfg.max_reversal_ticks == int(FS / (2 * 1.2)) == 416
    assert OscillationConfig(sample_hz=500.0, steering_band_hz=3.0).max_half_period_ticks == 83
    assert cfg.max_bang_bang_ticks == int(FS / (2 * 1.25)) == 400
    assert OscillationConfig(sample_hz=500.0, bang_bang_band_hz=0.9).max_bang_bang_ticks == 277


def test_the_shipped_bang_bang_thresholds() -> None:
    """Pinned: what tests/controller/test_oscillation.py measures the margins of on the simulated bike."""
    cfg = OscillationConfig()
    assert (cfg.bang_bang_band_hz, cfg.bang_bang_reversals, cfg.bang_bang_growth) == (1.25, 2, 1.4)
    assert cfg.bang_bang_swing_rad == math.radians(0.5)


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

    six = feed(6)
    assert six.reason is OscillationReason.LIMITER_ALTERNATION
    assert six.detail == f"limiter_alternation: sustained oscillation at ≈ {six.frequency_hz:.1f} Hz (the assist banging between its limits)"
    assert six.longest_runs["bang_bang"] == 0  # the bar stands still: not the bang-bang detector's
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
    """The monitor's state array: the scalar fields and the four alternation counters (five fields
    each) occupy distinct slots and fill ST_SIZE exactly, so no counter writes another's field;
    likewise the thresholds fill their array."""
    counter_names = ("ST_THETA_COUNTER", "ST_TORQUE_COUNTER", "ST_LIMITER_COUNTER", "ST_BANG_BANG_COUNTER")
    scalars = [v for k, v in vars(oscillation).items() if k.startswith("ST_") and k not in ("ST_SIZE", *counter_names)]
    fields = [v for k, v in vars(oscillation).items() if k.startswith("C_")]
    counters = [getattr(oscillation, name) for name in counter_names]
    slots = scalars + [base + f for base in counters for f in fields]
    assert len(fields) == 5 and len(scalars) == 18
    assert sorted(slots) == list(range(oscillation.ST_SIZE))
    cfg_slots = [v for k, v in vars(oscillation).items() if k.startswith("CFG_")]
    assert sorted(cfg_slots) == list(range(len(OscillationMonitor().arrays[0])))


def test_the_thresholds_cannot_be_changed_under_a_running_monitor() -> None:
    cfg = OscillationConfig()
    with pytest.raises(AttributeError):
        cfg.half_cycles = 100  # type: ignore[misc]
    monitor = OscillationMonitor(cfg)
    assert monitor.config is cfg
    thresholds, state = monitor.arrays
    assert thresholds.shape == (16,) and state.shape == (oscillation.ST_SIZE,)
    monitor.update(0.1, 0.0, False)
    assert state[oscillation.ST_TICK] == 1.0  # the array the monitor steps, not a copy


# --- the limiter bang–bang: T_M held at alternating limits -----------------------------------------

def _bang_bang(intervals: tuple[int, ...], *, level: float = 5.0, other: float | None = None,
               bar: tuple[tuple[int, float], ...] = ((2, math.radians(3.0)),),
               config: OscillationConfig = OscillationConfig(), saturated: bool = True, lead: int = 200, tail: int = 2000,
               monitor: OscillationMonitor | None = None) -> tuple[OscillationMonitor, int | None, list[int]]:
    """Feed a bang–bang: after `lead` ticks at rest the applied torque jumps to level, −level, … (its
    first tick at a new value is not yet *held*: each entry is one tick after the jump), the entries
    `intervals` ticks apart, the last episode lasting `tail` (`other`: the second, fourth, … episodes'
    torque instead of −level). `bar`: the bar's moves in each episode,
    (tick into the episode, angle in that episode's torque direction, rad), from where the last
    episode left it. Returns (monitor, feed index of the trip or None, the entries' feed indices)."""
    monitor = monitor or OscillationMonitor(config)
    k, theta, entries = 0, 0.0, []
    for _ in range(lead):
        if monitor.update(theta, 0.0, False) is not OscillationReason.NONE:
            return monitor, k, entries
        k += 1
    for i, length in enumerate((*intervals, tail)):
        torque = level if i % 2 == 0 else (-level if other is None else other)
        entries.append(k + 1)
        moves = dict(bar)
        for j in range(length):
            theta += moves.get(j, 0.0) * (1.0 if torque > 0.0 else -1.0)
            if monitor.update(theta, torque, saturated) is not OscillationReason.NONE:
                return monitor, k, entries
            k += 1
    return monitor, None, entries


def test_a_saturated_square_wave_limit_cycle_trips_on_entering_its_third_limit() -> None:
    """Two limit-to-limit reversals 0.3 s apart, the bar swinging with the torque: the trip is the
    tick T_M is first held at the third limit, 0.6 s after the first; the frequency is the mean
    half-period's. One reversal (two limits) is a stroke braked at its end: no trip."""
    monitor, trip, entries = _bang_bang((300, 300))
    assert trip == entries[2] and entries[2] - entries[0] == 600
    assert monitor.reason is OscillationReason.LIMITER_BANG_BANG
    assert monitor.frequency_hz == pytest.approx(FS / 600.0, abs=1e-12)
    assert monitor.detail == f"limiter_bang_bang: sustained oscillation at ≈ {FS / 600.0:.1f} Hz (the assist banging between its limits)"
    assert monitor.update(0.0, 0.0, False) is OscillationReason.LIMITER_BANG_BANG  # latched
    one, trip, _ = _bang_bang((300,))
    assert trip is None and one.longest_runs["bang_bang"] == 1
    # the same with the first limit negative, and fewer fast reversals than a setting of three
    flipped, trip, entries = _bang_bang((300, 300), level=-5.0)
    assert trip == entries[2] and flipped.reason is OscillationReason.LIMITER_BANG_BANG
    three = OscillationConfig(bang_bang_reversals=3)
    assert _bang_bang((300, 300), config=three)[1] is None
    monitor, trip, entries = _bang_bang((300, 300, 300), config=three)
    assert trip == entries[3] and monitor.longest_runs["bang_bang"] == 3


def test_the_interval_bound_is_inclusive() -> None:
    """Entries 400 ticks apart (1/(2·1.25 Hz)) count, 401 do not, whichever of the two intervals it is."""
    assert _bang_bang((400, 400))[0].reason is OscillationReason.LIMITER_BANG_BANG
    for intervals in ((401, 400), (400, 401)):
        monitor, trip, _ = _bang_bang(intervals)
        assert trip is None and monitor.longest_runs["bang_bang"] == 1, intervals


def test_the_bar_must_swing_with_the_torque() -> None:
    """Each counted reversal needs the bar to have moved bang_bang_swing_rad (0.5°) in the previous
    torque's direction from its lowest point since that torque's entry: a torque banging against a
    bar that stands still or moves the other way is not this detector's (the slower alternation
    detector takes it)."""
    assert _bang_bang((300, 300), bar=((2, math.radians(0.6)),))[0].tripped
    for bar in (((2, math.radians(0.4)),), (), ((2, -math.radians(3.0)),)):
        monitor, trip, _ = _bang_bang((300, 300), bar=bar)
        assert trip is None and monitor.longest_runs["bang_bang"] == 0, bar
    # against the torque first, then 0.8° back with it: 0.8° above its low, −0.2° from the entry
    back = ((2, -math.radians(1.0)), (100, math.radians(0.8)))
    assert _bang_bang((300, 300), bar=back)[0].reason is OscillationReason.LIMITER_BANG_BANG
    # the bound itself counts (0 → 0.25 → 0 rad: exact in floating point), a hair less does not
    exact = OscillationConfig(bang_bang_swing_rad=0.25)
    assert _bang_bang((300, 300), bar=((2, 0.25),), config=exact)[0].tripped
    assert not _bang_bang((300, 300), bar=((2, 0.2499),), config=exact)[0].tripped
    # the swing is measured per episode: a big swing in the first does not carry over to the second
    monitor = OscillationMonitor()
    monitor, trip, _ = _bang_bang((300,), bar=((2, math.radians(3.0)),), tail=300, monitor=monitor)
    assert trip is None
    monitor, trip, _ = _bang_bang((1,), bar=(), lead=0, tail=300, monitor=monitor)  # − (still bar), then +
    assert trip is None and monitor.longest_runs["bang_bang"] == 1


def test_only_a_torque_held_at_the_limit_beyond_the_threshold_counts() -> None:
    """Held = saturated and the very same T_M as on the previous tick (the limiter's magnitude bound,
    whatever it is); a slew-limited saturation moves T_M every tick. |T_M| must exceed the 1 N·m
    threshold; a held plateau below it neither counts nor breaks a chain."""
    monitor, trip, _ = _bang_bang((300, 300), saturated=False)
    assert trip is None and monitor.longest_runs["bang_bang"] == 0
    slewing = OscillationMonitor()
    for k in range(1200):
        side = 1.0 if (k // 300) % 2 == 0 else -1.0
        assert slewing.update(0.05 * side, side * (4.0 + 1e-3 * (k % 2)), True) is OscillationReason.NONE
    assert slewing.longest_runs["bang_bang"] == 0
    for level, other in ((1.0, -5.0), (5.0, -1.0), (1.0, -1.0)):  # the threshold itself does not count
        assert _bang_bang((300, 300), level=level, other=other)[1] is None, (level, other)
    assert _bang_bang((300, 300), level=1.0 + 1e-9)[0].reason is OscillationReason.LIMITER_BANG_BANG
    assert _bang_bang((300, 300), level=5.0, other=-1.0 - 1e-9)[0].reason is OscillationReason.LIMITER_BANG_BANG
    # +5 and +0.5 held in turn, the bar swinging: one side only, no reversal at all
    monitor, trip, _ = _bang_bang((300, 300, 300, 300), level=5.0, other=0.5)
    assert trip is None and monitor.longest_runs["bang_bang"] == 0
    # +5 held, then 50 ticks held at +0.5, −5 held, 50 at +0.5, …: the plateaus are ignored
    monitor, theta, k, trip = OscillationMonitor(), 0.0, 0, None
    for side in (1.0, -1.0, 1.0):
        for j in range(300):
            theta += side * math.radians(3.0) if j == 2 else 0.0
            if monitor.update(theta, side * 5.0 if j < 250 else 0.5, True) is not OscillationReason.NONE and trip is None:
                trip = k
            k += 1
    assert trip == 601 and monitor.reason is OscillationReason.LIMITER_BANG_BANG
    assert monitor.frequency_hz == pytest.approx(FS / 600.0)


def test_a_chain_that_slows_down_starts_afresh() -> None:
    """The chain's second interval may be at most bang_bang_growth (1.4) times its first: a rider's
    quick first stroke followed by a normal one is not a cycle. The failing reversal starts a new
    chain of one, so a third interval like it trips."""
    growth = OscillationConfig(bang_bang_growth=1.5)
    monitor, trip, entries = _bang_bang((200, 300), config=growth)  # 300 = 1.5 · 200: still a cycle
    assert trip == entries[2] and monitor.frequency_hz == pytest.approx(FS / 500.0)
    monitor, trip, _ = _bang_bang((200, 301), config=growth)
    assert trip is None and monitor.longest_runs["bang_bang"] == 1
    monitor, trip, entries = _bang_bang((200, 301, 301), config=growth)
    assert trip == entries[3] and monitor.frequency_hz == pytest.approx(FS / 602.0)
    # shorter intervals always continue it; the default growth is 1.4
    assert _bang_bang((300, 150))[0].tripped
    # a new chain after a slow reversal is timed from its own first entry (frequency of its two intervals)
    monitor, trip, entries = _bang_bang((300, 500, 300, 300))
    assert trip == entries[4] and monitor.frequency_hz == pytest.approx(FS / 600.0, abs=1e-12)
    assert _bang_bang((200, 279))[0].tripped and not _bang_bang((200, 281))[0].tripped


def test_a_single_step_a_riders_alternation_and_noise_do_not_trip() -> None:
    """A step into the limit held for seconds; a rider's strokes driving a strong assist into both
    limits (a quick first stroke, then 0.5 s apart: 1 Hz); noise on the torque and the bar."""
    step = OscillationMonitor()
    for k in range(10_000):
        assert step.update(math.radians(min(k, 1000) * 0.02), 5.0 if k > 100 else 0.05 * k, k > 100) is OscillationReason.NONE
    monitor, trip, _ = _bang_bang((200, 500, 500, 500, 500, 500), bar=((2, math.radians(30.0)),))
    assert trip is None and monitor.longest_runs["bang_bang"] == 1 and monitor.longest_runs["limiter"] == 1
    monitor, trip, _ = _bang_bang((200, 350, 430, 350), bar=((2, math.radians(30.0)),))  # 350 > 1.4 · 200, 430 > 400
    assert trip is None and monitor.longest_runs["bang_bang"] == 1
    rng = np.random.default_rng(22)
    noisy = OscillationMonitor()
    for _k in range(20_000):
        torque = float(rng.normal(0.0, 0.15))  # below the 1 N·m threshold: the sensor noise a K_p 1 law passes on
        assert noisy.update(float(rng.normal(0.0, math.radians(0.1))), torque, bool(rng.random() < 0.3)) is OscillationReason.NONE
    at_limit = OscillationMonitor()  # held at +5 with single-tick dips, the bar trembling
    for _k in range(20_000):
        dip = rng.random() < 0.05
        result = at_limit.update(float(rng.normal(0.0, math.radians(0.3))), 4.9 if dip else 5.0, not dip)
        assert result is OscillationReason.NONE
    assert at_limit.longest_runs["bang_bang"] == 0


def test_non_finite_input_changes_no_state_of_the_bang_bang() -> None:
    """NaN and ±inf samples between the ticks of a bang–bang leave the arrays exactly as they were:
    the same trip on the same judged tick (a NaN does not make the next tick look 'not held')."""
    clean, dirty = OscillationMonitor(), OscillationMonitor()
    theta = 0.0
    for k in range(1200):
        side = 1.0 if (k // 300) % 2 == 0 else -1.0
        if k % 300 == 2:
            theta += side * math.radians(2.0)
        for bad in ((math.nan, 5.0), (theta, math.inf), (theta, -math.nan), (math.inf, -5.0)):
            before = dirty.arrays[1].copy()
            dirty.update(bad[0], bad[1], True)
            assert np.array_equal(dirty.arrays[1], before)
        r1, r2 = clean.update(theta, side * 5.0, True), dirty.update(theta, side * 5.0, True)
        assert r1 is r2 and np.array_equal(clean.arrays[1], dirty.arrays[1])
    assert clean.reason is OscillationReason.LIMITER_BANG_BANG


def test_reset_forgets_the_bang_bang() -> None:
    monitor, trip, entries = _bang_bang((300, 300))
    assert trip is not None
    monitor.reset()
    assert not np.any(monitor.arrays[1]) and not monitor.tripped
    again, trip2, entries2 = _bang_bang((300, 300), monitor=monitor)
    assert again is monitor and trip2 is not None and trip2 - entries2[0] == trip - entries[0]


def test_the_compiled_bang_bang_kernels_equal_their_python_form() -> None:
    """oscillation_update and bang_bang_feed compiled and as Python (`.py_func`), bit for bit, on a
    bang–bang that trips with NaN samples and a slewing stretch among them (as tests/controller/
    test_kernels.py does for the other kernels)."""
    def both(kernel, *args):  # type: ignore[no-untyped-def]
        copies = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
        compiled = kernel(*args)
        python = getattr(kernel, "py_func", kernel)(*copies)
        assert compiled == python
        for a, c in zip(args, copies):
            if isinstance(a, np.ndarray):
                assert np.array_equal(a, c, equal_nan=True)
        return compiled

    rng = np.random.default_rng(6)
    cfg, st = OscillationMonitor().arrays
    theta, reasons = 0.0, []
    for k in range(1500):
        side = 1.0 if (k // 280) % 2 == 0 else -1.0
        if k % 280 == 3:
            theta += side * math.radians(2.0)
        torque = side * 5.0 if k % 280 < 200 else side * (3.0 + 1e-3 * k)
        sample = math.nan if k % 97 == 0 else theta + float(rng.normal(0.0, 1e-4))
        reasons.append(both(oscillation_update, cfg, st, sample, torque, k % 280 < 240))
    assert reasons[-1] == 4  # it tripped: the tripped path is covered too
    st = np.zeros(oscillation.ST_SIZE)
    for k in range(400):
        st[oscillation.ST_SWUNG] = float(k % 3 != 0)
        both(oscillation.bang_bang_feed, cfg, st, float(rng.normal(0.0, 0.1)), 1.0 if rng.random() < 0.5 else -1.0,
             float(k * int(rng.integers(50, 500))))
