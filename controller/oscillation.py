"""Run-time oscillation monitor: defence in depth behind the stability guard.

The guard proves a configuration stable over the declared envelope; a bike outside it (a
stiffer grip, a heavier load, a wrong spring setting) can still turn the assist into a limit
cycle. This monitor watches, every tick, for what such a loop does and the rider does not:

* **limiter bang–bang** (the fast detector) — the applied T_M *held at the limiter's magnitude
  bound* with alternating sign: each entry at the opposite limit within half a period of
  `bang_bang_band_hz` (1.25 Hz: 0.4 s) of the previous entry, the bar having swung
  `bang_bang_swing_rad` (0.5°) with the previous episode's torque, and not slower than
  `bang_bang_growth` (1.4) times the previous interval; `bang_bang_reversals` (2) such
  reversals in a row trip, i.e. on entering the third limit. The paper's DOB forced on the
  standstill bike at 10 kg with the calibrated rider (ω_c 8 and 25 Hz) trips 0.61–0.62 s after
  the assist first reached the limiter (the alternation detector alone: 1.13–1.52 s), hands
  off 0.73–0.75 s (1.37–2.29 s). It cannot be much faster: until its third limit the cycle is a
  stroke assisted into one limit and braked into the other, and so is a stroke with the stable
  DOBs the server tests run on the live loop (J_T 0.2 kg·m², ω_c 8 or 10 Hz, 4–5 N·m: θ_H
  within 2° of the paper's DOB's over that 26° stroke), which never reach a third limit. The
  intervals that trip the DOB at condition 3 are 0.27–0.32 s, each within 1.11 times the
  previous, the bar swinging ≥ 1.5°. A rider's are longer: a strong assist driven into both
  limits on every swing by a 30° sine rider at ≤ 1.2 Hz gives one quick first interval (the
  stroke that starts the motion, followed by one ≥ 1.6 times longer) and then ≥ 0.41 s
  (tests/controller/test_oscillation_batch.py and test_oscillation.py);
* **limiter alternation** — the assist saturating (magnitude or slew) with alternating sign,
  each reversal within half a period of `limiter_band_hz` (1.2 Hz) of the previous one,
  `limiter_reversals` (6) in a row: a bang–bang that builds up slowly, stays slew-limited or
  lets the bar stand still. The paper's DOB (ω_c 8 Hz) on the sticking tyre swings the command
  between −5 and +5 N·m at ≈ 2 Hz with the rider's strokes and ≈ 1.3 Hz hands off, below the
  steering band's edge, so these two detectors look lower than the next two. A rider's
  reversals are further apart: even a vigorous 30° sine at 1 Hz that drives a strong assist into
  the limiter on every swing gives reversals ≈ 0.45–0.5 s apart (longest run of fast ones: 1),
  the paper's strokes 1.2–2.5 s;
* **narrow-band oscillation of θ_H or of the applied T_M above the steering band** — the
  signal high-passed at the band edge swings beyond an amplitude threshold, alternately
  positive and negative, for several consecutive half-cycles each shorter than half a period
  of the band edge (the unsaturated ones: the proportional law at K_p 2 on the rolling bike
  oscillates at ≈ 4.6 Hz, ± 2.5 N·m, below the limits).

Riders steer below ≈ 2 Hz (`steering_band_hz`): a rider's stroke, even a quick one, is one or
two half-cycles of the high-passed signal, not a train of them (the thresholds and the margins
to normal riding are measured in tests/controller/test_oscillation.py on the simulated bike:
riding off, with the default tuning and with a lively stable assist, the longest run of fast
alternations is 0–2 of the 6 that trip). The amplitude thresholds (1°, 1 N·m of the high-passed
signal) only keep quantisation and friction chatter out of the count. What trips is latched
until `reset()`.

Known trips that are not an instability of the loop: a child shaking the bar above 2 Hz hard
enough to swing it more than 1° (a 3 N·m shake at 3 Hz moves the held bar 0.65°); a rider who
drives a light felt handlebar through its resonance with the arms (≈ 1.3 Hz for 0.3 kg·m²)
while the assist sits at the limiter 50–70 % of the time; a rider steering at 1.25 Hz or faster
hard enough to drive a strong assist into both limits on every swing (the alternation detector
trips on it too, ≈ 1–2 s later). All end in the safe state (the assist ramps to zero), which is
where such a bar belongs.

Invariants of the kernel `oscillation_update` (the tests pin each):

* pure: its thresholds and state are the two float64 arrays (CFG_*, ST_* layouts); it allocates
  nothing and calls only `alternation_feed`, `bang_bang_feed` and `_trip`;
* a non-finite θ_H or T_M is not judged and changes no state (not even the tick count);
* once tripped it returns the same reason and changes no state until `reset()`;
* a tick counts for the bang–bang detector only when saturated *and* T_M equals the previous
  judged tick's T_M bit for bit: the limiter holds T_M unchanged only when the command lies
  beyond ±max_abs_nm and T_M already sits there (a slew-limited tick always moves it), so the
  detector needs no knowledge of the limit and follows a changed limit at once;
* the bang–bang chain grows only at an entry at the opposite limit with |T_M| above
  `torque_amplitude_nm`; it never exceeds the number of such entries minus one, and a trip
  needs `bang_bang_reversals` + 1 alternating entries within
  `bang_bang_reversals` · `max_bang_bang_ticks` ticks.

Per tick (`update`, the kernel `oscillation_update`): two biquad high-passes and a few comparisons
on floats; no allocation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from controller.kernels import kernel


class OscillationReason(str, Enum):
    """Why the monitor tripped (NONE while it has not)."""

    NONE = "none"
    LIMITER_ALTERNATION = "limiter_alternation"
    HANDLEBAR_OSCILLATION = "handlebar_oscillation"
    TORQUE_OSCILLATION = "torque_oscillation"
    LIMITER_BANG_BANG = "limiter_bang_bang"


@dataclass(frozen=True)
class OscillationConfig:
    """Thresholds of the monitor (defaults justified in the module docstring and the tests).

    Attributes:
        sample_hz: tick rate, Hz.
        steering_band_hz: upper edge of the band riders steer in, Hz: the high-pass corner, and
            a half-cycle counts only if shorter than 1/(2·steering_band_hz).
        theta_amplitude_rad: high-passed θ_H amplitude a half-cycle must exceed, rad.
        torque_amplitude_nm: high-passed applied T_M amplitude a half-cycle must exceed, N·m; also
            the |T_M| a saturated tick must have to count as a limiter reversal.
        half_cycles: consecutive qualifying half-cycles that make a sustained oscillation.
        limiter_band_hz: a saturated sign reversal counts if within 1/(2·limiter_band_hz) of the
            previous one, Hz.
        limiter_reversals: consecutive such reversals that make a limiter limit cycle.
        bang_bang_band_hz: an entry at the opposite limit counts if within
            1/(2·bang_bang_band_hz) of the previous entry, Hz.
        bang_bang_reversals: consecutive such limit-to-limit reversals that make a bang–bang.
        bang_bang_swing_rad: how far the bar must have swung in the direction of the previous
            episode's torque (from its extreme against it) for the reversal to count, rad.
        bang_bang_growth: a reversal slower than this multiple of the previous counted interval
            does not continue the chain (a transient that slows down) but starts a new one.
    """

    sample_hz: float = 1000.0
    steering_band_hz: float = 2.0
    theta_amplitude_rad: float = math.radians(1.0)
    torque_amplitude_nm: float = 1.0
    half_cycles: int = 6
    limiter_band_hz: float = 1.2
    limiter_reversals: int = 6
    bang_bang_band_hz: float = 1.25
    bang_bang_reversals: int = 2
    bang_bang_swing_rad: float = math.radians(0.5)
    bang_bang_growth: float = 1.4

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sample_hz) and 100.0 <= self.sample_hz <= 10_000.0):
            raise ValueError(f"sample_hz must be within 100…10000 Hz, got {self.sample_hz!r}")
        for name in ("steering_band_hz", "limiter_band_hz", "bang_bang_band_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.1 <= value <= 0.2 * self.sample_hz):
                raise ValueError(f"{name} must be within 0.1 Hz … sample_hz/5, got {value!r}")
        for name in ("theta_amplitude_rad", "torque_amplitude_nm", "bang_bang_swing_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        for name in ("half_cycles", "limiter_reversals", "bang_bang_reversals"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 2 <= value <= 1000):
                raise ValueError(f"{name} must be an integer within 2…1000, got {value!r}")
        if not (math.isfinite(self.bang_bang_growth) and 1.0 <= self.bang_bang_growth <= 10.0):
            raise ValueError(f"bang_bang_growth must be within 1…10, got {self.bang_bang_growth!r}")

    @property
    def max_half_period_ticks(self) -> int:
        """A half-cycle of θ_H or T_M longer than this is steering, not oscillation."""
        return int(self.sample_hz / (2.0 * self.steering_band_hz))

    @property
    def max_reversal_ticks(self) -> int:
        """A saturated reversal longer than this after the previous one is a stroke, not a limit cycle."""
        return int(self.sample_hz / (2.0 * self.limiter_band_hz))

    @property
    def max_bang_bang_ticks(self) -> int:
        """An entry at the opposite limit later than this after the previous entry is a stroke."""
        return int(self.sample_hz / (2.0 * self.bang_bang_band_hz))


def _highpass_coefficients(corner_hz: float, sample_hz: float) -> tuple[float, float, float, float, float]:
    """2nd-order Butterworth high-pass s²/(s² + √2·ω·s + ω²), Tustin prewarped at the corner:
    (b0, b1, b2, a1, a2) of y = b0·x + b1·x₁ + b2·x₂ − a1·y₁ − a2·y₂."""
    k = math.tan(math.pi * corner_hz / sample_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = norm
    return b0, -2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm


# Layout of the monitor's arrays. Configuration:
(CFG_B0, CFG_B1, CFG_B2, CFG_A1, CFG_A2, CFG_THETA_AMPLITUDE, CFG_TORQUE_AMPLITUDE, CFG_MAX_HALF_PERIOD_TICKS,
 CFG_MAX_REVERSAL_TICKS, CFG_HALF_CYCLES, CFG_LIMITER_REVERSALS, CFG_SAMPLE_HZ, CFG_MAX_BANG_BANG_TICKS,
 CFG_BANG_BANG_REVERSALS, CFG_BANG_BANG_SWING, CFG_BANG_BANG_GROWTH) = range(16)  # fmt: skip
# State: the tick count, the two high-passes, the peaks, the verdict, then four alternation counters,
# then the bang-bang detector's T_M of the previous judged tick, the bar's swing with the current
# episode's torque (the lowest sign·θ_H since the episode's entry, and 1 once θ_H rose
# bang_bang_swing_rad above it) and the ticks between the chain's last two entries.
(ST_TICK, ST_STARTED, ST_TH_X1, ST_TH_X2, ST_TH_Y1, ST_TH_Y2, ST_TM_X1, ST_TM_X2, ST_TM_Y1, ST_TM_Y2,
 ST_TH_PEAK, ST_TM_PEAK, ST_REASON, ST_FREQUENCY_HZ) = range(14)  # fmt: skip
ST_THETA_COUNTER, ST_TORQUE_COUNTER, ST_LIMITER_COUNTER, ST_BANG_BANG_COUNTER = 14, 19, 24, 29
# an alternation counter's fields, from its base: consecutive fast alternations beyond ±threshold,
# each within max_ticks of the previous one; span = the ticks they took (mean half-period =
# span/count); most = the longest run since reset (for the margins)
C_SIGN, C_LAST_TICK, C_COUNT, C_SPAN_TICKS, C_MOST = range(5)
ST_PREVIOUS_TORQUE, ST_SWING_LOW, ST_SWUNG, ST_LAST_INTERVAL = 34, 35, 36, 37
ST_SIZE = 38
REASON_CODES = (OscillationReason.NONE, OscillationReason.LIMITER_ALTERNATION, OscillationReason.HANDLEBAR_OSCILLATION,
                OscillationReason.TORQUE_OSCILLATION, OscillationReason.LIMITER_BANG_BANG)
"""`oscillation_update`'s return value indexes this."""


