"""Robust stability of the assist on the rolling bike: the law over speed, load and the rider's arms.

The standstill guard (`controller.robustness`) judges a law on the rig: the handlebar against the
tyre's contact patch. On the road the bar is the front frame of a bicycle whose roll and steer are
coupled (`controller.bicycle.coupled_state_space`), and below the weave speed that bicycle is not
stable by itself. So the question here is relative, as the issue that asked for it put it: *is the
assisted bike no less self-stable than the loaded bike with the assist off?* For every point of
the envelope

    speed (`RollingEnvelope.speeds_m_s`), load on the seat, the rider's arms (a spring–damper on the
    bar, hands off included), the observer's idea of the load (the bicycle law), one sample of delay,

the discrete loop as run (the plant ZOH at the controller's rate, the controller's own discrete
matrices, the arms' torque T_H = −K·δ − B·δ̇ also what a torque sensor reads) gives its least-stable
decay rate σ (the largest Re s, s = ln z / T, 1/s: > 0 grows). What is judged:

* hands off: every mode. Δσ = σ(assist) − σ(assist off) ≤ `TOLERANCE_PER_S`: the assisted bike is
  no less self-stable than the loaded bike without it;
* the rider's arms on the bar: the modes above the steering band (`STEERING_BAND_HZ`, the drive's
  spring resonance, the observer's) must decay, σ_fast < 0. The slow ones (capsize, weave) are the
  rider's to balance, and any law that amplifies the rider's torque stiffens passive arms — which a
  bicycle, steering into its lean, dislikes (a passive-arm model has no balance: the rider does);
  they are reported (`sigma_assisted_per_s`), not judged.

Which law runs where: the bicycle law (`controller.bicycle_assist`) above its hand-over speed
v_off (blend 1), its standstill law below v_on (blend 0) — both in the hysteresis band; any other
law at every speed. Blend 1 loops leave the standstill law's filters out (they do not reach the
motor then and are stable by themselves), blend 0 loops the bicycle law's observer likewise.

The bicycle law's observer: with `estimate_load` its load is the estimate, which the law waits for
before it takes over (`bicycle_assist.LOAD_INFORMATION_MIN`), so the points run it at the actual
load and `LOAD_ESTIMATE_ERROR_KG` either side of it; without, at the configured load, and the actual
load is within `FIXED_LOAD_BAND_KG` of it. Either way an observer off by the whole load is not in
the envelope: it makes the bike far less stable (measured: 15 kg on the seat, the observer at 0 kg,
a 20 Hz mode of the drive growing at 10 1/s at 8 m/s with K_b = 1).

What this cannot see: the rider's own active steering (its reflexes, the delays of the arms): a law
whose gain drives the rider's steering loop into a 3–5 Hz buzz (measured on the simulated rider,
`hwio.rider_balance`) passes here; the run-time oscillation monitor is the guard for that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller import bicycle_assist as ba
from controller.assist import AssistConfig, AssistMode, controller_state_space
from controller.models import zoh

TOLERANCE_PER_S = 0.1
"""How much faster, 1/s, the least-stable mode may grow hands off with the assist than without it."""
STEERING_BAND_HZ = 2.0
"""Modes below this frequency (Hz) are the rider's to balance; those above must decay whatever the arms."""
FIXED_LOAD_BAND_KG = 3.0
"""Without a load estimate: how far the actual load may be from the configured one, kg."""
LOAD_ESTIMATE_ERROR_KG = 1.0
"""With the estimate: how far it may be from the actual load once the law has taken over, kg. An
assumption the verdict rests on, not a measured bound: on the simulated slalom the estimate's p95
error while the law acts is 0.8–2.6 kg (mostly an under-estimate), and at a 2 kg band the default
bicycle law fails this guard (Δσ up to 1.1 1/s hands off at 7 m/s on an empty seat)."""


