"""Regression tests for the safety review: e-stop racing a reset, the assist-path excitation
under the limiter, limits changed during the safe-state ramp, a NaN angle that a backend failed
to flag, a change that timed out never applied late, a reset during shutdown (the last two on a real
loop process, the reset landing on ticks the test chooses)."""

from __future__ import annotations

import json
import math
import time
from concurrent.futures import Future
from pathlib import Path

import pytest

from controller.assist import AssistConfig
from controller.limiter import LimiterConfig, TorqueLimiter
from controller.loop import LoopCore, SafeCause, TickInputs
from controller.sample import Health, SensorSample
from server.errors import LoopUnavailable
from server.loop import messages as m
from server.loop.client import LoopClient
from server.loop.process import LoopOptions
from server.loop.process import MAX_COMMANDS_PER_TICK
from tests.server.fake_backends import FAKE
from tests.server.processes import wait_for

DT = 1e-3


def _sample(k: int, theta: float = 0.05, health: Health = Health.OK) -> SensorSample:
    return SensorSample(t_s=k * DT, theta_h_rad=theta, theta_m_rad=theta, rider_torque_nm=0.5, health=health)


def _core(limits: LimiterConfig | None = None) -> LoopCore:
    return LoopCore(AssistConfig(mode="proportional", proportional_gain=6.0), limits or LimiterConfig(max_abs_nm=5.0))


def test_estop_after_a_pending_reset_is_not_cleared_by_it() -> None:
    core = _core()
    for k in range(50):
        core.tick(_sample(k), TickInputs(wall_t=0.0, dt_s=DT))
    core.request_reset("client A")  # e.g. an operator clearing an old fault…
    core.estop("client B")           # …while another stops the bike within the same tick
    for k in range(50, 120):
        result = core.tick(_sample(k), TickInputs(wall_t=0.0, dt_s=DT))
    assert core.safety.latched and core.safety.cause is SafeCause.ESTOP
    assert result.applied_nm == 0.0
    core.request_reset("client A, after the stop")  # a reset issued after it does leave it
    core.tick(_sample(200), TickInputs(wall_t=0.0, dt_s=DT))
    assert not core.safety.latched


def test_excitation_goes_through_the_limiter_and_the_ramp_starts_from_what_was_written() -> None:
    limits = LimiterConfig(max_abs_nm=5.0, max_slew_nm_per_s=200.0, safe_ramp_s=0.05)
    core = LoopCore(AssistConfig(mode="off"), limits)
    written = []
    for k in range(400):
        extra = 5.0 * math.sin(2 * math.pi * 80.0 * k * DT)  # far faster than the slew limit allows
        if k == 300:
            core.enter_safe_state(SafeCause.HW_FAULT, "test", 0.0, None)  # a fault ramps (an e-stop cuts)
        written.append(core.tick(_sample(k), TickInputs(wall_t=0.0, dt_s=DT, extra_torque_nm=extra)).applied_nm)
    steps = [abs(b - a) for a, b in zip(written, written[1:])]
    assert max(steps[:299]) <= 200.0 * DT + 1e-9  # slew limit holds with the excitation on
    after = written[300:]
    assert all(abs(b) <= abs(a) + 1e-12 for a, b in zip([written[299]] + after, after))  # monotone to 0
    assert all(v * written[299] >= 0.0 for v in after)  # no sign flip on entering the safe state
    assert after[int(0.05 / DT)] == 0.0


def test_nonfinite_excitation_enters_the_safe_state() -> None:
    core = LoopCore(AssistConfig(mode="off"), LimiterConfig())
    core.tick(_sample(0), TickInputs(wall_t=0.0, dt_s=DT, extra_torque_nm=math.nan))
    assert core.safety.latched and core.safety.cause is SafeCause.NONFINITE


@pytest.mark.parametrize("new_max_abs, new_slew", [(2.0, 200.0), (11.9, 1.0)])
def test_lowering_limits_mid_ramp_never_stretches_it(new_max_abs: float, new_slew: float) -> None:
    limiter = TorqueLimiter(LimiterConfig(max_abs_nm=20.0, max_slew_nm_per_s=1e5, safe_ramp_s=0.05))
    limiter.step(20.0, DT)  # at the limit
    ticks = 0
    out = limiter.step(0.0, DT, safe=True)
    limiter.reconfigure(LimiterConfig(max_abs_nm=new_max_abs, max_slew_nm_per_s=new_slew, safe_ramp_s=0.05))
    while out.applied_nm != 0.0:
        out = limiter.step(0.0, DT, safe=True)
        ticks += 1
        assert ticks < 1000
    assert (ticks + 1) * DT <= 0.05 + 1e-9


def test_nan_angle_with_ok_health_is_implausible() -> None:
    core = _core()
    core.tick(_sample(0), TickInputs(wall_t=0.0, dt_s=DT))
    core.tick(_sample(1, theta=math.nan), TickInputs(wall_t=0.0, dt_s=DT))
    assert core.safety.latched and core.safety.cause is SafeCause.IMPLAUSIBLE


