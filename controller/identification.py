"""Fits of the identification experiments: the spring (Fig 7), the motor side and the handlebar side.

The paper identified k by the twist angle against torque (Section II-D, Fig 7) and the rest of
Table I "by preliminary experiments". The experiments are in `controller.identification_protocols`;
this module takes what one of them recorded (a `Recording`) and returns each parameter with a 95 %
interval and the fit's diagnostics (a `FitResult`). Pure: no I/O, no threads.

    fit_spring     bar clamped, slow torque ramp both ways → k (and f_M from the hysteresis)
    fit_motor      bar clamped, torque steps, the motor ringing on the spring → J_M, C_M, f_M
    fit_handlebar  bar free, hands off, chirp through the motor → J_H, C_H, f_H

The equations fitted are (1)–(2) with the corrected sign (MODEL_NOTES 1) and the dry friction
written out, as the simulated bike has it (MODEL_NOTES 4):

    J_M·θ̈_M + C_M·θ̇_M + f_M·sgn θ̇_M + b_M = T_M − k·(θ_M − θ_H)
    J_H·θ̈_H + C_H·θ̇_H + f_H·sgn θ̇_H + b_H = k·(θ_M − θ_H) (+ T_H if a rider torque is measured)

b_M, b_H are constant torques (a drive's current offset, a tilted stand) estimated and reported
but not part of the model. Each axis is fitted on its own — the spring torque k·twist is what the
two encoders measure between them — so the handlebar fit needs no motor parameters and the motor
fit no handlebar parameters; both need k, whose uncertainty is carried into theirs.

**How an axis is fitted** (`_fit_axis`: a masked, filtered equation error). The equation holds
exactly between samples: for sampled angles and a torque held over each period (ZOH), the
central second difference (θ_{k+1} − 2θ_k + θ_{k−1})/Δt² is the triangle-weighted average of θ̈
over [t_{k−1}, t_{k+1}], so it equals the same average of the torques: (T_{k−1} + T_k)/2 for the
held command, ≈ the sample itself for the smooth spring torque. The term that does not average
simply is sgn θ̇ on the samples next to a reversal, and a stuck axis has a static friction that is
not f·sgn at all. So (1) samples at rest or next to a velocity reversal get weight 0, with a
raised-cosine taper back to 1; (2) every column of the sample equation is multiplied by those
weights and low-pass filtered (Kaiser FIR, 100 dB stop band): a filtered sum of exact equations is
exact, and the filter removes what the differences do to the encoder quantisation (a second
difference multiplies it by 4/Δt² at Nyquist: J_H·θ̈_H would carry ≈ 200 N·m of noise
unfiltered); (3) ordinary least squares on the filtered equations. The weights must be smooth:
a jagged mask would fold the blue quantisation noise into the pass band. Filtering without the
mask (the usual state-variable filter) was tried first and is biased by 10–40 % on C_M: the
filtered velocity's zero crossings shift at the Coulomb kink, so the filtered sign regressor is
wrong by a little at every reversal, and C_M (ζ ≈ 0.004) is a small effect. Dry friction is its
own regressor (sgn θ̇), so it is identified as Coulomb friction and not folded into the viscous
term; the two are told apart because the viscous torque grows with the speed and the Coulomb
torque does not, which is why the motor steps and the chirp each cover a range of amplitudes.

**Intervals.** The filtered residuals are correlated over the filter length, so the covariance is
the cluster-robust (sandwich) estimate over contiguous time blocks several filter lengths long,
with Student's t at (blocks − 1) degrees of freedom (delta method for k = 1/slope and f_M = −c/slope);
k's variance is propagated into the motor and handlebar parameters through their exact linear
dependence on k. That covers the noise-like part of the error but not all of the encoder
quantisation's: the quantisation of a slow, smooth motion is not noise but a deterministic
function of the motion, and it moves C_H by ~2 % at 14 kg, more than the sandwich's scatter
(those intervals alone covered the truth 89 % of the time). Its size is measured on the bike's own
data: the fit is repeated on the recording re-quantised to 2 and 3 counts, in every alignment of the
coarse grid on the encoder's (`REQUANTISATIONS`), and s_q = rms((β_coarse − β)/factor) — the
estimate's sensitivity to where the grid falls, scaled to one count as if the error grew in
proportion to the count — is added to the sandwich in quadrature as a normal error:
half-width = √((t·se)² + (1.96·s_q)²) (`quantisation_se` in the diagnostics). Measured coverage of
these intervals over seeded repetitions: tests/controller/test_identification.py (they over-cover,
≈ 99 %, rather than under-cover).

Arrays: a `Recording` holds one row per controller tick: the sample at t_k and the torque the
drive held over [t_k, t_k+1) (the "assist_torque_nm" the loop applied at tick k). Sampling is
taken as uniform at `sample_hz` (the row index is the time base: a CAN backend's clock jitter does
not enter).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, cast
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import signal, stats

from controller.models import g_m
from controller.parameter_sets import PARAMETER_NAMES, Estimate
from controller.params import PlantParams
from controller.run_analysis import measured_frequency_response

Array = NDArray[np.float64]

# --- results ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class FitResult:
    """What one protocol's fit produced.

    Attributes:
        kind: "spring", "motor" or "handlebar".
        parameters: identified parameters by `PARAMETER_NAMES` name.
        diagnostics: JSON-ready fit details (method, residuals, R², the data used, and for the
            handlebar the measured frequency response with its coherence).
    """

    kind: str
    parameters: Mapping[str, Estimate]
    diagnostics: Mapping[str, Any]


def combine(fits: Sequence[FitResult]) -> dict[str, Any]:
    """The body of GET /api/identification/{id} without the status: every parameter identified so
    far (None for those no fit produced) and each fit's diagnostics under its kind."""
    parameters: dict[str, Any] = dict.fromkeys(PARAMETER_NAMES)
    for fit in fits:
        parameters.update({name: est.as_dict() for name, est in fit.parameters.items()})
    return {"parameters": parameters, "fit": {fit.kind: dict(fit.diagnostics) for fit in fits}}


