"""Identification runs: the spring, motor-side and handlebar-side tests of a bike, fitted (issue 15).

Each test is a protocol of `controller.identification_protocols` — a known motor torque with the
assist law off, its limits, the state the bike must be in — whose recording the fits of
`controller.identification` turn into parameters with 95 % intervals:

    spring      bar clamped, slow ramp both ways → k (Fig 7)
    motor       bar clamped, steps sized for that k → J_M, C_M, f_M
    handlebar   bar free, hands off, wheel lifted, chirp → J_H, C_H, f_H (at the front-seat mass)
    all         the three: spring first, then motor and handlebar with its k

Two ways to run them, like every experiment (server.experiments.engine):
* **batch** (the simulated bike, "realtime": false): each test a pure function of the simulated bike
  of the live demo (its mass, spring, friction: what GET /api/sim reports as the truth) put in the
  protocol's state (`sim_knobs`), run by the batch engine in the worker pool (motor and handlebar
  in parallel once k is known) and fitted there;
* **live** (the real bike over CAN, always; the sim with "realtime": true): on the live loop, one
  test after the other, the operator having put the bike in the state each protocol's
  `instructions` describe. The loop ends a test in the safe state if the spring twists or the bar
  moves beyond the protocol's limits (cause injection_limit); the run then fails with that cause.

A run's directory data_dir/identification/<id>/ holds identification.json (the status and result),
run.mcap + ticks.csv (every test's ticks, back to back), twist.png (Fig 7) and
frequency-response.png (the measured handlebar response against the identified model and the
running one).
"""

from __future__ import annotations

import builtins
import json
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from collections.abc import Callable

import numpy as np

from controller.assist import AssistConfig, AssistMode
from controller.identification import Estimate, FitResult, Recording, combine, fit_handlebar, fit_motor, fit_spring, motor_to_handlebar_response
from controller.identification_protocols import SEQUENCE, HandlebarProtocol, IdentificationProtocol, default_protocol
from controller.limiter import LimiterConfig
from controller.params import PlantParams
from controller.telemetry import FIELDS
from server.errors import Conflict, Invalid
from server.experiments.live import RowBuffer, restore_changes, sim_base
from server.experiments.pool import SimPool
from server.experiments.registry import FINAL, RunRegistry, write_status
from server.experiments.runs import LiveLoopLease, iso, software
from server.identification_plots import frequency_response_png, twist_plot_png
from server.loop.client import LoopClient
from server.loop.pump import TelemetryPump
from server.parameter_store import IdentifiedParameters
from server.recording.run_file import RunPart, write_run

KINDS = (*SEQUENCE, "all")
ID_PREFIX = "ident-"
STATUS_FILE = "identification.json"
SETTLE_S = 0.2
"""At rest, torque off, before a protocol starts, s (the filters and the bar settle)."""
LIVE_BUFFER_S = 300.0
"""Ticks a live run keeps in memory, s of them (the sequence "all" takes ≈ 90 s)."""
STALL_S = 10.0
"""A live test whose recorded time does not advance for this long fails, s."""
CANCEL_WAIT_S = 30.0
"""How long `cancel` waits for a run to wind down (a live one restores the configuration), s."""
_T, _THETA_H, _THETA_M, _APPLIED = (FIELDS.index(n) for n in ("t_s", "theta_h_rad", "theta_m_rad", "assist_torque_nm"))


@dataclass(frozen=True)
class TestRun:
    """One protocol's ticks (FIELDS columns; t from the run's start) and how the test ended."""

    kind: str
    protocol: dict[str, Any]
    rows: np.ndarray
    stopped: str | None
    """Why the loop stopped the test (its limits, a fault), or None."""
    lost: tuple[tuple[float, int], ...] = ()
    """Holes in `rows` (live runs): (t_s of the first row after the hole, NaN at the end; ticks lost)
    for each block of ticks the loop's telemetry ring overwrote before the server read it."""

    @property
    def lost_rows(self) -> int:
        return sum(n for _, n in self.lost)


def _recording(rows: np.ndarray, sample_hz: float) -> Recording:
    return Recording(rows[:, _THETA_H].copy(), rows[:, _THETA_M].copy(), rows[:, _APPLIED].copy(), sample_hz)


def fit(kind: str, rows: np.ndarray, sample_hz: float, k: Estimate | None, protocol: IdentificationProtocol) -> FitResult:
    """The fit of one test's rows (in a worker); k: the spring test's, needed by the handlebar fit."""
    rec = _recording(rows, sample_hz)
    if kind == "spring":
        return fit_spring(rec)
    if kind == "motor":
        return fit_motor(rec, k)
    assert k is not None and isinstance(protocol, HandlebarProtocol)  # kind "handlebar": its protocol, the spring's k
    return fit_handlebar(rec, k, protocol.f1_hz)


