"""Second-order sections in a scaled state space, and cascades of them.

Every filter in the controller is a cascade of sections of the form

    H(s) = (b2·s̃² + b1·s̃ + b0) / (s̃² + a·s̃ + 1),     s̃ = s/ω,

realised with the scaled states x1 = z, x2 = ż/ω of z = u/(s̃² + a·s̃ + 1). Every entry
of A and B is then of the order of ω, whatever ω is, so a cascade stays well conditioned
from 0.5 Hz to 200 Hz, where a single `tf2ss` of the expanded 4th-order polynomial
(leading coefficient 1/ω_c⁴ ≈ 1e-13 at 200 Hz) is not. Each section is discretised once
(`scipy.signal.cont2discrete`) once, off the loop.

Per tick the sections are stepped by the kernels `cascade_output` / `cascade_step`
(`controller.kernels`) on two arrays: one row of stepping coefficients per section (`COEF_*`
columns) and one row of state (`STATE_*`). A `SectionCascade` owns such arrays or, inside an
`AssistController`, a range of rows in the controller's shared ones, so the whole controller is
stepped by one kernel call; `DiscreteSection` is the Python view of one row (retuning and settling
work on the same arrays, in Python).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Literal, cast
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from controller.kernels import kernel

DiscretizationMethod = Literal["bilinear", "zoh"]
PREWARP_BELOW_DAMPING = 0.2
"""Sections with a = 2ζ below this are prewarped at their natural frequency (Tustin only)."""
Matrix = NDArray[np.float64]


@dataclass(frozen=True)
class SectionSpec:
    """One continuous second-order section (see module docstring).

    Attributes:
        omega_rad_s: the section's natural frequency ω, rad/s.
        damping: a = 2ζ of the normalised denominator s̃² + a·s̃ + 1.
        b2, b1, b0: numerator coefficients in powers of s̃ (so b0 is the DC gain).
    """

    omega_rad_s: float
    damping: float
    b2: float = 0.0
    b1: float = 0.0
    b0: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.omega_rad_s) and self.omega_rad_s > 0.0):
            raise ValueError(f"section natural frequency must be positive, got {self.omega_rad_s!r}")
        if not (math.isfinite(self.damping) and self.damping > 0.0):
            raise ValueError(f"section damping must be positive (stable section), got {self.damping!r}")

    @staticmethod
    def from_physical(
        omega_rad_s: float, damping: float, s2: float = 0.0, s1: float = 0.0, s0: float = 1.0
    ) -> SectionSpec:
        """Section with numerator s2·s² + s1·s + s0 in powers of the physical s."""
        return SectionSpec(omega_rad_s, damping, s2 * omega_rad_s**2, s1 * omega_rad_s, s0)

    def continuous(self) -> tuple[Matrix, Matrix, Matrix, Matrix]:
        """(A, B, C, D) of the scaled continuous realisation."""
        w, a = self.omega_rad_s, self.damping
        A = np.array([[0.0, w], [-w, -a * w]])
        B = np.array([[0.0], [w]])
        C = np.array([[self.b0 - self.b2, self.b1 - a * self.b2]])
        D = np.array([[self.b2]])
        return A, B, C, D

    def response(self, s: NDArray[np.complex128] | complex) -> NDArray[np.complex128]:
        """H(s) evaluated directly from the factored form (no polynomial expansion)."""
        st = np.asarray(s, dtype=complex) / self.omega_rad_s
        return (self.b2 * st**2 + self.b1 * st + self.b0) / (st**2 + self.damping * st + 1.0)

    def taylor(self) -> tuple[float, float, float]:
        """(h0, h1, h2) of H(s) = h0 + h1·s + h2·s² + …, the section's low-frequency series."""
        w, a = self.omega_rad_s, self.damping
        return (
            self.b0,
            (self.b1 - a * self.b0) / w,
            (self.b2 - a * self.b1 + (a * a - 1.0) * self.b0) / (w * w),
        )

    @property
    def strictly_proper(self) -> bool:
        return self.b2 == 0.0