@dataclass(frozen=True)
class Recording:
    """The arrays of one protocol run, one row per controller tick.

    Attributes:
        theta_h_rad, theta_m_rad: the encoder angles at t_k, rad.
        motor_torque_nm: the torque the drive held over [t_k, t_k+1), N·m: the command as the
            limiter passed it (not a measured current: the spring fit reads the ramp direction
            off its sample-to-sample change).
        sample_hz: the controller rate, Hz (rows are taken as uniformly spaced).
        rider_torque_nm: a measured rider torque at t_k, N·m, when the handlebar test is run
            with the hands lightly on the bar and a torque sensor (None = hands off, T_H = 0).
        encoder_quantum_rad: the encoders' count, rad (e.g. 2π/10 000); None = read off the data
            (`quanta`), which works for any encoder whose readings lie on a grid.
    """

    theta_h_rad: Array
    theta_m_rad: Array
    motor_torque_nm: Array
    sample_hz: float
    rider_torque_nm: Array | None = None
    encoder_quantum_rad: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sample_hz) and 100.0 <= self.sample_hz <= 10_000.0):
            raise ValueError(f"sample_hz must be within 100…10000 Hz, got {self.sample_hz!r}")
        columns = {"theta_h_rad": self.theta_h_rad, "theta_m_rad": self.theta_m_rad, "motor_torque_nm": self.motor_torque_nm}
        if self.rider_torque_nm is not None:
            columns["rider_torque_nm"] = self.rider_torque_nm
        n = None
        for name, values in columns.items():
            array = np.asarray(values, dtype=float)
            if array.ndim != 1 or not np.all(np.isfinite(array)):
                raise ValueError(f"{name} must be a 1-D array of finite numbers")
            if n is not None and array.size != n:
                raise ValueError(f"all columns must have the same length, {name} has {array.size} not {n}")
            n = array.size
            object.__setattr__(self, name, array)
        if n is None or n < int(2 * self.sample_hz):
            raise ValueError("a recording needs at least 2 s of samples")
        q = self.encoder_quantum_rad
        if q is not None and not (isinstance(q, (int, float)) and math.isfinite(q) and 0.0 < q < 0.1):
            raise ValueError(f"encoder_quantum_rad must be None or within (0, 0.1) rad, got {q!r}")

    @property
    def twist_rad(self) -> Array:
        """θ_M − θ_H, rad."""
        return self.theta_m_rad - self.theta_h_rad

    @property
    def quanta(self) -> tuple[float | None, float | None]:
        """The count of the handlebar and the motor encoder, rad (None: that angle never moved,
        or its readings are not on a grid)."""
        if self.encoder_quantum_rad is not None:
            return self.encoder_quantum_rad, self.encoder_quantum_rad
        return _grid_step(self.theta_h_rad), _grid_step(self.theta_m_rad)

    def requantised(self, factor: int, phase: float) -> Recording:
        """The same run as an encoder `factor` times coarser would have read it, its grid shifted
        by `phase` of a coarse count (both angles; one without a known count is left as is)."""
        angles = []
        for theta, quantum in zip((self.theta_h_rad, self.theta_m_rad), self.quanta):
            if quantum is None:
                angles.append(theta)
                continue
            coarse = factor * quantum
            angles.append(theta[0] + coarse * (np.round((theta - theta[0]) / coarse + phase) - phase))
        return replace(self, theta_h_rad=angles[0], theta_m_rad=angles[1])


