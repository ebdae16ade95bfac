"""The live runner: conditions run on the live loop, in real time (the view follows), recorded, analysed.

The only runner for the real bike, and the one for a simulated run asked with "realtime": true.
It drives the loop process only through the `LoopClient`'s public requests — the same path as
PATCH /api/config and /api/sim:

    1. open a `Recorder` (MCAP + CSV) in the run's directory, attach it and an in-memory
       `RowBuffer` to the telemetry pump (which reads the loop's shared ring; nothing runs in the
       loop process), subscribe to config/sim/event notifications (recorded as they happen)
    2. per condition: set the sim knobs (mass, rider starting at a sim time t0 just ahead, extra
       knobs), then the controller configuration; wait until the recorded backend time reaches
       t0 + duration_s
    3. detach, restore the configuration, sim knobs and pacing of before the run; close the
       recorder; analyse (summaries, verdicts, comparison PNG, frequency response)

On a backend without sim knobs (the CAN bike) step 2 only changes the controller: the rider is a
person and the mass is a label. A run on the live simulated bike starts from the state the demo is
in (its history matters: a law switched on while the bar moves can find a limit cycle a start from
rest does not); for results that depend on the spec alone use the batch runner (server.experiments.pooled).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Callable

import numpy as np

from controller.conditions import HOLD_S, LAW_LEAD_S, ConditionSpec
from controller.telemetry import FIELDS
from server.errors import Refused
from server.experiments.analysis import comparison_png, condition_summary, frequency_response_result, verdicts
from server.experiments.can_log import CanFrameLog
from server.experiments.runs import FRF_FILE, PNG_FILE, ExperimentRun, recording_stats, table_row
from server.loop.changes import CONFIG_FIELDS, PARAMETER_SET
from server.loop.client import LoopClient
from server.loop.pump import TelemetryPump
from server.recording.recorder import Recorder

STALL_S = 10.0
"""Abort an experiment whose recorded time does not advance for this long (wall, s)."""
RESTORE_KEYS = tuple(k for k in CONFIG_FIELDS if k != "sample_hz")
"""What a run puts back: every settable field (the rate is fixed while running)."""


def restore_changes(loop: LoopClient, prev_config: dict[str, Any]) -> dict[str, Any]:
    """The change that puts back `prev_config` (a GET /api/config body taken before a run) and the
    model running now (call it before the run changes anything): every settable field, and the model
    itself as it is — its seven values, and its name if it has one (a parameter set, Table I), else
    none (a set edited by a spring change, `parameter_set` null) — so a run that switched springs
    leaves neither an identified bike's model with spring A's k nor an edited model with a set's
    name. The model carries its k, so `spring` is not sent; the target is put back by its fields."""
    changes = {k: prev_config[k] for k in RESTORE_KEYS if k in prev_config and k != "spring"}
    return {**changes, PARAMETER_SET: loop.current_configs()[0].plant}
_N = len(FIELDS)
_T = FIELDS.index("t_s")


class RowBuffer:
    """Every tick of a run in memory (preallocated numpy rows), filled by the telemetry pump.

    Past `capacity` rows are counted in `dropped`, never stored; rows the loop's ring lost
    before the pump read them are counted in `lost_rows`, each hole in `losses` as (the buffer
    position of the first row after it, rows lost). Readers look at `rows[:count]`.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.rows = np.full((capacity, _N), np.nan)
        self.count = 0
        self.dropped = 0
        self.lost_rows = 0
        self.losses: list[tuple[int, int]] = []

    def offer_rows(self, rows: np.ndarray, first_index: int) -> None:
        """Store a block of ticks ((n, len(FIELDS)), FIELDS order). The pump's call."""
        n = min(len(rows), self.capacity - self.count)
        self.rows[self.count:self.count + n] = rows[:n]
        self.count += n
        self.dropped += len(rows) - n

    def lost(self, n_rows: int, at_index: int) -> None:
        """The pump's call: `n_rows` ticks before ring index `at_index` were overwritten unread."""
        self.lost_rows += n_rows
        self.losses.append((self.count, n_rows))

    def latest_t_s(self) -> float | None:
        """Backend time of the newest stored row, s (None before the first)."""
        n = self.count
        if n == 0:
            return None
        t = float(self.rows[n - 1, _T])
        return t if t == t else None


@dataclass
class Segment:
    """One condition's rows in the buffer and its timing."""

    spec: ConditionSpec
    t0_s: float
    start: int
    end: int = -1
    config: Any = None
    """The AssistConfig in force during the condition."""
    late_s: float = 0.0
    """How long after t0 the condition's configuration was in force, s (0 = before the rider started)."""