@dataclass(frozen=True)
class SectionCoefficients:
    """A section discretised once: the stepping coefficients and the map to continuous state.

    Built by `discretize_section`, off the control loop (it calls scipy); applying one to a
    running section (`DiscreteSection.retune`) is then plain float arithmetic.

    With the bilinear method the discrete state ξ relates to the continuous x by
    x = M⁻¹(ξ + h·u), ξ = M·x − h·u, where M = I − ½T′A and h = ½T′B (T′ = T, or the
    prewarped period); with ZOH, ξ = x.
    """

    spec: SectionSpec
    method: DiscretizationMethod
    a: tuple[float, float, float, float]
    b: tuple[float, float]
    c: tuple[float, float]
    d: float
    m: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 1.0)
    m_inv: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 1.0)
    h: tuple[float, float] = (0.0, 0.0)

    def matrices(self) -> tuple[Matrix, Matrix, Matrix, Matrix]:
        return (
            np.array(self.a).reshape(2, 2),
            np.array(self.b).reshape(2, 1),
            np.array(self.c).reshape(1, 2),
            np.array([[self.d]]),
        )


@lru_cache(maxsize=4096)
def discretize_section(spec: SectionSpec, dt_s: float, method: DiscretizationMethod, prewarp: bool) -> SectionCoefficients:
    """Discretise one section. With `prewarp` (bilinear only) Tustin is built with the period T′
    for which s = jω_n maps exactly onto z = e^{jω_n·T}: T′ = 2·tan(ω_n·T/2)/ω_n.

    A pure function of hashable, immutable arguments and result, cached: a sweep of runs or a
    controller rebuilt for the same configuration does not call scipy again (≈ 2 ms a section)."""
    dt_map = dt_s
    if method == "bilinear" and prewarp:
        dt_map = 2.0 * math.tan(0.5 * spec.omega_rad_s * dt_s) / spec.omega_rad_s
    # imported here, not with the module: the loop process imports this module for its kernels and
    # discretises nothing (configurations arrive prepared), and scipy.signal alone costs ≈ 0.3 s and
    # a dozen scipy packages there
    from scipy.signal import cont2discrete

    A, B, C, D = spec.continuous()
    Ad, Bd, Cd, Dd, _ = cont2discrete((A, B, C, D), dt_map, method=method)
    a, b, c, d = _floats4(Ad), _floats2(Bd), _floats2(Cd), float(np.ravel(Dd)[0])
    if method == "bilinear":
        M = np.eye(2) - 0.5 * dt_map * A
        return SectionCoefficients(spec, method, a, b, c, d, m=_floats4(M), m_inv=_floats4(np.linalg.inv(M)),
                                   h=_floats2(0.5 * dt_map * B[:, 0]))
    return SectionCoefficients(spec, method, a, b, c, d)


def _floats2(values: NDArray[np.floating[Any]]) -> tuple[float, float]:
    """The two entries of a 2-vector (or 1×2 / 2×1 matrix) as floats."""
    v0, v1 = (float(v) for v in np.ravel(values))
    return v0, v1


def _floats4(values: NDArray[np.floating[Any]]) -> tuple[float, float, float, float]:
    """The four entries of a 2×2 matrix, row-major, as floats."""
    v0, v1, v2, v3 = (float(v) for v in np.ravel(values))
    return v0, v1, v2, v3


# Column layout of the section arrays (one row per section).
COEF_A11, COEF_A12, COEF_A21, COEF_A22, COEF_B1, COEF_B2, COEF_C1, COEF_C2, COEF_D = range(9)
COEF_SIZE = 9
STATE_X1, STATE_X2, STATE_LAST_INPUT = range(3)
STATE_SIZE = 3


