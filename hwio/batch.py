"""The batch engine: a simulated run as a pure function of its spec, in one compiled loop.

    run(RunSpec(sim=SimConfig(...), config=AssistConfig(...), limits=LimiterConfig(...),
                segments=(Segment(2000), Segment(48000, config=..., sim={...}))))  → BatchRun

A run gets a fresh `SimBike` of `spec.sim` placed in `spec.initial` (at rest), a fresh
`LoopCore` (its filters settle on the first sample, as in the live loop), and the noise of
`spec.sim.sensors.seed` (counter-based: the noise of tick k depends only on the seed and k). It then
runs the segments one after the other: at a segment's first tick boundary its changes are applied
as the loop process applies commands between ticks — the controller configuration and limits
(`LoopCore.apply`), the simulation knobs (`SimBike.configure`), the assist-path excitation (a torque
chirp added to the law's command, as `server.loop.engine` does), a reset request — and then
`ticks` periods run: read → `LoopCore.tick` → write, the tick inputs those of a free-running loop
on a simulated bike (one period held, no wall-clock checks: no watchdog, heartbeat or supervisor),
the events stamped with simulated time. The same spec gives the same rows, bit for bit.

**One tick implementation.** The compiled loop (`fast_ticks`) calls the very kernels the Python
classes call per tick (`hwio.kernels.sim_read`/`sim_write`, `controller.assist.controller_compute`/
`controller_commit`, `controller.limiter.limiter_step`, `controller.oscillation.oscillation_update`)
on the same objects' arrays, and runs only ticks on which nothing happens that needs `LoopCore`'s
Python — a healthy sample, a finite law, no trip: the normal state and the latched safe state
alike. Before each tick it copies the controller's, limiter's and monitor's state; when the tick
turns out abnormal (an unusable sample, a non-finite command or state, an oscillation trip) it puts
them back and returns, the sample read, and that tick runs through `LoopCore.tick` in Python —
events, safe-state entry, controller reset — before the compiled loop takes over again. So the
rows are those of the live loop's code for the same inputs (tested against `run(spec,
compiled=False)`, the plain tick-by-tick loop, including NaN positions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal
from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from controller.assist import AssistConfig, BicycleArrays, PreparedConfig, controller_commit, controller_compute
from controller.bicycle_assist import bicycle_commit, blend_bicycle
from controller.conditions import ChirpExcitation, torque_chirp
from controller.kernels import kernel, torque_chirp_kernel
from controller.limiter import LimiterConfig, limiter_step
from controller.identification_protocols import Limits
from controller.injection import Injection, TorqueSource
from controller.loop import Event, LoopCore, SafeCause, TickInputs
from controller.oscillation import OscillationConfig, oscillation_update
from controller.sections import states_finite
from controller.telemetry import COLUMN, N_FIELDS
from hwio import kernels as kn
from hwio.sim import SimBike, SimConfig

KEEP: Literal["keep"] = "keep"
"""A segment's `excitation` that leaves the running one as it is."""


@dataclass(frozen=True)
class Excitation:
    """The assist-path torque chirp (`controller.conditions.torque_chirp`) and its start.

    Attributes:
        chirp: the chirp's parameters.
        t0_s: simulated time at which the chirp's t = 0, s.
    """

    chirp: ChirpExcitation
    t0_s: float = 0.0


@dataclass(frozen=True)
class InjectedTorque:
    """A known torque of any shape on the assist path (an identification protocol), with its limits.

    Runs in Python tick by tick (the compiled loop knows only the chirp), as the live loop runs it:
    `controller.injection.Injection`, fresh for each run, ending in the safe state (cause
    injection_limit) past `limits`.

    Attributes:
        source: `torque(t_s)` (s since t0_s, N·m), picklable.
        t0_s: simulated time of the source's t = 0, s.
        limits: twist and travel limits, or None.
    """

    source: TorqueSource
    t0_s: float = 0.0
    limits: Limits | None = None


