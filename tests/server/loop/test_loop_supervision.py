"""The loop process's wait between ticks (`server.loop.process._Supervision.idle`), driven by hand:
an e-stop that arrives in the wait — on the command channel or on the e-stop port's wire — writes
0 N·m to the drive at once (not a period later) and is answered with the first safe tick.

No process: a real LoopEngine on the fake bike, a real Pipe and a real wire (socketpair)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from multiprocessing import Pipe
from typing import Any

import pytest

from controller.assist import AssistConfig, AssistController, AssistMode
from controller.limiter import LimiterConfig
from controller.loop import LoopCore
from server.loop import estop_wire
from server.loop import messages as m
from server.loop.engine import LoopEngine
from server.loop.process import LoopOptions, LoopSpec, _Supervision
from server.loop.shm import LoopShm, ShmLayout
from tests.server.fake_backends import FakeBike

PERIOD_S = 1e-3


@pytest.fixture
def rig() -> Iterator[dict[str, Any]]:
    shm = LoopShm.create(ShmLayout(telemetry_rows=1024), PERIOD_S)
    bike = FakeBike()
    config = AssistConfig(mode=AssistMode.PROPORTIONAL, proportional_gain=0.5)
    core = LoopCore(config, LimiterConfig())
    engine = LoopEngine(bike, core, shm, 1.0 / PERIOD_S)
    server_end, loop_end = Pipe()
    wire_loop, wire_port = estop_wire.pair()
    spec = LoopSpec(options=LoopOptions(backend="fake", backend_options={}, sample_hz=1.0 / PERIOD_S),
                    config=AssistController(config).prepare(config), limits=LimiterConfig(), shm_name=shm.name,
                    parent_pid=0, estop_fd=wire_loop.detach())
    sup = _Supervision(spec, loop_end, engine)
    try:
        yield {"sup": sup, "engine": engine, "bike": bike, "server": server_end, "wire": wire_port}
    finally:
        wire_port.close()
        server_end.close()
        engine.close()
        shm.close()


def _ticks(engine: LoopEngine, n: int) -> None:
    for _ in range(n):
        sample, error = engine.read()
        engine.update_and_write(sample, error, dt_s=PERIOD_S, gap_s=None, supervisor_age_s=None, heartbeat_age_s=None)


def test_an_estop_on_the_wire_in_the_wait_writes_zero_at_once(rig: dict[str, Any]) -> None:
    engine, bike, sup = rig["engine"], rig["bike"], rig["sup"]
    _ticks(engine, 50)
    assert bike.writes[-1] != 0.0 and not engine.core.safety.latched  # assisting
    writes, ticks = len(bike.writes), engine.ticks
    rig["wire"].send(estop_wire.encode_request(7, "pedal"))
    before = time.monotonic()
    sup.idle(0.05)
    written = time.monotonic()
    assert engine.core.safety.latched and engine.core.safety.detail == "pedal"
    assert len(bike.writes) == writes + 1 and bike.writes[-1] == 0.0  # written in the wait
    assert engine.ticks == ticks  # no tick ran
    rig["wire"].setblocking(False)
    with pytest.raises(BlockingIOError):
        rig["wire"].recv(64)  # not answered before the tick's row exists
    _ticks(engine, 1)
    sup.acknowledge_written()
    assert bike.writes[-1] == 0.0  # the tick it names writes 0 too
    answer = estop_wire.decode_answer(rig["wire"].recv(64))
    assert answer is not None and answer[:2] == (7, ticks) and before <= answer[2] <= written  # the moment of the first write


def test_an_estop_on_the_channel_in_the_wait_writes_zero_at_once(rig: dict[str, Any]) -> None:
    engine, bike, sup = rig["engine"], rig["bike"], rig["sup"]
    _ticks(engine, 50)
    writes, ticks = len(bike.writes), engine.ticks
    rig["server"].send(m.Command(3, m.Estop("operator")))
    sup.idle(0.05)
    written = time.monotonic()
    assert engine.core.safety.latched and bike.writes[-1] == 0.0 and len(bike.writes) == writes + 1
    assert not rig["server"].poll(0)
    _ticks(engine, 1)
    sup.acknowledge_written()
    ack = rig["server"].recv()
    assert isinstance(ack, m.Ack) and ack.seq == 3 and ack.tick == ticks and ack.error is None and ack.mono_s <= written


def test_an_estop_taken_at_a_ticks_start_is_answered_after_that_ticks_write(rig: dict[str, Any]) -> None:
    engine, bike, sup = rig["engine"], rig["bike"], rig["sup"]
    _ticks(engine, 50)
    writes = len(bike.writes)
    rig["wire"].send(estop_wire.encode_request(9, "late in the wait"))
    sup.take_commands()  # a tick's start
    assert engine.core.safety.latched and len(bike.writes) == writes  # nothing written yet…
    _ticks(engine, 1)
    sup.acknowledge_written()
    answer = estop_wire.decode_answer(rig["wire"].recv(64))
    assert answer is not None and answer[:2] == (9, engine.ticks - 1) and bike.writes[-1] == 0.0  # …its tick wrote 0


def test_the_wire_closing_changes_nothing_for_the_loop(rig: dict[str, Any]) -> None:
    engine, sup = rig["engine"], rig["sup"]
    _ticks(engine, 5)
    rig["wire"].close()
    sup.idle(0.01)
    sup.take_commands()
    assert sup.wire is not None and not sup.wire.open
    assert not engine.core.safety.latched and sup.gone is None
    _ticks(engine, 5)