@kernel("float64(float64[::1], int64, float64, float64, float64, float64)")
def alternation_feed(st, base, threshold, max_ticks, value, tick):
    """The count of consecutive fast alternations after this sample (counter at `base` of `st`).

    An alternation is the signal entering the opposite side (beyond ∓threshold); its duration is
    the time since it entered the current side, so a half-cycle is timed from entry to entry
    whatever the amplitude.
    """
    if value > threshold:
        new = 1.0
    elif value < -threshold:
        new = -1.0
    else:
        return st[base + C_COUNT]
    if new == st[base + C_SIGN]:
        return st[base + C_COUNT]
    elapsed = tick - st[base + C_LAST_TICK]
    if st[base + C_SIGN] != 0.0 and elapsed <= max_ticks:
        st[base + C_COUNT] += 1.0
        st[base + C_SPAN_TICKS] += elapsed
        if st[base + C_COUNT] > st[base + C_MOST]:
            st[base + C_MOST] = st[base + C_COUNT]
    else:  # the first entry, or it stayed on one side longer than a half-cycle of the band edge
        st[base + C_COUNT] = 0.0
        st[base + C_SPAN_TICKS] = 0.0
    st[base + C_SIGN] = new
    st[base + C_LAST_TICK] = tick
    return st[base + C_COUNT]


