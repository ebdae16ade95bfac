"""Robust stability of the assist over the bike's envelope: grid plus a worst-case search.

The controller is one fixed configuration (its model: the 10 kg load of Table I and the spring
the mechanic fitted); the bike around it is not. The envelope (`Envelope`) says what the bike
may be while that configuration runs:

    front-seat mass (the toddler climbs on and off: the model's load is not the actual one),
    tyre contact stiffness (the patch sticks at standstill; 0 for a lifted or rolling wheel),
    the rider's arms, a spring–damper, or hands off (both 0),
    spring A or B (the controller's spring model follows the spring fitted),
    a computation delay of 0 or 1 sample at the controller's rate.

Every point is the discrete loop as run (`controller.analysis.closed_loop`: the controller's own
discrete matrices, the plant of that mass ZOH-discretised, the environment K·θ_H + B·θ̇_H acting
on the handlebar, K = tyre + arms, B = arms). Its decay rate is that of its least-stable pole,
σ = −ln|z|/T (1/s; the rigid-body mode of a free handlebar excluded, a second one counts as
σ = 0): > 0 stable, and 1/σ is how long the slowest disturbance takes to fall to 1/e.

σ alone is a poor margin: the bike itself has slow modes — a barely damped bar on a stuck patch
(σ = C_H/2J_H ≈ 0.22 1/s at 15 kg, hands off), a heavily damped one on a soft spring (σ ≈ K/B,
→ 0 with K) — that no assist is to blame for, and the controller's own model of the motor on its
spring is a filter with σ = C_M/2J_M ≈ 0.42 1/s. So the margin of a point is relative: ρ = σ/σ₀,
σ₀ the decay rate of the same loop with the assist off (then the loop is block-triangular: the
plant with its environment, passive and damped, beside the controller's filters, all stable).
ρ = 1: as stable as with the assist off; ρ ≤ 0: unstable. The verdict is ρ > 0 everywhere;
"with margin" means ρ ≥ 0.5. The worst case is the least ρ among stable points, and among
unstable ones the fastest growth (least σ): near K = 0 a tiny σ₀ would make ρ of an unstable
point arbitrarily negative without it being the worst instability.

The search: a grid over the continuous coordinates (mass, K, B for hands on; mass, K_tyre for
hands off) for every spring and delay, then Nelder–Mead over the same continuous coordinates
(in the box) from the worst grid points. Only K = K_tyre + K_arm enters the loop, so the grid
runs over K and a point reports the split with the tyre taking what it can. K is gridded
logarithmically above 0 (from `SOFTEST_CONTACT`, 0.3 N·m/rad): what matters is the contact
mode √(K/J), and the empty bar (J_R) already resonates at 0.6 Hz on 0.3 N·m/rad — a soft
contact in the DOB's band is where a light bar fails. The local search keeps K at 0 or above
`CENTRING_STIFFNESS_MIN` (0.1 N·m/rad): below it, on a heavily damped bar (K < C²/4J), the
rigid-body mode only turns into a centring mode whose decay rate K/C goes to 0 with K, the bar
coasting, not a loss of stability (K = 0 itself is on the grid).

What the envelope forbids outright (`target_floor`): take the hands off and the wheel lifted
(K = B = 0) with the lightest load m_min on the seat, the spring as rigid (k/P_M ≈ 1). The
rendered impedance is then Z_A − Q·(Z_model − Z_T), and on the positive real axis the loop's
characteristic function is σ·f(σ) with

    f(σ) = J(m_min)·σ + C(m_min) − Q(σ)·((J_model − J_T)·σ + (C_model − C_T)),

f(∞) > 0. A real unstable pole exists if f(0) < 0, i.e. C_T < C_model − C(m_min), or if f turns
negative where Q ≈ 1, which it does once J_T < J_model − J(m_min) by more than f(0)/σ allows:
a DOB that removes more inertia or damping than the lightest load's bar has renders a negative
one, at any ω_c (σ scales with ω_c). The floor is necessary, not sufficient.

The toddler grabbing the bar is a torque source: an input, not part of the loop, so it moves no
pole; what it does to the bar's excursion is measured on the simulated bike (`hwio.toddler`).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from collections.abc import Iterator

import numpy as np
from scipy.optimize import minimize

from controller.analysis import RIGID_MODE_TOL, closed_loop, discrete_stability
from controller.assist import AssistConfig, controller_state_space
from controller.models import plant_state_space
from controller.params import SpringType, handlebar_for_mass
from controller.sections import Matrix

Range = tuple[float, float]
CENTRING_STIFFNESS_MIN = 0.1
"""Smallest nonzero K the local search tries, N·m/rad (see module docstring)."""
SOFTEST_CONTACT = 0.3
"""Smallest nonzero K on the grid, N·m/rad (see module docstring)."""


def _check_range(name: str, value: Range, low: float, high: float) -> None:
    a, b = value
    ok = all(isinstance(v, (int, float)) and math.isfinite(v) for v in (a, b))
    if not (ok and low <= a <= b <= high):
        raise ValueError(f"{name} must be a range (lo, hi) with {low} ≤ lo ≤ hi ≤ {high}, got {value!r}")


@dataclass(frozen=True)
class Envelope:
    """What the bike may be while one configuration runs (see module docstring); SI units.

    Attributes:
        mass_kg: actual front-seat load, kg (0 … 40).
        tyre_stiffness_nm_per_rad: torsional stiffness of the contact patch, N·m/rad.
        arm_stiffness_nm_per_rad: the rider's arms, N·m/rad (hands on).
        arm_damping_nms_per_rad: the rider's arms, N·m·s/rad (hands on).
        hands_off: also the points with no arms at all (K_arm = B_arm = 0).
        springs: the spring sets the configuration may run with.
        delay_samples: computation delays to cover (0 and/or 1 sample).
    """

    mass_kg: Range = (0.0, 15.0)
    tyre_stiffness_nm_per_rad: Range = (0.0, 60.0)
    arm_stiffness_nm_per_rad: Range = (0.0, 40.0)
    arm_damping_nms_per_rad: Range = (0.5, 10.0)
    hands_off: bool = True
    springs: tuple[str, ...] = ("A", "B")
    delay_samples: tuple[int, ...] = (0, 1)

    def __post_init__(self) -> None:
        _check_range("mass_kg", self.mass_kg, 0.0, 40.0)
        _check_range("tyre_stiffness_nm_per_rad", self.tyre_stiffness_nm_per_rad, 0.0, 1e4)
        _check_range("arm_stiffness_nm_per_rad", self.arm_stiffness_nm_per_rad, 0.0, 1e4)
        _check_range("arm_damping_nms_per_rad", self.arm_damping_nms_per_rad, 0.0, 1e3)
        object.__setattr__(self, "springs", tuple(SpringType(s).value for s in self.springs))
        if not self.springs or len(set(self.springs)) != len(self.springs):
            raise ValueError(f"springs must be a non-empty set of 'A'/'B', got {self.springs!r}")
        if not self.delay_samples or not set(self.delay_samples) <= {0, 1} or len(set(self.delay_samples)) != len(self.delay_samples):
            raise ValueError(f"delay_samples must be a non-empty subset of (0, 1), got {self.delay_samples!r}")

    @property
    def stiffness_range(self) -> Range:
        """K = tyre + arms with hands on, N·m/rad."""
        return (
            self.tyre_stiffness_nm_per_rad[0] + self.arm_stiffness_nm_per_rad[0],
            self.tyre_stiffness_nm_per_rad[1] + self.arm_stiffness_nm_per_rad[1],
        )

    def point(self, mass_kg: float, stiffness_nm_per_rad: float, damping_nms_per_rad: float | None, spring: str, delay: int) -> EnvelopePoint:
        """The envelope point of loop coordinates (K total; damping None = hands off), the tyre
        taking as much of K as its range allows."""
        if damping_nms_per_rad is None:
            return EnvelopePoint(mass_kg, stiffness_nm_per_rad, 0.0, 0.0, spring, delay)
        t_lo, t_hi = self.tyre_stiffness_nm_per_rad
        a_lo, a_hi = self.arm_stiffness_nm_per_rad
        tyre = min(max(stiffness_nm_per_rad - a_lo, t_lo), t_hi)
        arm = min(max(stiffness_nm_per_rad - tyre, a_lo), a_hi)
        return EnvelopePoint(mass_kg, tyre, arm, damping_nms_per_rad, spring, delay)


DEFAULT_ENVELOPE = Envelope()


@dataclass(frozen=True)
class EnvelopePoint:
    """One bike: load, ground, arms, spring, delay (SI units; arms 0/0 = hands off)."""

    mass_kg: float
    tyre_stiffness_nm_per_rad: float
    arm_stiffness_nm_per_rad: float
    arm_damping_nms_per_rad: float
    spring: str
    delay_samples: int

    @property
    def hands_off(self) -> bool:
        return self.arm_stiffness_nm_per_rad == 0.0 and self.arm_damping_nms_per_rad == 0.0

    @property
    def environment(self) -> tuple[float, float]:
        """(K N·m/rad, B N·m·s/rad) acting on θ_H."""
        return (self.tyre_stiffness_nm_per_rad + self.arm_stiffness_nm_per_rad, self.arm_damping_nms_per_rad)

    def as_dict(self) -> dict[str, object]:
        return {**asdict(self), "hands_off": self.hands_off}


@dataclass(frozen=True)
class PointMargin:
    """The least-stable pole of one point and its margin (module docstring).

    Attributes:
        margin: ρ = σ/σ₀, dimensionless (> 0 stable, 1 = as the unassisted bike).
        decay_rate_per_s: σ = −ln|z|/T of the least-stable pole, 1/s (0 for a second rigid-body pole).
        unassisted_decay_rate_per_s: σ₀, the same bike with the assist off, 1/s.
        pole_z: the least-stable pole, (re, im) in the z-plane.
        freq_hz, damping: that pole as a mode (Hz, ζ).
    """

    point: EnvelopePoint
    margin: float
    decay_rate_per_s: float
    unassisted_decay_rate_per_s: float
    pole_z: tuple[float, float]
    freq_hz: float
    damping: float

    @property
    def severity(self) -> float:
        """What the search minimises: ρ where stable, σ (1/s, < 0) where not; continuous at 0."""
        return self.margin if self.decay_rate_per_s >= 0.0 else self.decay_rate_per_s

    def as_dict(self) -> dict[str, object]:
        return {
            "point": self.point.as_dict(),
            "margin": self.margin,
            "decay_rate_per_s": self.decay_rate_per_s,
            "unassisted_decay_rate_per_s": self.unassisted_decay_rate_per_s,
            "pole": {"z": list(self.pole_z), "abs": math.hypot(*self.pole_z), "freq_hz": self.freq_hz, "damping": self.damping},
        }


def _least_stable(eig: np.ndarray, dt_s: float, drift_is_unstable: bool = True) -> tuple[float, complex, int]:
    """(σ 1/s, the pole, rigid-body poles) of the discrete poles `eig`, the rigid-body mode excluded.

    One pole at z = 1 is the bar's free rotation (it neither grows nor decays: no restoring
    torque); a second one is a drift that grows with time, so then σ is at most 0 — for the
    assisted loop. The margin's reference decay rates (the controller's filters, the unassisted
    plant) pass `drift_is_unstable=False`: they divide, and a reference of 0 would make the
    margin a division by zero instead of a comparison of how the rest decays.
    """
    rigid = np.abs(eig - 1.0) < RIGID_MODE_TOL
    rest = eig[~rigid]
    worst = complex(rest[int(np.argmax(np.abs(rest)))])
    sigma = -math.log(abs(worst)) / dt_s
    n_rigid = int(rigid.sum())
    if n_rigid > 1 and drift_is_unstable:
        sigma = min(sigma, 0.0)
    return sigma, worst, n_rigid


class LoopFamily:
    """The discrete loop as run of one configuration, for any point of an envelope.

    The controller's matrices depend only on the configuration and the spring, so they are
    built once per spring; a point then costs the plant's ZOH, the interconnection and two
    eigenvalue problems, the loop's and the unassisted plant's (≈ 0.25 ms with one BLAS thread).
    """

    def __init__(self, config: AssistConfig, springs: tuple[str, ...]) -> None:
        self._configs = {spring: config.with_spring(spring) for spring in springs}
        self._controllers: dict[str, tuple[Matrix, Matrix, Matrix, Matrix]] = {
            spring: controller_state_space(cfg, discrete=True) for spring, cfg in self._configs.items()
        }
        # the controller's own filters: half of the assist-off loop's poles, the same at every point
        self._filter_decay = {
            spring: _least_stable(np.linalg.eigvals(ss[0]), cfg.dt_s, drift_is_unstable=False)[0]
            for (spring, ss), cfg in zip(self._controllers.items(), self._configs.values())
        }
        self.evaluations = 0

    def margin(self, point: EnvelopePoint) -> PointMargin:
        cfg = self._configs[point.spring]
        plant = cfg.plant.with_load_mass(point.mass_kg)
        stiffness, damping = point.environment
        loop = closed_loop(
            cfg,
            discrete=True,
            actual_plant=plant,
            computation_delay_samples=point.delay_samples,
            environment=(stiffness, damping),
            controller_ss=self._controllers[point.spring],
        )
        self.evaluations += 1
        sigma, worst, _ = _least_stable(np.linalg.eigvals(loop.A), cfg.dt_s)
        Ap = plant_state_space(plant)[0]
        Ap[3, 2] -= stiffness / plant.loaded.inertia_kgm2
        Ap[3, 3] -= damping / plant.loaded.inertia_kgm2
        # the ZOH plant's poles are exp(λ·T) of the continuous ones: no matrix exponential needed
        sigma_plant, _, _ = _least_stable(np.exp(np.linalg.eigvals(Ap) * cfg.dt_s), cfg.dt_s, drift_is_unstable=False)
        sigma_off = min(sigma_plant, self._filter_decay[point.spring])
        s = complex(math.log(abs(worst)), math.atan2(worst.imag, worst.real)) / cfg.dt_s
        wn = abs(s)
        return PointMargin(
            point,
            sigma / sigma_off,
            sigma,
            sigma_off,
            (worst.real, worst.imag),
            abs(s.imag) / (2.0 * math.pi),
            -s.real / wn if wn > 0.0 else 0.0,
        )


@dataclass(frozen=True)
class SearchSettings:
    """How hard to look: grid points per continuous coordinate and the local search's budget."""

    mass_steps: int = 5
    stiffness_steps: int = 8
    damping_steps: int = 5
    starts: int = 3
    """Local searches, each from one of the worst grid points (of distinct spring/delay/hands combos first)."""
    max_evaluations: int = 60
    """Loop evaluations per local search."""


