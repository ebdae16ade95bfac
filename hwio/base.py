"""The hardware seam: one sensor sample in, one motor torque out.

In the spirit of ros2_control's read/write and python-can's `BusABC`: the controller loop
only ever calls `read()`, `write()` and `close()`, whatever is behind them. Backends are
registered by name and imported lazily (`hwio.registry`), so the simulator never needs a
CAN adapter.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from types import TracebackType

from controller.sample import SensorSample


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

    @property
    def paces_loop(self) -> bool:
        """True when `read()` waits for the bike's own sensor cycle, so the cycle wakes the loop
        (CAN: the loop answers each sensor frame at once); False: the loop keeps its own clock."""
        return False

    def __enter__(self) -> "BikeIO":
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
