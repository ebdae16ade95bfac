"""The toddler grabbing the handlebar: a torque on the steering axis that is not the rider's.

The child on the front seat sits between the rider's arms with the bar within reach; it can
shove the bar or shake it. For the assist this is a torque source T_c on the handlebar: it
enters eq (2) beside the rider's torque (J_H·θ̈_H = T_H + T_c + k(θ_M − θ_H) − …), the torque
sensor in the bar's shaft does not see it, and the DOB cannot tell it from the rider's (T̂_H
estimates T_H + T_c). So an assist that makes the bar feel lighter also lets the child move
it further; `hwio.sim.SimBike` takes a `ToddlerGrab` and the scenario of the tests measures how
much further than without assist, with the rider holding the bar.

Scale: a 2–3-year-old pushes or pulls with some 30–50 N; on the grip, ≈ 0.25 m from the
steering axis, that is 7–12 N·m at full effort, a few N·m casually. The default is no grab (0 N·m); the tests use a 5 N·m shove.

    shove (shake_hz = 0):  T_c = A·½(1 − cos(2π·τ/D)) for τ = t − start in [0, D]   (one smooth push)
    shake (shake_hz > 0):  T_c = A·w(τ)·sin(2π·f·τ), w the same raised cosine over D  (to and fro)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Callable

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class ToddlerGrab:
    """One grab of the bar by the child (SI units; grab_torque_nm = 0: no toddler at the bar).

    Attributes:
        grab_torque_nm: peak torque A, N·m (−20 … 20; the sign is the direction, CCW positive).
        grab_start_s: when the grab starts, s of simulated time.
        grab_duration_s: D, how long it lasts, s.
        grab_shake_hz: 0 for a shove, else the frequency of a shake, Hz.
    """

    grab_torque_nm: float = 0.0
    grab_start_s: float = 1.0
    grab_duration_s: float = 0.4
    grab_shake_hz: float = 0.0

    def __post_init__(self) -> None:
        checks = {
            "grab_torque_nm": (-20.0, 20.0),
            "grab_start_s": (0.0, 3600.0),
            "grab_duration_s": (0.01, 60.0),
            "grab_shake_hz": (0.0, 20.0),
        }
        for name, (low, high) in checks.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high):
                raise ValueError(f"toddler.{name} must be within {low}…{high}, got {value!r}")

    @property
    def active(self) -> bool:
        return self.grab_torque_nm != 0.0

    def torque_function(self) -> Callable[[float], float] | None:
        """t (s) → T_c (N·m), or None when there is no grab (so the simulator can skip it)."""
        if not self.active:
            return None
        amplitude, start, duration = self.grab_torque_nm, self.grab_start_s, self.grab_duration_s
        end = start + duration
        window_rate = TWO_PI / duration
        shake_rate = TWO_PI * self.grab_shake_hz
        cos, sin = math.cos, math.sin

        if shake_rate == 0.0:

            def shove(t_s: float) -> float:
                if t_s <= start or t_s >= end:
                    return 0.0
                return amplitude * 0.5 * (1.0 - cos(window_rate * (t_s - start)))

            return shove

        def shake(t_s: float) -> float:
            if t_s <= start or t_s >= end:
                return 0.0
            tau = t_s - start
            return amplitude * 0.5 * (1.0 - cos(window_rate * tau)) * sin(shake_rate * tau)

        return shake

    def torque_nm(self, t_s: float) -> float:
        """T_c at t_s, N·m (for tests and plots; the simulator uses `torque_function`)."""
        fn = self.torque_function()
        return fn(t_s) if fn is not None else 0.0