@dataclass(frozen=True)
class Segment:
    """`ticks` periods with the changes applied at their first tick boundary.

    Attributes:
        ticks: periods to run (≥ 0).
        config: a new controller configuration (bumpless, as `LoopCore.apply`), or None.
        limits: new torque limits, or None.
        sim: simulation knobs (`SimBike.configure`), empty for none.
        excitation: an assist-path chirp or another injected torque from here on, None to stop it,
            KEEP to leave it.
        reset: request a reset of the safe state (as POST /api/reset).
    """

    ticks: int
    config: AssistConfig | PreparedConfig | None = None
    limits: LimiterConfig | None = None
    sim: Mapping[str, Any] = field(default_factory=dict)
    excitation: Excitation | InjectedTorque | None | Literal["keep"] = KEEP
    reset: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.ticks, int) and self.ticks >= 0):
            raise ValueError(f"ticks must be a non-negative integer, got {self.ticks!r}")


@dataclass(frozen=True)
class InitialState:
    """Where the bike starts, at rest (rad); θ_M None = θ_H, the spring relaxed."""

    theta_h_rad: float = 0.0
    theta_m_rad: float | None = None


@dataclass(frozen=True)
class RunSpec:
    """Everything a simulated run depends on (the noise seed is `sim.sensors.seed`).

    Attributes:
        sim: the simulated bike.
        config: the controller at the start.
        limits: the torque limiter at the start.
        segments: what happens, in order.
        initial: the bike's initial state.
        oscillation: the run-time oscillation monitor (None: none, as `LoopCore`).
    """

    sim: SimConfig = field(default_factory=SimConfig)
    config: AssistConfig | PreparedConfig = field(default_factory=AssistConfig)
    limits: LimiterConfig = field(default_factory=LimiterConfig)
    segments: tuple[Segment, ...] = ()
    initial: InitialState = field(default_factory=InitialState)
    oscillation: OscillationConfig | None = field(default_factory=OscillationConfig)

    @property
    def ticks(self) -> int:
        return sum(segment.ticks for segment in self.segments)


@dataclass(frozen=True)
class BatchRun:
    """A run's outcome.

    Attributes:
        rows: one telemetry row per tick (`controller.telemetry.FIELDS` columns), shape (ticks, N_FIELDS).
        rider_torque_true_nm: the simulation's true rider torque T_H at each row's t_k, N·m, shape
            (ticks,) — not a telemetry column (no real bike has it): for the analysis of a bike
            without a torque sensor, whose rider_torque_nm column is NaN.
        events: LoopCore's events, in order (t = simulated time, s).
        safety: the safe-state machine at the end (`SafetyState.as_dict`).
        saturated_ticks: ticks on which the limiter changed the command.
        compiled_ticks: how many of the ticks the compiled loop ran (the rest ran through LoopCore.tick).
    """

    rows: NDArray[np.float64]
    events: list[Event]
    safety: dict[str, object]
    saturated_ticks: int
    compiled_ticks: int
    rider_torque_true_nm: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))


# the telemetry columns fast_ticks writes, by name (module constants: numba compiles them in)
_T_S, _THETA_H, _THETA_M, _RIDER_TORQUE = COLUMN["t_s"], COLUMN["theta_h_rad"], COLUMN["theta_m_rad"], COLUMN["rider_torque_nm"]
_ESTIMATE, _COMMAND, _APPLIED = COLUMN["rider_torque_est_nm"], COLUMN["assist_cmd_nm"], COLUMN["assist_torque_nm"]
_ROLL, _ROLL_RATE, _SPEED, _SAFE = COLUMN["roll_rad"], COLUMN["roll_rate_rad_s"], COLUMN["speed_m_s"], COLUMN["safe_state"]

EXCITATION_SIZE = 8
"""[on, t0_s, then torque_chirp's six parameters in its order] (the kernel's excitation array)."""


def _excitation_array(excitation: Excitation | None) -> NDArray[np.float64]:
    if excitation is None:
        return np.zeros(EXCITATION_SIZE)
    c = excitation.chirp
    return np.array([1.0, excitation.t0_s, c.amplitude_nm, c.f0_hz, c.f1_hz, c.period_s, c.ramp_s, c.amplitude_exponent])


@kernel("UniTuple(int64, 3)(int64, float64[:, ::1], int64,"
        " float64[::1], float64[::1], float64[::1], float64[::1],"
        " float64[:, ::1], float64[:, ::1], int64[:, ::1], int64, float64[::1], float64[::1],"
        " float64[::1], float64[::1], float64[::1], float64[::1], boolean,"
        " boolean, boolean, float64, float64[::1],"
        " float64[:, ::1], float64[::1], float64[::1], float64[::1],"
        " boolean, float64[::1], float64[::1], float64[::1], float64[::1])")
