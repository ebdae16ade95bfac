"""The loop process: the backend, the 1 kHz tick and nothing else.

`run(spec, conn)` is the process's whole life. `LoopClient` starts it as
`python -m server.loop --fd N` (server/loop/__main__.py) with one end of a socket pair as the command channel
(a `multiprocessing.connection.Connection`); the first message on it is the `LoopSpec`. So the
process inherits nothing from the server but that socket, and imports only what a tick needs.

    1. scheduling: CPU affinity, SCHED_FIFO, mlockall where permitted (what was refused is
       an event and shows in the status), the collector frozen (or off) after start-up
    2. attach the shared memory, open the backend, build the tick (`LoopEngine`), say `Ready`
    3. loop: wait for the tick (clock deadline, free-running, or the sensor frame) → take the
       waiting commands (at most a few per tick) → read → update → write → record the timing →
       republish the status if due. Paced by the clock, the wait itself applies commands as
       they arrive while `SLACK_BUDGET_S` of it is left, so a configuration change (≈ 0.35 ms
       to unpickle and retune) is mostly done in the slack, not in front of a tick. An e-stop
       (from the command channel or the e-stop port's wire, server/loop/estop_wire.py) taken in
       the wait writes 0 N·m to the drive at once; taken at a tick's start, that tick writes it;
       either way it is acknowledged after the next tick's write (its row, the first in the safe
       state, exists then), with the moment 0 N·m was written.
       A tick that overran its period: for real hardware the pacer skips the missed deadlines;
       for a simulated bike it catches up, the ticks it owes run back to back (at most
       `LoopEngine.catch_up_periods` behind), so the bike's time keeps the wall clock's and
       the controller still steps once per period of it (server/loop/pacing.py).
    4. supervision: while the server is silent longer than `SupervisionPolicy.ramp_s` the
       assist ramps to zero; beyond `latch_s` the safe state latches (cause "supervisor"; the
       loop stays, latched, for the server to recover);
       the pipe closed or the parent gone: the safe state, the torque ramped to zero, the
       backend closed, exit — the loop never steers without a supervisor, never lingers
    5. `Stop`: the same ramp to zero and exit (cause "shutdown")
"""

from __future__ import annotations

import gc
import math
import os
import select
import signal
import socket
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from controller.assist import PreparedConfig
from controller.limiter import LimiterConfig
from controller.loop import LoopCore, SafeCause, SensorGapPolicy, SupervisionPolicy
from hwio.registry import backend_class
from server.loop import estop_wire
from server.loop import messages as m
from server.loop import shm as shm_words
from server.loop.engine import LoopEngine
from server.loop.gcstats import GcPauses
from server.loop.pacing import ClockPacer, FramePacer, FreeRun
from server.loop.scheduling import configure_scheduling, set_realtime
from server.loop.shm import FRAME_ERROR, FRAME_EXTENDED, FRAME_TX, LoopShm, ShmLayout

MAX_COMMANDS_PER_TICK = 8
"""A flood of commands cannot starve the tick: the rest wait for the next boundary."""
SLACK_BUDGET_S = 0.0004
"""Commands arriving in the wait before a tick are applied at once while this much of the wait
is left (an accepted configuration: ≈ 0.14 ms to unpickle + ≈ 0.21 ms to retune on a quiet core);
later ones at the tick's start, before its read."""
ESTOP_PORT_ROUTE = "POST /api/estop (e-stop port)"
"""The route of an e-stop port's audit event (the REST app's write events name their route)."""
PARENT_CHECK_EVERY_TICKS = 100
"""How often the loop checks that its parent still lives (besides the pipe's end-of-file)."""
STOP_GRACE_S = 0.05
"""After the safe-state ramp time, the loop stops even if the torque has not reached zero, s."""