def _grid_step(theta: Array) -> float | None:
    """The step of the grid the readings lie on (their smallest difference), or None."""
    steps = np.diff(np.unique(theta))
    steps = steps[steps > 1e-12]
    if steps.size == 0:
        return None
    step = float(steps.min())
    counts = (theta - theta[0]) / step
    return step if float(np.max(np.abs(counts - np.round(counts)))) < 1e-3 else None


REQUANTISATIONS: tuple[tuple[int, float], ...] = ((2, 0.25), (2, 0.75), (3, 0.0), (3, 1.0 / 3.0), (3, 2.0 / 3.0))
"""(factor, grid phase) of the coarser refits behind the quantisation error (module docstring):
every way a grid of 2 or 3 counts can lie on the encoder's without a reading on a cell edge."""


def _with_quantisation_error(fit: Callable[[Recording], FitResult], rec: Recording) -> FitResult:
    """`fit(rec)` with the quantisation's share of the error added to each interval in quadrature:
    s_q = rms over `REQUANTISATIONS` of (β(factor·q) − β(q))/factor, half-width √((t·se)² + (1.96·s_q)²)."""
    base = fit(rec)
    quanta = rec.quanta
    if quanta == (None, None):
        return replace(base, diagnostics={**base.diagnostics, "quantisation_se": None, "encoder_quantum_rad": [None, None]})
    coarse = [(factor, fit(rec.requantised(factor, phase))) for factor, phase in REQUANTISATIONS]
    parameters: dict[str, Estimate] = {}
    quantisation_se: dict[str, float] = {}
    for name, est in base.parameters.items():
        s_q = math.sqrt(float(np.mean([((c.parameters[name].value - est.value) / factor) ** 2 for factor, c in coarse])))
        half = math.hypot(est.half_width, 1.96 * s_q)
        parameters[name] = Estimate(est.value, (est.value - half, est.value + half))
        quantisation_se[name] = s_q
    diagnostics = {**base.diagnostics, "quantisation_se": quantisation_se, "encoder_quantum_rad": list(quanta)}
    return FitResult(base.kind, parameters, diagnostics)


# --- the regression core -----------------------------------------------------------------------


@dataclass(frozen=True)
class _LinearFit:
    coef: Array
    cov: Array
    t95: float
    residuals: Array
    r_squared: float
    n_blocks: int


def _linear_fit(X: Array, y: Array, block: NDArray[np.int64], sensitivity: Array | None = None, var_k: float = 0.0) -> _LinearFit:
    """OLS of y on X with the cluster-robust (CR1) covariance over the blocks `block` (one label
    per row, contiguous in time), plus ∂coef/∂k·var_k·∂coef/∂kᵀ when y depends linearly on an
    uncertain k through `sensitivity` = ∂y/∂k."""
    solution, *_ = np.linalg.lstsq(X, y, rcond=None)
    coef = cast(Array, solution)  # float64 for float64 X and y (numpy's stubs say floating[Any])
    residuals = y - X @ coef
    bread = np.linalg.inv(X.T @ X)
    labels, index = np.unique(block, return_inverse=True)
    scores = np.zeros((labels.size, X.shape[1]))
    np.add.at(scores, index, X * residuals[:, None])
    n, p, g = X.shape[0], X.shape[1], labels.size
    if g < 3:
        raise ValueError("too little usable data for an interval (fewer than 3 blocks)")
    correction = g / (g - 1) * (n - 1) / (n - p)
    cov = correction * bread @ (scores.T @ scores) @ bread
    if sensitivity is not None and var_k > 0.0:
        dcoef = bread @ (X.T @ sensitivity)
        cov = cov + var_k * np.outer(dcoef, dcoef)
    total = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(residuals @ residuals) / total if total > 0.0 else float("nan")
    return _LinearFit(coef, cov, float(stats.t.ppf(0.975, g - 1)), residuals, r2, g)


