"""The command channel between the server and the loop process: small picklable messages.

Server → loop: a `Command` {seq, body, deadline}; the loop applies the body at a tick
boundary and answers with an `Ack` {seq, tick, mono_s, result | error}. A body with a
deadline (monotonic clock, shared by both processes) is applied only if the loop takes it
before that time; after it, the loop answers `expired` and changes nothing, so a server that
gave up waiting can say truthfully that nothing changed (`LoopClient` waits for the ack
a little longer than the deadline). E-stops carry no deadline: late is better than never.

Loop → server: a `Ready` once the backend is open, then `Ack`s. Everything else the loop
publishes (telemetry, events, timing, status) goes through shared memory (server/loop/shm.py),
so the loop never waits on a reader.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from controller.assist import AssistConfig, PreparedConfig
from controller.identification_protocols import Limits
from controller.injection import TorqueSource
from controller.limiter import LimiterConfig


@dataclass(frozen=True)
class ApplyConfig:
    """A configuration already validated, guard-checked and discretised by the server."""

    config: AssistConfig | PreparedConfig
    limits: LimiterConfig


@dataclass(frozen=True)
class SimChange:
    """Knobs for the backend's `configure(**changes)` (simulated bike only)."""

    changes: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class SimRest:
    """The simulated bike at rest, latched in the safe state (simulated bike only): the loop latches
    the safe state first, its torque cut to 0 N·m at once (as an e-stop's; cause "estop" with
    `detail`), then puts the bike at rest (`SimBike.rest`) and settles the controller's filters
    and resets the oscillation monitor at that state. Acknowledged with the safety state."""

    detail: str


@dataclass(frozen=True)
class Estop:
    cause: str


@dataclass(frozen=True)
class Reset:
    who: str


@dataclass(frozen=True)
class TimingReset:
    """Start the timing statistics afresh."""


@dataclass(frozen=True)
class SetFreeRun:
    """Run as fast as possible (sim only) or paced; with `until_t_s` (backend time, s) the loop
    itself returns to pacing at the first sample at or after it."""

    free: bool
    until_t_s: float | None = None


@dataclass(frozen=True)
class SetExcitation:
    """A known torque added to the law's command from backend time `t0_s` on (None: off).

    `source.torque(t_s)` (s since t0, N·m) is evaluated every tick: a `ChirpExcitation` (the
    assist-path frequency response) or an identification protocol (controller.identification_protocols).
    With `limits`, every tick checks the spring twist and the handlebar travel since t0 against
    them and ends the injection in the safe state (cause injection_limit) when one is exceeded.
    """

    source: TorqueSource | None
    t0_s: float = 0.0
    limits: Limits | None = None


@dataclass(frozen=True)
class Heartbeat:
    """The supervisor is alive; `client_heartbeat_age_s` is the age of the last client heartbeat
    at sending (None when no client heartbeat is required)."""

    client_heartbeat_age_s: float | None = None


@dataclass(frozen=True)
class Stop:
    """Ramp the torque to zero, close the backend and exit."""

    reason: str = "server shutdown"


Body = ApplyConfig | SimChange | SimRest | Estop | Reset | TimingReset | SetFreeRun | SetExcitation


@dataclass(frozen=True)
class Command:
    seq: int
    body: Body
    deadline_mono_s: float | None = None


@dataclass(frozen=True)
class Ack:
    """The loop's answer to `Command` seq: applied at `tick` (monotonic time `mono_s`), or not.

    Attributes:
        error: None when applied; else (kind, text) with kind "expired" (deadline passed:
            nothing changed), "invalid" (the backend refused the value: nothing changed) or
            "failed" (an unexpected error).
        result: what the change returns (the new sim config for SimChange, the safety state
            for Estop/SimRest, …).
    """

    seq: int
    tick: int
    mono_s: float
    result: Any = None
    error: tuple[str, str] | None = None


@dataclass(frozen=True)
class Ready:
    """The loop process is up: its pid, what it could get from the OS, the backend's sim config."""

    pid: int
    instance: int
    sim_config: Any
    scheduling: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Failed:
    """The loop process could not start (the backend did not open, …)."""

    error: str
