"""Per-run figures and the measured frequency response, from recorded arrays (pure numpy/scipy).

Every function takes the columns of `controller.telemetry.FIELDS` as arrays (NaN = absent) and
returns plain dicts of floats, so the same numbers appear in the REST summary, the CSV and the
report.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray
from scipy import signal

Array = NDArray[np.float64]


def _range_stats(values: Array) -> dict[str, float | None]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"min": None, "max": None, "rms": None, "peak": None}
    return {
        "min": float(finite.min()),
        "max": float(finite.max()),
        "rms": float(math.sqrt(float(np.mean(finite**2)))),
        "peak": float(np.max(np.abs(finite))),
    }


def summarize_run(columns: Mapping[str, Array], target_theta_rad: Array | None = None) -> dict[str, object]:
    """Rider-torque range/RMS/peak (N·m), assist range, angle tracking, T̂_H error, roll RMS.

    Args:
        columns: arrays by `FIELDS` name, one entry per tick.
        target_theta_rad: the rider's target angle per tick, rad, when the run had one.

    Rows in safe state still count: they are part of what the rider felt.
    """
    rider = np.asarray(columns["rider_torque_nm"], dtype=float)
    estimate = np.asarray(columns["rider_torque_est_nm"], dtype=float)
    theta = np.asarray(columns["theta_h_rad"], dtype=float)
    t = np.asarray(columns["t_s"], dtype=float)
    summary: dict[str, object] = {
        "n_samples": int(t.size),
        "duration_s": float(t[-1] - t[0]) if t.size > 1 else 0.0,
        "rider_torque_nm": _range_stats(rider),
        "assist_torque_nm": _range_stats(np.asarray(columns["assist_torque_nm"], dtype=float)),
        "theta_h_deg": _range_stats(np.degrees(theta)),
        "safe_state_fraction": float(np.mean(np.asarray(columns["safe_state"], dtype=float) > 0.5)) if t.size else 0.0,
    }
    both = np.isfinite(rider) & np.isfinite(estimate)
    if both.any():
        err = estimate[both] - rider[both]
        summary["estimate_error_nm"] = {
            "rms": float(math.sqrt(float(np.mean(err**2)))),
            "peak": float(np.max(np.abs(err))),
            "bias": float(np.mean(err)),
            "lag_ms": _lag_ms(rider[both], estimate[both], t),
        }
    else:
        summary["estimate_error_nm"] = None  # no torque sensor: nothing to compare against
    if target_theta_rad is not None:
        err = np.degrees(theta - np.asarray(target_theta_rad, dtype=float))
        summary["tracking_error_deg"] = {"rms": float(math.sqrt(float(np.mean(err**2)))), "peak": float(np.max(np.abs(err)))}
    roll = np.asarray(columns["roll_rad"], dtype=float)
    summary["roll_rms_deg"] = (
        float(np.degrees(math.sqrt(float(np.nanmean(roll**2))))) if np.isfinite(roll).any() else None
    )
    return summary


def _lag_ms(reference: Array, delayed: Array, t: Array) -> float | None:
    """Lag (ms) of `delayed` behind `reference` at the cross-correlation peak, within ±0.5 s."""
    if reference.size < 16 or t.size < 2:
        return None
    dt = float(np.median(np.diff(t)))
    a = reference - reference.mean()
    b = delayed - delayed.mean()
    if not (np.any(a) and np.any(b)):
        return None
    max_lag = min(int(0.5 / dt), a.size - 1)
    corr = signal.correlate(b, a, mode="full", method="fft")
    lags = signal.correlation_lags(b.size, a.size, mode="full")
    keep = np.abs(lags) <= max_lag
    return float(lags[keep][np.argmax(corr[keep])] * dt * 1000.0)


def measured_frequency_response(
    input_signal: Array, output_signal: Array, sample_hz: float, segment_s: float = 20.0
) -> dict[str, list[float]]:
    """H1 estimate output/input with coherence (Welch, Hann, 50 % overlap).

    Returns f_hz, mag_db, phase_deg (unwrapped) and coherence (0…1); a point is trustworthy
    where the coherence is near 1, i.e. where the injected signal had energy.
    """
    x = np.asarray(input_signal, dtype=float)
    y = np.asarray(output_signal, dtype=float)
    nperseg = int(min(x.size, max(64, round(segment_s * sample_hz))))
    f, pxy = signal.csd(x, y, fs=sample_hz, nperseg=nperseg, detrend="linear")
    _, pxx = signal.welch(x, fs=sample_hz, nperseg=nperseg, detrend="linear")
    _, coh = signal.coherence(x, y, fs=sample_hz, nperseg=nperseg, detrend="linear")
    h = pxy / np.where(pxx > 0, pxx, np.nan)
    keep = f > 0
    return {
        "f_hz": f[keep].tolist(),
        "mag_db": (20.0 * np.log10(np.abs(h[keep]))).tolist(),
        "phase_deg": np.degrees(np.unwrap(np.angle(h[keep]))).tolist(),
        "coherence": coh[keep].tolist(),
    }