def _estimate(value: float, se: float, t95: float) -> Estimate:
    return Estimate(float(value), (float(value - t95 * se), float(value + t95 * se)))


def _lowpass(cutoff_hz: float, sample_hz: float) -> Array:
    """Kaiser-window FIR low-pass, 100 dB stop band, transition width = cutoff (linear phase)."""
    numtaps, beta = signal.kaiserord(100.0, cutoff_hz / (0.5 * sample_hz))
    return signal.firwin(numtaps | 1, cutoff_hz, window=("kaiser", beta), fs=sample_hz)


def _second_difference(x: Array, dt_s: float) -> Array:
    out = np.zeros_like(x)
    out[1:-1] = (x[2:] - 2.0 * x[1:-1] + x[:-2]) / (dt_s * dt_s)
    return out


def _central_difference(x: Array, dt_s: float) -> Array:
    out = np.zeros_like(x)
    out[1:-1] = (x[2:] - x[:-2]) / (2.0 * dt_s)
    return out


def _taper_weights(excluded: NDArray[np.bool_], taper: int) -> Array:
    """0 on excluded samples, rising as a raised cosine to 1 over `taper` samples away from them."""
    position = np.arange(excluded.size)
    bad = np.nonzero(excluded)[0]
    if bad.size == 0:
        return np.ones(excluded.size)
    after = np.searchsorted(bad, position)  # the first excluded sample at or after each one
    left, right = bad[np.maximum(after - 1, 0)], bad[np.minimum(after, bad.size - 1)]
    distance = np.minimum(np.abs(position - left), np.abs(right - position))
    return np.where(distance >= taper, 1.0, 0.5 - 0.5 * np.cos(np.pi * distance / taper))


@dataclass(frozen=True)
class _AxisFit:
    fit: _LinearFit
    used: NDArray[np.bool_]
    moving_fraction: float


def _fit_axis(theta: Array, known_torque: Array, sample_hz: float, cutoff_hz: float, *,
              extra: Array | None = None, sensitivity: Array | None = None, var_k: float = 0.0,
              min_block_s: float = 1.0, speed_floor_fraction: float = 0.02, reversal_margin: int = 1) -> _AxisFit:
    """Fit J·θ̈ + C·θ̇ + f·sgn θ̇ + b (+ c·extra) = known_torque for one axis (module docstring).

    Coefficient order: J, C, f, b (, c). `sensitivity` = ∂known_torque/∂k with var_k = Var(k̂).
    """
    dt = 1.0 / sample_hz
    taps = _lowpass(cutoff_hz, sample_hz)
    detect_taps = _lowpass(min(2.0 * cutoff_hz, 0.35 * sample_hz), sample_hz)
    half = taps.size // 2

    def smooth(x: Array, h: Array = taps) -> Array:
        return np.convolve(x, h, mode="same")

    speed = _central_difference(smooth(theta, detect_taps), dt)
    floor = speed_floor_fraction * float(np.percentile(np.abs(speed), 99))
    at_rest = np.abs(speed) <= floor
    direction = np.where(at_rest, 0.0, np.sign(speed))
    reversal = np.zeros(theta.size, dtype=bool)
    reversal[1:] = direction[1:] != direction[:-1]
    excluded = np.convolve((reversal | at_rest).astype(float), np.ones(2 * reversal_margin + 1), mode="same") > 0
    excluded[[0, -1]] = True
    weight = _taper_weights(excluded, taper=max(3, int(round(0.5 * sample_hz / cutoff_hz))))
    columns = [_second_difference(theta, dt), _central_difference(theta, dt), direction, np.ones_like(theta)]
    if extra is not None:
        columns.append(extra)
    X = np.column_stack([smooth(weight * c) for c in columns])
    y = smooth(weight * known_torque)
    support = smooth(weight)
    used = support >= 0.5
    used[: half + 1] = False
    used[-half - 1:] = False
    if used.sum() < 10 * X.shape[1]:
        raise ValueError("the axis hardly moved: too little usable data to fit")
    block_len = max(int(min_block_s * sample_hz), 4 * taps.size)
    block = np.arange(theta.size) // block_len
    s = smooth(weight * sensitivity)[used] if sensitivity is not None else None
    fit = _linear_fit(X[used], y[used], block[used], s, var_k)
    return _AxisFit(fit, used, float(np.mean(~at_rest)))