def simulate_test(kind: str, protocol: IdentificationProtocol, sim: Any, config: AssistConfig, limits: LimiterConfig) -> TestRun:
    """One protocol on a fresh simulated bike (a pure function of its arguments; in a worker)."""
    from hwio.batch import InjectedTorque, RunSpec, Segment, run
    from hwio.sim import apply_knobs

    bike = apply_knobs(sim, dict(protocol.sim_knobs))
    hz = config.sample_hz
    settle = int(round(SETTLE_S * hz))
    ticks = int(round(protocol.duration_s * hz))
    spec = RunSpec(sim=bike, config=config, limits=limits, oscillation=None,
                   segments=(Segment(settle), Segment(ticks, excitation=InjectedTorque(protocol, settle / hz, protocol.limits))))
    out = run(spec)
    stopped = out.safety.get("detail") if out.safety.get("safe_state") else None
    assert stopped is None or isinstance(stopped, str)  # SafetyState.as_dict's detail is a str
    return TestRun(kind, protocol.as_dict(), out.rows[settle:], stopped)


def simulate_and_fit(kind: str, protocol: IdentificationProtocol, sim: Any, config: AssistConfig, limits: LimiterConfig,
                     k: Estimate | None) -> tuple[TestRun, FitResult | None]:
    """A worker's job: one test and its fit (no fit when the test was stopped)."""
    test = simulate_test(kind, protocol, sim, config, limits)
    return test, None if test.stopped else fit(kind, test.rows, config.sample_hz, k, protocol)


@dataclass
class IdentificationRun:
    """One run's state (mutated by its thread; read by the API)."""

    run_id: str
    run_dir: Path
    kind: str
    engine: str
    mass_kg: float | None
    seed: int
    status: str = "queued"
    progress: float = 0.0
    current: str | None = None
    started_wall: float = field(default_factory=time.time)
    ended_wall: float | None = None
    error: str | None = None
    tests: list[TestRun] = field(default_factory=list)
    fits: list[FitResult] = field(default_factory=list)
    protocols: list[dict[str, Any]] = field(default_factory=list)
    truth: dict[str, float] | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None

    def status_dict(self) -> dict[str, Any]:
        result = combine(self.fits) if self.fits else {"parameters": None, "fit": {}}
        final = self.status in FINAL
        return {
            "id": self.run_id, "status": self.status, "progress": round(self.progress, 4), "kind": self.kind,
            "engine": self.engine, "mass_kg": self.mass_kg, "seed": self.seed, "current_test": self.current,
            "started": iso(self.started_wall), "ended": iso(self.ended_wall) if self.ended_wall else None,
            "error": self.error, "protocols": self.protocols, **result,
            "truth": self.truth,
            "files": {name: final and (self.run_dir / file).exists() for name, file in FILES.items()},
        }

    def write(self) -> None:
        """identification.json, atomically."""
        write_status(self.run_dir, STATUS_FILE, self.status_dict())


FILES = {"twist.png": "twist.png", "frequency-response.png": "frequency-response.png", "data.mcap": "run.mcap", "data.csv": "ticks.csv"}


def write_outputs(run_dir: Path, metadata: dict[str, Any], tests: list[TestRun], fits: list[FitResult],
                  running: PlantParams, identified: PlantParams | None, sample_hz: float) -> None:
    """The run's files (in a worker): the recording, Fig 7, the frequency response."""
    parts, offset = [], 0.0
    for test in tests:
        rows = test.rows.copy()
        shift = offset - rows[0, _T]
        rows[:, _T] += shift
        start = {"t_s": offset, "kind": "identification_test", "cause": test.kind, "detail": json.dumps(test.protocol, default=str)}
        events = [start] + ([{"t_s": float(rows[-1, _T]), "kind": "identification_stopped", "cause": test.kind, "detail": test.stopped}]
                            if test.stopped else [])
        events += [{"t_s": float(rows[-1, _T]) if t != t else max(t + shift, offset), "kind": "telemetry_lost", "cause": "ring",
                    "detail": f"{n} ticks of the {test.kind} test were overwritten in the loop's ring before they were recorded"}
                   for t, n in test.lost]
        parts.append(RunPart(rows, events, rows_lost=test.lost_rows))
        offset = float(rows[-1, _T]) + 1.0 / sample_hz
    write_run(run_dir, metadata, parts)
    by_kind = {f.kind: f for f in fits}
    if "spring" in by_kind:
        k = by_kind["spring"].parameters["k_nm_per_rad"].as_dict()
        (run_dir / "twist.png").write_bytes(twist_plot_png(by_kind["spring"].diagnostics, k))
    chirp = next((t for t in tests if t.kind == "handlebar"), None)
    if "handlebar" in by_kind and chirp is not None:
        rec = _recording(chirp.rows, sample_hz)
        top = float(chirp.protocol["f1_hz"])
        responses = [dict(by_kind["handlebar"].diagnostics["frequency_response"])]
        if identified is not None:
            responses.append({**motor_to_handlebar_response(rec, identified, top), "label": "θ_H / T_M, identified set"})
        responses.append({**motor_to_handlebar_response(rec, running, top), "label": "θ_H / T_M, running set"})
        (run_dir / "frequency-response.png").write_bytes(frequency_response_png(responses))