@kernel("float64(float64[:, ::1], float64[:, ::1], int64, int64, float64)")
def cascade_output(coef, state, start, stop, u):
    """y(k) of sections start…stop−1 in series for input u(k); the state is not touched."""
    for i in range(start, stop):
        u = coef[i, COEF_C1] * state[i, STATE_X1] + coef[i, COEF_C2] * state[i, STATE_X2] + coef[i, COEF_D] * u
    return u


@kernel("float64(float64[:, ::1], float64[:, ::1], int64, int64, float64)")
def cascade_step(coef, state, start, stop, u):
    """`cascade_output`, then advance every section ξ(k) → ξ(k+1), in one pass; returns y(k)."""
    for i in range(start, stop):
        x1 = state[i, STATE_X1]
        x2 = state[i, STATE_X2]
        y = coef[i, COEF_C1] * x1 + coef[i, COEF_C2] * x2 + coef[i, COEF_D] * u
        state[i, STATE_X1] = coef[i, COEF_A11] * x1 + coef[i, COEF_A12] * x2 + coef[i, COEF_B1] * u
        state[i, STATE_X2] = coef[i, COEF_A21] * x1 + coef[i, COEF_A22] * x2 + coef[i, COEF_B2] * u
        state[i, STATE_LAST_INPUT] = u
        u = y
    return u


@kernel("boolean(float64[:, ::1])")
def states_finite(state):
    """True when every section's x1 and x2 are finite."""
    for i in range(state.shape[0]):
        if not (math.isfinite(state[i, STATE_X1]) and math.isfinite(state[i, STATE_X2])):
            return False
    return True


SectionStorage = tuple[NDArray[np.float64], NDArray[np.float64], int]
"""(coefficient array, state array, row) where a section lives."""