@dataclass
class LiveState:
    """The live runner's part of a run (`ExperimentRun.detail`)."""

    buffer: RowBuffer
    segments: list[Segment] = field(default_factory=list)
    sim_before: dict[str, Any] | None = None


class LiveRunner:
    """Runs an experiment on the live loop (module docstring).

    Args:
        loop: the loop client. pump: the telemetry pump feeding the recorder and the buffer.
        recorder_options: extra keyword options for each `Recorder` (tests: a tiny queue).
        can_channel: the CAN channel name written into can.asc (CAN backend), None: no raw log.
    """

    def __init__(self, loop: LoopClient, pump: TelemetryPump, *, recorder_options: dict[str, Any] | None = None,
                 can_channel: str | None = None) -> None:
        self.loop = loop
        self.pump = pump
        self.recorder_options = dict(recorder_options or {})
        self.can_channel = can_channel
        self.sample_hz = 1.0 / loop.period_s

    @property
    def has_sim(self) -> bool:
        return self.loop.sim_snapshot() is not None

    def run(self, run: ExperimentRun, metadata: dict[str, Any]) -> None:
        """The run's thread body: every condition, the restore, the analysis; the status at the end."""
        loop = self.loop
        prev_config = loop.config_snapshot()
        restore = restore_changes(loop, prev_config)
        prev_sim = loop.sim_snapshot()
        prev_free = loop.free_run
        total_s = sum(s.duration_s + HOLD_S + 2.0 for s in run.specs)
        state = LiveState(RowBuffer(int(total_s * self.sample_hz) + 1000), sim_before=prev_sim)
        run.detail = state
        can_log: CanFrameLog | None = None
        unsubscribe: Callable[[], None] | None = None
        attached: list[Any] = []
        try:
            run.realtime_effective = loop.set_free_run(not run.realtime) is False
            run.write_status()
            run.recorder = Recorder(run.run_dir, {**metadata, "realtime": run.realtime_effective}, **self.recorder_options)
            run.recorder.start()
            rec = run.recorder

            def on_notice(kind: str, payload: dict[str, Any]) -> None:
                if kind == "event":
                    rec.event(payload.get("sample_t_s"), str(payload.get("kind")), str(payload.get("cause")),
                              str(payload.get("detail")), wall_time_s=payload.get("t"))
                elif kind == "config":
                    rec.config(None, payload)
                elif kind == "sim":
                    rec.event(None, "sim_config", "experiment", json.dumps(payload, default=str))

            unsubscribe = loop.subscribe(on_notice)
            rec.config(None, loop.config_snapshot())
            if self.can_channel is not None:
                can_log = CanFrameLog(loop.shm.frames, run.run_dir, channel=self.can_channel)
            for sink in (rec, state.buffer):
                self.pump.attach(sink)
                attached.append(sink)
            for i, spec in enumerate(run.specs):
                if run.cancel.is_set():
                    break
                run.current = i
                self._run_condition(run, state, i, spec)
            run.status = "cancelled" if run.cancel.is_set() else "analysing"
        except Exception as exc:  # noqa: BLE001 - reported in the status, the config is still restored
            run.status = "failed"
            run.add_error(f"{type(exc).__name__}: {exc}")
        finally:
            self.pump.pump()  # what the loop wrote up to now reaches the recorder before it closes
            for sink in attached:
                self.pump.detach(sink)
            if unsubscribe is not None:
                unsubscribe()
            restore_error = self._restore(prev_config, restore, prev_sim, prev_free)
            if restore_error:
                run.add_error(restore_error)
            if can_log is not None:
                counts = can_log.stop()
                if run.recorder is not None:
                    run.recorder.event(None, "can_log_closed", "can", json.dumps(counts))
            failed = close_recorder(run)
            try:
                run.summary = self._analyse(run, state)
            except Exception as exc:  # noqa: BLE001
                failed = True
                run.add_error(f"analysis failed: {exc!r}")
            # a condition without its samples is not a result, whatever else went well
            empty = [c["name"] for c in (run.summary or {}).get("conditions", []) if c.get("error")]
            if empty and run.status not in ("cancelled", "failed"):
                failed = True
                run.add_error(f"condition(s) {empty}: no samples recorded in the analysed window")
            finish(run, failed)

    def _run_condition(self, run: ExperimentRun, state: LiveState, index: int, spec: ConditionSpec) -> None:
        loop, buf, rec = self.loop, state.buffer, run.recorder
        assert rec is not None
        latest = buf.latest_t_s()
        if latest is None:
            row = loop.telemetry.latest()
            latest = row["t_s"] if row is not None else 0.0
        simulated = self.has_sim
        # Protocol of a condition (sim; controller.conditions.HOLD_S, LAW_LEAD_S): assist off, new
        # load and a rider holding the bar still at the profile's start until t0; the law switched
        # on LAW_LEAD_S before t0; the profile from t0.
        # Changes take a request round trip each and a config change discretises the filters and
        # checks stability (tens of ms): the loop is paced while they happen, or free-running sim
        # time would run seconds ahead meanwhile.
        free = loop.free_run
        loop.set_free_run(False)
        loop.request_config_change({"assist_mode": "off"}, force=run.force, who=f"experiment {run.run_id}")
        self.pump.pump()
        if simulated:
            latest = buf.latest_t_s() or latest
        t0 = latest + (HOLD_S if simulated else 0.0)
        segment = Segment(spec, t0, buf.count)
        state.segments.append(segment)
        rec.event(None, "condition_start", spec.name, json.dumps({"index": index, "t0_s": t0, **spec.as_dict()}, default=str))
        if simulated:
            loop.request_sim_change(self._sim_changes(spec, t0, state), who=f"experiment {run.run_id}")
            # the loop paces itself at t0 − LAW_LEAD_S, however late this thread wakes up
            loop.set_free_run(free, until_t_s=t0 - LAW_LEAD_S)
            self._wait_until(run, buf, t0 - LAW_LEAD_S, spec)
            loop.set_free_run(False)
        loop.request_config_change(spec.config_changes(), force=run.force, who=f"experiment {run.run_id}")
        segment.config = loop.current_configs()[0]
        self.pump.pump()
        applied_t = buf.latest_t_s()
        segment.late_s = max(0.0, (applied_t or t0) - t0) if simulated else 0.0
        if segment.late_s > 0.0:
            rec.event(None, "condition_late_start", spec.name, f"law in force {segment.late_s:.3f} s after t0")
        if spec.excitation is not None and spec.injection == "assist":
            loop.set_excitation(spec.excitation, t0)
        # paced again at the end by the loop itself, so the next condition starts where this one ended
        loop.set_free_run(free, until_t_s=t0 + spec.duration_s if simulated else None)
        n = len(run.specs)
        start_t = t0 - (HOLD_S if simulated else 0.0)

        def progress(t: float) -> None:
            span = spec.duration_s + (t0 - start_t)
            run.progress = (index + min(max((t - start_t) / span, 0.0), 1.0)) / n

        try:
            self._wait_until(run, buf, t0 + spec.duration_s, spec, progress)
        finally:
            loop.set_excitation(None)
        segment.end = buf.count
        rec.event(None, "condition_end", spec.name, json.dumps({"index": index, "cancelled": run.cancel.is_set()}))
        run.progress = (index + 1) / n

    def _wait_until(self, run: ExperimentRun, buf: RowBuffer, t_end: float, spec: ConditionSpec,
                    progress: Callable[[float], None] | None = None) -> None:
        """Wait until the recorded backend time reaches t_end (s), the run is cancelled, or the loop stalls."""
        last_t, last_change = buf.latest_t_s(), time.monotonic()
        while not run.cancel.is_set():
            t = buf.latest_t_s()
            if t is not None and t != last_t:
                last_t, last_change = t, time.monotonic()
            if t is not None and t >= t_end:
                return
            if time.monotonic() - last_change > STALL_S or not self.loop.alive:
                raise RuntimeError(f"the loop stopped ticking during condition {spec.name}")
            if progress is not None and t is not None:
                progress(t)
            time.sleep(0.005)

    def _sim_changes(self, spec: ConditionSpec, t0_s: float, state: LiveState) -> dict[str, Any]:
        """The full sim knob set of a condition: the knobs in force before the run, overlaid with the
        condition's (nested groups merged), the rider started at t0_s."""
        base = sim_base(state.sim_before or {})
        changes = spec.sim_changes()
        for key, value in changes.items():
            if isinstance(value, dict) and isinstance(base.get(key), dict) and key != "rider_params":
                base[key] = {**base[key], **value}
            else:
                base[key] = value
        base["rider_params"] = {**dict(changes.get("rider_params", {})), "t0_s": t0_s}
        return base

    def _restore(self, prev_config: dict[str, Any], restore: dict[str, Any], prev_sim: dict[str, Any] | None,
                 prev_free: bool) -> str | None:
        """Put back the configuration, sim knobs and pacing of before the run; an error text or None."""
        errors: list[str] = []
        changes = restore
        force = bool(prev_config.get("forced_unstable")) or prev_config.get("stable") is False
        steps: list[tuple[str, Callable[[], Any]]] = [
            ("the excitation", lambda: self.loop.set_excitation(None)),
            ("the configuration", lambda: self.loop.request_config_change(changes, force=force, who="experiment restore")),
        ]
        if prev_sim is not None:
            steps.append(("the sim", lambda: self.loop.request_sim_change(sim_base(prev_sim), who="experiment restore")))
        steps.append(("the pacing", lambda: self.loop.set_free_run(prev_free)))
        for what, step in steps:
            try:
                step()
            except Refused as exc:
                errors.append(f"restoring {what} failed: {exc.detail}")
        return "; ".join(errors) or None

    def _analyse(self, run: ExperimentRun, state: LiveState) -> dict[str, Any] | None:
        buf = state.buffer
        if not state.segments:
            return None
        rows = buf.rows[: buf.count]
        simulated = self.has_sim
        conditions: list[dict[str, Any]] = []
        plots: list[tuple[str, np.ndarray, float]] = []
        for seg in state.segments:
            end = seg.end if seg.end >= 0 else buf.count
            part = rows[seg.start:end]
            summary = condition_summary(seg.spec, part, seg.t0_s, simulated=simulated)
            summary["t0_s"] = seg.t0_s
            summary["mass_applied"] = simulated
            summary["late_start_s"] = seg.late_s
            conditions.append(summary)
            plots.append((seg.spec.label, part[part[:, _T] >= seg.t0_s], seg.t0_s))
            if seg.spec.excitation is not None and part.shape[0] > 0 and seg.config is not None:
                frf = frequency_response_result(seg.spec, part, seg.t0_s, seg.config)
                (run.run_dir / FRF_FILE).write_text(json.dumps(frf, allow_nan=False))
                summary["frequency_response_band"] = frf["band"] | {"f_hz": None}
        comparison_png(run.run_dir / PNG_FILE, plots)
        return {
            "conditions": conditions,
            "verdicts": verdicts(conditions),
            "table": [table_row(c) for c in conditions],
            "recording": recording_stats(run.recorder),
            "buffer_dropped": buf.dropped,
            "realtime": run.realtime_effective,
            "backend": self.loop.backend_name,
            "mass_is_label": not simulated,
        }