@dataclass(frozen=True)
class LoopOptions:
    """How to run the loop process: what the server's settings say of it (server/api/lifespan.py
    `loop_options` turns the one `Settings` into these; the loop process reads them in its spec).

    Attributes:
        backend: registry name or "module:Class"; backend_options: its constructor options.
        sample_hz: loop rate, Hz. free_run: start free-running (sim only).
        watchdog_s: tick-gap watchdog for real hardware, s (None = off).
        heartbeat_timeout_s: client heartbeat lapse, s (None = not required).
        supervision: the graded response to a silent server.
        gap_policy: graded response to sensor gaps.
        start_in_safe_state: start latched (the client names why in `LoopSpec.start_latched`).
        rt_priority: SCHED_FIFO priority 1…99, None = normal scheduling.
        cpu: the CPU to pin the loop to (None = any).
        lock_memory: mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT): every page the loop has
            touched stays resident, so no page is swapped out under it (configure_scheduling).
        gc_mode: "freeze" (collector kept for the young generations, the start-up heap frozen),
            "off" (disabled after start-up), "on" (Python's default).
        spin_s: busy-wait before each clock deadline, s.
        layout: the shared memory's layout (ring sizes).
    """

    backend: str
    backend_options: dict[str, Any]
    sample_hz: float = 1000.0
    free_run: bool = False
    watchdog_s: float | None = 0.1
    heartbeat_timeout_s: float | None = None
    supervision: SupervisionPolicy = SupervisionPolicy()
    gap_policy: SensorGapPolicy = SensorGapPolicy()
    start_in_safe_state: bool = False
    rt_priority: int | None = None
    cpu: int | None = None
    lock_memory: bool = True
    gc_mode: str = "freeze"
    spin_s: float = 200e-6
    layout: ShmLayout = ShmLayout()


@dataclass(frozen=True)
class LoopSpec:
    """Everything one loop process needs (picklable): the options, and what this start adds.

    Attributes:
        options: how to run it (the server's settings).
        config: the initial configuration, discretised by the server; limits: the limiter's.
        shm_name: the shared memory to attach (laid out as `options.layout`).
        parent_pid: the server's pid.
        instance: 1 for the first loop process of a server, +1 per restart.
        start_latched: start in the safe state with cause "startup" and this detail (None = don't).
        estop_fd: the loop's end of the e-stop wire (server/loop/estop_wire.py), inherited at
            this descriptor number; None = no e-stop port.
    """

    options: LoopOptions
    config: PreparedConfig
    limits: LimiterConfig
    shm_name: str
    parent_pid: int
    instance: int = 1
    start_latched: str | None = None
    estop_fd: int | None = None


def frame_tap(shm: LoopShm) -> Any:
    """A frame tap (BackendCapabilities.frame_tap) that copies each frame into the shared frame ring."""
    frames = shm.frames

    def tap(msg: Any, is_tx: bool) -> None:
        flags = (FRAME_TX if is_tx else 0) | (FRAME_EXTENDED if msg.is_extended_id else 0) | (FRAME_ERROR if msg.is_error_frame else 0)
        frames.append(msg.timestamp or time.time(), msg.arbitration_id, bytes(msg.data), flags)

    return tap


