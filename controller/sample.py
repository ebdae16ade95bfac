"""The loop's input: one sensor sample and its health flags, SI units.

Every backend (`hwio`) produces these; the loop (`controller.loop`) consumes them. They live
with the loop so that `controller` depends on nothing else in the repository.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntFlag


class Health(IntFlag):
    """Health flags of one sample; `OK` (0) means everything is fresh and plausible."""

    OK = 0
    STALE = 1 << 0
    """The per-tick sensor values (encoders, torque sensor) are older than the backend's limit:
    a sensor gap, whose length is `age_s` (the loop grades its response by it)."""
    IMPLAUSIBLE = 1 << 1
    """A value is out of its physical range or not finite."""
    HW_FAULT = 1 << 2
    """The drive or a sensor reported a fault (status frame)."""
    BUS_ERROR = 1 << 3
    """The bus or adapter failed (bus-off, adapter gone, send error)."""
    NO_TORQUE_SENSOR = 1 << 4
    """The backend has no rider-torque sensor: `rider_torque_nm` is None."""
    STATUS_STALE = 1 << 5
    """A slow frame (IMU, drive status) is older than its limit: the drive's faults cannot be seen."""


@dataclass(frozen=True)
class SensorSample:
    """One reading of every sensor, SI units.

    Attributes:
        t_s: time of the sample on the backend's clock, s (simulated time for `sim`).
        theta_h_rad: handlebar angle θ_H, rad (counter-clockwise positive).
        theta_m_rad: motor-side angle θ_M, rad.
        rider_torque_nm: torque-sensor reading of the rider torque T_H, N·m (None if absent).
        roll_rad: bike roll angle from the IMU, rad (None when the backend has none).
        roll_rate_rad_s: roll rate, rad/s (None when the backend has none).
        speed_m_s: forward speed from the wheel-speed sensor, m/s (None when the backend has none).
        age_s: how old the per-tick sensor values (encoders, torque sensor) are, s: the time
            since their frame arrived (0 for an ideal simulated sensor).
        health: `Health` flags.
        detail: human-readable cause when health is not OK.
    """

    t_s: float
    theta_h_rad: float
    theta_m_rad: float
    rider_torque_nm: float | None
    roll_rad: float | None = None
    roll_rate_rad_s: float | None = None
    speed_m_s: float | None = None
    age_s: float = 0.0
    health: Health = Health.OK
    detail: str = ""

    @property
    def usable(self) -> bool:
        """True when the loop may compute an assist from this sample."""
        return not (self.health & UNUSABLE)


UNUSABLE = Health.STALE | Health.IMPLAUSIBLE | Health.HW_FAULT | Health.BUS_ERROR | Health.STATUS_STALE
"""Flags that stop the loop computing an assist from a sample."""