def fast_ticks(n, rows, row0, st, p, rp, table, coef, cstate, bounds, n_theta, plan, outputs,
               lim_cfg, lim_st, osc_cfg, osc_st, monitor, safe, cut, dt_s, excitation,
               cstate_saved, lim_saved, osc_saved, true_torque, bicycle, btable, bparams, bstate, bstate_saved):
    """Up to `n` ticks of read → LoopCore.tick's steady path → write, rows from `row0` on (see the
    module docstring); `safe`/`cut`: the latched safe state and an e-stop's cut, as LoopCore has them;
    `true_torque[r]`: the simulation's true rider torque of row r (N·m, beside the rows); `bicycle`:
    the bicycle law runs (`AssistController.bicycle_arrays`: btable, bparams, bstate), as compute/commit run it.

    A bike without a torque sensor measures NaN with a healthy state: a normal tick here (the law
    gets 0 N·m for it, as LoopCore gives it for None), so it does not fall back to Python.

    Returns (ticks done, of them saturated, 1 if it stopped at an abnormal tick whose sample is read
    and waits for LoopCore.tick, else 0).
    """
    saturated_ticks = 0
    for i in range(n):
        t_s, theta, theta_m, tau, roll, roll_rate, speed, _, health = kn.sim_read(st, p, rp, table)
        if health != kn.HEALTH_OK or not math.isfinite(theta):
            return i, saturated_ticks, 1
        cstate_saved[:, :] = cstate
        lim_saved[:] = lim_st
        osc_saved[:] = osc_st
        command, estimate = controller_compute(coef, cstate, bounds, n_theta, plan, outputs, theta,
                                               tau if math.isfinite(tau) else 0.0)
        if bicycle:
            bstate_saved[:] = bstate
            command, estimate = blend_bicycle(btable, bparams, bstate, command, estimate, theta, theta_m, roll,
                                              roll_rate, speed)
        extra = 0.0
        if excitation[0] != 0.0 and not safe:
            extra = torque_chirp_kernel(t_s - excitation[1], excitation[2], excitation[3], excitation[4],
                                        excitation[5], excitation[6], excitation[7])
        total = command + extra
        normal = math.isfinite(command) and math.isfinite(estimate) and math.isfinite(total)
        applied = 0.0
        saturated = False
        if normal:
            applied, saturated, _ = limiter_step(lim_cfg, lim_st, total, dt_s, safe, safe and cut)
            committed = applied - extra
            controller_commit(coef, cstate, bounds, n_theta, committed if math.isfinite(committed) else applied)
            if bicycle:
                bicycle_commit(btable, bparams, bstate, committed if math.isfinite(committed) else applied)
            normal = states_finite(cstate)
            if normal and monitor and not safe:
                normal = oscillation_update(osc_cfg, osc_st, theta, applied, saturated) == 0
        if not normal:  # LoopCore.tick takes this tick: as if the compiled loop had never started it
            cstate[:, :] = cstate_saved
            lim_st[:] = lim_saved
            osc_st[:] = osc_saved
            if bicycle:
                bstate[:] = bstate_saved
            return i, saturated_ticks, 1
        if saturated:
            saturated_ticks += 1
        kn.sim_write(st, p, applied)
        r = row0 + i
        rows[r, _T_S] = t_s
        rows[r, _THETA_H] = theta
        rows[r, _THETA_M] = theta_m
        rows[r, _RIDER_TORQUE] = tau  # NaN without a torque sensor, as telemetry_row's None is stored
        rows[r, _ESTIMATE] = estimate
        rows[r, _COMMAND] = command
        rows[r, _APPLIED] = applied
        rows[r, _ROLL] = roll
        rows[r, _ROLL_RATE] = roll_rate
        rows[r, _SPEED] = speed
        rows[r, _SAFE] = 1.0 if safe else 0.0
        true_torque[r] = st[kn.S_RIDER_TRUE]
    return n, saturated_ticks, 0


_NO_BICYCLE = np.zeros(1)


def _bicycle_arguments(arrays: BicycleArrays | None) -> tuple[Any, ...]:
    """fast_ticks's bicycle-law arguments: (runs?, table, parameters, state, a buffer to save the state in)."""
    if arrays is None:
        return False, _NO_BICYCLE, _NO_BICYCLE, _NO_BICYCLE, np.zeros(1)
    return True, arrays.table, arrays.parameters, arrays.state, np.empty_like(arrays.state)