FULL_SEARCH = SearchSettings()
GUARD_SEARCH = SearchSettings(mass_steps=3, stiffness_steps=6, damping_steps=3, starts=3, max_evaluations=30)
"""The guard's budget (≈ 380 loop evaluations, 0.1–0.2 s with one BLAS thread; see robust_guard)."""


def _levels(lo: float, hi: float, n: int, log: bool = False) -> list[float]:
    if hi <= lo or n <= 1:
        return [lo] if hi <= lo else [lo, hi]
    if log and lo > 0.0:
        return [float(v) for v in np.geomspace(lo, hi, n)]
    return [float(v) for v in np.linspace(lo, hi, n)]


def _stiffness_levels(lo: float, hi: float, n: int) -> list[float]:
    """lo, then logarithmic from max(lo, SOFTEST_CONTACT) to hi (K = 0 and the soft contacts first)."""
    if hi <= lo or n <= 1:
        return _levels(lo, hi, n)
    start = max(lo, min(SOFTEST_CONTACT, hi))
    return ([lo] if lo < start else []) + _levels(start, hi, n - (1 if lo < start else 0), log=True)


def _grid(envelope: Envelope, settings: SearchSettings) -> Iterator[tuple[float, float, float | None, str, int]]:
    """(mass, K, B or None for hands off, spring, delay) over the grid."""
    masses = _levels(*envelope.mass_kg, settings.mass_steps)
    k_on = _stiffness_levels(*envelope.stiffness_range, settings.stiffness_steps)
    b_on = _levels(*envelope.arm_damping_nms_per_rad, settings.damping_steps, log=True)
    k_off = _stiffness_levels(*envelope.tyre_stiffness_nm_per_rad, settings.stiffness_steps)
    for spring in envelope.springs:
        for delay in envelope.delay_samples:
            for m in masses:
                for k in k_on:
                    for b in b_on:
                        yield m, k, b, spring, delay
                if envelope.hands_off:
                    for k in k_off:
                        yield m, k, None, spring, delay


