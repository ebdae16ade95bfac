"""The shared memory between the loop process and the server: a reader racing the writer.

The writer runs in a process of its own (as the loop does) and writes as fast as it can into
small rings, so it laps the reader all the time; this process reads concurrently and checks
every row, event and snapshot it gets against what the writer must have written there. A torn
record (half old, half new) would fail those checks; lapped records must be dropped, never
returned.
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from controller.loop import Event
from controller.telemetry import FIELDS, N_FIELDS, TelemetryRing
from server.loop.shm import LoopShm, ShmLayout
from tests.server.processes import REPO

LAYOUT = ShmLayout(telemetry_rows=64, timing_ticks=128, event_slots=8, snapshot_bytes=4096, frame_slots=16)

WRITER = """
import sys, math
from controller.loop import Event
from server.loop.shm import LoopShm, ShmLayout
layout = ShmLayout(telemetry_rows=64, timing_ticks=128, event_slots=8, snapshot_bytes=4096, frame_slots=16)
shm = LoopShm.attach(sys.argv[1], layout, 1e-3)
n = int(sys.argv[2])
for i in range(n):
    # every field of row i is a function of i: a reader can tell exactly what belongs there
    shm.telemetry.append(tuple(float(i) + k / 16.0 for k in range(%d)))
    if i %% 7 == 0:
        shm.events.append(Event(float(i), "probe", "test", "x" * (i %% 300), float(i)))
        shm.snapshot.write({"i": i, "pad": [i] * (i %% 200)})
    if i %% 5 == 0:
        shm.frames.append(float(i), i %% 2048, bytes([i %% 256] * 8), 0)
shm.live[0] = n
shm.close()
""" % N_FIELDS  # noqa: UP031 - the writer's source is %-formatted (its own % are escaped as %%)


def _expected_rows(first: int, n: int) -> np.ndarray:
    idx = np.arange(first, first + n, dtype=float)[:, None]
    return idx + np.arange(N_FIELDS)[None, :] / 16.0


def test_a_reader_racing_the_writer_never_sees_a_torn_record() -> None:
    shm = LoopShm.create(LAYOUT, 1e-3)
    n = 200_000
    writer = subprocess.Popen([sys.executable, "-c", WRITER, shm.name, str(n)], cwd=REPO)
    rows_checked = events_checked = snapshots_checked = frames_checked = 0
    lapped = 0
    try:
        event_index = frame_index = 0
        deadline = time.monotonic() + 120.0
        while writer.poll() is None and time.monotonic() < deadline:
            window = shm.telemetry.last(40)
            if window is not None:
                block = window.array()
                np.testing.assert_array_equal(block, _expected_rows(window.first_index, len(window)))
                rows_checked += len(window)
                lapped += int(len(window) < 40 and window.first_index > 0)
            events, event_index, _ = shm.events.since(event_index)
            for ev in events:
                i = int(ev["t"])
                assert i % 7 == 0 and ev["detail"] == "x" * (i % 300) and ev["sample_t_s"] == float(i)
                events_checked += 1
            doc = shm.snapshot.read()
            if doc is not None:
                assert doc["pad"] == [doc["i"]] * (doc["i"] % 200)
                snapshots_checked += 1
            frames, frame_index, _ = shm.frames.since(frame_index)
            for rec in frames:
                i = int(rec["t"])
                assert int(rec["arbitration_id"]) == i % 2048 and bytes(rec["data"]) == bytes([i % 256] * 8)
                frames_checked += 1
        assert writer.wait(30) == 0
    finally:
        if writer.poll() is None:
            writer.kill()
        final = shm.telemetry.last(64)
        shm.close()
    assert final is not None and final.first_index + len(final) == n
    # the race really happened: many checks while the writer lapped the 64-row ring thousands of times
    assert rows_checked > 10_000 and events_checked > 10 and snapshots_checked > 100 and frames_checked > 10
    assert lapped > 0 or rows_checked > 100_000


def test_rows_keep_their_values_and_none_becomes_nan() -> None:
    ring = TelemetryRing(8)
    rows = [tuple(float(i * 10 + k) if k != 3 else None for k in range(N_FIELDS)) for i in range(20)]
    for row in rows:
        ring.append(row)
    assert ring.count == 20
    window = ring.since(0)
    assert window is not None and window.first_index == 13  # capacity − 1 rows are safe to read
    block = window.array()
    assert np.isnan(block[:, 3]).all()
    np.testing.assert_array_equal(block[:, 0], [i * 10.0 for i in range(13, 20)])
    assert ring.latest() == {name: (float(190 + k) if k != 3 else pytest.approx(float("nan"), nan_ok=True))
                             for k, name in enumerate(FIELDS)}
    assert ring.since(25) is None and ring.last(0) is None


def test_a_restarted_writer_continues_the_counts() -> None:
    shm = LoopShm.create(LAYOUT, 1e-3)
    try:
        shm.telemetry.append((1.0,) * N_FIELDS)
        shm.events.append(Event(1.0, "k", "c", "d"))
        again = LoopShm.attach(shm.name, LAYOUT, 1e-3)  # as a new loop process attaches
        again.telemetry.append((2.0,) * N_FIELDS)
        again.events.append(Event(2.0, "k", "c", "d"))
        again.close()
        assert shm.telemetry.count == 2 and shm.events.count == 2
        window = shm.telemetry.since(0)
        assert window is not None and list(window.data["t_s"]) == [1.0, 2.0]
    finally:
        shm.close()
    buffer = bytearray(TelemetryRing.nbytes(8))
    TelemetryRing(8, buffer)
    with pytest.raises(ValueError):
        TelemetryRing(4, buffer, attach=True)  # not the ring that was written there