def _ringing_frequency_hz(theta: Array, sample_hz: float) -> float:
    """The dominant frequency of the axis's speed above 2 Hz (the motor ringing on the spring)."""
    speed = _central_difference(theta, 1.0 / sample_hz)
    spectrum = np.abs(np.fft.rfft(speed * np.hanning(speed.size)))
    freqs = np.fft.rfftfreq(speed.size, 1.0 / sample_hz)
    band = (freqs > 2.0) & (freqs < 0.3 * sample_hz)
    return float(freqs[band][np.argmax(spectrum[band])])


def _decimated(values: Array, n_max: int = 2000) -> list[float]:
    step = max(1, int(math.ceil(values.size / n_max)))
    return np.asarray(values[::step], dtype=float).tolist()


# --- the fits -----------------------------------------------------------------------------------


def _fit_spring(rec: Recording, block_s: float = 1.0) -> FitResult:
    """k from the clamped-bar torque ramp (Fig 7): twist = T_M/k − (f_M/k)·d − b/k + e per sample.

    d = ±1 is the ramp direction (sgn dT_M/dt): while the motor slides quasi-statically its
    friction is f_M·d, so twist against torque is two parallel lines 2·f_M/k apart, and the
    regression of the twist (the noisy variable: encoder quantisation) on the exact torque and d
    is unbiased. After each reversal (and from the start) the motor sticks until the torque has
    changed by 2·f_M (f_M from rest): those samples lie on a horizontal segment of the plot and
    are left out, first a quarter of the peak, then 3·f̂_M (at least 5 % of the peak) from a first
    fit. Also reported: f_M from this hysteresis (a cross-check of the motor fit's f_M) and the
    twist at zero torque.
    """
    torque, twist = rec.motor_torque_nm, rec.twist_rad
    peak = float(np.max(np.abs(torque)))
    if peak <= 0.0:
        raise ValueError("the spring recording has no torque ramp")
    slope = np.diff(torque, prepend=torque[0])
    direction = np.sign(slope)
    moving = direction != 0.0
    # torque at the last reversal (or where the ramp started), per sample
    turn = np.zeros(torque.size, dtype=bool)
    turn[1:] = (direction[1:] != direction[:-1]) & moving[1:]
    turn_torque = np.where(turn, torque, np.nan)
    turn_torque[0] = torque[0]
    last_turn = _forward_fill(turn_torque)
    travel_since_turn = np.abs(torque - last_turn)
    block = np.arange(torque.size) // int(block_s * rec.sample_hz)

    def regress(band: float) -> tuple[_LinearFit, NDArray[np.bool_]]:
        used = moving & (travel_since_turn > band)
        X = np.column_stack([torque, direction, np.ones_like(torque)])[used]
        return _linear_fit(X, twist[used], block[used]), used

    fit, used = regress(0.25 * peak)
    friction = -fit.coef[1] / fit.coef[0]
    band = float(min(max(3.0 * abs(friction), 0.05 * peak), 0.5 * peak))
    fit, used = regress(band)
    a, c, d = fit.coef
    k = 1.0 / a
    se_k = math.sqrt(fit.cov[0, 0]) / a**2
    grad_f = np.array([c / a**2, -1.0 / a, 0.0])  # f = −c/a
    f_m = -c / a
    se_f = math.sqrt(float(grad_f @ fit.cov @ grad_f))
    fitted = a * torque + c * direction + d  # the line of each ramp direction
    diagnostics = {
        "method": "twist regressed on torque and ramp direction (two parallel lines), stuck samples after each reversal left out",
        "n_samples": int(torque.size),
        "n_used": int(used.sum()),
        "excluded_band_nm": band,
        "r_squared": fit.r_squared,
        "residual_rms_rad": float(np.sqrt(np.mean(fit.residuals**2))),
        "n_blocks": fit.n_blocks,
        "twist_at_zero_torque_rad": float(d),
        "f_M_from_hysteresis_nm": _estimate(f_m, se_f, fit.t95).as_dict(),
        "plot": {
            "torque_nm": _decimated(torque),
            "twist_rad": _decimated(twist),
            "fitted_twist_rad": _decimated(fitted),
            "used": [bool(u) for u in _decimated(used.astype(float))],
            "direction": _decimated(direction),
        },
    }
    return FitResult("spring", {"k_nm_per_rad": _estimate(k, se_k, fit.t95)}, diagnostics)