def _refine(family: LoopFamily, envelope: Envelope, start: PointMargin, budget: int) -> PointMargin:
    """Nelder–Mead on the continuous coordinates of `start`'s spring/delay/hands, in the unit box
    (logarithmic in the stiffness and the damping, like the grid)."""
    p = start.point
    hands_off = p.hands_off
    k_lo, k_hi = envelope.tyre_stiffness_nm_per_rad if hands_off else envelope.stiffness_range
    k_box = (max(k_lo, min(CENTRING_STIFFNESS_MIN, k_hi)), k_hi)
    boxes = [envelope.mass_kg, k_box]
    if not hands_off:
        boxes.append(envelope.arm_damping_nms_per_rad)
    free = [i for i, (lo, hi) in enumerate(boxes) if hi > lo]
    if not free:
        return start
    k, b = p.environment
    x_start = [p.mass_kg, min(max(k, k_box[0]), k_box[1])] + ([] if hands_off else [b])
    best = start

    log_axis = [False, True, True]  # mass linear; K (> 0 in its box) and B logarithmic

    def to_unit(i: int, value: float) -> float:
        lo, hi = boxes[i]
        if log_axis[i] and lo > 0.0:
            return math.log(value / lo) / math.log(hi / lo)
        return (value - lo) / (hi - lo)

    def coords(u: np.ndarray) -> list[float]:
        x = list(x_start)
        for j, i in enumerate(free):
            lo, hi = boxes[i]
            v = min(max(float(u[j]), 0.0), 1.0)
            x[i] = lo * (hi / lo) ** v if log_axis[i] and lo > 0.0 else lo + v * (hi - lo)
        return x

    def objective(u: np.ndarray) -> float:
        nonlocal best
        x = coords(u)
        point = envelope.point(x[0], x[1], None if hands_off else x[2], p.spring, p.delay_samples)
        result = family.margin(point)
        if result.severity < best.severity:
            best = result
        return result.severity

    u0 = np.array([to_unit(i, x_start[i]) for i in free])
    # a simplex a quarter of the box wide, so the search leaves the grid cell it started in
    simplex = [u0] + [np.clip(u0 + 0.25 * np.where(np.arange(len(free)) == j, 1.0 if u0[j] < 0.5 else -1.0, 0.0), 0, 1) for j in range(len(free))]
    minimize(
        objective,
        u0,
        method="Nelder-Mead",
        bounds=[(0.0, 1.0)] * len(free),
        options={"maxfev": budget, "initial_simplex": np.array(simplex), "xatol": 1e-3, "fatol": 1e-4},
    )
    return best


