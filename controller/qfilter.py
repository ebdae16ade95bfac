"""The DOB's low-pass Q(s) of eq (4): two quadratic factors in s/ω_c.

    Q(s) = 1 / ((s̃² + a1·s̃ + 1)(s̃² + a2·s̃ + 1)),   s̃ = s/ω_c,   ω_c = 2π·f_c.

The factors are those of a 4th-order Butterworth low-pass: a1 = 2·sin(π/8) = 0.7654,
a2 = 2·sin(3π/8) = 1.8478. The paper prints 1.8748 (MODEL_NOTES 2); `PAPER_PRINTED`
keeps that value for anyone reproducing the paper literally. The default is Butterworth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from controller.sections import SectionSpec


class QVariant(str, Enum):
    """Which pair of damping coefficients Q(s) uses."""

    BUTTERWORTH = "butterworth"
    PAPER_PRINTED = "paper_printed"


Q_DAMPING: dict[QVariant, tuple[float, float]] = {
    QVariant.BUTTERWORTH: (2.0 * math.sin(math.pi / 8.0), 2.0 * math.sin(3.0 * math.pi / 8.0)),
    QVariant.PAPER_PRINTED: (0.7654, 1.8748),
}

OMEGA_C_HZ_MIN = 0.5
OMEGA_C_HZ_MAX = 200.0
"""The range of ω_c the implementation is built and tested for, Hz."""


@dataclass(frozen=True)
class QFilter:
    """Q(s) with cut-off `omega_c_hz` (Hz) and the chosen damping pair."""

    omega_c_hz: float
    variant: QVariant = QVariant.BUTTERWORTH

    def __post_init__(self) -> None:
        if not (math.isfinite(self.omega_c_hz) and OMEGA_C_HZ_MIN <= self.omega_c_hz <= OMEGA_C_HZ_MAX):
            raise ValueError(
                f"omega_c_hz must be within {OMEGA_C_HZ_MIN}…{OMEGA_C_HZ_MAX} Hz, got {self.omega_c_hz!r}"
            )
        object.__setattr__(self, "variant", QVariant(self.variant))

    @property
    def omega_c_rad_s(self) -> float:
        return 2.0 * math.pi * self.omega_c_hz

    @property
    def damping(self) -> tuple[float, float]:
        return Q_DAMPING[self.variant]

    def sections(
        self, first_numerator_physical: tuple[float, float, float] | None = None, gain: float = 1.0
    ) -> list[SectionSpec]:
        """Q(s) as two sections; optionally the first carries a physical numerator.

        Args:
            first_numerator_physical: (s2, s1, s0) of a numerator s2·s² + s1·s + s0 in the
                physical s, put over the first factor, e.g. J s² + C s + k for Q·P(s).
            gain: scalar gain folded into the second section.
        """
        w = self.omega_c_rad_s
        a1, a2 = self.damping
        if first_numerator_physical is None:
            first = SectionSpec(w, a1)
        else:
            first = SectionSpec.from_physical(w, a1, *first_numerator_physical)
        return [first, SectionSpec(w, a2, b0=gain)]

    def response(self, s: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """Q(s) evaluated in factored form."""
        out = np.ones_like(np.asarray(s, dtype=complex))
        for spec in self.sections():
            out = out * spec.response(s)
        return out