@kernel("float64(float64[::1], float64[::1], float64, float64, float64)")
def bang_bang_feed(cfg, st, theta_h_rad, side, tick):
    """The bang–bang chain after a tick held at the limit on `side` (+1 or −1, |T_M| above the threshold).

    An entry at the opposite limit continues the chain when it comes within max_bang_bang_ticks of
    the previous entry, the bar having swung bang_bang_swing_rad with the previous torque, and not
    later than bang_bang_growth times the previous interval; one that meets the first two
    conditions but not the third starts a new chain of one (itself) — so does the first reversal
    of a chain, whatever the previous interval. Anything else — the first entry, a slow one, a bar
    that did not follow — starts a chain of none.
    """
    base = ST_BANG_BANG_COUNTER
    if side == st[base + C_SIGN]:
        return st[base + C_COUNT]
    elapsed = tick - st[base + C_LAST_TICK]
    if st[base + C_SIGN] != 0.0 and elapsed <= cfg[CFG_MAX_BANG_BANG_TICKS] and st[ST_SWUNG] != 0.0:
        if elapsed > cfg[CFG_BANG_BANG_GROWTH] * st[ST_LAST_INTERVAL]:
            st[base + C_COUNT] = 1.0  # slower than the chain so far (a transient): counted afresh
            st[base + C_SPAN_TICKS] = elapsed
        else:
            st[base + C_COUNT] += 1.0
            st[base + C_SPAN_TICKS] += elapsed
        st[ST_LAST_INTERVAL] = elapsed
        if st[base + C_COUNT] > st[base + C_MOST]:
            st[base + C_MOST] = st[base + C_COUNT]
    else:
        st[base + C_COUNT] = 0.0
        st[base + C_SPAN_TICKS] = 0.0
    st[base + C_SIGN] = side
    st[base + C_LAST_TICK] = tick
    st[ST_SWING_LOW] = side * theta_h_rad  # the bar's swing with the new torque is measured from here
    st[ST_SWUNG] = 0.0
    return st[base + C_COUNT]