@dataclass(frozen=True)
class RollingEnvelope:
    """The rolling bikes a law must not make less self-stable (SI units).

    Attributes:
        speeds_m_s: forward speeds, m/s.
        loads_kg: loads on the front seat, kg (with a fixed-load law: only those within
            FIXED_LOAD_BAND_KG of its configured load, and that load itself).
        arms: (K N·m/rad, B N·m·s/rad) of the rider's arms on the bar; (0, 0) = hands off.
        delays: computation delays, samples (0 or 1).
    """

    speeds_m_s: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    loads_kg: tuple[float, ...] = (0.0, 5.0, 10.0, 15.0)
    arms: tuple[tuple[float, float], ...] = ((0.0, 0.0), (5.0, 0.5), (40.0, 3.0))
    delays: tuple[int, ...] = (0, 1)


DEFAULT_ROLLING_ENVELOPE = RollingEnvelope()


@dataclass(frozen=True)
class RollingPoint:
    """One rolling bike and what runs on it: its margin Δσ and the two decay rates (1/s)."""

    speed_m_s: float
    load_kg: float
    arm_stiffness_nm_per_rad: float
    arm_damping_nms_per_rad: float
    delay_samples: int
    law: str
    observer_load_kg: float | None
    sigma_assisted_per_s: float
    sigma_off_per_s: float
    worst_mode_hz: float
    sigma_fast_per_s: float

    @property
    def hands_off(self) -> bool:
        return self.arm_stiffness_nm_per_rad == 0.0 and self.arm_damping_nms_per_rad == 0.0

    @property
    def margin_per_s(self) -> float:
        """How far the point is from failing, 1/s (≤ 0 passes): hands off Δσ − TOLERANCE_PER_S,
        with arms σ_fast (the fastest-growing mode above the steering band)."""
        if self.hands_off:
            return self.sigma_assisted_per_s - self.sigma_off_per_s - TOLERANCE_PER_S
        return self.sigma_fast_per_s

    def as_dict(self) -> dict[str, Any]:
        return {"speed_m_s": self.speed_m_s, "load_kg": self.load_kg, "arm_stiffness_nm_per_rad": self.arm_stiffness_nm_per_rad,
                "arm_damping_nms_per_rad": self.arm_damping_nms_per_rad, "delay_samples": self.delay_samples,
                "law": self.law, "observer_load_kg": self.observer_load_kg,
                "sigma_assisted_per_s": self.sigma_assisted_per_s, "sigma_off_per_s": self.sigma_off_per_s,
                "sigma_fast_per_s": self.sigma_fast_per_s, "margin_per_s": self.margin_per_s,
                "worst_mode_hz": self.worst_mode_hz}


@dataclass(frozen=True)
class RollingReport:
    """The verdict over the rolling envelope and its worst point (largest Δσ)."""

    points: tuple[RollingPoint, ...] = field(repr=False)

    @property
    def worst(self) -> RollingPoint:
        return max(self.points, key=lambda p: p.margin_per_s)

    @property
    def stable_everywhere(self) -> bool:
        return self.worst.margin_per_s <= 0.0

    def as_dict(self, with_points: bool = False) -> dict[str, Any]:
        body: dict[str, Any] = {"stable_everywhere": self.stable_everywhere, "tolerance_per_s": TOLERANCE_PER_S,
                                "worst": self.worst.as_dict(), "points": len(self.points)}
        if with_points:
            body["grid"] = [p.as_dict() for p in self.points]
        return body


def _plant(load_kg: float, speed_m_s: float, config: AssistConfig, arms: tuple[float, float]) -> tuple[NDArray[np.float64], ...]:
    """(A_d, B_d for T_M, C_y [φ, φ̇, δ, θ_M], c_sensor: T_H = c_sensor·x) of the rolling bike with arms."""
    from controller.bicycle import SteerDrive, canonical, loaded_bicycle, parameter_set
    from controller.bicycle import coupled_state_space
    from controller.params import handlebar_for_mass

    can = canonical(loaded_bicycle(parameter_set("toddler_ebike"), load_kg))
    bearing = handlebar_for_mass(load_kg)
    motor = config.plant.motor
    drive = SteerDrive(config.plant.spring_stiffness_nm_per_rad, motor, bearing.viscous_nms_per_rad, 0.0)
    a, b, _ = coupled_state_space(can, drive, speed_m_s)
    k_arm, c_arm = arms
    sensor = np.zeros(6)
    sensor[1], sensor[4] = -k_arm, -c_arm
    a = a + np.outer(b[:, 1], sensor)
    ad, bd = zoh(a, b[:, 0:1], config.dt_s)
    cy = np.zeros((4, 6))
    cy[0, 0] = cy[1, 3] = cy[2, 1] = cy[3, 2] = 1.0
    return ad, bd[:, 0], cy, sensor