def _forward_fill(values: Array) -> Array:
    """Each NaN replaced by the last non-NaN value before it (values[0] must be finite)."""
    index = np.where(np.isnan(values), 0, np.arange(values.size))
    np.maximum.accumulate(index, out=index)
    return values[index]


def _fit_motor(rec: Recording, k: Estimate | None) -> FitResult:
    """J_M, C_M, f_M from the torque steps with the bar clamped (works with the bar free too: the
    motor equation involves θ_H only through the twist).

    With k from the spring test, known torque = (T_{k−1} + T_k)/2 − k·twist (the held command
    averaged as the second difference averages θ̈) and k's variance is propagated; without it, k
    is estimated here as a fifth coefficient (reported in the diagnostics). Filter cut-off 3.5×
    the measured ringing frequency.
    """
    fs = rec.sample_hz
    held = np.empty_like(rec.motor_torque_nm)
    held[0] = rec.motor_torque_nm[0]
    held[1:] = 0.5 * (rec.motor_torque_nm[1:] + rec.motor_torque_nm[:-1])
    twist = rec.twist_rad
    ringing_hz = _ringing_frequency_hz(rec.theta_m_rad, fs)
    cutoff = float(np.clip(3.5 * ringing_hz, 10.0, 0.3 * fs))
    if k is not None:
        se_k = k.half_width / 1.96
        axis = _fit_axis(rec.theta_m_rad, held - k.value * twist, fs, cutoff, sensitivity=-twist, var_k=se_k**2)
        k_value = k.value
    else:
        axis = _fit_axis(rec.theta_m_rad, held, fs, cutoff, extra=twist)
        k_value = float(axis.fit.coef[4])
    fit = axis.fit
    se = np.sqrt(np.diag(fit.cov))
    j, c, f = fit.coef[:3]
    params = {
        "J_M_kgm2": _estimate(j, se[0], fit.t95),
        "C_M_nms_per_rad": _estimate(c, se[1], fit.t95),
        "f_M_nm": _estimate(f, se[2], fit.t95),
    }
    diagnostics: dict[str, Any] = {
        **_axis_diagnostics("motor", rec.theta_m_rad.size, axis, cutoff, se),
        "ringing_hz_measured": ringing_hz,
        "ringing_hz_model": math.sqrt(max(k_value, 0.0) / j) / (2.0 * math.pi) if j > 0 else None,
        "k_used_nm_per_rad": k_value,
    }
    if k is None:
        diagnostics["k_from_ringing"] = _estimate(k_value, se[4], fit.t95).as_dict()
    return FitResult("motor", params, diagnostics)


def _axis_diagnostics(name: str, n_samples: int, axis: Any, cutoff_hz: float, se: np.ndarray) -> dict[str, Any]:
    """What the motor and the handlebar fits both report of their axis fit (`_fit_axis`'s result, its
    coefficients' standard errors `se`; the fourth coefficient is the torque offset b, N·m)."""
    fit = axis.fit
    return {
        "method": f"masked, filtered equation error of the {name} axis (see controller.identification)",
        "n_samples": int(n_samples),
        "n_used": int(axis.used.sum()),
        "moving_fraction": axis.moving_fraction,
        "cutoff_hz": cutoff_hz,
        "r_squared": fit.r_squared,
        "residual_rms_nm": float(np.sqrt(np.mean(fit.residuals**2))),
        "n_blocks": fit.n_blocks,
        "torque_offset_nm": _estimate(float(fit.coef[3]), se[3], fit.t95).as_dict(),
    }


