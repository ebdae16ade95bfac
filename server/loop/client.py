"""The server's handle on the loop process: start and supervise it, send it commands, read its rings.

`LoopClient` is what the API, the live view and the experiment engine use. Everything it
answers is read without waiting on the loop: the telemetry and timing from shared memory,
the configuration and sim knobs from what the loop last acknowledged, events from the event
ring (pumped into `EventLog`). A change is validated and guard-checked here, discretised
here (`AssistController.prepare`), and sent as a command with a deadline; the loop applies it
at a tick boundary and acknowledges the tick (server/loop/messages.py).

Threads of the client (none of them in the loop process):

    loop-acks         reads acknowledgements; end-of-file = the loop process died
    loop-supervisor   every 10 ms: a heartbeat to the loop, new loop events into the log
    loop-notify       delivers notifications to subscribers (config, sim, event)

    loop-estop-late   writes the e-stops that found the command channel full (below)
    estop-port-watch  one per e-stop port process: waits for its end, replaces it if the loop lives

Failure semantics: the loop process dies → within one read of the pipe (and at the latest
the supervisor's next poll) `alive` turns False, an event "loop_died" records how, /healthz
turns 503, and requests are refused (`LoopUnavailable`). Only `reset()` starts a new loop
process, latched in the safe state (cause "startup"); a second reset leaves it. The e-stop port
process dies while its loop lives → an event "estop_port_died" records how, and a new one is
started at once on the same listening socket and wire (server/api/estop_port.py).

No sender ever blocks on a loop that does not read its commands (stalled, stopped): a message
is written only while the channel has room (`_write`; pickled before the lock, so the lock is
held for the write alone). A heartbeat is then skipped, a change refused (`LoopUnavailable`,
nothing changed), and an e-stop queued for `loop-estop-late`, which writes it as soon as the
loop reads again; nothing overtakes it meanwhile. So an e-stop on the event loop
(`estop_async`) never waits for a full channel, nor more than ESTOP_LOCK_WAIT_S for the lock:
before, the heartbeat thread blocked in a write to a loop stalled for ≈ 3 s (the channel
full) holding the lock, and an e-stop then blocked the server's event loop, /healthz included.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import os
import queue
import select
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from concurrent.futures import Future
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler
from typing import Any, Protocol, cast
from collections.abc import Callable

from controller.assist import AssistConfig, AssistController
from controller.identification_protocols import Limits
from controller.injection import TorqueSource
from controller.limiter import LimiterConfig
from controller.telemetry import TelemetryRing, state_body
from server.errors import Busy, Invalid, LoopUnavailable, NotAvailable
from server.loop import estop_wire
from server.loop import messages as m
from server.loop import shm as shm_words
from server.loop.changes import build_config, config_dict
from server.loop.stability_guard import StabilityGuard
from server.loop.status import LoopStatus
from server.loop.process import LoopOptions, LoopSpec
from server.loop.scheduling import set_realtime
from server.loop.shm import LoopShm
from server.plain import plain
from server.worker_exit import exit_how

log = logging.getLogger("powersteer.loop")

CHANGE_TIMEOUT_S = 2.0
"""How long a change may wait for the loop (its deadline), s."""
CHANGE_QUEUE_S = 2.0
"""How long a change may wait for the one before it (judged and applied one at a time), s; then
Busy (503, retry): concurrent writers queue here in the server's request threads, and an
unbounded queue would starve every other request (an e-stop's, a reset's) of those threads."""
ACK_GRACE_S = 1.0
"""How much longer than the deadline the client waits for the acknowledgement, s: the loop
acknowledges at once, so only a server that cannot run its ack reader for this long could
miss an acknowledgement of a change that was applied (it is then still taken in, late, and
recorded as the event "change_applied_late")."""
START_TIMEOUT_S = 60.0
"""How long the loop process may take to start (imports, backend), s."""
SUPERVISE_PERIOD_S = 0.01
"""Heartbeat and event-pump period, s (the loop ramps its assist down after 10× this of silence)."""
SUPERVISOR_RT_BELOW_LOOP = 10
"""The heartbeat thread's SCHED_FIFO priority is the loop's minus this (the loop always wins)."""
STALL_S = 0.25
"""The loop counts as stalled when no tick finished for this long, s (GET /healthz). Well above
the machine's stalls of the whole process (≤ 70 ms seen), and short enough that a dead loop is
reported even before the kernel has torn its process down (that can take tens of ms)."""
ESTOP_LOCK_WAIT_S = 0.001
"""The longest an e-stop waits for the command channel's lock before loop-estop-late takes it, s
(others hold it for one write of a message that fits: microseconds)."""
ESTOP_PORT_QUICK_DEATH_S = 2.0
"""A port process that dies sooner than this after its start counts as a quick death."""
ESTOP_PORT_QUICK_DEATHS_FREE = 2
"""Quick deaths in a row replaced at once; each further one after a back-off doubling from 0.25 s
(a crash at start-up must not become a loop of process starts)."""
ESTOP_PORT_MAX_BACKOFF_S = 5.0
"""The longest back-off before replacing a port process that keeps dying at start-up, s."""
PROJECT_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
"""The source tree the loop process imports from (the server's own)."""


def _child_env() -> dict[str, str]:
    """The environment of the client's children (loop and e-stop port processes), which start in
    PROJECT_ROOT: the server's, with the project first on PYTHONPATH."""
    extra = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": PROJECT_ROOT + (os.pathsep + extra if extra else "")}


class EstopPortCommands(Protocol):
    """What the client needs of the e-stop port (server/api/estop_port.py `EstopPort`, which
    the API layer binds): a pure command builder for its process; the client owns the children."""

    @property
    def url(self) -> str: ...

    @property
    def port(self) -> int: ...

    def command(self, wire_fd: int) -> tuple[list[str], list[int], bytes]:
        """(argv, descriptors to pass, standard input) of a port process on the wire end `wire_fd`."""
        ...

    def refuse_waiting(self) -> int:
        """Answer 503 to connections queued while no port process ran; how many."""
        ...

Callback = Callable[[str, dict[str, Any]], None]


def _wait_or_kill(process: subprocess.Popen[bytes], timeout_s: float) -> None:
    """Wait for a child that was told to end; SIGKILL it after `timeout_s`."""
    try:
        process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(2.0)


def _has_room(conn: Connection) -> bool:
    """The command channel takes a message now without blocking: writable (for a Unix socket, at
    most a quarter of its send buffer in use: room for any command, the largest being a few kB)."""
    return bool(select.select([], [conn.fileno()], [], 0)[1])


class EventLog:
    """The server's bounded log of events (the loop's and its own), as dicts; any thread."""

    def __init__(self, capacity: int = 512) -> None:
        self._events: deque[dict[str, Any]] = deque(maxlen=capacity)
        self._lock = threading.Lock()  # held only for the append itself
        self.total = 0
        self._listeners: list[Callable[[dict[str, Any]], None]] = []

    def add_listener(self, listener: Callable[[dict[str, Any]], None]) -> None:
        self._listeners.append(listener)

    def append(self, event: dict[str, Any]) -> None:
        with self._lock:
            self._events.append(event)
            self.total += 1
        for listener in self._listeners:
            listener(event)

    def add(self, kind: str, cause: str, detail: str, sample_t_s: float | None = None) -> None:
        self.append({"t": time.time(), "kind": kind, "cause": cause, "detail": detail, "sample_t_s": sample_t_s})

    def recent(self, n: int = 50) -> list[dict[str, Any]]:
        with self._lock:
            return list(self._events)[-n:]


class LoopClient:
    """The loop process and everything the server knows of it (see the module docstring).

    Args:
        options: how to run the process.
        config: the initial controller configuration.
        limits: the initial limiter configuration.
        backend_name: the name reported in the status (default options.backend).
        stability: the stability guard that judges every change (default: one computing in the
            calling thread, owned and closed by this client).
        estop_port: the e-stop port (server/api/estop_port.py `EstopPort`): beside each loop
            process, a port process on its own e-stop wire (None: e-stops through the server only).
    """

    def __init__(self, options: LoopOptions, config: AssistConfig, limits: LimiterConfig,
                 backend_name: str | None = None, stability: StabilityGuard | None = None,
                 estop_port: EstopPortCommands | None = None) -> None:
        self.options = options
        self.backend_name = backend_name or options.backend
        self.period_s = 1.0 / options.sample_hz
        self.events = EventLog()
        self._preparer = AssistController(config)  # discretises changes here, off the loop
        self._change_lock = threading.Lock()
        self._target_config, self._target_limits = config, limits
        self._owns_stability = stability is None
        self.stability = stability if stability is not None else StabilityGuard(workers=0)
        """The guard every configuration change goes through (also used by the experiments)."""
        initial = self.stability.verdict(config)
        self._config_snap = config_dict(config, limits, initial.stable, forced=not initial.stable)
        self._initial_unstable = not initial.stable
        self._sim_config: Any = None
        self._sim_snap: dict[str, Any] | None = None
        self._shm = LoopShm.create(options.layout, self.period_s)
        self.telemetry: TelemetryRing = self._shm.telemetry
        """The loop's telemetry ring (read by index; see controller.telemetry)."""
        self._process: subprocess.Popen[bytes] | None = None
        self._estop_port = estop_port
        self._estop_process: subprocess.Popen[bytes] | None = None
        self._estop_wire: socket.socket | None = None
        """The server's copy of the port's end of the current loop's e-stop wire: kept open, so a
        port process that dies can be replaced on the same wire (the loop keeps its end)."""
        self._estop_lock = threading.Lock()  # the port process and its wire: replaced vs reaped
        self.estop_port_restarts = 0
        self._estop_exit: dict[str, Any] | None = None
        self._estop_quick_deaths = 0
        self._estop_instance = 0
        """The loop process (its instance) the current port process and wire belong to."""
        self._late_estops: deque[Any] = deque()
        """Pickled e-stops that found the command channel full (written by loop-estop-late)."""
        self._late_wake = threading.Event()
        self._conn: Connection | None = None
        self._send_lock = threading.Lock()
        self._pending: dict[int, Future[m.Ack]] = {}
        self._seq = itertools.count(1)
        self._alive = False
        self._stopping = False
        self._restart_lock = threading.Lock()
        """Held while a reset replaces a dead loop process: two at once started two loop processes,
        two controllers writing one ring and commanding one drive (found by the fault campaign)."""
        self.restarts = 0
        self._instance = 0
        self._ready: m.Ready | None = None
        self._exit: dict[str, Any] | None = None
        self._event_index = self._shm.events.count
        self._pump_lock = threading.Lock()
        self._last_client_heartbeat = time.monotonic()
        self._subscribers: list[Callback] = []
        self._notify_q: queue.SimpleQueue[tuple[str, dict[str, Any]] | None] = queue.SimpleQueue()
        self.events.add_listener(lambda ev: self._notify_q.put(("event", ev)))
        self._threads: list[threading.Thread] = []
        self._stop_threads = threading.Event()
        self._started_mono: float | None = None
        self._closed = False
        self._supervisor_rt: int | None = None
        self._heartbeat_gap_max_s = 0.0

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Start the loop process (and the client's threads); raises RuntimeError if it cannot start."""
        self._stop_threads.clear()
        for name, target in (("loop-notify", self._notify_loop), ("loop-supervisor", self._supervise),
                             ("loop-estop-late", self._write_late_estops)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        detail = None
        if self.options.start_in_safe_state:
            detail = "started in the safe state (setting start_in_safe_state); reset to assist"
        elif self._initial_unstable:
            # never start assisting with a configuration the guard would refuse
            detail = "the initial configuration is unstable (stability guard); reset to run it"
        try:
            self._spawn(detail)
        except BaseException:
            self.stop()  # threads and shared memory: a failed start leaves nothing behind
            raise
        self._started_mono = time.monotonic()

    def _spawn(self, start_latched: str | None) -> None:
        self._instance += 1
        wire_loop, wire_port = estop_wire.pair() if self._estop_port is not None else (None, None)
        spec = LoopSpec(
            options=self.options, config=self._preparer.prepare(self._target_config), limits=self._target_limits,
            shm_name=self._shm.name, parent_pid=os.getpid(), instance=self._instance, start_latched=start_latched,
            estop_fd=wire_loop.fileno() if wire_loop is not None else None,
        )
        ours, theirs = socket.socketpair()
        try:
            process = subprocess.Popen(
                [sys.executable, "-m", "server.loop", "--fd", str(theirs.fileno())],
                pass_fds=[theirs.fileno()] + ([wire_loop.fileno()] if wire_loop is not None else []),
                cwd=PROJECT_ROOT, env=_child_env(),
            )
        finally:
            theirs.close()
            if wire_loop is not None:
                wire_loop.close()
        try:
            self._handshake(process, ours, spec)
        except BaseException:
            if wire_port is not None:
                wire_port.close()
            raise
        if wire_port is not None:
            with self._estop_lock:
                self._estop_wire, self._estop_instance = wire_port, self._instance
                self._start_estop_port(refuse_waiting=True)

    def _start_estop_port(self, refuse_waiting: bool, replacing: str = "") -> None:
        """A port process on the current wire (it ends with the loop's end of it), watched by a
        thread of its own. Called with `_estop_lock` held."""
        assert self._estop_port is not None and self._estop_wire is not None
        if refuse_waiting:  # a new loop process: what queued while none ran must not be applied now
            refused = self._estop_port.refuse_waiting()
            if refused:
                self.events.add("estop_port_refused", "process", f"{refused} e-stop request(s) made while no loop process ran "
                                "were answered 503 (not applied: they would come after what happened since)")
        argv, fds, stdin = self._estop_port.command(self._estop_wire.fileno())
        process = subprocess.Popen(argv, pass_fds=fds, stdin=subprocess.PIPE, cwd=PROJECT_ROOT, env=_child_env())
        assert process.stdin is not None
        process.stdin.write(stdin)
        process.stdin.close()
        self._estop_process = process
        watch = threading.Thread(target=self._watch_estop_port, args=(process, time.monotonic()),
                                 name="estop-port-watch", daemon=True)
        watch.start()
        self._threads = [t for t in self._threads if t.is_alive()] + [watch]
        self.events.add("estop_port_started", "process",
                        f"e-stop port process {process.pid} on {self._estop_port.url}{replacing}")

    def _watch_estop_port(self, process: subprocess.Popen[bytes], started_mono: float) -> None:
        """Wait for the port process's end; if its loop process still runs, record the death with
        its cause (the event log: the status, the dashboard, a run's recording) and replace it."""
        code = process.wait()
        lived_s = time.monotonic() - started_mono
        with self._estop_lock:
            if process is not self._estop_process or self._stopping or not self._loop_runs():
                return  # reaped with its loop (it ends with its wire), or the server stops
            self._estop_process = None
            how = exit_how(code)
            self._estop_exit = {"exit_code": code, "how": how, "pid": process.pid, "t": time.time()}
            self._estop_quick_deaths = self._estop_quick_deaths + 1 if lived_s < ESTOP_PORT_QUICK_DEATH_S else 0
            quick = self._estop_quick_deaths - ESTOP_PORT_QUICK_DEATHS_FREE
            backoff = min(ESTOP_PORT_MAX_BACKOFF_S, 0.25 * 2.0 ** (quick - 1)) if quick > 0 else 0.0
            self.events.add("estop_port_died", "estop_port_process",
                            f"e-stop port process {process.pid} ended ({how}) after {lived_s:.1f} s while loop process "
                            f"{self.pid} ran; a new one takes {self._estop_port.url if self._estop_port else '?'}"
                            + (f" in {backoff:g} s ({self._estop_quick_deaths} in a row died soon after their start)"
                               if backoff else ""))
        if backoff and self._stop_threads.wait(backoff):
            return
        with self._estop_lock:
            if self._estop_process is not None or self._estop_wire is None or self._stopping or not self._loop_runs():
                return
            self.estop_port_restarts += 1
            try:
                self._start_estop_port(refuse_waiting=False,
                                       replacing=f" (restart {self.estop_port_restarts}, replacing {process.pid})")
            except OSError as exc:  # cannot start a process now: said, and e-stops go through the REST route
                self.events.add("estop_port_failed", "estop_port_process", f"a new e-stop port process could not start: {exc}")

    def _loop_runs(self) -> bool:
        """The loop process runs and has not closed its end of the e-stop wire (it is not ending)."""
        process, wire = self._process, self._estop_wire
        if not self._alive or process is None or process.poll() is not None:
            return False
        if wire is None:
            return True
        try:  # end-of-file on the server's copy of the port's end: the loop's end is closed
            return wire.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) != b""
        except (BlockingIOError, InterruptedError):
            return True  # nothing waiting: the loop's end is open
        except OSError:
            return False

    def _reap_estop_port(self, timeout_s: float = 2.0, instance: int | None = None) -> None:
        """The port process ends with its wire; wait for it (kill it if it lingers), close the wire.
        With `instance`: only if they belong to that loop process (not to one started since)."""
        with self._estop_lock:
            if instance is not None and instance != self._estop_instance:
                return
            process, self._estop_process = self._estop_process, None
            wire, self._estop_wire = self._estop_wire, None
        if process is not None:
            _wait_or_kill(process, timeout_s)
        if wire is not None:
            wire.close()

    def _handshake(self, process: subprocess.Popen[bytes], ours: socket.socket, spec: LoopSpec) -> None:
        parent_conn = Connection(ours.detach())
        parent_conn.send(spec)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not parent_conn.poll(0.05):
            if process.poll() is not None:
                raise RuntimeError(f"the loop process exited during start-up (exit code {process.returncode})")
            if time.monotonic() > deadline:
                process.kill()
                process.wait(5.0)
                raise RuntimeError("the loop process did not start in time")
        first = parent_conn.recv()
        if isinstance(first, m.Failed):
            process.wait(5.0)
            raise RuntimeError(f"the loop process could not open the backend: {first.error}")
        assert isinstance(first, m.Ready)
        self._ready, self._exit = first, None
        with self._send_lock:
            self._late_estops.clear()  # e-stops meant for a loop process that ended (their futures failed then)
            self._process, self._conn = process, parent_conn
        self._sim_config = first.sim_config
        self._sim_snap = plain(first.sim_config) if first.sim_config is not None else None
        self._alive = True
        self._last_client_heartbeat = time.monotonic()
        acks = threading.Thread(target=self._read_acks, args=(parent_conn, process, spec.instance), name="loop-acks", daemon=True)
        acks.start()
        self._threads.append(acks)
        self.events.add("loop_started", "process", f"loop process {first.pid} (instance {first.instance}) on backend "
                        f"{self.backend_name}; scheduling {first.scheduling}")

    def stop(self, timeout_s: float = 3.0) -> None:
        """Ramp the torque to zero, stop the loop process, the threads, and free the shared memory (idempotent)."""
        if self._closed:
            return
        self._stopping = True
        process, conn = self._process, self._conn
        if process is not None and process.poll() is None:
            try:
                self._write(ForkingPickler.dumps(m.Stop()))  # not written (a loop not reading): killed after timeout_s
            except (OSError, ValueError):
                pass
            _wait_or_kill(process, timeout_s)
        self._reap_estop_port()
        self._alive = False
        self._stop_threads.set()
        self._notify_q.put(None)
        for thread in self._threads:
            thread.join(2.0)
        self._threads = []
        if conn is not None:
            conn.close()
        self._pump_events()  # the loop's last events (its shutdown) into the log
        self._shm.close()
        if self._owns_stability:
            self.stability.close()
        self._closed = True

    @property
    def alive(self) -> bool:
        """True while the loop process runs (in the safe state too)."""
        return self._alive

    @property
    def free_run(self) -> bool:
        """True while the simulated bike free-runs (faster than real time)."""
        return bool(self._shm.live[shm_words.W_FREE_RUN] == 1.0)

    @property
    def pid(self) -> int | None:
        return self._ready.pid if self._ready is not None else None

    def _read_acks(self, conn: Any, process: subprocess.Popen[bytes], instance: int) -> None:
        while True:
            try:
                ack = conn.recv()
            except (EOFError, OSError):
                break
            if isinstance(ack, m.Ack):
                fut = self._pending.pop(ack.seq, None)
                if fut is not None:
                    fut.set_result(ack)
        if process is self._process:
            self._on_death(process, instance)

    def _on_death(self, process: subprocess.Popen[bytes], instance: int) -> None:
        self._alive = False  # at once: the channel's end-of-file is the news (the exit code can wait)
        try:
            code: int | None = process.wait(1.0)
        except subprocess.TimeoutExpired:  # the channel broke but the process lingers: it cannot be supervised
            process.kill()
            code = process.wait(2.0)
        self._alive = False
        self._late_estops.clear()
        for seq in list(self._pending):
            fut = self._pending.pop(seq, None)
            if fut is not None and not fut.done():
                fut.set_exception(LoopUnavailable("the loop process ended before it applied the change"))
        how = exit_how(code)
        self._exit = {"exit_code": code, "how": how, "t": time.time()}
        if not self._stopping:
            self.events.add("loop_died", "loop_process", f"loop process {process.pid} ended ({how}); the drive's "
                            "command timeout zeroes the motor; POST /api/reset starts a new loop, latched")
        # it ends with the loop's end of its wire; after the news, which must not wait (and not a
        # port process of a loop a quick reset has started since)
        self._reap_estop_port(instance=instance)

    # --- supervision: heartbeat + events -----------------------------------------------------

    def _supervise(self) -> None:
        # The loop ramps its assist down when this thread is silent for SupervisionPolicy.ramp_s, so
        # where permitted it runs at real-time priority, below the loop's.
        rt = self.options.rt_priority
        self._supervisor_rt = max(1, rt - SUPERVISOR_RT_BELOW_LOOP) if rt is not None and set_realtime(
            max(1, rt - SUPERVISOR_RT_BELOW_LOOP)) else None
        last = time.monotonic()
        while not self._stop_threads.wait(SUPERVISE_PERIOD_S):
            now = time.monotonic()
            self._heartbeat_gap_max_s = max(self._heartbeat_gap_max_s, now - last)
            last = now
            if self._alive:
                hb = self.options.heartbeat_timeout_s
                age = (time.monotonic() - self._last_client_heartbeat) if hb is not None else None
                try:  # skipped when the loop does not read (the channel full): never blocks this thread
                    self._write(ForkingPickler.dumps(m.Heartbeat(age)))
                except (OSError, ValueError, AttributeError):
                    pass  # the ack reader notices the end
            self._pump_events()

    def _pump_events(self) -> None:
        with self._pump_lock:  # one reader at a time, so the log keeps the loop's order
            events, self._event_index, lost = self._shm.events.since(self._event_index)
            if lost:
                self.events.add("events_lost", "event_ring", f"{lost} loop events were overwritten before they were read")
            for event in events:
                self.events.append(event)

    # --- notifications -----------------------------------------------------------------------

    def subscribe(self, callback: Callback) -> Callable[[], None]:
        """callback(kind, payload) on the notifier thread: "config", "sim" (new bodies), "event"; returns unsubscribe."""
        self._subscribers.append(callback)

        def unsubscribe() -> None:
            try:
                self._subscribers.remove(callback)
            except ValueError:
                pass

        return unsubscribe

    def _notify_loop(self) -> None:
        while True:
            item = self._notify_q.get()
            if item is None:
                return
            kind, payload = item
            for cb in list(self._subscribers):
                try:
                    cb(kind, payload)
                except Exception:
                    log.exception("subscriber failed")

    # --- commands ----------------------------------------------------------------------------

    def _send(self, body: m.Body, timeout_s: float, withdrawable: bool) -> Future[m.Ack]:
        """Send a command; the future of its acknowledgement (LoopUnavailable if it cannot be sent)."""
        if not self._alive:
            raise LoopUnavailable("the loop process is not running; POST /api/reset starts it")
        seq = next(self._seq)
        fut: Future[m.Ack] = Future()
        self._pending[seq] = fut
        deadline = time.monotonic() + timeout_s if withdrawable else None
        estop = isinstance(body, m.Estop)
        data = ForkingPickler.dumps(m.Command(seq, body, deadline))  # pickled here, not under the lock
        try:
            written = self._write(data, estop=estop)
        except (OSError, ValueError) as exc:
            self._pending.pop(seq, None)
            raise LoopUnavailable(f"the loop process cannot be reached: {exc}") from None
        if not written:
            if estop:  # never refused: written by loop-estop-late as soon as the loop reads again
                self._late_estops.append(data)
                self._late_wake.set()
            else:
                self._pending.pop(seq, None)
                raise LoopUnavailable("the loop process is not reading its commands (stalled?); nothing was changed")
        return fut

    def _write(self, data: Any, estop: bool = False) -> bool:
        """Write one pickled message if the channel has room now and no late e-stop waits ahead of
        it; False otherwise. Never blocks on a loop that does not read. An e-stop (it may be on the
        event loop) waits at most ESTOP_LOCK_WAIT_S for the lock, held by others for a write only."""
        if not self._send_lock.acquire(timeout=ESTOP_LOCK_WAIT_S if estop else -1):
            return False
        try:
            conn = self._conn
            if conn is None or self._late_estops or not _has_room(conn):
                return False
            conn.send_bytes(data)
            return True
        finally:
            self._send_lock.release()

    def _write_late_estops(self) -> None:
        """loop-estop-late: the e-stops `_write` could not write at once, in order, as soon as the
        channel has room (polled: a loop that does not read wakes nobody)."""
        while not self._stop_threads.is_set():
            self._late_wake.clear()
            if not self._late_estops:
                self._late_wake.wait(0.1)
                continue
            try:
                with self._send_lock:
                    conn = self._conn
                    while self._late_estops and conn is not None and _has_room(conn):
                        conn.send_bytes(self._late_estops[0])
                        self._late_estops.popleft()
            except (OSError, ValueError):
                self._late_estops.clear()  # the channel is gone: their futures fail with the loop's death
            if self._late_estops:
                self._stop_threads.wait(0.002)

    def _unanswered(self, body: m.Body, fut: Future[m.Ack], withdrawable: bool,
                    on_late: Callable[[m.Ack], None] | None) -> LoopUnavailable:
        """The error for a command not acknowledged in time; a late acknowledgement is still taken in."""
        def late(done: Future[m.Ack]) -> None:
            if done.exception() is None and done.result().error is None:
                self.events.add("change_applied_late", type(body).__name__,
                                f"acknowledged at tick {done.result().tick} after the request was answered 503")
                if on_late is not None:
                    on_late(done.result())

        fut.add_done_callback(late)
        if withdrawable:
            return LoopUnavailable("the loop did not take the change before its deadline; nothing was changed")
        return LoopUnavailable("the loop has not acknowledged the e-stop yet; it stays queued")

    @staticmethod
    def _checked(ack: m.Ack) -> m.Ack:
        if ack.error is not None:
            kind, text = ack.error
            if kind == "invalid":
                raise Invalid(text)
            if kind == "expired":
                raise LoopUnavailable("the loop took the change after its deadline and did not apply it; nothing was changed")
            raise LoopUnavailable(f"the loop failed to apply the change: {text}")
        return ack

    def _submit(self, body: m.Body, timeout_s: float = CHANGE_TIMEOUT_S, withdrawable: bool = True,
                on_late: Callable[[m.Ack], None] | None = None) -> m.Ack:
        """Send a command and wait for its acknowledgement.

        A withdrawable command carries a deadline: the loop applies it only before then, so when
        no acknowledgement came in time the answer "nothing was changed" is true. An e-stop is
        not withdrawable: it stays queued and is applied late rather than never. `on_late(ack)`
        takes in an acknowledgement that arrives after the caller was answered (see ACK_GRACE_S).
        """
        fut = self._send(body, timeout_s, withdrawable)
        try:
            ack = fut.result(timeout_s + ACK_GRACE_S)
        except TimeoutError:
            raise self._unanswered(body, fut, withdrawable, on_late) from None
        return self._checked(ack)

    def current_configs(self) -> tuple[AssistConfig, LimiterConfig]:
        """The (immutable) controller and limiter configurations last applied."""
        return self._target_config, self._target_limits

    @contextmanager
    def _queued_change(self) -> Iterator[None]:
        """Hold the change lock (changes are judged and applied one at a time), or Busy after CHANGE_QUEUE_S."""
        if not self._change_lock.acquire(timeout=CHANGE_QUEUE_S):
            raise Busy(f"other changes are still being judged or applied after {CHANGE_QUEUE_S:.0f} s; retry")
        try:
            yield
        finally:
            self._change_lock.release()

    def request_config_change(self, changes: dict[str, Any], force: bool = False, who: str = "request",
                              timeout_s: float = CHANGE_TIMEOUT_S) -> dict[str, Any]:
        """Validate, guard, discretise and apply at a tick boundary; the new GET /api/config body.

        Raises Invalid (bad field), Unstable (the guard, unless `force`), LoopUnavailable (the loop
        did not take it within `timeout_s`: nothing changed), Busy (other changes ahead of it for
        CHANGE_QUEUE_S: nothing changed).
        """
        with self._queued_change():
            new_cfg, new_lim = build_config(self._target_config, self._target_limits, changes)
            stable = self._config_snap.get("stable")
            forced = bool(self._config_snap.get("forced_unstable"))
            controller_changed = new_cfg != self._target_config
            forced_now = False
            body: m.ApplyConfig
            if controller_changed:
                report = self.stability.check(new_cfg, force, requested=changes)
                stable, forced = report.stable, not report.stable
                forced_now = not report.stable
                body = m.ApplyConfig(self._preparer.prepare(new_cfg), new_lim)
            else:
                body = m.ApplyConfig(new_cfg, new_lim)
            snap = config_dict(new_cfg, new_lim, stable, forced)

            def take_in(_: m.Ack) -> None:
                self._target_config, self._target_limits = new_cfg, new_lim
                self._config_snap = snap

            ack = self._submit(body, timeout_s=timeout_s, on_late=take_in)
            take_in(ack)
            snap = dict(snap)
        if forced_now:
            self.events.add("config_forced", "force", f"unstable configuration applied with force at tick {ack.tick} "
                            f"by {who}: {changes!r}")
        else:
            self.events.add("config_changed", who, f"at tick {ack.tick}: {changes!r}")
        self._notify_q.put(("config", dict(snap)))
        return snap

    def preview_change(self, changes: dict[str, Any]) -> tuple[AssistConfig, Any]:
        """What the guard would say of `changes`, without applying them: (config, GuardVerdict). Invalid if invalid."""
        cfg, _ = build_config(self._target_config, self._target_limits, changes)
        return cfg, self.stability.verdict(cfg)

    def request_sim_change(self, changes: dict[str, Any], who: str = "request") -> dict[str, Any]:
        """Sim knobs to the backend at a tick boundary; the new GET /api/sim body.

        Raises NotAvailable (no sim knobs), Invalid (the backend rejects a value; nothing changed).
        """
        if self._sim_snap is None:
            raise NotAvailable(f"backend {self.backend_name!r} has no simulation knobs")
        if not isinstance(changes, dict) or not changes:
            raise Invalid("changes must be a non-empty object")
        with self._queued_change():
            ack = self._submit(m.SimChange(tuple(changes.items())))
            self._sim_config = ack.result
            self._sim_snap = plain(ack.result)
            snap = dict(self._sim_snap)
        self.events.add("sim_changed", who, f"at tick {ack.tick}: {changes!r}")
        self._notify_q.put(("sim", dict(snap)))
        return snap

    def rest_sim(self, who: str = "request") -> dict[str, Any]:
        """The simulated bike at rest, latched in the safe state (messages.SimRest, LoopEngine.rest_sim):
        the safety state after it, with the tick it took effect at (`applied_at_tick`).

        Raises NotAvailable (no simulated bike), LoopUnavailable (not taken before its deadline:
        nothing changed), Busy (other changes ahead of it for CHANGE_QUEUE_S: nothing changed).
        """
        if self._sim_snap is None:
            raise NotAvailable(f"backend {self.backend_name!r} has no simulated bike to put at rest")
        with self._queued_change():
            ack = self._submit(m.SimRest(f"the simulated bike put at rest by {who}"))
        self.events.add("sim_rest", who, f"at tick {ack.tick}: the simulated bike at rest, latched in the safe state")
        self._wait_ticks(2, after=ack.tick)  # GET /api/state shows a row of the bike at rest
        return {**ack.result, "applied_at_tick": ack.tick}

    @property
    def sim_config(self) -> Any:
        """The simulated bike's config object as last acknowledged (None without sim knobs)."""
        return self._sim_config

    def estop(self, cause: str = "emergency stop") -> dict[str, Any]:
        """The safe state now (0 N·m from the next tick); the safety state as the loop acknowledged it."""
        sent = time.monotonic()
        return self._estop_answer(self._submit(m.Estop(cause or "emergency stop"), withdrawable=False), sent)

    async def estop_async(self, cause: str = "emergency stop") -> dict[str, Any]:
        """`estop` for an event loop: the same command, its acknowledgement awaited there.

        No hand-off to a worker thread: behind a busy thread pool that hand-off was most of the
        e-stop's time over REST (benchmarks/loop_under_load.py)."""
        body = m.Estop(cause or "emergency stop")
        sent = time.monotonic()
        fut = self._send(body, CHANGE_TIMEOUT_S, withdrawable=False)
        try:
            ack = await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(fut)), CHANGE_TIMEOUT_S + ACK_GRACE_S)
        except TimeoutError:
            raise self._unanswered(body, fut, False, None) from None
        return self._estop_answer(self._checked(ack), sent)

    @staticmethod
    def _estop_answer(ack: m.Ack, sent_mono_s: float) -> dict[str, Any]:
        # when, on the machine's CLOCK_MONOTONIC: the server sent the e-stop to the loop; the loop's
        # tick took it (that same tick wrote 0 N·m to the drive). A client that notes its own
        # request start can tell the server's share of the latency from the loop's.
        return {**ack.result, "applied_at_tick": ack.tick, "applied_mono_s": ack.mono_s, "sent_mono_s": sent_mono_s}

    def reset(self, who: str = "operator") -> dict[str, Any]:
        """Leave the safe state at the next tick; with the loop process dead, start a new one, latched.

        Returns the safety state after the loop's next ticks (if a cause persists, it is latched again).
        """
        self._last_client_heartbeat = time.monotonic()  # a reset counts as a heartbeat
        if not self._alive and not self._stopping:
            with self._restart_lock:
                # every reset sent while the loop was dead asks for one new process, latched: the
                # first starts it, the others it overtook find it running and clear nothing
                if not self._alive and not self._stopping:
                    self.restarts += 1
                    why = (self._exit or {}).get("how", "it had stopped")
                    self._spawn(f"loop process restarted by {who} after it ended ({why}); reset again to assist")
                    self.events.add("loop_restarted", who, f"restart {self.restarts}: new loop process {self.pid}, latched")
                    self._wait_ticks(2)
                return self.safety_snapshot()
        ack = self._submit(m.Reset(who))
        self._wait_ticks(2, after=ack.tick)
        return self.safety_snapshot()

    def reset_timing(self) -> dict[str, Any]:
        """Start the loop's timing statistics afresh (at the next tick boundary); the status after it."""
        ack = self._submit(m.TimingReset())
        self._wait_ticks(2, after=ack.tick)  # the tick count moves before that tick's timing is recorded
        return self.status_snapshot()

    def heartbeat(self) -> None:
        """A client is alive (matters when heartbeat_timeout_s is set)."""
        self._last_client_heartbeat = time.monotonic()

    def set_free_run(self, free: bool, until_t_s: float | None = None) -> bool:
        """Free-run the simulated bike (or pace it); with until_t_s the loop paces itself again at that sim time."""
        return bool(self._submit(m.SetFreeRun(free, until_t_s)).result)

    def set_excitation(self, source: TorqueSource | None, t0_s: float = 0.0, limits: Limits | None = None) -> None:
        """A known torque on the assist path from backend time t0_s on (through the limiter); None: off.

        `source.torque(t)` is evaluated by the loop every tick (a ChirpExcitation, an identification
        protocol); with `limits` the loop ends it in the safe state when the spring twists or the bar
        moves beyond them (messages.SetExcitation)."""
        self._submit(m.SetExcitation(source, t0_s, limits))

    def _wait_ticks(self, n: int, after: int | None = None, timeout_s: float = 0.5) -> None:
        """Wait until the loop has run `n` ticks after tick `after` (default: now), so snapshots show a change."""
        live = self._shm.live
        start = int(live[shm_words.W_TICKS]) if after is None else after
        deadline = time.monotonic() + timeout_s
        while self._alive and int(live[shm_words.W_TICKS]) < start + n and time.monotonic() < deadline:
            time.sleep(0.0005)

    # --- what the loop publishes -------------------------------------------------------------

    def _loop_snapshot(self) -> LoopStatus:
        """What the loop process last published of itself (empty before its first publish)."""
        return cast(LoopStatus, self._shm.snapshot.read() or {})  # the loop's own LoopStatus, through JSON

    def since_last_tick_s(self) -> float | None:
        """Wall time since the loop last finished a tick, s (None before the first)."""
        last = float(self._shm.live[shm_words.W_LAST_TICK_MONO])
        return time.monotonic() - last if last == last else None

    def config_snapshot(self) -> dict[str, Any]:
        """GET /api/config body."""
        return dict(self._config_snap)

    def sim_snapshot(self) -> dict[str, Any] | None:
        """GET /api/sim body (None without sim knobs)."""
        return dict(self._sim_snap) if self._sim_snap is not None else None

    def safety_snapshot(self) -> dict[str, Any]:
        safety = self._loop_snapshot().get("safety")
        if safety is None:
            return {"safe_state": True, "cause": None, "detail": "the loop has not started", "since": None, "entries": {}}
        return dict(safety)

    def state_snapshot(self) -> dict[str, Any]:
        """GET /api/state body: the newest telemetry row."""
        body = state_body(self.telemetry.latest(), self.telemetry.count)
        if body["safe_state"] is None:
            body["safe_state"] = bool(self.safety_snapshot()["safe_state"])
        return body

    def loop_info(self) -> dict[str, Any]:
        """The loop process as GET /api/status reports it."""
        sched = (self._ready.scheduling if self._ready is not None else {}) or {}
        return {
            "pid": self.pid, "alive": self._alive, "restarts": self.restarts, "instance": self._instance,
            "rt_priority": sched.get("rt_priority"), "cpu": sched.get("cpu"), "memory_locked": sched.get("memory_locked"),
            "scheduling_refused": sched.get("refused", []), "gc_mode": self.options.gc_mode, "exit": self._exit,
            "supervisor_rt_priority": self._supervisor_rt,
            "heartbeat_gap_max_s": self._heartbeat_gap_max_s,
            "estop_port": self.estop_port_info(),
        }

    def estop_port_info(self) -> dict[str, Any] | None:
        """The e-stop port (None without one): its URL and its process of this loop process."""
        if self._estop_port is None:
            return None
        process = self._estop_process
        return {"url": self._estop_port.url, "port": self._estop_port.port, "pid": process.pid if process is not None else None,
                "alive": process is not None and process.poll() is None, "restarts": self.estop_port_restarts,
                "last_exit": self._estop_exit}

    def status_snapshot(self) -> dict[str, Any]:
        """GET /api/status body."""
        self._pump_events()  # so the events listed are those the loop has written by now
        loop = self._loop_snapshot()
        timing = self._shm.timing.summary(time.perf_counter())
        safety = loop.get("safety") or self.safety_snapshot()
        hb_age = time.monotonic() - self._last_client_heartbeat
        return {
            "backend": self.backend_name,
            "running": self._alive,
            "free_run": bool(loop.get("free_run", False)),
            "free_run_stopped_at_t_s": loop.get("free_run_stopped_at_t_s"),
            "excitation_active": bool(loop.get("excitation_active", False)),
            "sample_hz": 1.0 / self.period_s,
            "uptime_s": (time.monotonic() - self._started_mono) if self._started_mono else 0.0,
            "ticks": timing["ticks"],
            "since_last_tick_s": self.since_last_tick_s(),
            "overruns": timing["overruns"],
            "timing": timing,
            "safety": safety,
            "fault_counts": dict(safety.get("entries", {})),
            "sensor_gaps": loop.get("sensor_gaps"),
            "supervisor_gaps": loop.get("supervisor_gaps", 0),
            "gap_policy": loop.get("gap_policy"),
            "nonfinite_resets": loop.get("nonfinite_resets", 0),
            "saturated_ticks": loop.get("saturated_ticks", 0),
            "sim_missed_periods": loop.get("sim_missed_periods"),
            "bicycle_law": loop.get("bicycle_law"),
            "backend_counters": loop.get("backend_counters", {}),
            "last_unusable_detail": loop.get("last_unusable_detail", ""),
            "heartbeat": {"required": self.options.heartbeat_timeout_s is not None,
                          "timeout_s": self.options.heartbeat_timeout_s, "age_s": hb_age},
            "loop_error": loop.get("loop_error"),
            "gc": loop.get("gc"),
            "loop": self.loop_info(),
            "loop_config": loop.get("running_config"),
            "events": self.events.recent(50),
        }

    def healthy(self) -> bool:
        """The loop process runs and ticks (in the safe state too): GET /healthz."""
        since = self.since_last_tick_s()
        return self._alive and (since is None or since < STALL_S)

    @property
    def shm(self) -> LoopShm:
        """The shared memory (for the telemetry pump and the raw-frame log)."""
        return self._shm
