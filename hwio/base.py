"""The hardware seam: one sensor sample in, one motor torque out.

In the spirit of ros2_control's read/write and python-can's `BusABC`: the controller loop
only ever calls `read()`, `write()` and `close()`, whatever is behind them. Backends are
registered by name and imported lazily (`hwio.registry`), so the simulator never needs a
CAN adapter.

What a backend is and which optional parts of the seam it has is declared by its class,
`capabilities` (a `BackendCapabilities`), never probed: the server reads it from the class
before the backend opens in the loop process (`hwio.registry.backend_capabilities`). A backend
that declares nothing is real hardware with nothing optional, the safe assumption.
"""

from __future__ import annotations

import abc
import inspect
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, ClassVar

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


@dataclass(frozen=True)
class BackendCapabilities:
    """What a backend is, and the optional parts of the seam it has: declared by its class
    (`BikeIO.capabilities`), read before it is opened. The defaults are the safe ones: a backend
    that declares nothing is real hardware with nothing optional.

    Attributes:
        real_hardware: a physical bike, a child may be on it. The server starts its loop latched
            in the safe state (cause "startup": the operator resets when the rider is ready),
            demands the token for every write, on loopback too, and runs every experiment on the
            live loop; its time is the wall clock's: the tick-gap watchdog applies and missed
            cycles are skipped. False: a simulated bike in simulated time: the loop may free-run,
            catches missed periods up, and has no tick-gap watchdog.
        sim_knobs: `configure(**knobs)` changes the simulation between ticks and `sim_config` is
            its configuration (GET/PATCH /api/sim; the experiments' and identification's sim
            changes). Simulated backends only: the server takes sim knobs to mean a simulated bike.
        frame_tap: the constructor takes `frame_tap`, a callable `(msg, is_tx)` it calls with every
            bus frame received and every command sent (the loop process copies them into shared
            memory, for a live run's can.asc).
        paced_by_sensor_cycle: `read()` waits for the bike's own sensor cycle, so that cycle wakes
            the loop, and `cycles_last_read` counts the cycles the last read took in (the time the
            previous command was held). False: the loop keeps its own clock.
    """

    real_hardware: bool = True
    sim_knobs: bool = False
    frame_tap: bool = False
    paced_by_sensor_cycle: bool = False

    def __post_init__(self) -> None:
        if self.real_hardware and self.sim_knobs:
            raise ValueError("sim_knobs needs real_hardware=False: simulation knobs make a backend a simulated bike")


class BikeIO(abc.ABC):
    """The seam. A backend is a context manager; `close()` is idempotent.

    `read()` never raises for a hardware problem: it returns a sample whose `health` says
    what is wrong. `write()` never raises either; a failed send is reported by the next
    sample's BUS_ERROR flag and by `counters`.

    A subclass declares what it is in `capabilities` (module docstring); a declaration its class
    does not back (sim knobs without `configure`/`sim_config`, a frame tap its constructor does not
    take) is a TypeError when the class is defined.
    """

    name: str = "abstract"
    capabilities: ClassVar[BackendCapabilities] = BackendCapabilities()
    """What this backend is (BackendCapabilities); the default: real hardware, nothing optional."""
    cycles_last_read: int = 1
    """Sensor cycles the last `read()` took in; kept by a backend `paced_by_sensor_cycle` (read only then)."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        caps = cls.capabilities
        if not isinstance(caps, BackendCapabilities):
            raise TypeError(f"{cls.__qualname__}.capabilities must be a BackendCapabilities, got {caps!r}")
        for stale in ("paced_by_simulation", "paces_loop"):
            if stale in vars(cls):
                raise TypeError(f"{cls.__qualname__}.{stale}: declare it in `capabilities` (BackendCapabilities)")
        if caps.sim_knobs and (cls.configure is BikeIO.configure or cls.sim_config is BikeIO.sim_config):
            raise TypeError(f"{cls.__qualname__} declares sim_knobs but does not implement configure() and sim_config")
        if caps.frame_tap and "frame_tap" not in inspect.signature(cls.__init__).parameters:
            raise TypeError(f"{cls.__qualname__} declares frame_tap but its constructor takes no frame_tap")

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

    def configure(self, **knobs: Any) -> Any:
        """Change the simulation between ticks; the new `sim_config` (`capabilities.sim_knobs` only).
        A bad knob raises ValueError and changes nothing."""
        raise NotImplementedError(f"backend {self.name!r} has no simulation knobs")

    @property
    def sim_config(self) -> Any:
        """The simulation's configuration (`capabilities.sim_knobs` only); None otherwise."""
        return None

    def rest(self) -> None:
        """Put the simulated bike at rest between ticks (`capabilities.sim_knobs` only, optional even
        then: POST /api/sim/rest; SimBike's is the reference)."""
        raise NotImplementedError(f"backend {self.name!r} has no simulated bike to put at rest")

    def __enter__(self) -> BikeIO:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
