"""An experiment on the CAN backend (real CanBike on a python-can `virtual` bus, real emulator):
the mass is a label, the run is recorded, and the raw CAN traffic of both directions lands in can.asc."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import can

from hwio.emulator import BikeEmulator
from hwio.sim import SimBike
from tests.server.conftest import start_server, test_settings


def test_can_experiment_records_raw_frames(tmp_path: Path) -> None:
    channel = f"powersteer-exp-{uuid.uuid4().hex[:8]}"
    live, stop = start_server(test_settings(backend="can", can_interface="virtual", can_channel=channel, data_dir=tmp_path))
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    emulator = BikeEmulator(emulator_bus, SimBike(mass_kg=10.0), pacing="command")
    try:
        c = live.client
        emulator.start()
        deadline = time.monotonic() + 15
        body_in = {"custom": {"mass_kg": 12.5, "assist_mode": "dob", "duration_s": 1.0}, "realtime": False}
        while True:
            # On a loaded machine a scheduling stall > 5 ms can latch "stale" again between the
            # reset and the request (409: in the safe state); that is the safety working, so retry.
            while c.post("/api/reset").json()["safe_state"]:
                assert time.monotonic() < deadline, "could not leave the safe state"
                time.sleep(0.05)
            r = c.post("/api/experiments", json=body_in)
            if r.status_code != 409 or "safe state" not in r.text or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert r.status_code == 202, r.text
        assert c.post("/api/experiments", json={"condition": "frf"}).status_code == 422  # needs the sim, busy or not
        while (body := c.get(r.headers["Location"]).json())["status"] not in ("done", "failed", "cancelled"):
            assert time.monotonic() < deadline + 30, body
            time.sleep(0.05)
        assert body["status"] == "done", body
        assert body["realtime"] is True  # hardware is never free-run
        summary = body["summary"]
        assert summary["mass_is_label"] is True and summary["conditions"][0]["mass_kg"] == 12.5
        assert summary["conditions"][0]["n_samples"] > 300
        frames = list(can.LogReader(tmp_path / body["id"] / "can.asc"))
        ids = {f.arbitration_id for f in frames}
        assert len(frames) > 300 and len(ids) >= 2  # sensor frames from the bike and the loop's commands
    finally:
        emulator.stop()
        emulator_bus.shutdown()
        stop()
