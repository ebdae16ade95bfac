"""The safety limiter on the assist motor torque T_M: magnitude, slew rate, and the safe-state ramp.

Whatever the assist law computes (huge, NaN, ±inf), the torque handed to the drive obeys

    |T_M| ≤ max_abs_nm                           every tick, without exception
    |T_M(k) − T_M(k−1)| ≤ max_slew · Δt          in normal operation
    T_M → 0 at ≥ max(max_slew, max_abs/ramp_s)   in the safe state, so it is 0 within `safe_ramp_s`
    T_M = 0 at once                              when cut (an operator's emergency stop)

A non-finite command is replaced by "hold toward zero" (the safe-state ramp) and reported in
`LimiterOutput.nonfinite`, so the loop can enter its safe state. Pure: no threads, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.kernels import kernel

TORQUE_LIMIT_CEILING_NM = 20.0
"""No configuration may allow more than this, N·m (the drive's rating referred to the handlebar)."""
SAFE_RAMP_MAX_S = 0.05
"""The safe-state ramp to 0 N·m may never take longer than this, s."""


@dataclass(frozen=True)
class LimiterConfig:
    """Limits of the torque limiter.

    Attributes:
        max_abs_nm: magnitude limit on T_M, N·m (> 0, ≤ TORQUE_LIMIT_CEILING_NM).
        max_slew_nm_per_s: slew-rate limit on T_M in normal operation, N·m/s (> 0).
        safe_ramp_s: in the safe state the torque reaches 0 within this time, s (> 0).
    """

    max_abs_nm: float = 5.0
    max_slew_nm_per_s: float = 200.0
    safe_ramp_s: float = 0.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_abs_nm) and 0.0 < self.max_abs_nm <= TORQUE_LIMIT_CEILING_NM):
            raise ValueError(f"max_abs_nm must be within (0, {TORQUE_LIMIT_CEILING_NM}] N·m, got {self.max_abs_nm!r}")
        if not (math.isfinite(self.max_slew_nm_per_s) and self.max_slew_nm_per_s > 0.0):
            raise ValueError(f"max_slew_nm_per_s must be finite and > 0 N·m/s, got {self.max_slew_nm_per_s!r}")
        if not (math.isfinite(self.safe_ramp_s) and 0.0 < self.safe_ramp_s <= SAFE_RAMP_MAX_S):
            raise ValueError(f"safe_ramp_s must be within (0, {SAFE_RAMP_MAX_S}] s, got {self.safe_ramp_s!r}")

    @property
    def safe_ramp_rate_nm_per_s(self) -> float:
        """Rate of the ramp to zero in the safe state, N·m/s (never slower than the slew limit)."""
        return max(self.max_slew_nm_per_s, self.max_abs_nm / self.safe_ramp_s)


@dataclass(frozen=True)
class LimiterOutput:
    """One tick of the limiter.

    Attributes:
        applied_nm: the torque to write to the drive, N·m.
        saturated: the magnitude or slew limit changed the (finite) command.
        nonfinite: the command was NaN or ±inf (it was ignored and the output ramps to 0).
    """

    applied_nm: float
    saturated: bool
    nonfinite: bool


@kernel("float64(float64, float64)")
def _clamp(value, bound):
    """min(max(value, −bound), bound), NaN passing through, Python's min/max written out."""
    low = -bound
    value = low if low > value else value  # = max(value, low): max keeps its first argument unless beaten
    return bound if bound < value else value  # = min(value, bound)


# Layout of the limiter's arrays.
CFG_MAX_ABS, CFG_MAX_SLEW, CFG_SAFE_RAMP_S, CFG_SAFE_RAMP_RATE = range(4)
ST_LAST, ST_RAMP_RATE, ST_RAMP_SET = range(3)
"""The last applied torque, N·m; the safe-state ramp's rate, N·m/s, valid while ST_RAMP_SET is 1."""
ST_SIZE = 3


