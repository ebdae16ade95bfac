"""Stand-in backends for tests of the loop process (the integration tests use the real SimBike/CanBike).

They run inside the loop process (backend "tests.server.fake_backends:FakeBike"), so a test steers
them with the same sim knobs as a real simulated bike (PATCH /api/sim, `request_sim_change`), and
reads what they were told through the report file they write when closed. `HardwareBike` is a
plug-in that declares no capabilities: real hardware by default (hwio.base.BackendCapabilities).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from typing import Any

from controller.sample import Health, SensorSample
from hwio.base import BackendCapabilities, BackendCounters, BikeIO
from hwio.sim import SimBike


@dataclass(frozen=True)
class FakeSimConfig:
    mass_kg: float = 10.0
    rider_profile: str = "sine"
    raise_on_read: bool = False
    health: int = 0
    stall_read_s: float = 0.0
    hold_reads_path: str = ""
    """While this file exists, read() waits (after writing `<path>.held` with the torque it holds):
    the test decides when the tick goes on, so what it queues meanwhile lands on known ticks."""


class FakeBike(BikeIO):
    """A handlebar on a spring driven by a sine rider torque; crude Euler physics, with sim knobs.

    Args:
        dt_s: step per read, s.
        report_path: where close() writes {"writes": the last commands, "closed": true} as JSON.
    """

    name = "fake"
    capabilities = BackendCapabilities(real_hardware=False, sim_knobs=True)

    def __init__(self, dt_s: float = 1e-3, report_path: str | None = None) -> None:
        self.dt_s = dt_s
        self.report_path = report_path
        self.t_s = 0.0
        self.theta = 0.0
        self.omega = 0.0
        self.torque_nm = 0.0
        self.writes: list[float] = []
        self._cfg = FakeSimConfig()
        self._counters = BackendCounters()
        self.closed = False

    @property
    def counters(self) -> BackendCounters:
        return self._counters

    @property
    def sim_config(self) -> FakeSimConfig:
        return self._cfg

    def configure(self, **changes: Any) -> FakeSimConfig:
        checks = {
            "mass_kg": lambda v: isinstance(v, (int, float)) and 0 <= v <= 40,
            "rider_profile": lambda v: v in ("sine", "none"),
            "raise_on_read": lambda v: isinstance(v, bool),
            "health": lambda v: isinstance(v, int) and 0 <= v < 64,
            "stall_read_s": lambda v: isinstance(v, (int, float)) and 0 <= v <= 5,
            "hold_reads_path": lambda v: isinstance(v, str),
        }
        for key, value in changes.items():
            if key not in checks:
                raise ValueError(f"unknown sim knob {key!r}")
            if not checks[key](value):
                raise ValueError(f"{key} out of range: {value!r}")
        self._cfg = FakeSimConfig(**{**self._cfg.__dict__, **changes})
        return self._cfg

    def read(self) -> SensorSample:
        cfg = self._cfg
        if cfg.raise_on_read:
            raise RuntimeError("adapter gone")
        if cfg.stall_read_s:
            time.sleep(cfg.stall_read_s)  # once: a hung adapter that recovers
            self._cfg = FakeSimConfig(**{**cfg.__dict__, "stall_read_s": 0.0})
        if cfg.hold_reads_path and os.path.exists(cfg.hold_reads_path):
            with open(cfg.hold_reads_path + ".tmp", "w") as f:
                json.dump({"torque_nm": self.torque_nm}, f)
            os.replace(cfg.hold_reads_path + ".tmp", cfg.hold_reads_path + ".held")  # whole, or not at all
            while os.path.exists(cfg.hold_reads_path):
                time.sleep(0.0005)
        self.t_s += self.dt_s
        rider = 1.0 * math.sin(2 * math.pi * 0.5 * self.t_s) if cfg.rider_profile == "sine" else 0.0
        j = 0.02 + 0.0076 * cfg.mass_kg
        acc = (rider + self.torque_nm - 0.3 * self.omega) / j
        self.omega += acc * self.dt_s
        self.theta += self.omega * self.dt_s
        self._counters.frames_rx += 1
        return SensorSample(t_s=self.t_s, theta_h_rad=self.theta, theta_m_rad=self.theta, rider_torque_nm=rider,
                            health=Health(cfg.health), detail="injected" if cfg.health else "")

    def write(self, motor_torque_nm: float) -> None:
        self.torque_nm = motor_torque_nm
        self.writes.append(motor_torque_nm)
        del self.writes[:-1000]
        self._counters.frames_tx += 1

    def close(self) -> None:
        self.closed = True
        if self.report_path:
            with open(self.report_path, "w") as f:
                json.dump({"writes": self.writes[-200:], "closed": True}, f)


FAKE = "tests.server.fake_backends:FakeBike"
"""The backend name of FakeBike for the loop process."""


class NoKnobsBike(FakeBike):
    """Like a real bike (CanBike): real hardware, no roll, and no sim knobs (FakeBike's configure is
    never called: not declared), so the mass of an experiment is only a label."""

    name = "can"
    capabilities = BackendCapabilities(real_hardware=True)


NO_KNOBS = "tests.server.fake_backends:NoKnobsBike"


class HardwareBike(BikeIO):
    """A hardware backend as a plug-in would be written: FakeBike's physics behind the seam, and no
    `capabilities` declared, so it is real hardware with nothing optional (BikeIO's default): the
    server starts it latched, demands a token, runs every experiment on the live loop; the loop
    applies the tick-gap watchdog.

    Args:
        dt_s: step per read, s.
        report_path: as FakeBike's.
        stall_path: how a test stalls it (it has no sim knobs): when this file exists, the next
            read() removes it and hangs `stall_s` (a stuck adapter that recovers).
        stall_s: how long, s.
    """

    name = "fake-hardware"

    def __init__(self, dt_s: float = 1e-3, report_path: str | None = None, stall_path: str | None = None,
                 stall_s: float = 0.3) -> None:
        self._bike = FakeBike(dt_s, report_path=report_path)
        self.stall_path, self.stall_s = stall_path, stall_s

    @property
    def counters(self) -> BackendCounters:
        return self._bike.counters

    def read(self) -> SensorSample:
        if self.stall_path and os.path.exists(self.stall_path):
            os.remove(self.stall_path)
            time.sleep(self.stall_s)
        return self._bike.read()

    def write(self, motor_torque_nm: float) -> None:
        self._bike.write(motor_torque_nm)

    def close(self) -> None:
        self._bike.close()


HARDWARE = "tests.server.fake_backends:HardwareBike"
"""The backend name of HardwareBike, loaded by "module:Class"."""


class SlowSimBike(SimBike):
    """The real SimBike whose read() costs `read_cost_s` more (busy-waited): every tick overruns
    its period when that is above it, as on a machine too loaded for the loop. Same numbers."""

    def __init__(self, read_cost_s: float = 0.0, **knobs: Any) -> None:
        super().__init__(**knobs)
        self.read_cost_s = read_cost_s

    def read(self) -> SensorSample:
        until = time.perf_counter() + self.read_cost_s
        while time.perf_counter() < until:
            pass
        return super().read()


SLOW_SIM = "tests.server.fake_backends:SlowSimBike"
"""The backend name of SlowSimBike for the loop process."""
