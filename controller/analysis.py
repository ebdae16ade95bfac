"""Analysis shown before a change is committed: frequency responses, closed-loop poles, margins.

The closed loop is assembled from the controller's own sections (`controller_state_space`),
so the discrete poles are those of the loop actually run: the plant discretised by ZOH at the
controller's rate (the drive holds T_M over a period), the controller's discrete matrices,
and optionally a one-sample computation delay.

The handlebar has no centring stiffness, so every loop keeps one pole at s = 0 (z = 1): the
handlebar angle is free to rest anywhere. That rigid-body mode is reported on its own and does
not count against `stable`; a second pole there (a Jordan block, so a drifting angle) would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray

from controller.assist import AssistConfig, AssistMode, controller_state_space
from controller.models import g_h, g_r, plant_state_space, zoh
from controller.params import PlantParams
from controller.sections import Matrix

RIGID_MODE_TOL = 1e-6
"""|s| (rad/s) or |z − 1| below which a pole counts as the handlebar's rigid-body mode."""


@dataclass(frozen=True)
class Bode:
    """One frequency response: magnitude in dB and unwrapped phase in degrees."""

    mag_db: list[float]
    phase_deg: list[float]


def _bode(h: NDArray[np.complex128]) -> Bode:
    mag = 20.0 * np.log10(np.abs(h))
    phase = np.degrees(np.unwrap(np.angle(h)))
    if phase.size and np.isfinite(phase[0]) and phase[0] > 0.0:
        # These are all lagging responses (an integrator at least): start in (−360°, 0°].
        phase = phase - 360.0
    return Bode(mag_db=mag.tolist(), phase_deg=phase.tolist())


def g_target(s: NDArray[np.complex128], config: AssistConfig) -> NDArray[np.complex128]:
    """G_T = 1/(J_T s² + C_T s): the felt handlebar the DOB is tuned to render, rad/(N·m)."""
    return 1.0 / (config.target_inertia_kgm2 * s**2 + config.target_damping_nms_per_rad * s)


def continuous_closed_loop_response(
    config: AssistConfig, f_hz: NDArray[np.float64], actual_plant: PlantParams | None = None
) -> NDArray[np.complex128]:
    """θ_H/T_H′ of the continuous design loop (the controller's own continuous sections)."""
    loop = closed_loop(config, discrete=False, actual_plant=actual_plant)
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    return _ss_response(loop.A, loop.B[:, 0], loop.C[0], loop.D[0, 0], s)


def frequency_response(
    config: AssistConfig, f_hz: NDArray[np.float64], actual_plant: PlantParams | None = None
) -> dict[str, object]:
    """G_R, G_H, the target G_T and the closed loop θ_H/T_H′ over `f_hz` (Hz): the paper's Fig 13.

    `ideal` is the paper's G_R (Table I's empty handlebar), `target` the felt handlebar the
    configuration asks for (G_T, = G_R for the paper's law). `closed_loop` is the continuous
    design loop (eq (8) with the target, plus damping injection and the friction
    compensation's slope when configured; exact model); `closed_loop_discrete` is the loop
    actually run (discrete controller, ZOH plant at config.sample_hz, `actual_plant` if given,
    else the model), evaluated only below the Nyquist frequency (NaN above).
    """
    f = np.asarray(f_hz, dtype=float)
    s = 2j * np.pi * f
    plant = config.plant
    cl_d = discrete_closed_loop_response(config, f, actual_plant)
    return {
        "f_hz": f.tolist(),
        "ideal": _bode(g_r(s, plant)).__dict__,
        "target": _bode(g_target(s, config)).__dict__,
        "with_mass": _bode(g_h(s, plant)).__dict__,
        "closed_loop": _bode(continuous_closed_loop_response(config, f)).__dict__,
        "closed_loop_discrete": _bode(cl_d).__dict__,
    }


@dataclass(frozen=True)
class ClosedLoop:
    """A closed loop as a state space: input T_H (N·m); outputs θ_H (rad), T_M (N·m), T̂_H (N·m)."""

    A: Matrix
    B: Matrix
    C: Matrix
    D: Matrix
    discrete: bool
    dt_s: float | None


