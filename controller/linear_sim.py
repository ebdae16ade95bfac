"""Linear simulation of the paper's Section V-B (Figs 14–15): ideal, loaded, and assisted handlebar.

The plants are the linear models of `controller.models`, discretised by ZOH at the controller
period (exact for inputs held over each period, which T_M is); the assisted case runs the very
`AssistController` the loop runs, tick by tick. No friction and no T_ℓ: the nonlinear bike is
`hwio.sim`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from controller.assist import AssistConfig, AssistController
from controller.models import ideal_state_space, plant_state_space, zoh
from controller.params import PlantParams

Array = NDArray[np.float64]
TorqueProfile = Callable[[Array], Array]


def sine_torque(amplitude_nm: float = 0.02, freq_hz: float = 0.2, ramp_s: float = 5.0) -> TorqueProfile:
    """T_H(t) = A·sin(2π f t), N·m, faded in linearly over `ramp_s` seconds.

    0.02 N·m at 0.2 Hz swings the ideal handlebar by about ±30°. The fade-in keeps the
    free (undamped-angle) handlebars from inheriting a large mean velocity from the start.
    """

    def profile(t: Array) -> Array:
        fade = np.clip(t / ramp_s, 0.0, 1.0) if ramp_s > 0 else np.ones_like(t)
        return amplitude_nm * fade * np.sin(2.0 * math.pi * freq_hz * t)

    return profile


@dataclass(frozen=True)
class LinearRun:
    """Time series of one linear experiment, SI units, one row per controller tick."""

    t_s: Array
    rider_torque_nm: Array
    theta_ideal_rad: Array
    theta_loaded_rad: Array
    theta_assisted_rad: Array
    motor_torque_nm: Array
    rider_torque_est_nm: Array




def _simulate_lti(Ad: Array, Bd: Array, c: Array, u: Array) -> Array:
    x = np.zeros(Ad.shape[0])
    out = np.empty(u.shape[0])
    for k in range(u.shape[0]):
        out[k] = c @ x
        x = Ad @ x + Bd @ u[k]
    return out


def simulate(
    config: AssistConfig,
    duration_s: float = 50.0,
    rider_torque: TorqueProfile | None = None,
    actual_plant: PlantParams | None = None,
    torque_limit_nm: float = math.inf,
) -> LinearRun:
    """Run the three handlebars from rest under the same rider torque T_H(t).

    Args:
        config: the controller (its mode is used for the assisted run).
        duration_s: length, s (the paper: 50 s at 1 ms).
        rider_torque: T_H(t) in N·m; default `sine_torque()`.
        actual_plant: the loaded plant simulated, if it differs from the controller's model.
        torque_limit_nm: clip on T_M, N·m (∞ = the linear design).
    """
    dt = config.dt_s
    n = int(round(duration_s / dt))
    t = np.arange(n, dtype=np.float64) * dt
    torque = (rider_torque or sine_torque())(t)
    plant = actual_plant or config.plant

    Ai, Bi, Ci, _ = ideal_state_space(plant)
    Aid, Bid = zoh(Ai, Bi, dt)
    theta_ideal = _simulate_lti(Aid, Bid, Ci[0], torque[:, None])

    Ap, Bp, Cp, _ = plant_state_space(plant)
    Apd, Bpd = zoh(Ap, Bp, dt)
    theta_loaded = _simulate_lti(Apd, Bpd, Cp[0], np.column_stack([np.zeros(n), torque]))

    controller = AssistController(config)
    x = np.zeros(4)
    theta_assisted = np.empty(n)
    motor = np.empty(n)
    estimate = np.empty(n)
    c_theta = Cp[0]
    for k in range(n):
        theta = float(c_theta @ x)
        out = controller.compute(theta, float(torque[k]))
        applied = min(max(out.motor_torque_cmd_nm, -torque_limit_nm), torque_limit_nm)
        if not math.isfinite(applied):
            applied = 0.0
        controller.commit(applied)
        theta_assisted[k], motor[k], estimate[k] = theta, applied, out.rider_torque_est_nm
        x = Apd @ x + Bpd @ np.array([applied, torque[k]])
    return LinearRun(t, torque, theta_ideal, theta_loaded, theta_assisted, motor, estimate)
