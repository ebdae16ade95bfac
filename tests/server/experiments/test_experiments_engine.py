"""The experiment engine against a real loop process (LoopClient over the real SimBike) and the
telemetry pump: overflow accounting, the pump's sinks, free-run switching, conditions, the rider shift."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.assist import AssistConfig
from controller.conditions import SLALOM_SPEED_M_S, ChirpExcitation, custom_condition, named_condition, torque_chirp
from controller.limiter import LimiterConfig
from controller.telemetry import COLUMN, N_FIELDS
from hwio.rider import Rider, RiderImpedance
from hwio.sim import SimBike
from server.errors import Invalid
from server.experiments.analysis import verdicts
from server.experiments.engine import ExperimentManager
from server.experiments.live import RowBuffer
from server.loop.client import LoopClient
from server.loop.process import LoopOptions
from server.loop.pump import TelemetryPump
from server.recording.mcap import read_mcap
from tests.server.fake_backends import NO_KNOBS


@dataclass
class Loop:
    client: LoopClient
    pump: TelemetryPump


def _loop(backend: str = "sim", **options: Any) -> Loop:
    backend_options = {"mass_kg": 10.0} if backend == "sim" else {}
    client = LoopClient(LoopOptions(backend=backend, backend_options=backend_options, rt_priority=None, **options),
                        AssistConfig(), LimiterConfig())
    client.start()
    pump = TelemetryPump(client.telemetry)
    pump.start()
    return Loop(client, pump)


@pytest.fixture()
def loop() -> Iterator[Loop]:
    rig = _loop()
    try:
        yield rig
    finally:
        rig.pump.stop()
        rig.client.stop()


def _wait_ticks(client: LoopClient, n: int) -> None:
    target = client.telemetry.count + n
    deadline = time.monotonic() + 20
    while client.telemetry.count < target:
        assert time.monotonic() < deadline
        time.sleep(0.005)


def test_recorder_overflow_is_counted_and_reported(loop: Loop, tmp_path: Path) -> None:
    # a tiny hand-over queue and a writer that sleeps 0.3 s: the free-running loop must overflow it
    manager = ExperimentManager(loop.client, loop.pump, tmp_path,
                                recorder_options={"queue_rows": 50, "poll_s": 0.3, "max_batch": 10})
    run = manager.start([named_condition("1", duration_s=3.0)], kind="condition", realtime=False)
    body = manager.wait(run.run_id, 60)
    assert body is not None and body["status"] == "failed", body  # a recording with holes is no good run
    assert "ticks and 0 events dropped" in body["error"]
    rec = body["summary"]["recording"]
    assert rec["overflow_count"] > 0
    assert rec["rows_offered"] == rec["rows_written"] + rec["overflow_count"]
    assert body["recording"]["overflow_count"] == rec["overflow_count"]  # also in the status
    buffer = run.detail.buffer  # the in-memory copy the analysis used is complete
    assert buffer.count == rec["rows_offered"] and buffer.dropped == 0
    mcap = read_mcap(tmp_path / run.run_id / "run.mcap")
    assert mcap.rows.shape[0] == rec["rows_written"]
    assert any(e["kind"] == "recorder_overflow" for e in mcap.events)


def test_the_pump_detaches_a_failing_sink_and_free_run_switches(loop: Loop) -> None:
    class Seen:
        def __init__(self) -> None:
            self.blocks: list[tuple[np.ndarray, int]] = []

        def offer_rows(self, rows: np.ndarray, first_index: int) -> None:
            self.blocks.append((rows, first_index))

        def lost(self, n_rows: int, at_index: int) -> None:
            raise AssertionError("nothing may be lost here")

    class Bad(Seen):
        def offer_rows(self, rows: np.ndarray, first_index: int) -> None:
            raise RuntimeError("boom")

    seen, bad = Seen(), Bad()
    first = loop.pump.attach(seen)
    loop.pump.attach(bad)
    _wait_ticks(loop.client, 50)
    loop.pump.pump()
    loop.pump.detach(seen)
    n = sum(len(b) for b, _ in seen.blocks)
    _wait_ticks(loop.client, 20)
    loop.pump.pump()
    assert sum(len(b) for b, _ in seen.blocks) == n >= 50
    assert loop.pump.sink_errors == 1
    # contiguous blocks from the attach index on, each row complete
    assert seen.blocks[0][1] == first
    assert all(b[1] + len(b[0]) == c[1] for b, c in zip(seen.blocks, seen.blocks[1:]))
    assert all(rows.shape[1] == N_FIELDS for rows, _ in seen.blocks)
    assert loop.client.set_free_run(True) is True
    _wait_ticks(loop.client, 200)
    assert loop.client.status_snapshot()["free_run"] is True
    assert loop.client.set_free_run(False) is False
    _wait_ticks(loop.client, 5)  # paced again and still ticking


def test_row_buffer_counts_drops_and_losses() -> None:
    buf = RowBuffer(3)
    rows = np.zeros((5, N_FIELDS))
    rows[:, COLUMN["t_s"]] = np.arange(5.0)
    rows[:, [COLUMN["theta_h_rad"], COLUMN["roll_rad"], COLUMN["roll_rate_rad_s"]]] = np.nan
    buf.offer_rows(rows[:2], 0)
    buf.lost(7, 9)
    buf.offer_rows(rows[2:], 9)
    assert buf.count == 3 and buf.dropped == 2 and buf.lost_rows == 7 and buf.latest_t_s() == 2.0
    assert buf.losses == [(2, 7)]  # the hole sits before the third stored row
    assert math.isnan(buf.rows[0, COLUMN["theta_h_rad"]])


def test_conditions_definitions() -> None:
    c1, c2, c3 = (named_condition(n) for n in ("1", "2", "3"))
    assert (c1.mass_kg, c1.assist_mode, c2.mass_kg, c2.assist_mode, c3.mass_kg, c3.assist_mode) == (0.0, "off", 10.0, "off", 10.0, "dob")
    assert c1.paper_range_nm == (-3.0, 4.0) and c2.paper_range_nm == (-3.0, 6.0)
    assert named_condition("3", assist_mode="proportional", proportional_gain=1.0).config_changes() == \
        {"assist_mode": "proportional", "proportional_gain": 1.0}
    with pytest.raises(ValueError):
        named_condition("2", assist_mode="dob")
    with pytest.raises(ValueError):
        named_condition("7")
    frf = named_condition("frf")
    assert frf.sim_only and frf.sim_changes()["dry_friction_scale"] == 0.0 and frf.rider_profile == "torque_chirp"
    assert named_condition("slalom").sim_changes()["ground"] == {"speed_m_s": SLALOM_SPEED_M_S}
    custom = custom_condition(mass_kg=5.0, assist_mode="dob", omega_c_hz=4.0, duration_s=3.0)
    assert custom.settle_s == 1.5 and custom.config_changes()["omega_c_hz"] == 4.0
    with pytest.raises(ValueError):
        ChirpExcitation(f0_hz=2.0, f1_hz=1.0)


def test_torque_chirp_sweeps_and_the_rider_shift() -> None:
    exc = ChirpExcitation(amplitude_nm=0.1, f0_hz=0.5, f1_hz=4.0, period_s=8.0, ramp_s=0.0, amplitude_exponent=0.0)
    t = np.arange(0.0, 8.0, 1e-3)
    x = np.array([torque_chirp(v, **exc.params()) for v in t])
    assert np.max(np.abs(x)) <= 0.1 + 1e-12 and np.max(np.abs(x)) > 0.099
    # zero crossings get denser: the frequency rises over the sweep
    crossings = np.nonzero(np.diff(np.sign(x)))[0]
    first, last = np.diff(crossings[:4]).mean(), np.diff(crossings[-4:]).mean()
    assert first > 5 * last
    assert torque_chirp(-1.0) == 0.0
    # t0_s shifts any profile: nothing before it, the profile from it on
    shifted = Rider("torque_chirp", {**exc.params(), "t0_s": 100.0}, RiderImpedance())
    assert shifted.torque(99.0, 0.0, 0.0) == 0.0
    assert shifted.torque(100.0 + 1.234, 0.0, 0.0) == pytest.approx(torque_chirp(1.234, **exc.params()))
    aim = Rider("sine", {"amplitude_deg": 10.0, "freq_hz": 1.0, "t0_s": 50.0}, RiderImpedance())
    assert aim.aim_rad(10.0) == 0.0 and aim.aim_rad(50.25) == pytest.approx(math.radians(10.0))
    bike = SimBike(mass_kg=10.0, rider_profile="torque_chirp", rider_params=exc.params())
    assert bike.sim_config.rider_profile == "torque_chirp"


def test_verdict_rules() -> None:
    rows = [
        {"name": "1", "rider_torque_range_nm": [-2.9, 3.9]},
        {"name": "2", "rider_torque_range_nm": [-4.2, 6.2]},
        {"name": "3", "rider_torque_range_nm": [-6.0, 5.9]},
    ]
    v = verdicts(rows)
    assert [x["ok"] for x in v] == [True, False, False]
    v = verdicts([rows[0], {"name": "3", "rider_torque_range_nm": [-2.1, 3.5]}])
    assert v[1]["ok"] and "simulated condition 1" in v[1]["rule"]


def test_without_sim_knobs_mass_is_a_label_and_frf_is_refused(tmp_path: Path) -> None:
    from controller.conditions import named_condition as nc

    rig = _loop(NO_KNOBS, watchdog_s=1.0)
    try:
        assert rig.client.sim_snapshot() is None
        manager = ExperimentManager(rig.client, rig.pump, tmp_path)
        with pytest.raises(Invalid):
            manager.start([nc("frf")], kind="condition")
        manager.check([nc("frf_assist")], force=False)  # the assist-path FRF needs no sim knobs
        run = manager.start([nc("3", duration_s=1.0)], kind="condition", realtime=False)
        body = manager.wait(run.run_id, 30)
        assert body is not None and body["status"] == "done", body
        assert body["realtime"] is True  # a hardware backend cannot free-run
        cond = body["summary"]["conditions"][0]
        assert body["summary"]["mass_is_label"] is True and cond["mass_applied"] is False
        assert cond["mass_kg"] == 10.0  # the stated label
        assert cond["tracking_error_deg"] is None  # a person's aim is unknown
        assert cond["roll_rms_deg"] is None  # no IMU: null, never a made-up number
        assert rig.client.config_snapshot()["assist_mode"] == AssistConfig().mode.value  # restored
    finally:
        rig.pump.stop()
        rig.client.stop()


def test_assist_path_frf_matches_the_model(loop: Loop, tmp_path: Path) -> None:
    """The chirp added to T_M by the loop (set_excitation; hands off the bar, friction and scrub off):
    measured θ_H/d within 1.5 dB and 15° of the model's θ_H/d at every point of 0.3…4 Hz with
    coherence > 0.9; the excitation is removed afterwards."""
    import json

    manager = ExperimentManager(loop.client, loop.pump, tmp_path)
    run = manager.start([named_condition("frf_assist")], kind="condition", realtime=False)
    body = manager.wait(run.run_id, 120)
    assert body is not None and body["status"] == "done", body
    _wait_ticks(loop.client, 60)
    assert loop.client.status_snapshot()["excitation_active"] is False  # removed afterwards, in the loop process
    assert loop.client.config_snapshot()["assist_mode"] == AssistConfig().mode.value
    d = json.loads((tmp_path / run.run_id / "frequency_response.json").read_text())
    assert d["injection"] == "assist"
    f = np.array(d["f_hz"])
    coh = np.array(d["measured"]["coherence"], dtype=float)
    band = (f >= 0.3) & (f <= 4.0) & (coh > 0.9)
    assert band.sum() >= 20
    dm = np.array(d["measured"]["mag_db"], dtype=float)[band] - np.array(d["model"]["mag_db"], dtype=float)[band]
    dp = np.array(d["measured"]["phase_deg"], dtype=float)[band] - np.array(d["model"]["phase_deg"], dtype=float)[band]
    assert np.max(np.abs(dm)) < 1.5 and np.max(np.abs(dp)) < 15.0