def closed_loop(
    config: AssistConfig,
    discrete: bool,
    actual_plant: PlantParams | None = None,
    computation_delay_samples: int = 0,
    environment: tuple[float, float] | None = None,
    controller_ss: tuple[Matrix, Matrix, Matrix, Matrix] | None = None,
) -> ClosedLoop:
    """Interconnect plant and controller (see module docstring).

    Args:
        environment: (K N·m/rad, B N·m·s/rad) of a spring–damper acting on θ_H, i.e. the part
            of T_H′ that reacts to the handlebar: the rider's arms, and the tyre while its patch
            sticks. None = the free handlebar of eq (8).
        controller_ss: `controller_state_space(config, discrete)`, when the caller already has
            it (a sweep over plants and environments builds it once instead of every time).
    """
    if computation_delay_samples not in (0, 1):
        raise ValueError("computation_delay_samples must be 0 or 1")
    if computation_delay_samples and not discrete:
        raise ValueError("a computation delay only exists in the discrete loop")
    plant = actual_plant or config.plant
    Ap, Bp, Cp, _ = plant_state_space(plant)
    if environment is not None:
        stiffness, damping = environment
        Ap = Ap.copy()
        Ap[3, 2] -= stiffness / plant.loaded.inertia_kgm2
        Ap[3, 3] -= damping / plant.loaded.inertia_kgm2
    if discrete:
        Ap, Bp = zoh(Ap, Bp, config.dt_s)
    Ac, Bc, Cc, Dc = controller_ss if controller_ss is not None else controller_state_space(config, discrete=discrete)
    if abs(Dc[0, 1]) > 0.0:
        raise AssertionError("controller must have no T_M feedthrough")
    np_, nc = Ap.shape[0], Ac.shape[0]
    c_theta = Cp[0:1, :]
    bp_m, bp_h = Bp[:, 0:1], Bp[:, 1:2]
    bc_t, bc_m, bc_h = Bc[:, 0:1], Bc[:, 1:2], Bc[:, 2:3]
    # Law output as a function of the loop state [xp, xc] and the input T_H.
    law_x = np.hstack([Dc[0:1, 0:1] @ c_theta, Cc[0:1, :]])
    law_u = Dc[0:1, 2:3]
    est_x = np.hstack([Dc[1:2, 0:1] @ c_theta, Cc[1:2, :]])
    est_u = Dc[1:2, 2:3]
    if computation_delay_samples == 0:
        applied_x, applied_u = law_x, law_u
        A = np.block([[Ap, np.zeros((np_, nc))], [bc_t @ c_theta, Ac]])
        A = A + np.vstack([bp_m, bc_m]) @ applied_x
        B = np.vstack([bp_h, bc_h]) + np.vstack([bp_m, bc_m]) @ applied_u
        n = np_ + nc
        out_x = np.vstack([np.hstack([c_theta, np.zeros((1, nc))]), applied_x, est_x])
        out_u = np.vstack([[[0.0]], applied_u, est_u])
    else:
        # Extra state: the command computed last tick, applied during this one.
        n = np_ + nc + 1
        A = np.zeros((n, n))
        A[:np_, :np_] = Ap
        A[:np_, -1:] = bp_m
        A[np_ : np_ + nc, :np_] = bc_t @ c_theta
        A[np_ : np_ + nc, np_ : np_ + nc] = Ac
        A[np_ : np_ + nc, -1:] = bc_m
        A[-1:, : np_ + nc] = law_x
        B = np.vstack([bp_h, bc_h, law_u])
        applied = np.zeros((1, n))
        applied[0, -1] = 1.0
        out_x = np.vstack([np.hstack([c_theta, np.zeros((1, nc + 1))]), applied, np.hstack([est_x, [[0.0]]])])
        out_u = np.vstack([[[0.0]], [[0.0]], est_u])
    return ClosedLoop(A=A, B=B, C=out_x, D=out_u, discrete=discrete, dt_s=config.dt_s if discrete else None)