@dataclass(frozen=True)
class RobustReport:
    """The verdict of one configuration over one envelope.

    Attributes:
        stable_everywhere: every point searched has ρ > 0.
        worst: the least-stable point found (grid and local search).
        grid: every grid point's margin.
        free_handlebar_decay_rate_per_s, free_handlebar_stable: the discrete loop of the nominal
            model with no environment (the check the guard made before the envelope existed), σ in 1/s.
        evaluations: loop evaluations made.
        elapsed_s: wall time of the analysis, s.
    """

    stable_everywhere: bool
    worst: PointMargin
    grid: list[PointMargin]
    free_handlebar_decay_rate_per_s: float
    free_handlebar_stable: bool
    evaluations: int
    elapsed_s: float
    envelope: Envelope = field(default_factory=Envelope)

    def as_dict(self, with_grid: bool = True) -> dict[str, object]:
        """JSON-ready: {"stable_everywhere", "worst_case": {"margin", "point", "pole"}, "grid", …}."""
        worst = self.worst.as_dict()
        return {
            "stable_everywhere": self.stable_everywhere,
            "worst_case": {"margin": self.worst.margin, "decay_rate_per_s": self.worst.decay_rate_per_s,
                           "unassisted_decay_rate_per_s": self.worst.unassisted_decay_rate_per_s,
                           "point": worst["point"], "pole": worst["pole"]},
            "free_handlebar": {"stable": self.free_handlebar_stable, "decay_rate_per_s": self.free_handlebar_decay_rate_per_s},
            "grid": [g.as_dict() for g in self.grid] if with_grid else None,
            "envelope": asdict(self.envelope),
            "evaluations": self.evaluations,
            "elapsed_s": self.elapsed_s,
        }