class IdentificationManager:
    """Runs identification tests on the simulated bike (batch) or the live loop; keeps the results.

    Args:
        loop: the loop client. pump: the telemetry pump (live runs record through it).
        pool: worker processes (None: every run is live).
        data_dir: the server's data directory.
    """

    def __init__(self, loop: LoopClient, pump: TelemetryPump, pool: SimPool | None, data_dir: Path,
                 lease: LiveLoopLease | None = None) -> None:
        self.loop = loop
        self.pump = pump
        self.pool = pool
        self.runs: RunRegistry[IdentificationRun] = RunRegistry(Path(data_dir) / "identification", ID_PREFIX, STATUS_FILE,
                                                                         what="identification runs")
        self._lock = threading.Lock()
        self.lease = lease or LiveLoopLease()

    def start(self, kind: str, *, mass_kg: float | None = None, seed: int = 0, realtime: bool = False) -> IdentificationRun:
        """Check and start a run; Invalid for a bad request, Conflict while the live loop is busy."""
        if kind not in KINDS:
            raise Invalid(f"unknown identification kind {kind!r}; known: {list(KINDS)}")
        sim = self.loop.sim_config
        batch = self.pool is not None and sim is not None and not realtime
        if sim is None and mass_kg is not None and not 0.0 <= mass_kg <= 40.0:
            raise Invalid("mass_kg must be within 0…40 kg")
        with self._lock:
            if not batch and self.loop.safety_snapshot()["safe_state"]:
                raise Conflict({"message": "the loop is in the safe state; POST /api/reset first"})
            base_sim = None
            if sim is not None:
                from hwio.sim import apply_knobs

                try:
                    base_sim = apply_knobs(sim, {"sensors": {"seed": seed}, **({"mass_kg": mass_kg} if mass_kg is not None else {})})
                except ValueError as exc:
                    raise Invalid(str(exc)) from None
            run_id = self.runs.new_id()
            run = IdentificationRun(run_id, self.runs.root / run_id, kind, "batch" if batch else "live",
                                    base_sim.mass_kg if base_sim is not None else mass_kg, seed)
            if base_sim is not None:
                from hwio.sim import SimBike

                run.truth = SimBike(base_sim).true_parameters()
            self.runs.add(run_id, run)
            if not batch:
                try:
                    self.lease.claim("identification", run)
                except Conflict:
                    self.runs.withdraw(run_id)
                    raise
            config, limits = self.loop.current_configs()
            off = replace(config, mode=AssistMode.OFF)
            target: Callable[[], None] = (lambda: self._run_batch(run, base_sim, off, limits)) if batch else \
                (lambda: self._run_live(run, off, limits))
            run.status = "running"
            run.thread = threading.Thread(target=target, name=run_id, daemon=True)
            run.thread.start()
            return run

    def get(self, run_id: str) -> dict[str, Any] | None:
        return self.runs.get(run_id)

    def list(self) -> list[dict[str, Any]]:
        """Every run (this server's and those on disk), newest first, without results."""
        keep = ("id", "status", "progress", "kind", "engine", "mass_kg", "started", "ended", "error")
        return self.runs.list(lambda body: {k: body.get(k) for k in keep})

    def run_dir(self, run_id: str) -> Path | None:
        return self.runs.run_dir(run_id)

    def cancel(self, run_id: str) -> dict[str, Any] | None:
        return self.runs.cancel(run_id, CANCEL_WAIT_S)

    def close(self) -> None:
        self.runs.close(CANCEL_WAIT_S)

    def lookup(self, run_id: str) -> IdentifiedParameters | None:
        """A finished run's parameters for a parameter set (POST /api/parameter-sets from_identification)."""
        body = self.get(run_id)
        if body is None:
            return None
        if body["status"] != "done" or not body.get("parameters"):
            raise Conflict({"message": f"identification {run_id} is {body['status']}: it has no result to save"})
        return IdentifiedParameters(body["parameters"], body.get("mass_kg"),
                                    f"identified by {run_id} ({body['kind']}, {body['engine']})")

    # --- runners ------------------------------------------------------------------------------

    def _plan(self, kind: str) -> builtins.list[str]:
        return list(SEQUENCE) if kind == "all" else [kind]

    def _model_k(self) -> Estimate:
        k = self.loop.current_configs()[0].plant.spring_stiffness_nm_per_rad
        return Estimate(k, (k, k))  # a handlebar test alone uses the running model's k (no interval of its own)

    def _protocol(self, kind: str, k: Estimate | None) -> IdentificationProtocol:
        plant = self.loop.current_configs()[0].plant
        if kind == "motor":
            return default_protocol("motor", k_nm_per_rad=(k or self._model_k()).value)
        if kind == "handlebar":
            return default_protocol("handlebar", inertia_guess_kgm2=plant.loaded.inertia_kgm2)
        return default_protocol(kind)

    def _run_batch(self, run: IdentificationRun, sim: Any, off: AssistConfig, limits: LimiterConfig) -> None:
        assert self.pool is not None
        pool = self.pool
        kinds = self._plan(run.kind)
        results: dict[str, tuple[TestRun, FitResult | None]] = {}
        try:
            run.write()
            k: Estimate | None = None
            first = ["spring"] if "spring" in kinds else []
            for group in (first, [kd for kd in kinds if kd != "spring"]):
                if not group:
                    continue
                if k is None and "handlebar" in group:
                    k = self._model_k()
                futures: dict[str, Future[Any]] = {}
                for kd in group:
                    protocol = self._protocol(kd, k)
                    run.protocols.append(protocol.as_dict())
                    futures[kd] = pool.submit(simulate_and_fit, kd, protocol, sim, off, limits, k)
                run.current = ", ".join(group)
                for kd, future in futures.items():
                    while not future.done():
                        if run.cancel.is_set():
                            raise _Cancelled
                        time.sleep(0.02)
                    results[kd] = pool.result(future)
                    run.progress = 0.9 * len(results) / len(kinds)
                if "spring" in results and results["spring"][1] is not None:
                    k = results["spring"][1].parameters["k_nm_per_rad"]
            self._finish(run, [results[kd] for kd in kinds if kd in results])
        except _Cancelled:
            self._close(run, "cancelled")
        except Exception as exc:  # noqa: BLE001 - reported in the status
            run.error = f"{type(exc).__name__}: {exc}"
            self._close(run, "failed")

    def _run_live(self, run: IdentificationRun, off: AssistConfig, limits: LimiterConfig) -> None:
        loop = self.loop
        before_cfg, before_sim = loop.config_snapshot(), loop.sim_snapshot()
        restore = restore_changes(loop, before_cfg)
        buffer = RowBuffer(int(LIVE_BUFFER_S / loop.period_s))
        self.pump.attach(buffer)
        results: list[tuple[TestRun, FitResult | None]] = []
        final = "done"
        try:
            run.write()
            loop.request_config_change({"assist_mode": "off"}, who=f"identification {run.run_id}")
            k: Estimate | None = None
            kinds = self._plan(run.kind)
            for i, kd in enumerate(kinds):
                if k is None and kd == "handlebar":
                    k = self._model_k()
                protocol = self._protocol(kd, k)
                run.protocols.append(protocol.as_dict())
                run.current = kd
                test = self._live_test(run, buffer, kd, protocol)
                fitted = None if test.stopped or test.lost else fit(kd, test.rows, 1.0 / loop.period_s, k, protocol)
                results.append((test, fitted))
                if test.stopped:
                    raise RuntimeError(f"the {kd} test was stopped: {test.stopped}")
                if test.lost:  # a test with a hole in its recording is no measurement
                    raise RuntimeError(f"the {kd} test lost {test.lost_rows} ticks: the loop's telemetry ring overwrote "
                                       "them before the server read them (the server's reader stalled for longer than "
                                       "the ring holds, telemetry_capacity; see the telemetry_lost events in the recording)")
                if kd == "spring" and fitted is not None:
                    k = fitted.parameters["k_nm_per_rad"]
                run.progress = 0.9 * (i + 1) / len(kinds)
        except _Cancelled:
            final = "cancelled"
        except Exception as exc:  # noqa: BLE001 - reported in the status
            final, run.error = "failed", f"{type(exc).__name__}: {exc}"
        self.pump.detach(buffer)
        try:  # the configuration and the sim's knobs of before, then the result
            loop.set_excitation(None)
            loop.request_config_change(restore, force=True, who="identification restore")
            if before_sim is not None:
                loop.request_sim_change(sim_base(before_sim), who="identification restore")
        except Exception as exc:  # noqa: BLE001
            final = "failed"
            run.error = (run.error + "; " if run.error else "") + f"restoring the configuration failed: {exc}"
        run.tests = [t for t, _ in results]
        run.fits = [f for _, f in results if f is not None]
        self._close(run, final)

    def _live_test(self, run: IdentificationRun, buffer: RowBuffer, kind: str, protocol: IdentificationProtocol) -> TestRun:
        loop = self.loop
        if loop.sim_snapshot() is not None:
            loop.request_sim_change(dict(protocol.sim_knobs), who=f"identification {run.run_id}")
        self.pump.pump()
        latest = buffer.latest_t_s() or (loop.telemetry.latest() or {}).get("t_s", 0.0)
        t0 = float(latest) + SETTLE_S
        start_index = buffer.count
        loop.set_excitation(protocol, t0, protocol.limits)
        end_t, last_t, last_change = t0 + protocol.duration_s, None, time.monotonic()
        stopped = None
        while True:
            if run.cancel.is_set():
                raise _Cancelled
            t = buffer.latest_t_s()
            if t is not None and t != last_t:
                last_t, last_change = t, time.monotonic()
            if t is not None and t >= end_t:
                break
            safety = loop.safety_snapshot()
            if safety["safe_state"]:
                stopped = f"{safety['cause']}: {safety['detail']}"
                break
            if time.monotonic() - last_change > STALL_S:
                raise RuntimeError(f"the loop stopped ticking during the {kind} test")
            time.sleep(0.01)
        loop.set_excitation(None)
        self.pump.pump()
        end_index = buffer.count
        rows = buffer.rows[start_index:end_index]
        rows = rows[(rows[:, _T] >= t0) & (rows[:, _T] < end_t)]
        lost = tuple((float(buffer.rows[at, _T]) if at < end_index else float("nan"), n)
                     for at, n in buffer.losses if at >= start_index)
        return TestRun(kind, protocol.as_dict(), rows.copy(), stopped, lost)

    def _finish(self, run: IdentificationRun, results: builtins.list[tuple[TestRun, FitResult | None]]) -> None:
        run.tests = [t for t, _ in results]
        run.fits = [f for _, f in results if f is not None]
        stopped = [t for t in run.tests if t.stopped]
        if stopped:
            run.error = "; ".join(f"the {t.kind} test was stopped: {t.stopped}" for t in stopped)
        self._close(run, "failed" if stopped else "done")

    def _close(self, run: IdentificationRun, final: str) -> None:
        """Write the files, then the final status (`final`; failed if writing failed): a client that
        sees the run ended finds its files complete."""
        try:
            if run.tests:
                running = self.loop.current_configs()[0].plant
                identified = None
                if final == "done":
                    from controller.parameter_sets import from_identification, from_plant

                    base = from_plant("running", running)
                    identified = from_identification("identified", combine(run.fits)["parameters"], base,
                                                     mass_kg=run.mass_kg).plant(running.ideal)
                metadata = {"kind": "identification", "run_id": run.run_id, "tests": run.kind, "engine": run.engine,
                            "protocols": run.protocols, "mass_kg": run.mass_kg, "seed": run.seed, "software": software(),
                            "start_time_utc": iso(run.started_wall)}
                sample_hz = 1.0 / self.loop.period_s
                args = (run.run_dir, metadata, run.tests, run.fits, running, identified, sample_hz)
                if self.pool is not None:
                    self.pool.result(self.pool.submit(write_outputs, *args))
                else:
                    write_outputs(*args)
        except Exception as exc:  # noqa: BLE001 - the files are part of the result
            final = "failed"
            run.error = (run.error + "; " if run.error else "") + f"writing the results: {type(exc).__name__}: {exc}"
        if final == "done":
            run.progress = 1.0
        run.current = None
        run.ended_wall = time.time()
        run.status = final
        try:
            run.write()
        except OSError as exc:
            run.status, run.error = "failed", f"status file: {exc}"


class _Cancelled(Exception):
    """The run was cancelled (internal)."""