def new_storage(rows: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Zeroed coefficient and state arrays for `rows` sections."""
    return np.zeros((rows, COEF_SIZE)), np.zeros((rows, STATE_SIZE))


class DiscreteSection:
    """A `SectionSpec` discretised at `dt_s`: the Python view of one row of the section arrays.

    `output(u)` gives y(k) = C·ξ(k) + D·u(k) without touching the state;
    `update(u)` advances ξ(k) → ξ(k+1). `SectionCascade.retune` uses the coefficients'
    map to continuous state to place the state for new coefficients. x1, x2, last_input and
    the stepping coefficients (a11 … d) read and write the row.

    Args:
        storage: where the row lives (None: arrays of its own).
    """

    __slots__ = ("coef", "dt_s", "method", "prewarp", "_c", "_x", "_row")

    def __init__(self, spec: SectionSpec | SectionCoefficients, dt_s: float, method: DiscretizationMethod,
                 prewarp: bool = False, storage: SectionStorage | None = None) -> None:
        """`spec` is discretised here (scipy), or given already discretised for these dt_s, method
        and prewarp (`discretize`'s result: the loop process builds its controller from those)."""
        self.dt_s = dt_s
        self.method = method
        self.prewarp = prewarp
        self._c, self._x, self._row = storage if storage is not None else (*new_storage(1), 0)
        self._x[self._row, :] = 0.0
        self._adopt(spec if isinstance(spec, SectionCoefficients) else self.discretize(spec))

    @property
    def spec(self) -> SectionSpec:
        return self.coef.spec

    def _get_state(self, column: int) -> float:
        return float(self._x[self._row, column])

    x1 = property(lambda self: self._get_state(STATE_X1), lambda self, v: self._x.__setitem__((self._row, STATE_X1), v))
    x2 = property(lambda self: self._get_state(STATE_X2), lambda self, v: self._x.__setitem__((self._row, STATE_X2), v))
    last_input = property(lambda self: self._get_state(STATE_LAST_INPUT),
                          lambda self, v: self._x.__setitem__((self._row, STATE_LAST_INPUT), v))
    a11 = property(lambda self: float(self._c[self._row, COEF_A11]))
    a12 = property(lambda self: float(self._c[self._row, COEF_A12]))
    a21 = property(lambda self: float(self._c[self._row, COEF_A21]))
    a22 = property(lambda self: float(self._c[self._row, COEF_A22]))
    b1 = property(lambda self: float(self._c[self._row, COEF_B1]))
    b2 = property(lambda self: float(self._c[self._row, COEF_B2]))
    c1 = property(lambda self: float(self._c[self._row, COEF_C1]))
    c2 = property(lambda self: float(self._c[self._row, COEF_C2]))
    d = property(lambda self: float(self._c[self._row, COEF_D]))

    def discretize(self, spec: SectionSpec) -> SectionCoefficients:
        """Coefficients for `spec` with this section's period, method and prewarping."""
        return discretize_section(spec, self.dt_s, self.method, self.prewarp)

    def _adopt(self, coef: SectionCoefficients) -> None:
        self.coef = coef
        self._c[self._row, :] = (*coef.a, *coef.b, *coef.c, coef.d)

    def discrete_matrices(self) -> tuple[Matrix, Matrix, Matrix, Matrix]:
        """(Ad, Bd, Cd, Dd) of the section as stepped."""
        return self.coef.matrices()

    def output(self, u: float) -> float:
        return float(cascade_output(self._c, self._x, self._row, self._row + 1, u))

    def update(self, u: float) -> None:
        cascade_step(self._c, self._x, self._row, self._row + 1, u)

    def _continuous_state(self, u: float) -> tuple[float, float]:
        c = self.coef
        if c.method == "zoh":
            return self.x1, self.x2
        v1, v2 = self.x1 + c.h[0] * u, self.x2 + c.h[1] * u
        i11, i12, i21, i22 = c.m_inv
        return i11 * v1 + i12 * v2, i21 * v1 + i22 * v2

    def _set_continuous_state(self, x1: float, x2: float, u: float) -> None:
        c = self.coef
        if c.method == "zoh":
            self.x1, self.x2 = x1, x2
            return
        m11, m12, m21, m22 = c.m
        self.x1 = m11 * x1 + m12 * x2 - c.h[0] * u
        self.x2 = m21 * x1 + m22 * x2 - c.h[1] * u

    def input_derivatives(self) -> tuple[float, float, float]:
        """(u, u̇, ü) of the input now, read off the state assuming quasi-static tracking.

        For slowly varying input, z = u − (a/ω)·u̇ + ((a²−1)/ω²)·ü and ż = u̇ − (a/ω)·ü (the
        series of 1/(s̃² + a·s̃ + 1)); the input now is the last one plus u̇·T.
        """
        spec = self.spec
        u_prev = self.last_input
        z, zdot_scaled = self._continuous_state(u_prev)
        zdot = zdot_scaled * spec.omega_rad_s
        w, a, T = spec.omega_rad_s, spec.damping, self.dt_s
        m11, m12 = 1.0, -a / w
        m21, m22 = T - a / w, (a * a - 1.0) / (w * w)
        det = m11 * m22 - m12 * m21
        u_dot = (zdot * m22 - m12 * (z - u_prev)) / det
        u_ddot = (m11 * (z - u_prev) - m21 * zdot) / det
        return u_prev + u_dot * T, u_dot, u_ddot

    @staticmethod
    def quasi_steady_state(spec: SectionSpec, u: float, u_dot: float, u_ddot: float) -> tuple[float, float]:
        """(z, ż) of `spec` tracking an input with these derivatives (series of 1/(s̃² + a·s̃ + 1))."""
        w, a = spec.omega_rad_s, spec.damping
        return u - (a / w) * u_dot + ((a * a - 1.0) / (w * w)) * u_ddot, u_dot - (a / w) * u_ddot

    def move_quasi_steady(
        self, coef: SectionCoefficients, old_input: tuple[float, float, float], new_input: tuple[float, float, float]
    ) -> None:
        """Adopt `coef`, moving the state by the change of its quasi-static part only.

        The old state = quasi-static part (old spec, old input) + a transient; the new state is
        the quasi-static part for the new spec and input plus the same transient. So a tiny
        retune moves the state by a tiny amount, and whatever the filter was ringing with is
        kept rather than discarded.
        """
        old_spec = self.coef.spec
        z, zdot_scaled = self._continuous_state(self.last_input)
        zdot = zdot_scaled * old_spec.omega_rad_s
        z_old_qs, zdot_old_qs = self.quasi_steady_state(old_spec, *old_input)
        z_new_qs, zdot_new_qs = self.quasi_steady_state(coef.spec, *new_input)
        u_now = new_input[0]
        self._adopt(coef)
        z_new = z + (z_new_qs - z_old_qs)
        zdot_new = zdot + (zdot_new_qs - zdot_old_qs)
        self._set_continuous_state(z_new, zdot_new / coef.spec.omega_rad_s, u_now)
        self.last_input = u_now

    def reset(self) -> None:
        self.x1 = self.x2 = self.last_input = 0.0

    def steady_state(self, u: float) -> None:
        """Put the section at rest for a constant input u (z = u, ż = 0)."""
        self._set_continuous_state(u, 0.0, u)
        self.last_input = u


def _spec(section: SectionSpec | SectionCoefficients) -> SectionSpec:
    return section.spec if isinstance(section, SectionCoefficients) else section


class SectionCascade:
    """Sections in series, the filter blocks of the controller.

    Args:
        specs: the continuous sections, input side first (or their coefficients from `prepare`).
        dt_s: sample period, s.
        method: discretisation of every section but possibly the first.
        first_method: discretisation of the first section. Use "zoh" for a block fed by
            the motor torque: the drive holds each command over the period, so ZOH is the
            exact discrete equivalent there, and it leaves the block with no feedthrough
            (its output at tick k never depends on the command being computed at tick k).

    Lightly damped sections (a < `PREWARP_BELOW_DAMPING`, i.e. the motor-on-spring resonance
    with ζ ≈ 0.004) are prewarped at their natural frequency: plain Tustin would move that
    peak by (πfT)²/3 of its frequency, a quarter of its half-power bandwidth at 17 Hz and 1 kHz.
    The Q sections are not prewarped, since that would rescale every lower frequency, and the
    DOB depends on the low-frequency (viscous) terms being exact.
    """

    def __init__(
        self,
        specs: Sequence[SectionSpec] | Sequence[SectionCoefficients],
        dt_s: float,
        method: DiscretizationMethod = "bilinear",
        first_method: DiscretizationMethod | None = None,
        storage: SectionStorage | None = None,
    ) -> None:
        if not specs:
            raise ValueError("a cascade needs at least one section")
        methods = [first_method or method] + [method] * (len(specs) - 1)
        coef, state, start = storage if storage is not None else (*new_storage(len(specs)), 0)
        self._coef, self._state, self._start, self._stop = coef, state, start, start + len(specs)
        given: Sequence[SectionSpec | SectionCoefficients] = specs
        self.sections = [  # specs, or coefficients from a cascade's `prepare` with these arguments
            DiscreteSection(spec, dt_s, m, prewarp=_spec(spec).damping < PREWARP_BELOW_DAMPING, storage=(coef, state, start + i))
            for i, (spec, m) in enumerate(zip(given, methods))
        ]

    @property
    def rows(self) -> tuple[int, int]:
        """The cascade's rows [start, stop) in its section arrays."""
        return self._start, self._stop

    @property
    def specs(self) -> list[SectionSpec]:
        return [section.spec for section in self.sections]

    @property
    def has_feedthrough(self) -> bool:
        """True when the output at tick k depends on the input at tick k."""
        return all(section.d != 0.0 for section in self.sections)

    def output(self, u: float) -> float:
        """y(k) for input u(k), state unchanged."""
        return float(cascade_output(self._coef, self._state, self._start, self._stop, u))

    def update(self, u: float) -> None:
        """Advance one tick with input u(k)."""
        cascade_step(self._coef, self._state, self._start, self._stop, u)

    def step(self, u: float) -> float:
        """`output` then `update` in one pass; returns y(k)."""
        return float(cascade_step(self._coef, self._state, self._start, self._stop, u))

    def prepare(self, specs: Sequence[SectionSpec]) -> list[SectionCoefficients]:
        """Discretise new specs for this cascade (slow: scipy; do it off the control loop)."""
        if len(specs) != len(self.sections):
            raise ValueError("retune must keep the number of sections")
        return [section.discretize(spec) for section, spec in zip(self.sections, specs)]

    def retune(self, new: Sequence[SectionSpec] | Sequence[SectionCoefficients]) -> None:
        """New coefficients with the same structure, without a transient of the switch's making.

        Accepts specs (discretised here) or coefficients from `prepare` (cheap: floats only).

        Keeping each section's (z, ż) would not do: a biproper section's output contains z̈,
        which for the same state differs between tunings by ω²·(lag difference), a kick of
        several N·m, and a changed gain leaves every downstream state scaled for the old one.
        Instead the input's local derivatives (u, u̇, ü) are read off the first section; each
        section's quasi-static part (where it would sit tracking that input) is moved from the
        old filter's to the new one's, passing (y, ẏ, ÿ) on through the Taylor coefficients,
        and its transient part (whatever it was ringing with) is kept as it was.
        """
        if len(new) != len(self.sections):
            raise ValueError("retune must keep the number of sections")
        coefs = [c for c in new if isinstance(c, SectionCoefficients)]
        if len(coefs) < len(new):
            # not all coefficients, so (by the signature: one kind or the other) all specs
            coefs = self.prepare(cast(Sequence[SectionSpec], new))
        if [c.spec for c in coefs] == self.specs:
            return
        old_in = new_in = self.sections[0].input_derivatives()
        for section, coef in zip(self.sections, coefs):
            old_spec = section.spec
            section.move_quasi_steady(coef, old_in, new_in)
            old_in = _through(old_spec, old_in)
            new_in = _through(coef.spec, new_in)

    def reset(self) -> None:
        for section in self.sections:
            section.reset()

    def steady_state(self, u: float) -> None:
        """Put every section at rest for a constant input u."""
        for section in self.sections:
            section.steady_state(u)
            u = section.spec.b0 * u

    def discrete_ss(self) -> tuple[Matrix, Matrix, Matrix, Matrix]:
        """(A, B, C, D) of the whole discrete cascade, for analysis."""
        return series([s.discrete_matrices() for s in self.sections])

    def continuous_ss(self) -> tuple[Matrix, Matrix, Matrix, Matrix]:
        """(A, B, C, D) of the continuous cascade the discrete one approximates."""
        return series([s.spec.continuous() for s in self.sections])

    def continuous_response(self, s: NDArray[np.complex128]) -> NDArray[np.complex128]:
        out = np.ones_like(np.asarray(s, dtype=complex))
        for section in self.sections:
            out = out * section.spec.response(s)
        return out


def _through(spec: SectionSpec, derivs: tuple[float, float, float]) -> tuple[float, float, float]:
    """(y, ẏ, ÿ) of a section's quasi-static output for input derivatives (u, u̇, ü)."""
    h0, h1, h2 = spec.taylor()
    u, u_dot, u_ddot = derivs
    return h0 * u + h1 * u_dot + h2 * u_ddot, h0 * u_dot + h1 * u_ddot, h0 * u_ddot


def series(blocks: Sequence[tuple[Matrix, Matrix, Matrix, Matrix]]) -> tuple[Matrix, Matrix, Matrix, Matrix]:
    """Series connection of SISO state-space blocks, input side first (continuous or discrete alike)."""
    A, B, C, D = blocks[0]
    for A2, B2, C2, D2 in blocks[1:]:
        n1, n2 = A.shape[0], A2.shape[0]
        A = np.block([[A, np.zeros((n1, n2))], [B2 @ C, A2]])
        B = np.vstack([B, B2 @ D])
        C = np.hstack([D2 @ C, C2])
        D = D2 @ D
    return A, B, C, D
