"""An experiment on the CAN backend (the loop process's CanBike over socketcand, the emulator in a
process of its own): the mass is a label, the run is recorded, and the raw CAN traffic of both
directions lands in can.asc, copied from the loop's frame ring."""

from __future__ import annotations

import time
from pathlib import Path

import can

from tests.server.conftest import start_server, test_settings
from tests.server.processes import EmulatorProcess, wait_for


def test_can_experiment_records_raw_frames(tmp_path: Path) -> None:
    emulator = EmulatorProcess(pacing="clock")
    try:  # a server that fails to start must not leave the emulator running
        live, stop = start_server(test_settings(backend="can", can_interface="socketcand", can_channel="can0",
                                                backend_options=emulator.backend_options(), data_dir=tmp_path,
                                                token="can-token"))
    except BaseException:
        emulator.stop()
        raise
    try:
        c = live.client
        wait_for(lambda: c.post("/api/reset", headers=live.auth()).json()["safe_state"] is False, 10.0, "leave the safe state", 0.05)
        body_in = {"custom": {"mass_kg": 12.5, "assist_mode": "dob", "duration_s": 3.0}, "realtime": False}
        r = c.post("/api/experiments", json=body_in, headers=live.auth())
        assert r.status_code == 202, r.text
        assert c.post("/api/experiments", json={"condition": "frf"}, headers=live.auth()).status_code == 422  # needs the sim, busy or not
        deadline = time.monotonic() + 60
        while (body := c.get(r.headers["Location"]).json())["status"] not in ("done", "failed", "cancelled"):
            assert time.monotonic() < deadline, body
            time.sleep(0.05)
        assert body["status"] == "done", body.get("error")  # the whole body is cut in pytest's report
        assert body["realtime"] is True  # hardware is never free-run
        summary = body["summary"]
        assert summary["mass_is_label"] is True and summary["conditions"][0]["mass_kg"] == 12.5
        n = summary["conditions"][0]["n_samples"]
        assert n > 0
        frames = list(can.LogReader(tmp_path / body["id"] / "can.asc"))
        ids = {f.arbitration_id for f in frames}
        directions = {f.is_rx for f in frames}
        assert ids >= {0x80, 0x100, 0x101, 0x102, 0x103}  # the loop's commands and every sensor frame of the bike
        assert directions == {True, False}
        # about one command and three sensor frames per tick recorded: nothing of the run's traffic is missing
        assert len(frames) >= 3 * n
    finally:
        stop()
        emulator.stop()