def _client(tmp_path: Path, config: AssistConfig, limits: LimiterConfig) -> LoopClient:
    client = LoopClient(LoopOptions(backend=FAKE, backend_options={"report_path": str(tmp_path / "report.json")},
                                    rt_priority=None), config, limits)
    client.start()
    return client


def _stalled(client: LoopClient, quiet_s: float, timeout_s: float = 10.0) -> None:
    """Return once the loop has written no telemetry row for `quiet_s` (it is stuck in a read)."""
    deadline = time.monotonic() + timeout_s
    last, since = client.telemetry.count, time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.002)
        count = client.telemetry.count
        if count != last:
            last, since = count, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
    raise AssertionError("the loop did not stall")


def test_a_change_that_timed_out_is_never_applied_late(tmp_path: Path) -> None:
    """The command carries a deadline: a loop that takes it later (here: stalled 0.5 s in read())
    answers "expired" and changes nothing, so the refusal the caller got is true."""
    client = _client(tmp_path, AssistConfig(), LimiterConfig(max_abs_nm=5.0))
    try:
        wait_for(lambda: client.telemetry.count > 100, 10.0, "ticking")
        before = client.config_snapshot()
        client.request_sim_change({"stall_read_s": 0.5})  # the next read() hangs, like a stuck adapter
        # The loop takes commands in its wait before a tick too: send the change only once the
        # stall has begun (no new row for 50 ms), or the loop may apply it before its next read.
        _stalled(client, quiet_s=0.05)
        with pytest.raises(LoopUnavailable) as refused:
            client.request_config_change({"torque_limit_nm": 2.0}, timeout_s=0.1)
        assert "nothing was changed" in str(refused.value.detail)
        count = client.telemetry.count
        wait_for(lambda: client.telemetry.count > count + 60, 10.0, "ticking again")
        assert client.status_snapshot()["loop_config"]["torque_limit_nm"] == 5.0  # not applied once it woke up
        assert client.config_snapshot() == before
    finally:
        client.stop()


def _held(client: LoopClient, gate: Path) -> float:
    """Hold the loop in its next read() (FakeBike's hold_reads_path); the torque it holds, N·m."""
    gate.touch()
    client.request_sim_change({"hold_reads_path": str(gate)})
    marker = gate.with_name(gate.name + ".held")
    wait_for(marker.exists, 10.0, "the loop held in read()")
    torque = float(json.loads(marker.read_text())["torque_nm"])
    marker.unlink()
    return torque


@pytest.mark.parametrize("ticks_after_stop", [0, 1])
def test_reset_during_shutdown_does_not_hold_the_torque(tmp_path: Path, ticks_after_stop: int) -> None:
    """A reset taken while the loop stops — on the very tick it takes the Stop, or on the next tick
    of the shutdown ramp — does not undo the shutdown. Deterministic: the loop is held in read()
    while the Stop, MAX_COMMANDS_PER_TICK − 1 heartbeats (for the next tick) and the Reset are
    queued, so the loop takes the Reset exactly `ticks_after_stop` ticks after the Stop."""
    client = _client(tmp_path, AssistConfig(mode="proportional", proportional_gain=4.0), LimiterConfig(max_abs_nm=5.0))
    gate = tmp_path / "hold"
    try:
        wait_for(lambda: client.telemetry.count > 300, 10.0, "ticking")
        while abs(held := _held(client, gate)) < 1.0:  # a ramp of at least 5 ticks (200 N·m/s): else retry
            gate.unlink()
        seq = next(client._seq)
        reset_ack: Future[m.Ack] = Future()
        client._pending[seq] = reset_ack
        fillers = [m.Heartbeat(None)] * ((MAX_COMMANDS_PER_TICK - 1) if ticks_after_stop else 0)
        with client._send_lock:  # one contiguous run on the channel, in this order
            for message in (m.Stop("test shutdown"), *fillers, m.Command(seq, m.Reset("a late client"), None)):
                client._conn.send(message)
        gate.unlink()  # release: the loop takes the queued messages, MAX_COMMANDS_PER_TICK a tick
        ack = reset_ack.result(10.0)
        assert ack.error is None  # the reset was taken (and overruled), not refused
    finally:
        gate.unlink(missing_ok=True)
        client.stop()
    kinds = [e["kind"] for e in client.events.recent(50)]
    shutdown = max(i for i, k in enumerate(kinds) if k == "safe_state_entered")
    assert client.events.recent(50)[shutdown]["cause"] == "shutdown"
    assert "safe_state_reset" not in kinds[shutdown:]  # the late reset did not undo the shutdown stop
    ramp = [abs(v) for v in json.loads((tmp_path / "report.json").read_text())["writes"]]
    start = max(i for i, v in enumerate(ramp) if v == abs(held))  # the last write before the hold
    after = ramp[start + 1:]  # the held tick's own write, then the shutdown ramp
    assert after[-1] == 0.0 and len(after) >= 3
    assert all(b <= a + 1e-12 for a, b in zip(after, after[1:]))  # from the Stop on the torque only falls
    assert len(after) <= int(0.05 / DT) + 2  # within the safe ramp