def robust_stability(
    config: AssistConfig, envelope: Envelope = DEFAULT_ENVELOPE, settings: SearchSettings = FULL_SEARCH
) -> RobustReport:
    """Grid plus worst-case search of the discrete loop as run over `envelope` (module docstring)."""
    started = time.perf_counter()
    family = LoopFamily(config, envelope.springs)
    grid = [family.margin(envelope.point(*coords)) for coords in _grid(envelope, settings)]
    ranked = sorted(grid, key=lambda r: r.severity)
    # Start the local searches from the worst point of each discrete combination first (a
    # second start near the first would find the same minimum), then from the next worst.
    starts: list[PointMargin] = []
    seen: set[tuple[str, int, bool]] = set()
    for r in ranked:
        key = (r.point.spring, r.point.delay_samples, r.point.hands_off)
        if key not in seen:
            seen.add(key)
            starts.append(r)
    starts = sorted(starts, key=lambda r: r.severity)[: settings.starts]
    worst = ranked[0]
    for start in starts:
        found = _refine(family, envelope, start, settings.max_evaluations)
        if found.severity < worst.severity:
            worst = found
    free = discrete_stability(config)
    return RobustReport(
        stable_everywhere=worst.margin > 0.0,
        worst=worst,
        grid=grid,
        free_handlebar_decay_rate_per_s=-math.log(1.0 - free.stability_margin) * config.sample_hz,
        free_handlebar_stable=free.stable,
        evaluations=family.evaluations + 1,
        elapsed_s=time.perf_counter() - started,
        envelope=envelope,
    )