@dataclass(frozen=True)
class PoleReport:
    """Closed-loop poles and the verdict.

    Attributes:
        poles: every eigenvalue of the loop, (re, im); rad/s (continuous) or the z-plane (discrete).
        stable: every pole but the single rigid-body one strictly stable.
        least_stable: the pole closest to instability, excluding the rigid-body mode.
        stability_margin: −max Re (rad/s) or 1 − max|z| of the remaining poles; > 0 when stable.
        rigid_body_poles: how many poles sit at s = 0 / z = 1 (1 is expected).
        least_stable_freq_hz, least_stable_damping: the least-stable pole as a mode (Hz, ζ).
    """

    poles: list[tuple[float, float]]
    stable: bool
    least_stable: tuple[float, float]
    stability_margin: float
    rigid_body_poles: int
    least_stable_freq_hz: float
    least_stable_damping: float


def pole_report(loop: ClosedLoop) -> PoleReport:
    eig = np.linalg.eigvals(loop.A)
    if loop.discrete:
        distance_to_rigid = np.abs(eig - 1.0)
    else:
        distance_to_rigid = np.abs(eig)
    rigid = distance_to_rigid < RIGID_MODE_TOL * (1.0 if loop.discrete else 1.0)
    rest = eig[~rigid]
    if loop.discrete:
        assert loop.dt_s is not None
        s_equiv = np.log(rest.astype(complex)) / loop.dt_s
        score = np.abs(rest)
        worst = int(np.argmax(score))
        margin = 1.0 - float(score[worst])
        s_worst = s_equiv[worst]
    else:
        worst = int(np.argmax(rest.real))
        margin = -float(rest.real[worst])
        s_worst = rest[worst]
    wn = abs(s_worst)
    stable = margin > 0.0 and int(rigid.sum()) <= 1
    return PoleReport(
        poles=[(float(p.real), float(p.imag)) for p in eig],
        stable=bool(stable),
        least_stable=(float(rest[worst].real), float(rest[worst].imag)),
        stability_margin=margin,
        rigid_body_poles=int(rigid.sum()),
        least_stable_freq_hz=float(abs(s_worst.imag) / (2 * math.pi)),
        least_stable_damping=float(-s_worst.real / wn) if wn > 0 else 0.0,
    )


def discrete_stability(
    config: AssistConfig, actual_plant: PlantParams | None = None, computation_delay_samples: int = 0
) -> PoleReport:
    """Pole report of the discrete loop as run: what the stability guard decides on (half the
    work of `stability`, which also analyses the continuous design)."""
    return pole_report(
        closed_loop(config, discrete=True, actual_plant=actual_plant, computation_delay_samples=computation_delay_samples)
    )


def stability(
    config: AssistConfig, actual_plant: PlantParams | None = None, computation_delay_samples: int = 0
) -> dict[str, PoleReport]:
    """Continuous loop (design) and discrete loop (as run) pole reports."""
    return {
        "continuous": pole_report(closed_loop(config, discrete=False, actual_plant=actual_plant)),
        "discrete": discrete_stability(config, actual_plant, computation_delay_samples),
    }


def discrete_closed_loop_response(
    config: AssistConfig, f_hz: NDArray[np.float64], actual_plant: PlantParams | None = None
) -> NDArray[np.complex128]:
    """θ_H/T_H of the discrete loop at `f_hz`; NaN at and above Nyquist."""
    loop = closed_loop(config, discrete=True, actual_plant=actual_plant)
    f = np.asarray(f_hz, dtype=float)
    out = np.full(f.shape, np.nan, dtype=complex)
    below = f < 0.5 * config.sample_hz
    z = np.exp(2j * np.pi * f[below] * config.dt_s)
    out[below] = _ss_response(loop.A, loop.B[:, 0], loop.C[0], loop.D[0, 0], z)
    return out


def _ss_response(A: Matrix, b: NDArray[np.float64], c: NDArray[np.float64], d: float, points: NDArray[np.complex128]) -> NDArray[np.complex128]:
    eye = np.eye(A.shape[0])
    return np.array([c @ np.linalg.solve(p * eye - A, b) + d for p in points])


@dataclass(frozen=True)
class Margins:
    """Classical margins of the assist loop broken at the motor-torque input.

    L = −(loop gain of the positive-feedback assist), so the usual negative-feedback
    definitions apply. None where no crossover exists in the band.

    Attributes:
        gain_margin_db: the smallest gain margin over the phase crossovers, dB.
        gain_margin_freq_hz: frequency of that phase crossover, Hz.
        phase_margin_deg: the phase margin of smallest magnitude over the gain crossovers, degrees.
        phase_margin_freq_hz: frequency of that gain crossover, Hz.
    """

    gain_margin_db: float | None
    gain_margin_freq_hz: float | None
    phase_margin_deg: float | None
    phase_margin_freq_hz: float | None