@kernel("int64(float64[::1], float64[::1], int64, int64)")
def _trip(cfg, st, reason, counter):
    """Latch `reason` with the tripping counter's frequency (from its mean half-period)."""
    st[ST_REASON] = reason
    span = st[counter + C_SPAN_TICKS]
    st[ST_FREQUENCY_HZ] = cfg[CFG_SAMPLE_HZ] * st[counter + C_COUNT] / (2.0 * span) if span != 0.0 else 0.0
    return reason


@kernel("int64(float64[::1], float64[::1], float64, float64, boolean)")
def oscillation_update(cfg, st, theta_h_rad, motor_torque_applied_nm, saturated):
    """One `OscillationMonitor.update` on the arrays; the index of the reason in REASON_CODES."""
    if st[ST_REASON] != 0.0:
        return int(st[ST_REASON])
    if not (math.isfinite(theta_h_rad) and math.isfinite(motor_torque_applied_nm)):
        return 0
    tick = st[ST_TICK]
    st[ST_TICK] = tick + 1.0
    if st[ST_STARTED] == 0.0:  # start the high-passes at rest on the first sample (no step)
        st[ST_TH_X1] = st[ST_TH_X2] = theta_h_rad
        st[ST_TM_X1] = st[ST_TM_X2] = motor_torque_applied_nm
        st[ST_STARTED] = 1.0
    b0, b1, b2, a1, a2 = cfg[CFG_B0], cfg[CFG_B1], cfg[CFG_B2], cfg[CFG_A1], cfg[CFG_A2]
    th = b0 * theta_h_rad + b1 * st[ST_TH_X1] + b2 * st[ST_TH_X2] - a1 * st[ST_TH_Y1] - a2 * st[ST_TH_Y2]
    st[ST_TH_X2], st[ST_TH_X1], st[ST_TH_Y2], st[ST_TH_Y1] = st[ST_TH_X1], theta_h_rad, st[ST_TH_Y1], th
    tm = b0 * motor_torque_applied_nm + b1 * st[ST_TM_X1] + b2 * st[ST_TM_X2] - a1 * st[ST_TM_Y1] - a2 * st[ST_TM_Y2]
    st[ST_TM_X2], st[ST_TM_X1], st[ST_TM_Y2], st[ST_TM_Y1] = st[ST_TM_X1], motor_torque_applied_nm, st[ST_TM_Y1], tm
    if th > st[ST_TH_PEAK] or -th > st[ST_TH_PEAK]:
        st[ST_TH_PEAK] = th if th > 0.0 else -th
    if tm > st[ST_TM_PEAK] or -tm > st[ST_TM_PEAK]:
        st[ST_TM_PEAK] = tm if tm > 0.0 else -tm
    torque_threshold = cfg[CFG_TORQUE_AMPLITUDE]
    # limiter bang-bang: the bar's swing in the current episode's direction (sign · θ_H) from its
    # lowest point since the episode's entry; T_M held at the limit (saturated and unchanged)
    along = st[ST_BANG_BANG_COUNTER + C_SIGN] * theta_h_rad
    if along < st[ST_SWING_LOW]:
        st[ST_SWING_LOW] = along
    if along - st[ST_SWING_LOW] >= cfg[CFG_BANG_BANG_SWING]:
        st[ST_SWUNG] = 1.0
    held = saturated and motor_torque_applied_nm == st[ST_PREVIOUS_TORQUE]
    st[ST_PREVIOUS_TORQUE] = motor_torque_applied_nm
    if held:
        side = 1.0 if motor_torque_applied_nm > torque_threshold else (-1.0 if motor_torque_applied_nm < -torque_threshold else 0.0)
        if side != 0.0 and bang_bang_feed(cfg, st, theta_h_rad, side, tick) >= cfg[CFG_BANG_BANG_REVERSALS]:
            return _trip(cfg, st, 4, ST_BANG_BANG_COUNTER)
    if saturated and alternation_feed(st, ST_LIMITER_COUNTER, torque_threshold, cfg[CFG_MAX_REVERSAL_TICKS],
                                      motor_torque_applied_nm, tick) >= cfg[CFG_LIMITER_REVERSALS]:
        return _trip(cfg, st, 1, ST_LIMITER_COUNTER)
    if alternation_feed(st, ST_THETA_COUNTER, cfg[CFG_THETA_AMPLITUDE], cfg[CFG_MAX_HALF_PERIOD_TICKS], th,
                        tick) >= cfg[CFG_HALF_CYCLES]:
        return _trip(cfg, st, 2, ST_THETA_COUNTER)
    if alternation_feed(st, ST_TORQUE_COUNTER, torque_threshold, cfg[CFG_MAX_HALF_PERIOD_TICKS], tm,
                        tick) >= cfg[CFG_HALF_CYCLES]:
        return _trip(cfg, st, 3, ST_TORQUE_COUNTER)
    return 0