def run(spec: LoopSpec, conn: Connection) -> None:
    """The process body (see the module docstring)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C in the terminal is the server's to handle
    signal.signal(signal.SIGTERM, lambda *_: _stop_requested.append("SIGTERM"))
    o = spec.options
    scheduling = configure_scheduling(o.rt_priority, o.cpu, o.lock_memory)
    shm = LoopShm.attach(spec.shm_name, o.layout, 1.0 / o.sample_hz)
    options = dict(o.backend_options)
    try:
        cls = backend_class(o.backend)
        if cls.capabilities.frame_tap:
            options["frame_tap"] = frame_tap(shm)
        backend = cls(**options)
    except Exception as exc:  # noqa: BLE001 - reported to the server, which refuses to start
        conn.send(m.Failed(f"{type(exc).__name__}: {exc}"))
        shm.close()
        return
    gc_pauses = GcPauses().install()
    core = LoopCore(
        spec.config, spec.limits,
        # sim time does not run while the loop stalls, so the tick-gap watchdog guards real hardware only
        watchdog_s=o.watchdog_s if backend.capabilities.real_hardware else None,
        heartbeat_timeout_s=o.heartbeat_timeout_s,
        supervision=o.supervision,
        gap_policy=o.gap_policy,
        on_event=shm.events.append,
    )
    if spec.start_latched is not None:
        core.enter_safe_state(SafeCause.STARTUP, spec.start_latched, time.time(), None)
    engine = LoopEngine(backend, core, shm, o.sample_hz, free_run=o.free_run, scheduling=scheduling, gc_pauses=gc_pauses)
    shm.live[shm_words.W_INSTANCE] = spec.instance
    for refusal in scheduling["refused"]:
        engine.record("scheduling_refused", "os", refusal)
    if o.gc_mode in ("freeze", "off"):
        gc_pauses.freeze(collect_first=True)  # the start-up heap leaves the collector's generations
        if o.gc_mode == "off":
            gc.disable()
    conn.send(m.Ready(pid=os.getpid(), instance=spec.instance, sim_config=engine.sim_config(), scheduling=scheduling))
    orphaned = False
    try:
        orphaned = _tick_loop(spec, conn, engine)
    finally:
        engine.close()
        shm.live[shm_words.W_STOPPING] = 2.0  # stopped
        engine.publish_status()
        gc_pauses.uninstall()
        if orphaned:
            shm.unlink()  # the server cannot any more
        shm.close()
        conn.close()


_stop_requested: list[str] = []


class _Supervision:
    """The server's side of the loop, as the loop sees it: messages, their age, the parent."""

    def __init__(self, spec: LoopSpec, conn: Connection, engine: LoopEngine) -> None:
        self.conn, self.engine, self.spec = conn, engine, spec
        self.last_message = time.monotonic()
        self.client_heartbeat_age_s: float | None = None
        self.client_heartbeat_at = self.last_message
        self.gone: str | None = None
        self.stop: str | None = None
        self.unwritten: list[tuple[int, Any]] = []
        """E-stops applied, acknowledged once a tick has written their 0 N·m: (seq, result)."""
        self.wire = estop_wire.LoopEnd(socket.socket(fileno=spec.estop_fd)) if spec.estop_fd is not None else None
        """The e-stop port's wire (None without one)."""
        self.zero_written_mono_s: float | None = None
        """When an e-stop taken in the wait wrote 0 N·m to the drive (until the next tick answers it)."""

    def idle(self, timeout_s: float) -> None:
        """The clock pacer's wait: commands and e-stops applied as they arrive while more than
        SLACK_BUDGET_S of it is left; returns early after applying some."""
        if self.gone is None and timeout_s > SLACK_BUDGET_S:
            waits: list[Any] = [self.conn]
            if self.wire is not None and self.wire.open:
                waits.append(self.wire)
            # select, not Connection.poll: poll's timeout is rounded up to whole milliseconds
            ready, _, _ = select.select(waits, [], [], timeout_s - SLACK_BUDGET_S)
            if ready:
                self.take_commands()
                if self._estops_unanswered() and self.zero_written_mono_s is None:
                    # an e-stop between ticks: 0 N·m to the drive now, not at the next tick (up
                    # to a period later)
                    self.engine.write_zero()
                    self.zero_written_mono_s = time.monotonic()
        else:
            time.sleep(timeout_s)

    def acknowledge_written(self) -> None:
        """After a tick's write: acknowledge the e-stops it applied — the first tick in the safe
        state, its row written — with the moment 0 N·m went to the drive (in the wait before the
        tick, or this tick's write: now)."""
        if self._estops_unanswered():
            tick, written = self.engine.ticks - 1, self.zero_written_mono_s or time.monotonic()
            for seq, result in self.unwritten:
                self._send_ack(m.Ack(seq, tick, written, result=result))
            self.unwritten.clear()
            if self.wire is not None:
                self.wire.answer(tick, written)
        self.zero_written_mono_s = None

    def _estops_unanswered(self) -> bool:
        return bool(self.unwritten) or (self.wire is not None and self.wire.pending)

    def take_commands(self) -> None:
        """The e-stop port's e-stops (each with its audit event: who sent it), then up to
        MAX_COMMANDS_PER_TICK waiting messages; note EOF (the server is gone)."""
        conn, engine, wire = self.conn, self.engine, self.wire
        if wire is not None and wire.open:
            # one select for both channels: a receive on an empty wire costs an exception per tick
            channels: list[Connection | estop_wire.LoopEnd] = [conn, wire]
            ready, _, _ = select.select(channels, [], [], 0)
            if wire in ready:
                for cause, audit in wire.take():
                    engine.apply(m.Estop(cause))
                    engine.record("write", ESTOP_PORT_ROUTE, audit)
            if conn not in ready:
                return
        for _ in range(MAX_COMMANDS_PER_TICK):
            try:
                if not conn.poll(0):
                    return
                msg = conn.recv()
            except (EOFError, OSError):
                self.gone = "the server closed the command channel (it exited or was killed)"
                return
            now = time.monotonic()
            self.last_message = now
            engine.shm.live[shm_words.W_HEARTBEAT_MONO] = now
            if isinstance(msg, m.Heartbeat):
                self.client_heartbeat_age_s, self.client_heartbeat_at = msg.client_heartbeat_age_s, now
                continue
            if isinstance(msg, m.Stop):
                self.stop = msg.reason
                continue
            self._apply(msg, now)

    def _apply(self, cmd: m.Command, now: float) -> None:
        engine = self.engine
        if cmd.deadline_mono_s is not None and now > cmd.deadline_mono_s:
            ack = m.Ack(cmd.seq, engine.ticks, now, error=("expired", "arrived after its deadline; not applied"))
        else:
            try:
                result = engine.apply(cmd.body)
                if isinstance(cmd.body, m.Estop):
                    self.unwritten.append((cmd.seq, result))
                    return
                ack = m.Ack(cmd.seq, engine.ticks, now, result=result)
            except (ValueError, TypeError) as exc:
                ack = m.Ack(cmd.seq, engine.ticks, now, error=("invalid", str(exc)))
            except Exception as exc:  # noqa: BLE001 - reported, the loop goes on
                engine.record("command_failed", type(cmd.body).__name__, repr(exc))
                ack = m.Ack(cmd.seq, engine.ticks, now, error=("failed", repr(exc)))
        self._send_ack(ack)

    def _send_ack(self, ack: m.Ack) -> None:
        try:
            self.conn.send(ack)
        except (OSError, ValueError):
            self.gone = "the server closed the command channel"

    def heartbeat_age_s(self, now: float) -> float | None:
        if self.client_heartbeat_age_s is None:
            return None
        return self.client_heartbeat_age_s + (now - self.client_heartbeat_at)

    def parent_alive(self) -> bool:
        return os.getppid() == self.spec.parent_pid


