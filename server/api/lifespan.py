"""Start and stop, with the FastAPI app: the loop process, the telemetry pump, the experiment
engine, the capture service and the live view.

Start-up: the stability guard's worker process, the e-stop port's listening socket (bound here,
once: its number and URL never change), the loop process (`LoopClient.start`: its backend opens
there; a backend that cannot open fails the start-up with the reason) with its e-stop port
process (the loop client replaces one that dies), the pump that reads its telemetry ring,
the experiment engine and the always-on capture, then the view. Shutdown runs in reverse:
view, experiments (a running one restores the configuration through the loop), capture,
pump, loop (torque ramped to zero, backend closed, process ended, shared memory freed; its port
process ends with it), the e-stop port's socket, guard. A dead guard worker, simulation worker or
capture writer is an event in the loop client's log (their `on_event`), as a dead loop or port process is.
"""

from __future__ import annotations

import gc
import logging
import os
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any
from collections.abc import AsyncIterator, Callable, Mapping

from fastapi import FastAPI
from threadpoolctl import threadpool_limits

from controller.assist import AssistConfig, AssistMode
from controller.limiter import LimiterConfig
from controller.loop import SensorGapPolicy, SupervisionPolicy
from controller.params import default_params
from hwio.registry import backend_capabilities
from hwio.rider import PROFILES
from server.api.auth import AccessPolicy, FailedAttempts, token_ok, writes_require_token
from server.api.estop_port import EstopPort, PortRules
from server.api.names import MODES, SPRINGS
from server.api.settings import Settings
from server.experiments.capture import CaptureService
from server.experiments.engine import ExperimentManager
from server.experiments.identification import IdentificationManager
from server.experiments.pool import SimPool
from server.experiments.runs import LiveLoopLease
from server.experiments.sweeps import SweepManager
from server.loop.client import LoopClient
from server.loop.process import LoopOptions
from server.loop.pump import TelemetryPump
from server.loop.shm import ShmLayout
from server.loop.stability_guard import StabilityGuard
from server.parameter_store import ParameterStore
from web.view import ViewChoices, start_view

log = logging.getLogger("powersteer")

DEMO_SIM_MASS_KG = 10.0
"""The simulated demo carries the paper's 10 kg front-seat load (what the controller's model assumes)."""

SETTINGS_OPTIONS: dict[str, Callable[[Settings], dict[str, Any]]] = {
    "sim": lambda s: {"mass_kg": DEMO_SIM_MASS_KG, "spring": s.spring, "sample_hz": s.sample_hz},
    "can": lambda s: {"interface": s.can_interface, "channel": s.can_channel, "bitrate": s.can_bitrate},
}
"""The constructor options a registered backend takes from the settings (`spring`, `can_*`); a
"module:Class" backend gets only `backend_options`. Options, not policy: what a backend is
comes from its class (`hwio.registry.backend_capabilities`)."""


def loop_options(settings: Settings) -> LoopOptions:
    """How to run the loop process for `settings`: the backend and its options, timing, supervision."""
    from_settings = SETTINGS_OPTIONS.get(settings.backend)
    options = from_settings(settings) if from_settings is not None else {}
    options.update(settings.backend_options)
    return LoopOptions(
        backend=settings.backend, backend_options=options, sample_hz=settings.sample_hz, free_run=settings.free_run,
        watchdog_s=settings.watchdog_s, heartbeat_timeout_s=settings.heartbeat_timeout_s,
        supervision=SupervisionPolicy(settings.supervisor_ramp_s, settings.supervisor_latch_s),
        gap_policy=SensorGapPolicy(settings.sensor_gap_hold_s, settings.sensor_gap_latch_s),
        # real hardware never starts assisting by itself: the operator resets when the rider is ready
        start_in_safe_state=settings.start_in_safe_state or backend_capabilities(settings.backend).real_hardware,
        rt_priority=settings.rt_priority, cpu=settings.loop_cpu,
        lock_memory=settings.lock_memory, gc_mode=settings.loop_gc, spin_s=settings.loop_spin_us * 1e-6,
        layout=ShmLayout(telemetry_rows=settings.telemetry_capacity),
    )


def initial_configs(settings: Settings) -> tuple[AssistConfig, LimiterConfig]:
    """The controller and limiter configuration the server starts with (`powersteer report` runs these too)."""
    config = AssistConfig(
        plant=default_params(settings.spring),
        omega_c_hz=settings.omega_c_hz,
        mode=AssistMode(settings.assist_mode),
        proportional_gain=settings.proportional_gain,
        sample_hz=settings.sample_hz,
    )
    limits = LimiterConfig(
        max_abs_nm=settings.torque_limit_nm,
        max_slew_nm_per_s=settings.torque_slew_nm_per_s,
        safe_ramp_s=settings.safe_ramp_s,
    )
    return config, limits


def build_loop(settings: Settings, stability: StabilityGuard | None = None, estop_port: EstopPort | None = None) -> LoopClient:
    """A loop client with the controller, limits and safety settings of `settings` (not started);
    its changes judged by `stability` (default: in the calling thread); with the e-stop port."""
    config, limits = initial_configs(settings)
    return LoopClient(loop_options(settings), config, limits, stability=stability, estop_port=estop_port)


def bind_estop_port(settings: Settings) -> EstopPort | None:
    """The e-stop port on settings.host:settings.estop_port with the REST app's rules (None when
    disabled, or when the port cannot be bound: logged, the REST e-stop still works)."""
    if settings.estop_port is None:
        return None

    def rules(port: int) -> PortRules:
        return PortRules(hosts=AccessPolicy.for_server(settings, port),
                         origins=AccessPolicy.for_server(settings, settings.port),  # the dashboard's page
                         token=settings.token, token_required=writes_require_token(settings),
                         parent_pid=os.getpid(), rt_priority=settings.rt_priority)

    try:
        return EstopPort(settings.host, settings.estop_port, rules)
    except OSError:
        log.exception("the e-stop port %s could not be bound; e-stops through the REST port only", settings.estop_port)
        return None