def _sigma(eig: NDArray[np.inexact[Any]], dt_s: float) -> tuple[float, float, float]:
    """(largest Re s, its |Im s|/2π Hz, largest Re s above STEERING_BAND_HZ) of discrete
    eigenvalues, 1/s (a pole at z = 0 decays at once; −inf when no mode is that fast)."""
    z = eig[np.abs(eig) > 1e-12]
    s = np.log(z.astype(complex)) / dt_s
    i = int(np.argmax(s.real))
    fast = s[np.abs(s.imag) > 2.0 * math.pi * STEERING_BAND_HZ]
    return float(s[i].real), float(abs(s[i].imag) / (2.0 * math.pi)), float(fast.real.max()) if fast.size else -math.inf


def _with_delay(a: NDArray[np.float64], b_u: NDArray[np.float64], u_row: NDArray[np.float64], delay: int) -> NDArray[np.float64]:
    """Closed-loop matrix x⁺ = a·x + b_u·u, u = u_row·x, with `delay` samples (0/1) between u and the plant."""
    if delay == 0:
        return a + np.outer(b_u, u_row)
    n = a.shape[0]
    out = np.zeros((n + 1, n + 1))
    out[:n, :n] = a
    out[:n, n] = b_u
    out[n, :n] = u_row
    return out


def _standstill_law_loop(config: AssistConfig, plant: tuple[NDArray[np.float64], ...], delay: int) -> NDArray[np.float64]:
    """The standstill law (its blocks, `controller_state_space`) on the rolling bike."""
    ad, bd, cy, sensor = plant
    ac, bc, cc, dc = controller_state_space(config, discrete=True)  # inputs [θ_H, T_M applied, T_H], outputs [T_M, T̂_H]
    theta = cy[2]
    n, m = ad.shape[0], ac.shape[0]
    # u = Cc·xc + Dc_θ·θ + Dc_τ·T_H (no T_M feedthrough); the controller is fed the torque it commanded
    u_row = np.concatenate([dc[0, 0] * theta + dc[0, 2] * sensor, cc[0]])
    top = np.hstack([ad, np.zeros((n, m))])
    bottom = np.hstack([np.outer(bc[:, 0], theta) + np.outer(bc[:, 2], sensor), ac])
    a = np.vstack([top, bottom])
    if delay == 0:
        return a + np.outer(np.concatenate([bd, bc[:, 1]]), u_row)
    closed = _with_delay(np.vstack([top, bottom]), np.concatenate([bd, np.zeros(m)]), u_row, 1)
    closed[n:n + m, :] += np.outer(bc[:, 1], np.concatenate([u_row, [0.0]]))  # the controller's own T_M: the commanded
    return closed