def loop_gain(config: AssistConfig, f_hz: NDArray[np.float64], discrete: bool, actual_plant: PlantParams | None = None) -> NDArray[np.complex128]:
    """L(jω) (negative-feedback convention) with the loop broken at the applied T_M."""
    plant = actual_plant or config.plant
    if config.standstill_law in (AssistMode.OFF, AssistMode.PROPORTIONAL):
        return np.zeros(len(f_hz), dtype=complex)
    Ap, Bp, Cp, _ = plant_state_space(plant)
    if discrete:
        Ap, Bp = zoh(Ap, Bp, config.dt_s)
    Ac, Bc, Cc, Dc = controller_state_space(config, discrete=discrete)
    f = np.asarray(f_hz, dtype=float)
    pts = np.exp(2j * np.pi * f * config.dt_s) if discrete else 2j * np.pi * f
    gm = _ss_response(Ap, Bp[:, 0], Cp[0], 0.0, pts)
    c_theta = _ss_response(Ac, Bc[:, 0], Cc[0], Dc[0, 0], pts)
    c_torque = _ss_response(Ac, Bc[:, 1], Cc[0], Dc[0, 1], pts)
    return -(c_theta * gm + c_torque)


def margins(config: AssistConfig, discrete: bool = True, actual_plant: PlantParams | None = None, n: int = 4000) -> Margins:
    """Gain and phase margins on a log grid from 1 mHz to Nyquist (or 1 kHz continuous)."""
    f_max = 0.499 * config.sample_hz if discrete else 1000.0
    f = np.logspace(-3, math.log10(f_max), n)
    L = loop_gain(config, f, discrete, actual_plant)
    if not np.any(L):
        return Margins(None, None, None, None)
    mag = np.abs(L)
    gm_db: float | None = None
    gm_f: float | None = None
    # Phase crossovers: L real and negative, i.e. Im L changes sign while Re L < 0.
    for i in np.nonzero(np.diff(np.sign(L.imag)) != 0)[0]:
        frac = float(L.imag[i] / (L.imag[i] - L.imag[i + 1]))
        at = L[i] + frac * (L[i + 1] - L[i])
        if at.real >= 0.0:
            continue
        value = -20.0 * math.log10(abs(at.real))
        if gm_db is None or value < gm_db:
            gm_db, gm_f = value, float(f[i] + frac * (f[i + 1] - f[i]))
    pm: float | None = None
    pm_f: float | None = None
    log_mag = np.log(mag)
    for i in np.nonzero(np.diff(np.sign(log_mag)) != 0)[0]:
        frac = float(-log_mag[i] / (log_mag[i + 1] - log_mag[i]))
        at = L[i] + frac * (L[i + 1] - L[i])
        value = math.degrees(math.atan2(at.imag, at.real)) + 180.0
        value = value - 360.0 if value > 180.0 else value
        if pm is None or abs(value) < abs(pm):
            pm, pm_f = value, float(f[i] + frac * (f[i + 1] - f[i]))
    return Margins(gm_db, gm_f, pm, pm_f)


def matching_band_hz(config: AssistConfig, tol_db: float = 1.0, tol_deg: float = 10.0) -> float:
    """Highest frequency (Hz) up to which the discrete closed loop stays within `tol_db` and
    `tol_deg` of the target G_T (the paper's G_R for the paper's law): the band in which the
    rider feels the handlebar the tuning promises."""
    f = np.logspace(-3, math.log10(0.45 * config.sample_hz), 600)
    cl = discrete_closed_loop_response(config, f)
    # a complex scalar times a float64 array is complex128 (numpy's stubs say complexfloating[Any, Any])
    ratio = cl / g_target(cast(NDArray[np.complex128], 2j * np.pi * f), config)
    ok = (np.abs(20 * np.log10(np.abs(ratio))) <= tol_db) & (np.abs(np.degrees(np.angle(ratio))) <= tol_deg)
    if not ok[0]:
        return 0.0
    bad = np.nonzero(~ok)[0]
    return float(f[bad[0] - 1]) if bad.size else float(f[-1])


