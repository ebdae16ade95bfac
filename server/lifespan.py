"""Start and stop the loop thread (and the optional live view) with the FastAPI app.

The backend is opened from the settings (`hwio.registry.open_backend`), the `LoopRunner`
started, then — if `web/view.py` exists and settings.viser_port is set — the live view via
`web.view.start_view(runner, settings)` (an object with `.stop()`). Shutdown runs in reverse:
view, loop (torque ramped to 0), backend.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, AsyncIterator, Callable

from fastapi import FastAPI

from controller.assist import AssistConfig, AssistMode
from controller.limiter import LimiterConfig
from controller.params import default_params
from hwio.base import BikeIO
from hwio.registry import open_backend
from server.runner import LoopRunner
from server.settings import Settings

log = logging.getLogger("powersteer")

BackendFactory = Callable[[Settings], BikeIO]

DEMO_SIM_MASS_KG = 10.0
"""The simulated demo carries the paper's 10 kg front-seat load (what the controller's model assumes)."""


def open_backend_from_settings(settings: Settings) -> BikeIO:
    """The backend named by settings.backend, with its options."""
    if settings.backend == "sim":
        options: dict[str, Any] = {"mass_kg": DEMO_SIM_MASS_KG, "spring": settings.spring, "sample_hz": settings.sample_hz}
        options.update(settings.backend_options)
        return open_backend("sim", **options)
    options = {
        "interface": settings.can_interface,
        "channel": settings.can_channel,
        "bitrate": settings.can_bitrate,
    }
    options.update(settings.backend_options)
    return open_backend("can", **options)


def build_runner(settings: Settings, backend: BikeIO) -> LoopRunner:
    """A runner with the controller, limits and safety settings of `settings`."""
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
    return LoopRunner(
        backend,
        config,
        limits,
        backend_name=settings.backend if getattr(backend, "name", None) in (None, settings.backend) else backend.name,
        free_run=settings.free_run,
        watchdog_s=settings.watchdog_s,
        heartbeat_timeout_s=settings.heartbeat_timeout_s,
        telemetry_capacity=settings.telemetry_capacity,
        start_in_safe_state=settings.start_in_safe_state,
        rt_priority=settings.rt_priority,
        spin_s=settings.loop_spin_us * 1e-6,
        gil_switch_s=settings.gil_switch_us * 1e-6,
    )


def start_view(runner: LoopRunner, settings: Settings) -> Any | None:
    """web.view.start_view(runner, settings) if the module exists and a viser port is set; else None."""
    if not settings.viser_port:
        return None
    if importlib.util.find_spec("web.view") is None:
        return None
    module = importlib.import_module("web.view")
    starter = getattr(module, "start_view", None)
    if starter is None:
        return None
    try:
        return starter(runner, settings)
    except Exception:  # noqa: BLE001 - the loop must run even if the view cannot start
        log.exception("live view failed to start; continuing without it")
        return None


def start_experiments(runner: LoopRunner, settings: Settings) -> tuple[Any, Any]:
    """The experiment engine and the always-on capture buffer (server/experiments*.py)."""
    from server.experiments import ExperimentManager
    from server.experiments_can import can_logger_factory
    from server.experiments_capture import CaptureService

    data_dir = Path(settings.data_dir)
    manager = ExperimentManager(runner, data_dir, can_logger=can_logger_factory(settings) if settings.backend == "can" else None)
    captures = None
    if settings.captures_enabled:
        captures = CaptureService(runner, data_dir / "captures", settings.capture_seconds, settings.capture_post_s)
        captures.start()
    return manager, captures


def stop_experiments(manager: Any, captures: Any) -> None:
    """Cancel a running experiment (restoring the configuration), then save pending captures."""
    for closer in (getattr(manager, "close", None), getattr(captures, "close", None)):
        if closer is None:
            continue
        try:
            closer()
        except Exception:  # noqa: BLE001 - shutting down anyway
            log.exception("experiment engine / capture buffer failed to stop")


def limit_blas_threads(threads: int) -> None:
    """Cap the BLAS/LAPACK thread pools of the whole process (threadpoolctl; numpy may already be loaded).

    The guard's eigenvalues and the discretisation's matrix exponentials are small; OpenBLAS's
    worker threads spin for a while after every call, on the two cores the loop needs
    (benchmarks/loop_under_load.py: 1.4 cores busy under the REST load with the default pool,
    0.5 with one thread).
    """
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=threads, user_api="blas")


def make_lifespan(settings: Settings, backend_factory: BackendFactory | None = None) -> Callable[[FastAPI], Any]:
    """The app's lifespan: open backend → start runner → start view; reverse on shutdown."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        limit_blas_threads(settings.blas_threads)
        backend = (backend_factory or open_backend_from_settings)(settings)
        runner = build_runner(settings, backend)
        if settings.gc_freeze:
            # The startup heap (imports, app, backend) lives as long as the server: take it out
            # of the collector's generations so a full collection, which stops every thread
            # (the loop too), walks only what was allocated since. Collected first so no
            # garbage is frozen; done before the loop starts so the collection stalls nothing.
            runner.gc_pauses.freeze(collect_first=True)
        runner.start()
        app.state.runner = runner
        experiments, captures = start_experiments(runner, settings)
        app.state.experiments, app.state.captures = experiments, captures
        view = start_view(runner, settings)
        app.state.view = view
        if settings.gc_freeze:
            runner.gc_pauses.freeze(collect_first=False)  # and what the view and experiments allocated (no collection: the loop runs)
        try:
            yield
        finally:
            if view is not None:
                try:
                    view.stop()
                except Exception:  # noqa: BLE001
                    log.exception("live view failed to stop")
            # before the loop stops: a running experiment restores the configuration through it
            stop_experiments(experiments, captures)
            app.state.experiments = app.state.captures = None
            runner.stop()
            app.state.runner = None

    return lifespan