def sim_base(snapshot: dict[str, Any]) -> dict[str, Any]:
    """Sim knobs of a sim snapshot that configure() accepts (sample_hz cannot change; the truth is derived)."""
    return {k: (dict(v) if isinstance(v, dict) else v) for k, v in snapshot.items() if k not in ("sample_hz", "truth")}


def close_recorder(run: ExperimentRun) -> bool:
    """Close the run's recorder; True when the recording failed (an error while writing or closing,
    ticks or events dropped because the writer fell behind, or ticks the loop's telemetry ring
    overwrote before the pump read them)."""
    rec = run.recorder
    if rec is None:
        return False
    try:
        rec.close()
    except Exception as exc:  # noqa: BLE001 - the run is reported failed with the reason
        run.add_error(f"recording: {exc}")
        return True
    st = rec.stats
    if st.error:
        run.add_error(f"recording: {st.error}")
        return True
    if st.overflow_count or st.events_dropped:  # the file misses ticks: not a complete recording
        run.add_error(f"recording: {st.overflow_count} ticks and {st.events_dropped} events dropped "
                      "(the writer fell behind; see the recorder_overflow events in the file)")
        return True
    if st.rows_lost:  # a hole in the file: not a complete recording either
        run.add_error(f"recording: {st.rows_lost} ticks lost: the loop's telemetry ring overwrote them before the "
                      "server read them (the server's reader stalled for longer than the ring holds, "
                      "telemetry_capacity; see the telemetry_lost events in the file)")
        return True
    return False


def finish(run: ExperimentRun, failed: bool) -> None:
    """The final status (failed if anything of the recording or the analysis failed) and experiment.json."""
    if failed:
        run.status = "failed"
    elif run.status == "analysing":
        run.status = "done"
        run.progress = 1.0
    run.current = None
    run.ended_wall = time.time()
    try:
        run.write_status()
    except OSError as exc:
        run.add_error(f"status file: {exc}")
        if run.status == "done":
            run.status = "failed"
