"""The hardware seam: one sensor sample in, one motor torque out.

In the spirit of ros2_control's read/write and python-can's `BusABC`: the controller loop
only ever calls `read()`, `write()` and `close()`, whatever is behind them. Backends are
registered by name and imported lazily (`hwio.registry`), so the simulator never needs a
CAN adapter.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from enum import IntFlag
from types import TracebackType


class Health(IntFlag):
    """Health flags of one sample; `OK` (0) means everything is fresh and plausible."""

    OK = 0
    STALE = 1 << 0
    """A sensor frame is older than the configured limit."""
    IMPLAUSIBLE = 1 << 1
    """A value is out of its physical range or not finite."""
    HW_FAULT = 1 << 2
    """The drive or a sensor reported a fault (status frame)."""
    BUS_ERROR = 1 << 3
    """The bus or adapter failed (bus-off, adapter gone, send error)."""
    NO_TORQUE_SENSOR = 1 << 4
    """The backend has no rider-torque sensor: `rider_torque_nm` is None."""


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
        age_s: how old the oldest sensor value in this sample is, s.
        health: `Health` flags.
        detail: human-readable cause when health is not OK.
    """

    t_s: float
    theta_h_rad: float
    theta_m_rad: float
    rider_torque_nm: float | None
    roll_rad: float | None = None
    roll_rate_rad_s: float | None = None
    age_s: float = 0.0
    health: Health = Health.OK
    detail: str = ""

    @property
    def usable(self) -> bool:
        """True when the loop may compute an assist from this sample."""
        return not (self.health & (Health.STALE | Health.IMPLAUSIBLE | Health.HW_FAULT | Health.BUS_ERROR))


@dataclass
class BackendCounters:
    """Counts a backend keeps for `GET /api/status` (all monotonically increasing)."""

    frames_rx: int = 0
    frames_tx: int = 0
    bad_checksum: int = 0
    bad_counter: int = 0
    stale_samples: int = 0
    bus_errors: int = 0
    extra: dict[str, int] = field(default_factory=dict)


class BikeIO(abc.ABC):
    """The seam. A backend is a context manager; `close()` is idempotent.

    `read()` never raises for a hardware problem: it returns a sample whose `health` says
    what is wrong. `write()` never raises either; a failed send is reported by the next
    sample's BUS_ERROR flag and by `counters`.
    """

    name: str = "abstract"

    @abc.abstractmethod
    def read(self) -> SensorSample:
        """The latest sample (for `sim`: advances simulated time by one controller period)."""

    @abc.abstractmethod
    def write(self, motor_torque_nm: float) -> None:
        """Command the assist motor torque T_M, N·m, held until the next write."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the hardware; afterwards the motor is commanded to zero torque where possible."""

    @property
    def counters(self) -> BackendCounters:
        return BackendCounters()

    @property
    def paced_by_simulation(self) -> bool:
        """True when time is simulated (the loop may run free, faster than real time)."""
        return False

    def __enter__(self) -> "BikeIO":
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