def robust_guard(config: AssistConfig, envelope: Envelope = DEFAULT_ENVELOPE) -> RobustReport:
    """The cheap variant for a request thread: a coarser grid and shorter searches (GUARD_SEARCH).

    It looks at fewer points, so it may miss a narrow unstable pocket the full search finds;
    the full analysis is the proof of a tuning, the guard the check of a change (the tests
    compare the two on the default tuning and on known unstable settings).
    """
    return robust_stability(config, envelope, GUARD_SEARCH)



@dataclass(frozen=True)
class TargetFloor:
    """Lower bounds on the DOB's target that the envelope's lightest load imposes (module docstring).

    Attributes:
        inertia_kgm2: J_model − J(m_min): J_T must exceed it, kg·m².
        damping_nms_per_rad: C_model − C(m_min): C_T + B_inj must exceed it, N·m·s/rad.
        lightest_load_kg: m_min, kg.
    """

    inertia_kgm2: float
    damping_nms_per_rad: float
    lightest_load_kg: float


def target_floor(config: AssistConfig, envelope: Envelope = DEFAULT_ENVELOPE) -> TargetFloor:
    """The necessary floor of the felt-handlebar target over `envelope` (hands off, wheel lifted).

    Necessary, not sufficient: the environment's stiffness and the DOB's own lag add to it
    (`robust_stability` is the proof). The model's load is `config.plant.loaded`; the lightest
    actual bar is `handlebar_for_mass(m_min)` with the plant's own empty handlebar.
    """
    m_min = envelope.mass_kg[0]
    lightest = handlebar_for_mass(m_min, config.plant.ideal)
    model = config.plant.loaded
    return TargetFloor(
        inertia_kgm2=model.inertia_kgm2 - lightest.inertia_kgm2,
        damping_nms_per_rad=model.viscous_nms_per_rad - lightest.viscous_nms_per_rad,
        lightest_load_kg=m_min,
    )