def _fit_handlebar(rec: Recording, k: Estimate, top_frequency_hz: float, frf_segment_s: float) -> FitResult:
    """J_H, C_H, f_H from the chirp with the bar free: known torque = k·twist (+ the measured
    rider torque when the hands were on the bar; its sensor offset goes into b_H), k's variance
    propagated. Filter cut-off 2.7× the chirp's top frequency. The diagnostics carry the measured
    frequency response θ_H / (k·twist) (H1, Welch) with its coherence beside the identified
    1/(J_H s² + C_H s).
    """
    fs = rec.sample_hz
    spring_torque = k.value * rec.twist_rad
    known = spring_torque if rec.rider_torque_nm is None else spring_torque + rec.rider_torque_nm
    cutoff = float(np.clip(2.7 * top_frequency_hz, 2.0, 0.3 * fs))
    se_k = k.half_width / 1.96
    axis = _fit_axis(rec.theta_h_rad, known, fs, cutoff, sensitivity=rec.twist_rad, var_k=se_k**2, min_block_s=4.0)
    fit = axis.fit
    se = np.sqrt(np.diag(fit.cov))
    j, c, f = fit.coef[:3]
    measured = measured_frequency_response(spring_torque, rec.theta_h_rad, fs, segment_s=frf_segment_s)
    diagnostics = {
        **_axis_diagnostics("handlebar", rec.theta_h_rad.size, axis, cutoff, se),
        "hands": "off" if rec.rider_torque_nm is None else "on (measured torque included)",
        "frequency_response": _frf_dict("θ_H / spring torque", measured, lambda s: 1.0 / (j * s**2 + c * s), 2.0 * top_frequency_hz),
    }
    params = {
        "J_H_kgm2": _estimate(j, se[0], fit.t95),
        "C_H_nms_per_rad": _estimate(c, se[1], fit.t95),
        "f_H_nm": _estimate(f, se[2], fit.t95),
    }
    return FitResult("handlebar", params, diagnostics)


def fit_spring(rec: Recording) -> FitResult:
    """k (N·m/rad) from the spring protocol's recording (method: `_fit_spring`), with the
    quantisation error."""
    return _with_quantisation_error(_fit_spring, rec)


def fit_motor(rec: Recording, k: Estimate | None = None) -> FitResult:
    """J_M, C_M, f_M from the motor protocol's recording (method: `_fit_motor`); k from the spring
    test, or None to estimate it here too."""
    return _with_quantisation_error(lambda r: _fit_motor(r, k), rec)


def fit_handlebar(rec: Recording, k: Estimate, top_frequency_hz: float = 3.0, frf_segment_s: float = 10.0) -> FitResult:
    """J_H, C_H, f_H from the handlebar protocol's recording (method: `_fit_handlebar`);
    `top_frequency_hz` is the chirp's f1."""
    return _with_quantisation_error(lambda r: _fit_handlebar(r, k, top_frequency_hz, frf_segment_s), rec)


def _frf_dict(label: str, measured: Mapping[str, list[float]], model: Callable[[NDArray[np.complex128]], NDArray[np.complex128]],
              f_max_hz: float) -> dict[str, Any]:
    """A measured response and its model on the Welch grid up to `f_max_hz` (beyond the chirp's
    band the estimate is noise); the model's phase is unwrapped from its low-frequency branch."""
    keep = np.asarray(measured["f_hz"]) <= f_max_hz
    f_hz = np.asarray(measured["f_hz"])[keep]
    h = model(2j * np.pi * f_hz)
    return {
        "label": label,
        "f_hz": f_hz.tolist(),
        "measured": {key: np.asarray(measured[key])[keep].tolist() for key in ("mag_db", "phase_deg")},
        "coherence": np.asarray(measured["coherence"])[keep].tolist(),
        "model": {"mag_db": (20.0 * np.log10(np.abs(h))).tolist(), "phase_deg": np.degrees(np.unwrap(np.angle(h))).tolist()},
    }


def motor_to_handlebar_response(rec: Recording, plant: PlantParams, top_frequency_hz: float = 3.0, segment_s: float = 10.0) -> dict[str, Any]:
    """The handlebar chirp's measured θ_H/T_M (H1 with coherence, up to twice the chirp's top
    frequency) beside G_M(s) = k/Δ of `plant` (e.g. the identified parameter set, or the running
    one): the plant the DOB inverts, measured against the model. Dry friction is not in G_M, so
    the two part where the bar sticks (low torque, low frequency)."""
    measured = measured_frequency_response(rec.motor_torque_nm, rec.theta_h_rad, rec.sample_hz, segment_s=segment_s)
    return _frf_dict("θ_H / T_M", measured, lambda s: g_m(s, plant), 2.0 * top_frequency_hz)