class _Run:
    """One run in progress: the bike, the loop core and the excitation."""

    def __init__(self, spec: RunSpec) -> None:
        self.bike = SimBike(spec.sim)
        init = spec.initial
        self.bike.set_state(theta_h_rad=init.theta_h_rad,
                            theta_m_rad=init.theta_h_rad if init.theta_m_rad is None else init.theta_m_rad)
        self.events: list[Event] = []
        self.core = LoopCore(spec.config, spec.limits, oscillation=spec.oscillation, on_event=self.events.append)
        self.dt_s = spec.sim.dt_s
        self.excitation: Excitation | None = None
        self._chirp_params: dict[str, float] = {}
        self.injection: Injection | None = None

    def apply(self, segment: Segment) -> None:
        """The segment's changes, at a tick boundary (as the loop process applies commands)."""
        if segment.config is not None or segment.limits is not None:
            self.core.apply(segment.config, segment.limits)
        if segment.sim:
            self.bike.configure(**dict(segment.sim))
        if segment.excitation != KEEP:
            exc = segment.excitation
            self.excitation = exc if isinstance(exc, Excitation) else None
            self._chirp_params = exc.chirp.params() if isinstance(exc, Excitation) else {}
            self.injection = Injection(exc.source, exc.t0_s, exc.limits) if isinstance(exc, InjectedTorque) else None
        if segment.reset:
            self.core.request_reset("batch")

    def python_tick(self, fresh: bool) -> tuple[float | None, ...]:
        """One tick as the loop process runs it (read unless the sample is already read, LoopCore.tick, write)."""
        sample = self.bike.read() if fresh else self.bike.last_sample()
        extra = 0.0
        if self.excitation is not None:
            extra = torque_chirp(sample.t_s - self.excitation.t0_s, **self._chirp_params)
        elif self.injection is not None:
            extra = self.injection.torque_nm(sample)
            if self.injection.violation is not None:
                self.core.enter_safe_state(SafeCause.INJECTION_LIMIT, self.injection.violation, sample.t_s, sample.t_s)
                self.injection = None
        result = self.core.tick(sample, TickInputs(wall_t=sample.t_s, dt_s=self.dt_s, extra_torque_nm=extra))
        self.bike.write(result.applied_nm)
        return result.row


def run(spec: RunSpec, compiled: bool = True) -> BatchRun:
    """Run `spec` (see the module docstring); `compiled` False runs every tick through LoopCore.tick
    in Python (the live loop's path, the reference the compiled one is tested against)."""
    r = _Run(spec)
    core, bike = r.core, r.bike
    rows = np.full((spec.ticks, N_FIELDS), np.nan)
    true_torque = np.full(spec.ticks, np.nan)
    state = bike.arrays[0]  # the bike's state array for its life (configure replaces only the rider's arrays)
    controller, limiter = core.controller.arrays, core.limiter.arrays
    monitor = core.monitor.arrays if core.monitor is not None else (np.zeros(1), np.zeros(1))
    saved = (np.empty_like(controller.state), np.empty_like(limiter[1]), np.empty_like(monitor[1]))
    row = compiled_ticks = 0
    for segment in spec.segments:
        r.apply(segment)
        excitation = _excitation_array(r.excitation)
        end = row + segment.ticks
        while row < end:
            steady, cut = core.steady()
            if compiled and steady and r.injection is None:  # an injected torque of any shape: Python
                st, p, rp, table = bike.arrays
                done, saturated, stopped = fast_ticks(
                    end - row, rows, row, st, p, rp, table, controller.coef, controller.state, controller.bounds,
                    controller.n_theta, controller.plan, controller.outputs, limiter[0], limiter[1], monitor[0],
                    monitor[1], core.monitor is not None, core.safety.latched, cut, r.dt_s, excitation, *saved,
                    true_torque, *_bicycle_arguments(core.controller.bicycle_arrays))
                core.ticks += done
                core.saturated_ticks += saturated
                compiled_ticks += done
                row += done
                if stopped:
                    rows[row] = r.python_tick(fresh=False)
                    true_torque[row] = state[kn.S_RIDER_TRUE]
                    row += 1
            else:
                rows[row] = r.python_tick(fresh=True)
                true_torque[row] = state[kn.S_RIDER_TRUE]
                row += 1
    return BatchRun(rows, r.events, core.safety.as_dict(), core.saturated_ticks, compiled_ticks, true_torque)