def _bicycle_law_loop(config: AssistConfig, plant: tuple[NDArray[np.float64], ...], speed_m_s: float,
                      observer_load_kg: float, delay: int) -> NDArray[np.float64]:
    """The bicycle law at blend 1 on the rolling bike (the kernels' arithmetic as matrices)."""
    ad, bd, cy, _ = plant
    table, coefficients = ba.bicycle_tables(config.plant.spring_stiffness_nm_per_rad, config.plant.motor.inertia_kgm2,
                                            config.plant.motor.viscous_nms_per_rad, config.dt_s)
    a_o, b_o, gain_l = ba.observer_matrices(table, speed_m_s, observer_load_kg)
    bp = ba.pack_parameters(config.bicycle_law, config.dt_s, coefficients)
    g, k_low, alpha = ba.law_row(bp, speed_m_s, observer_load_kg)
    n, no = ad.shape[0], ba.N_X
    c_o = np.zeros((ba.N_Y, no))
    c_o[0, ba.X_ROLL] = c_o[1, ba.X_ROLL_RATE] = c_o[2, ba.X_STEER] = c_o[3, ba.X_MOTOR] = 1.0
    m_o = np.eye(no) - gain_l @ c_o
    rider = np.zeros(no)
    rider[ba.X_RIDER] = 1.0
    # states [x (n), x̂⁻ (no), l (1)]: x̂ = M·x̂⁻ + L·C_y·x; l' = (1 − α)·l + α·T̂; u = g·x̂ + K_lf·l'
    est = np.hstack([gain_l @ cy, m_o, np.zeros((no, 1))])  # x̂ as a row block of the state
    low = (1.0 - alpha) * np.eye(1, n + no + 1, n + no)[0] + alpha * (rider @ est)
    u_row = g @ est + k_low * low
    size = n + no + 1
    a = np.zeros((size, size))
    a[:n, :n] = ad
    a[n:n + no, :] = a_o @ est
    a[n + no, :] = low
    if delay == 0:
        return a + np.outer(np.concatenate([bd, b_o, [0.0]]), u_row)
    closed = _with_delay(a, np.concatenate([bd, np.zeros(no + 1)]), u_row, 1)
    closed[n:n + no, :] += np.outer(b_o, np.concatenate([u_row, [0.0]]))  # the observer's commit: the commanded torque
    return closed


def rolling_guard(config: AssistConfig, envelope: RollingEnvelope = DEFAULT_ROLLING_ENVELOPE) -> RollingReport:
    """The law of `config` over the rolling envelope (module docstring); ≈ 0.1–0.5 s of numpy."""
    points: list[RollingPoint] = []
    bicycle = config.mode is AssistMode.BICYCLE
    law = config.bicycle_law
    v_off = law.handover_speed_m_s - law.handover_hysteresis_m_s
    for v in envelope.speeds_m_s:
        for load in envelope.loads_kg:
            if bicycle and not law.estimate_load and abs(load - law.seat_load_kg) > FIXED_LOAD_BAND_KG:
                continue
            for arms in envelope.arms:
                plant = _plant(load, v, config, arms)
                for delay in envelope.delays:
                    off = _sigma(np.linalg.eigvals(plant[0]), config.dt_s)[0]
                    loops: list[tuple[str, float | None, NDArray[np.float64]]] = []
                    if (not bicycle or v <= law.handover_speed_m_s) and config.standstill_law is not AssistMode.OFF:
                        loops.append((config.standstill_law.value, None, _standstill_law_loop(config, plant, delay)))
                    if bicycle and v >= v_off:
                        if law.estimate_load:
                            observed = {min(max(load + e, 0.0), ba.LOAD_MAX_KG) for e in (-LOAD_ESTIMATE_ERROR_KG, 0.0, LOAD_ESTIMATE_ERROR_KG)}
                        else:
                            observed = {law.seat_load_kg}
                        for m in sorted(observed):
                            loops.append(("bicycle", m, _bicycle_law_loop(config, plant, v, m, delay)))
                    if not loops:
                        loops.append(("off", None, plant[0]))
                    for name, m_obs, a in loops:
                        sigma, hz, fast = _sigma(np.linalg.eigvals(a), config.dt_s)
                        points.append(RollingPoint(v, load, arms[0], arms[1], delay, name, m_obs, sigma, off, hz, fast))
    return RollingReport(tuple(points))


def rolling_report_dict(config: AssistConfig, with_points: bool = False) -> dict[str, Any]:
    """`rolling_guard(config).as_dict(with_points)`: GET /api/analysis/robustness's `rolling` (a module-level
    function, so the server's analysis worker can run it by name)."""
    return rolling_guard(config).as_dict(with_points=with_points)