def view_token_check(settings: Settings, failures: FailedAttempts) -> Callable[[str | None, str], str | None]:
    """The live view's Unlock check (web.controls.TokenCheck): None when `token` may write, else why not."""

    def token_check(token: str | None, who: str) -> str | None:
        if token_ok(settings, token):  # first: earlier wrong tokens never lock out the right one
            return None
        if token is None:
            return "locked: enter the token and press Unlock"
        # counted like the REST app's (FailedAttempts); answered at once, not delayed: viser runs
        # every client's callbacks on one small thread pool, which a sleeping check would tie up
        refusal = failures.refusal(who, token_sent=True, may_delay=False)
        return "wrong token: writes stay locked" if refusal.status == 401 else "too many wrong tokens: writes stay locked; wait"

    return token_check


def _view(loop: LoopClient, settings: Settings, failures: FailedAttempts) -> Any | None:
    """The live view on settings.viser_port (None when disabled or when it cannot start)."""
    if not settings.viser_port:
        return None
    choices = ViewChoices(modes=MODES, springs=SPRINGS, rider_profiles=tuple(p for p in PROFILES if p != "recorded"))
    policies: dict[int, AccessPolicy] = {}

    def access_check(headers: Mapping[str, str], websocket: bool, port: int) -> str | None:
        policy = policies.setdefault(port, AccessPolicy.for_server(settings, port))  # the port viser bound
        reason = policy.host_refusal(headers.get("host"))
        if reason is None and websocket:
            reason = policy.browser_refusal(headers.get("origin"), headers.get("referer"))
        return reason

    try:
        return start_view(loop, host=settings.host, port=settings.viser_port, choices=choices,
                          token_required=writes_require_token(settings), token_check=view_token_check(settings, failures),
                          access_check=access_check)
    except Exception:
        log.exception("live view failed to start; continuing without it")
        return None


def _quietly(what: str, stop: Callable[[], Any]) -> None:
    try:
        stop()
    except Exception:
        log.exception("%s failed to stop", what)


def make_lifespan(settings: Settings) -> Callable[[FastAPI], Any]:
    """The app's lifespan (see the module docstring)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # The guard's eigenvalues and the discretisation's matrix exponentials are small; OpenBLAS's
        # worker threads spin after every call (benchmarks/loop_under_load.py: 1.4 cores busy
        # under the REST load with the default pool, 0.5 with one thread).
        threadpool_limits(limits=settings.blas_threads, user_api="blas")
        stability = StabilityGuard(workers=settings.guard_workers)
        estop_port = bind_estop_port(settings)
        try:
            loop = build_loop(settings, stability, estop_port)
            stability.on_event = loop.events.add  # a dead guard worker is an event, as the loop's death is
            if settings.gc_freeze:
                # The start-up heap lives as long as the server: out of the collector's generations, so a
                # full collection walks only what was allocated since (one held the server 110 ms). Done
                # before the loop starts: a collection holds the interpreter lock, and the heartbeat the
                # loop process needs every 10 ms cannot be sent meanwhile.
                gc.collect()
                gc.freeze()
            loop.start()
        except BaseException:
            stability.close()  # a failed start leaves no worker behind
            if estop_port is not None:
                estop_port.close()
            raise
        pump = TelemetryPump(loop.telemetry)
        pump.start()
        data_dir = Path(settings.data_dir)
        app.state.parameter_sets = ParameterStore(data_dir / "parameter_sets")
        pool = SimPool(settings.sim_workers, on_event=loop.events.add) if settings.sim_workers != 0 else None
        lease = LiveLoopLease()  # one live run at a time, experiment or identification
        identification = IdentificationManager(loop, pump, pool, data_dir, lease)
        app.state.identification_lookup = identification.lookup  # POST /api/parameter-sets from_identification
        # a backend with a frame tap fills the frame ring: a live run writes it to can.asc
        can_log = backend_capabilities(settings.backend).frame_tap
        experiments = ExperimentManager(loop, pump, data_dir, pool=pool, lease=lease,
                                        can_channel=settings.can_channel if can_log else None)
        sweeps = SweepManager(loop, pool, data_dir) if pool is not None else None
        captures = None
        if settings.captures_enabled:
            captures = CaptureService(loop, data_dir / "captures", settings.capture_seconds, settings.capture_post_s)
            captures.start()
        view = _view(loop, settings, app.state.failed_tokens)
        app.state.loop, app.state.pump, app.state.experiments, app.state.sweeps, app.state.captures, app.state.view = (
            loop, pump, experiments, sweeps, captures, view)
        app.state.identification = identification
        if settings.gc_freeze:
            gc.freeze()  # and what the view and the engine allocated (no collection: the loop runs)
        try:
            yield
        finally:
            if view is not None:
                _quietly("live view", view.stop)
            _quietly("experiment engine", experiments.close)  # restores the configuration through the loop
            if sweeps is not None:
                _quietly("sweeps", sweeps.close)
            _quietly("identification", identification.close)  # a live run restores the configuration
            if pool is not None:
                _quietly("simulation workers", pool.close)
            if captures is not None:
                _quietly("capture buffer", captures.close)
            _quietly("telemetry pump", pump.stop)
            _quietly("loop", loop.stop)  # and its e-stop port process
            if estop_port is not None:
                _quietly("e-stop port", estop_port.close)
            _quietly("stability guard", stability.close)
            app.state.loop = app.state.experiments = app.state.sweeps = app.state.identification = None
            app.state.captures = app.state.view = None

    return lifespan