def _tick_loop(spec: LoopSpec, conn: Connection, engine: LoopEngine) -> bool:
    """The ticks until stopped; True when the loop stopped because the server is gone."""
    core, backend, timing = engine.core, engine.backend, engine.shm.timing
    period = 1.0 / spec.options.sample_hz
    perf = time.perf_counter
    frames = backend.capabilities.paced_by_sensor_cycle
    sup = _Supervision(spec, conn, engine)

    def make_pacer() -> Any:
        if frames:
            return FramePacer()
        return FreeRun() if engine.free_run else ClockPacer(period, spec.options.spin_s, engine.catch_up_periods)

    pacer = make_pacer()
    free = engine.free_run
    if free:
        set_realtime(None)  # started free-running: never spin a core at RT priority
    prev_start: float | None = None
    skipped = 0
    stopping_since: float | None = None
    while True:
        if engine.free_run != free:  # switched by a command or by the free-run window's end
            free = engine.free_run
            set_realtime(None if free else engine.scheduling.get("rt_priority"))  # never spin a core at RT priority
            pacer, prev_start = make_pacer(), None  # paced again: a fresh deadline grid, no catch-up burst
        pacer.wait(sup.idle)
        start = perf()
        now = time.monotonic()
        sup.take_commands()
        if engine.ticks % PARENT_CHECK_EVERY_TICKS == 0 and sup.gone is None and not sup.parent_alive():
            sup.gone = "the server process is gone (the loop was re-parented)"
        if _stop_requested and sup.stop is None:
            sup.stop = f"{_stop_requested[0]} received"
        if sup.gone is not None or sup.stop is not None:
            cause = SafeCause.SUPERVISOR if sup.gone is not None else SafeCause.SHUTDOWN
            # every tick: a reset arriving meanwhile cannot undo it
            core.enter_safe_state(cause, sup.gone or sup.stop or "", time.time(), None)
            engine.shm.live[shm_words.W_STOPPING] = 1.0
            if stopping_since is None:
                stopping_since = start
            elif core.limiter.last_applied_nm == 0.0 or start - stopping_since > core.limits.safe_ramp_s + STOP_GRACE_S:
                return sup.gone is not None
        sample, error = engine.read()
        woken = perf() if frames else start
        gap = (woken - prev_start) if (prev_start is not None and not free) else None
        cycles = backend.cycles_last_read if frames else 1
        # the time the previous command was held: a frame-paced bike says how many cycles; clock-paced
        # real hardware held it over the skipped cycles too; a simulated bike advanced one period
        dt = period * (max(cycles, 1) if frames else 1 + (0 if engine.paced_by_simulation else skipped))
        engine.update_and_write(sample, error, dt_s=dt, gap_s=gap, supervisor_age_s=now - sup.last_message,
                                heartbeat_age_s=sup.heartbeat_age_s(now))
        end = perf()
        sup.acknowledge_written()
        age = sample.age_s if sample is not None and math.isfinite(sample.age_s) else 0.0
        lateness, missed, skipped = pacer.account(woken, end, age, cycles)
        timing.record(woken, (woken - prev_start) if prev_start is not None else None, lateness, end - woken, missed,
                      latency_s=age + (end - woken))
        engine.count_late_periods(missed, skipped)
        prev_start = woken
        engine.publish_status_if_due()