class OscillationMonitor:
    """Feed it every tick; it reports a sustained oscillation once (see module docstring).

    Its thresholds and state live in two arrays (`arrays`: CFG_*, ST_* layout) that
    `oscillation_update` steps.

    Attributes:
        reason: what tripped (`OscillationReason.NONE` until something does; then latched).
        frequency_hz: the tripping oscillation's frequency from its mean half-period, Hz (0 before).
    """

    def __init__(self, config: OscillationConfig = OscillationConfig()) -> None:
        self.config = config
        # Only a saturation with a real torque counts as a limiter reversal (the torque threshold): the
        # limiter also flags commands it changed by a rounding error, and a tiny command alternating in
        # sign is no limit cycle.
        self._cfg = np.array([*_highpass_coefficients(config.steering_band_hz, config.sample_hz),
                              config.theta_amplitude_rad, config.torque_amplitude_nm, config.max_half_period_ticks,
                              config.max_reversal_ticks, config.half_cycles, config.limiter_reversals, config.sample_hz,
                              config.max_bang_bang_ticks, config.bang_bang_reversals, config.bang_bang_swing_rad,
                              config.bang_bang_growth],
                             dtype=np.float64)
        self._st = np.zeros(ST_SIZE)

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(thresholds, state) as `oscillation_update` takes them (for a compiled loop: `hwio.batch`)."""
        return self._cfg, self._st

    def reset(self) -> None:
        """Forget everything (after the safe state was left, or a new run)."""
        self._st[:] = 0.0

    @property
    def reason(self) -> OscillationReason:
        return REASON_CODES[int(self._st[ST_REASON])]

    @property
    def frequency_hz(self) -> float:
        return float(self._st[ST_FREQUENCY_HZ])

    @property
    def tripped(self) -> bool:
        return self.reason is not OscillationReason.NONE

    def update(self, theta_h_rad: float, motor_torque_applied_nm: float, saturated: bool) -> OscillationReason:
        """One tick: θ_H (rad), the applied T_M (N·m) and the limiter's saturation flag.

        Returns the reason once tripped (and every tick after, until `reset`), else NONE.
        Non-finite inputs are not judged here (the loop's own checks handle them).
        """
        return REASON_CODES[oscillation_update(self._cfg, self._st, theta_h_rad, motor_torque_applied_nm, saturated)]

    @property
    def longest_runs(self) -> dict[str, int]:
        """The longest runs of fast alternations seen since `reset` (how close normal riding came)."""
        st = self._st
        return {"handlebar": int(st[ST_THETA_COUNTER + C_MOST]), "torque": int(st[ST_TORQUE_COUNTER + C_MOST]),
                "limiter": int(st[ST_LIMITER_COUNTER + C_MOST]), "bang_bang": int(st[ST_BANG_BANG_COUNTER + C_MOST])}

    @property
    def peak_highpassed(self) -> tuple[float, float]:
        """Largest |high-passed θ_H| (rad) and |high-passed T_M| (N·m) seen since `reset`."""
        return float(self._st[ST_TH_PEAK]), float(self._st[ST_TM_PEAK])

    @property
    def detail(self) -> str:
        """Text for the safe-state event (built only when asked, never per tick)."""
        reason = self.reason
        if reason is OscillationReason.NONE:
            return ""
        if reason in (OscillationReason.LIMITER_BANG_BANG, OscillationReason.LIMITER_ALTERNATION):
            where = "the assist banging between its limits"
        else:
            where = f"above the {self.config.steering_band_hz:g} Hz steering band"
        return f"{reason.value}: sustained oscillation at ≈ {self.frequency_hz:.1f} Hz ({where})"