@kernel("Tuple((float64, boolean, boolean))(float64[::1], float64[::1], float64, float64, boolean, boolean)")
def limiter_step(cfg, st, command_nm, dt_s, safe, cut):
    """One `TorqueLimiter.step` on the arrays: (applied_nm, saturated, nonfinite)."""
    nonfinite = not math.isfinite(command_nm)
    if cut:
        st[ST_LAST] = 0.0
        st[ST_RAMP_SET] = 0.0
        return 0.0, False, nonfinite
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        dt_s = 0.0
    max_abs = cfg[CFG_MAX_ABS]
    last = _clamp(st[ST_LAST], max_abs)
    if safe or nonfinite:
        # The rate is fixed when the ramp starts (fast enough to reach 0 within safe_ramp_s
        # from where the torque is), so new limits mid-ramp can only speed it up.
        if st[ST_RAMP_SET] == 0.0:
            from_here = abs(last) / cfg[CFG_SAFE_RAMP_S]
            st[ST_RAMP_RATE] = from_here if from_here > cfg[CFG_SAFE_RAMP_RATE] else cfg[CFG_SAFE_RAMP_RATE]
            st[ST_RAMP_SET] = 1.0
        rate = cfg[CFG_SAFE_RAMP_RATE] if cfg[CFG_SAFE_RAMP_RATE] > st[ST_RAMP_RATE] else st[ST_RAMP_RATE]
        step = rate * dt_s
        applied = 0.0 if abs(last) <= step + 1e-9 else last - math.copysign(step, last)
        saturated = False
    else:
        st[ST_RAMP_SET] = 0.0
        step = cfg[CFG_MAX_SLEW] * dt_s
        target = _clamp(command_nm, max_abs)
        applied = last + _clamp(target - last, step)
        saturated = applied != command_nm
    applied = _clamp(applied, max_abs)
    if not math.isfinite(applied):  # belt and braces: cannot happen with finite limits
        applied = 0.0
    st[ST_LAST] = applied
    return applied, saturated, nonfinite


def config_array(config: LimiterConfig) -> np.ndarray:
    """The kernel's view of `config` (CFG_* layout)."""
    return np.array([config.max_abs_nm, config.max_slew_nm_per_s, config.safe_ramp_s, config.safe_ramp_rate_nm_per_s])


class TorqueLimiter:
    """Stateful limiter: remembers the last applied torque for the slew limit.

    Its limits and state live in two arrays (`arrays`: CFG_*, ST_* layout) that `limiter_step`
    steps; `reconfigure` and `reset` change them in place.
    """

    def __init__(self, config: LimiterConfig) -> None:
        self._config = config
        self._cfg = config_array(config)
        self._st = np.zeros(ST_SIZE)

    @property
    def config(self) -> LimiterConfig:
        return self._config

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(limits, state) as `limiter_step` takes them (for a compiled loop: `hwio.batch`)."""
        return self._cfg, self._st

    @property
    def last_applied_nm(self) -> float:
        """The torque applied at the previous tick, N·m."""
        return float(self._st[ST_LAST])

    @property
    def _last_nm(self) -> float:  # the attribute the state was before it moved into the array (tests place it)
        return float(self._st[ST_LAST])

    @_last_nm.setter
    def _last_nm(self, value: float) -> None:
        self._st[ST_LAST] = value

    def reconfigure(self, config: LimiterConfig) -> None:
        """New limits, effective at the next `step` (a lower magnitude limit applies at once)."""
        self._config = config
        self._cfg[:] = config_array(config)

    def reset(self) -> None:
        """Forget the last torque (the drive is known to be at 0 N·m)."""
        self._st[:] = 0.0

    def step(self, command_nm: float, dt_s: float, safe: bool = False, cut: bool = False) -> LimiterOutput:
        """Limit one command.

        Args:
            command_nm: the law's demand, N·m (any float, including NaN/inf).
            dt_s: time since the previous applied torque, s (nominal period × ticks elapsed).
            safe: in the safe state: ignore the command and ramp to 0.
            cut: ignore the command and apply 0 N·m now (stop category 0; the spring between
                motor and handlebar still passes the release on to the bar at its own rate).
        """
        applied, saturated, nonfinite = limiter_step(self._cfg, self._st, command_nm, dt_s, safe, cut)
        return LimiterOutput(applied_nm=applied, saturated=saturated, nonfinite=nonfinite)