def highest_stable_omega_c_hz(config: AssistConfig, discrete: bool = True, lo_hz: float = 0.5, hi_hz: float = 200.0) -> float | None:
    """The ω_c (Hz) above which the loop of `config` (its mode, spring, rate) first goes unstable,
    by bisection to 0.05 Hz; None if stable over the whole range. Assumes one crossing, which the
    sweep in the README confirms for the Table I plant."""
    from dataclasses import replace

    key = "discrete" if discrete else "continuous"

    def stable(fc: float) -> bool:
        return stability(replace(config, omega_c_hz=fc))[key].stable

    hi_hz = min(hi_hz, 0.45 * config.sample_hz)
    if stable(hi_hz):
        return None
    if not stable(lo_hz):
        return lo_hz
    while hi_hz - lo_hz > 0.05:
        mid = 0.5 * (lo_hz + hi_hz)
        lo_hz, hi_hz = (mid, hi_hz) if stable(mid) else (lo_hz, mid)
    return lo_hz


@dataclass(frozen=True)
class TargetMatch:
    """How closely the closed loop renders its target G_T over a band.

    Attributes:
        f_lo_hz, f_hi_hz: the band, Hz.
        continuous_max_db, continuous_max_deg: largest |gain error| (dB) and |phase error| (°)
            of the continuous design loop against G_T in the band.
        discrete_max_db, discrete_max_deg: the same for the discrete loop as run.
        felt_inertia_kgm2: {f Hz: J_felt}, the inertia the rider feels at f in the discrete loop,
            −Re(1/CL(jω))/ω² (kg·m²), for the frequencies asked for.
    """

    f_lo_hz: float
    f_hi_hz: float
    continuous_max_db: float
    continuous_max_deg: float
    discrete_max_db: float
    discrete_max_deg: float
    felt_inertia_kgm2: dict[float, float]

    def within(self, tol_db: float = 1.0, tol_deg: float = 10.0) -> bool:
        return max(self.continuous_max_db, self.discrete_max_db) <= tol_db and max(
            self.continuous_max_deg, self.discrete_max_deg
        ) <= tol_deg


def felt_inertia_kgm2(response: NDArray[np.complex128], f_hz: NDArray[np.float64]) -> NDArray[np.float64]:
    """The inertia a closed loop θ_H/T_H′ feels like at each frequency: −Re(Z)/ω² with Z = 1/response, kg·m²
    (a pure J s² + C s gives J at every frequency; a stiffness shows as a negative contribution)."""
    w = 2.0 * np.pi * np.asarray(f_hz, dtype=float)
    return -np.real(1.0 / response) / w**2


def target_match(
    config: AssistConfig,
    f_lo_hz: float = 0.05,
    f_hi_hz: float = 2.0,
    felt_at_hz: tuple[float, ...] = (0.5,),
    actual_plant: PlantParams | None = None,
    n: int = 120,
) -> TargetMatch:
    """Gain and phase of the closed loop against its own target G_T over [f_lo_hz, f_hi_hz]."""
    f = np.logspace(math.log10(f_lo_hz), math.log10(f_hi_hz), n)
    s = cast(NDArray[np.complex128], 2j * np.pi * f)  # complex128, as in `matching_band_hz`
    target = g_target(s, config)

    def errors(response: NDArray[np.complex128]) -> tuple[float, float]:
        ratio = response / target
        return float(np.max(np.abs(20.0 * np.log10(np.abs(ratio))))), float(np.max(np.abs(np.degrees(np.angle(ratio)))))

    c_db, c_deg = errors(continuous_closed_loop_response(config, f, actual_plant))
    d_db, d_deg = errors(discrete_closed_loop_response(config, f, actual_plant))
    f_felt = np.asarray(felt_at_hz, dtype=float)
    felt = felt_inertia_kgm2(discrete_closed_loop_response(config, f_felt, actual_plant), f_felt)
    return TargetMatch(f_lo_hz, f_hi_hz, c_db, c_deg, d_db, d_deg, {float(k): float(v) for k, v in zip(f_felt, felt)})
