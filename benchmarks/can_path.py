"""CAN path: bus load of the DBC frame set, and the real loop over the cross-process emulator.

Run: python benchmarks/can_path.py [--seconds 30] [--clock-seconds 10] [--rt-priority N] [--smoke] [--out FILE]

1. Computed from hwio/powersteer.dbc (no run): frames/s and bus load of the frame set with the
   1 ms frames at 1 kHz, at 1 Mbit/s and 500 kbit/s, nominal (no stuff bits) and worst-case
   stuffing, per frame and total; the wire time of one control cycle.
2. Measured: the bike emulator (`hwio.emulator.BikeEmulator` behind
   `hwio.socketcand_server.SocketcandServerBus`) runs in a child process on 127.0.0.1; this
   process runs the server's loop on it exactly as `powersteer serve --backend can
   --can-interface socketcand --backend-option host=… --backend-option port=…` does
   (`server.lifespan.build_runner` → `LoopRunner` paced at 1 kHz → `CanBike` defaults),
   except that CanBike is handed an already open python-can socketcand client (the `bus`
   option) that timestamps every frame it passes. The primary run uses the emulator's default
   command pacing (the bars are judged on it); a second, shorter run uses its own 1 kHz clock
   (a free-running drive). Reported: frames/s per ID both ways, bus load from the frames seen
   (exact stuffed length of every frame, `hwio.frames.frame_bits`, plus nominal and worst
   case), sensor→command latency, the loop's timing, stale/CRC/counter counts.

Latency, and which clock: every sensor frame carries, in the socketcand text, the time the
emulator wrote it to its socket (its `time.time()`, µs resolution), which python-can's client
turns into `msg.timestamp`. The controller side notes, for every command it sends, the send
time (its `time.time()` as the command is handed to the socket write) and the `msg.timestamp` of the newest
Encoders frame (the frame that closes a sensor cycle) it had received, i.e. the sample the
command was computed from. The emulator child notes the time it parsed each command. Both
processes read the same kernel CLOCK_REALTIME, so on one machine the differences are valid
to a few µs; the end-to-end figure (sensor frame sent → command received, both at the
emulator) uses the emulator's clock only. Commands are matched to the emulator's receptions
by order (TCP loses and reorders nothing) and checked by their alive counter.

`--smoke` (2 s + 1 s) checks that the path still works; its figures mean nothing.
"""

from __future__ import annotations

import array
import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import can  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import Bar, finish, now_utc, parser  # noqa: E402
from hwio.frames import (  # noqa: E402
    COUNTER_BYTE,
    bus_load,
    frame_bits,
    load_database,
    nominal_frame_bits,
    worst_case_frame_bits,
)

BITRATES = (1_000_000, 500_000)
CONTROL_HZ = 1000.0
PERIOD_US = 1e6 / CONTROL_HZ
BUS_LOAD_LIMIT_PCT = 50.0
LATENCY_LIMIT_US = PERIOD_US
HOST = "127.0.0.1"
CHANNEL = "can0"

_DB = load_database()
ID_OF = {m.name: m.frame_id for m in _DB.messages}
NAME_OF = {m.frame_id: m.name for m in _DB.messages}
LENGTH_OF = {m.frame_id: m.length for m in _DB.messages}
CMD_ID = ID_OF["MotorTorqueCmd"]
ENC_ID = ID_OF["Encoders"]
RT_ID = ID_OF["RiderTorque"]


def _kbit(bitrate: int) -> str:
    return f"{bitrate // 1000}k"


def _pct(fraction: float) -> float:
    return 100.0 * fraction


def _dist_us(values: np.ndarray) -> dict[str, float | int | None]:
    if values.size == 0:
        return {"n": 0, "p50": None, "p99": None, "p999": None, "max": None, "min": None, "mean": None}
    p50, p99, p999 = np.percentile(values, [50.0, 99.0, 99.9])
    return {
        "n": int(values.size),
        "min": float(values.min()),
        "mean": float(values.mean()),
        "p50": float(p50),
        "p99": float(p99),
        "p999": float(p999),
        "max": float(values.max()),
    }


# --- 1. computed from the DBC ---------------------------------------------------------------


def computed_load() -> dict[str, Any]:
    """Per frame and total, from the DBC layout (hwio.frames.bus_load and its bit counts)."""
    per_frame: dict[str, Any] = {}
    totals = {"frames_per_s": 0.0, "bits_per_s_nominal": 0.0, "bits_per_s_worst_case": 0.0}
    reference = {b: bus_load(b, control_hz=CONTROL_HZ) for b in BITRATES}
    for name, rate in reference[BITRATES[0]].per_frame_hz.items():
        message = _DB.get_message_by_name(name)
        nominal, worst = nominal_frame_bits(message.length), worst_case_frame_bits(message.length)
        entry: dict[str, Any] = {
            "id": f"0x{message.frame_id:03X}",
            "sender": ",".join(message.senders),
            "payload_bytes": message.length,
            "frames_per_s": rate,
            "bits_nominal": nominal,
            "bits_worst_case": worst,
        }
        for bitrate in BITRATES:
            entry[f"load_pct_{_kbit(bitrate)}_nominal"] = _pct(rate * nominal / bitrate)
            entry[f"load_pct_{_kbit(bitrate)}_worst_case"] = _pct(rate * worst / bitrate)
        per_frame[name] = entry
        totals["frames_per_s"] += rate
        totals["bits_per_s_nominal"] += rate * nominal
        totals["bits_per_s_worst_case"] += rate * worst
    for bitrate in BITRATES:
        key = _kbit(bitrate)
        totals[f"load_pct_{key}_nominal"] = _pct(totals["bits_per_s_nominal"] / bitrate)
        totals[f"load_pct_{key}_worst_case"] = _pct(totals["bits_per_s_worst_case"] / bitrate)
        # cross-check against hwio.frames.bus_load itself
        assert math.isclose(reference[bitrate].nominal_fraction * 100, totals[f"load_pct_{key}_nominal"], rel_tol=1e-9)
        assert math.isclose(reference[bitrate].worst_case_fraction * 100, totals[f"load_pct_{key}_worst_case"], rel_tol=1e-9)
    # one control period on the wire: the three 1 ms frames; every 10th period also the 100 Hz ones
    fast = [n for n, e in per_frame.items() if e["frames_per_s"] >= CONTROL_HZ]
    cycle: dict[str, Any] = {}
    for label, names in (("fast_cycle", fast), ("slow_cycle", list(per_frame))):
        bits_nom = sum(per_frame[n]["bits_nominal"] for n in names)
        bits_worst = sum(per_frame[n]["bits_worst_case"] for n in names)
        cycle[label] = {"frames": names, "bits_nominal": bits_nom, "bits_worst_case": bits_worst}
        for bitrate in BITRATES:
            cycle[label][f"wire_us_{_kbit(bitrate)}_nominal"] = bits_nom / bitrate * 1e6
            cycle[label][f"wire_us_{_kbit(bitrate)}_worst_case"] = bits_worst / bitrate * 1e6
    return {"control_hz": CONTROL_HZ, "per_frame": per_frame, "total": totals, "wire_time_per_period": cycle}


# --- the emulator child -----------------------------------------------------------------------


def emulator_child(pacing: str, log_path: Path, duration_s: float, parent_pid: int, rt_priority: int | None) -> int:
    """Runs in the child process: the emulator on socketcand, noting when each command arrives."""
    from hwio.emulator import BikeEmulator
    from hwio.sim import SimBike
    from hwio.socketcand_server import SocketcandServerBus

    class TimedServerBus(SocketcandServerBus):
        """The stock server; notes the parse time (its time.time()) and counter of every command.

        The notes go into array.array buffers, which the cyclic garbage collector never walks
        (a list of tuples would make every full collection, which stops the process, longer).
        """

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            self.command_t = array.array("d")
            self.command_counter = array.array("B")
            super().__init__(*args, **kwargs)

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            msg, filtered = super()._recv_internal(timeout)
            if msg is not None and msg.arbitration_id == CMD_ID and len(msg.data) > COUNTER_BYTE:
                self.command_t.append(msg.timestamp)
                self.command_counter.append(msg.data[COUNTER_BYTE] & 0x0F)
            return msg, filtered

    if rt_priority is not None:  # the bike is its own hardware: with --rt-priority it gets it too
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        except (OSError, AttributeError, ValueError) as exc:
            print(f"emulator: SCHED_FIFO refused: {exc!r}", file=sys.stderr, flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())

    def orphan_guard() -> None:  # never outlive the benchmark, whatever killed it
        while not stop.wait(0.5):
            if os.getppid() != parent_pid:
                stop.set()

    threading.Thread(target=orphan_guard, daemon=True).start()
    sim = SimBike(mass_kg=10.0, spring="B", rider_profile="alternating_30deg")
    bus = TimedServerBus(host=HOST, port=0, channel=CHANNEL)
    print(f"emulator: socketcand on {HOST}:{bus.port} bus {CHANNEL}, pacing {pacing}", flush=True)
    emulator = BikeEmulator(bus, sim, pacing=pacing)
    try:
        emulator.run(duration_s=duration_s, stop=stop)
    finally:
        bus.shutdown()
        log_path.write_text(
            json.dumps({"pacing": pacing, "command_t": bus.command_t.tolist(), "command_counter": bus.command_counter.tolist(),
                        "counters": emulator.counters, "sim_t_s": sim.truth.t_s})
        )
    return 0


def start_emulator(
    pacing: str, log_path: Path, duration_s: float, stderr_path: Path, rt_priority: int | None
) -> tuple[subprocess.Popen[str], int]:
    command = [sys.executable, str(Path(__file__).resolve()), "--emulator-child", pacing, "--child-log", str(log_path),
               "--child-duration", str(duration_s), "--child-parent", str(os.getpid())]
    if rt_priority is not None:
        command += ["--rt-priority", str(rt_priority)]
    with open(stderr_path, "w") as err:
        process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        banner = process.stdout.readline() if process.stdout else ""
        found = re.search(r"socketcand on [\d.]+:(\d+)", banner)
        if not found:
            raise RuntimeError(f"emulator did not start: {banner!r} {stderr_path.read_text()[-2000:]}")
        return process, int(found.group(1))
    except BaseException:
        process.kill()
        process.wait(timeout=10)
        raise


def stop_emulator(process: subprocess.Popen[str]) -> None:
    if process.poll() is None:
        process.terminate()
    try:
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout=10)
    if process.stdout is not None:
        process.stdout.close()


# --- the controller side ----------------------------------------------------------------------


def timed_client_class() -> type:
    from can.interfaces.socketcand import SocketCanDaemonBus

    class TimedSocketcandClient(SocketCanDaemonBus):
        """python-can's stock socketcand client, noting every frame it passes (about a µs each).

        rx, per frame received: dequeued at (time.time()), msg.timestamp (= the emulator's send
        time), id, data (8 bytes as a little-endian integer).
        tx, per frame sent: handed to the socket at, data, the msg.timestamp of the newest
        Encoders and RiderTorque frames received before it (NaN before the first), when that
        Encoders frame was dequeued, how long the socket write took.
        The notes go into array.array buffers, which the cyclic garbage collector never walks.
        """

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            self.rx = {k: array.array(t) for k, t in (("deq", "d"), ("stamp", "d"), ("id", "l"), ("data", "Q"))}
            self.tx = {k: array.array(t) for k, t in (("sent", "d"), ("data", "Q"), ("enc_stamp", "d"), ("rt_stamp", "d"),
                                                        ("enc_deq", "d"), ("write", "d"))}
            self._enc_stamp = self._enc_deq = self._rt_stamp = math.nan
            super().__init__(*args, **kwargs)

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            msg, filtered = super()._recv_internal(timeout)
            if msg is not None:
                now = time.time()
                rx = self.rx
                rx["deq"].append(now)
                rx["stamp"].append(msg.timestamp)
                rx["id"].append(msg.arbitration_id)
                rx["data"].append(int.from_bytes(bytes(msg.data[:8]), "little"))
                if msg.arbitration_id == ENC_ID:
                    self._enc_stamp, self._enc_deq = msg.timestamp, now
                elif msg.arbitration_id == RT_ID:
                    self._rt_stamp = msg.timestamp
            return msg, filtered

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            enc_stamp, enc_deq, rt_stamp, sent = self._enc_stamp, self._enc_deq, self._rt_stamp, time.time()
            super().send(msg, timeout)
            done = time.time()
            tx = self.tx
            tx["sent"].append(sent)
            tx["data"].append(int.from_bytes(bytes(msg.data[:8]), "little"))
            tx["enc_stamp"].append(enc_stamp)
            tx["rt_stamp"].append(rt_stamp)
            tx["enc_deq"].append(enc_deq)
            tx["write"].append(done - sent)

    return TimedSocketcandClient


def _counters(backend: Any) -> dict[str, int]:
    c = asdict(backend.counters)
    extra = c.pop("extra", {})
    return {**c, **extra}


def run_loop(pacing: str, seconds: float, warmup_s: float, rt_priority: int | None, workdir: Path) -> dict[str, Any]:
    """One run of the loop against an emulator child; raw logs + runner figures."""
    from hwio.registry import open_backend
    from server.lifespan import build_runner
    from server.settings import Settings

    log_path = workdir / f"emulator_{pacing}.json"
    process, port = start_emulator(
        pacing, log_path, duration_s=seconds + warmup_s + 60.0, stderr_path=workdir / f"emulator_{pacing}.err", rt_priority=rt_priority
    )
    result: dict[str, Any] = {"pacing": pacing, "port": port}
    gc_frozen = False
    try:
        bus = timed_client_class()(channel=CHANNEL, host=HOST, port=port)
        try:
            settings = Settings(backend="can", can_interface="socketcand", can_channel=CHANNEL, viser_port=None,
                                backend_options={"host": HOST, "port": port}, rt_priority=rt_priority)
            backend = open_backend("can", interface="socketcand", channel=CHANNEL, bus=bus)
            try:
                runner = build_runner(settings, backend)
            except BaseException:
                backend.close()
                raise
            # as server.lifespan does when the settings ask for it (gc.freeze of the startup heap)
            gc_frozen = settings.gc_freeze
            if gc_frozen:
                runner.gc_pauses.freeze(collect_first=True)
            runner.start()
            try:
                # the first samples are stale (handshake quiet time): the loop latches the safe state
                time.sleep(warmup_s)
                deadline = time.monotonic() + 5.0
                while runner.reset("can_path benchmark")["safe_state"] and time.monotonic() < deadline:
                    time.sleep(0.1)
                time.sleep(0.1)
                runner.reset_timing()  # the window starts at a tick boundary
                t0 = time.time()
                counters0 = _counters(backend)
                faults0 = dict(runner.status_snapshot()["fault_counts"])
                load0 = os.getloadavg()
                time.sleep(seconds)
                t1 = time.time()
                status = runner.status_snapshot()
                counters1 = _counters(backend)
                load1 = os.getloadavg()
            finally:
                runner.stop()  # ramps to 0, closes CanBike (which does not shut down a bus it was given)
        finally:
            bus.shutdown()
    finally:
        stop_emulator(process)
    emulator = json.loads(log_path.read_text()) if log_path.exists() else None
    result.update(
        t0=t0, t1=t1, status=status, emulator=emulator,
        rx={k: np.frombuffer(v, dtype=v.typecode if v.typecode != "l" else np.int_).copy() for k, v in bus.rx.items()},
        tx={k: np.frombuffer(v, dtype=v.typecode).copy() for k, v in bus.tx.items()},
        counters={k: counters1.get(k, 0) - counters0.get(k, 0) for k in counters1},
        safe_state_entries={k: v - faults0.get(k, 0) for k, v in status["fault_counts"].items() if v - faults0.get(k, 0)},
        load_avg_1m=[round(load0[0], 2), round(load1[0], 2)],
        gc_frozen=gc_frozen,
    )
    return result


# --- analysis ---------------------------------------------------------------------------------

_bits_cache: dict[tuple[int, bytes], int] = {}


def _frame_bits(arbitration_id: int, data: bytes) -> int:
    key = (arbitration_id, data)
    bits = _bits_cache.get(key)
    if bits is None:
        bits = _bits_cache[key] = frame_bits(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
    return bits


def analyse(run: dict[str, Any]) -> dict[str, Any]:
    t0, t1 = run["t0"], run["t1"]
    window = t1 - t0
    rx, tx = run["rx"], run["tx"]
    # frames in the window: sensor frames by their send time at the emulator, commands by their send time here
    in_rx = (rx["stamp"] >= t0) & (rx["stamp"] < t1)
    in_tx = (tx["sent"] >= t0) & (tx["sent"] < t1)
    frames: dict[int, np.ndarray] = {int(arb): rx["data"][in_rx & (rx["id"] == arb)] for arb in np.unique(rx["id"][in_rx])}
    frames[CMD_ID] = tx["data"][in_tx]

    per_id: dict[str, Any] = {}
    bits_actual = 0
    bits_nominal = bits_worst = 0
    for arb in sorted(frames):
        stuffed = [_frame_bits(arb, int(d).to_bytes(LENGTH_OF.get(arb, 8), "little")) for d in frames[arb]]
        n = len(stuffed)
        actual = sum(stuffed)
        length = LENGTH_OF.get(arb, 8)
        nominal, worst = n * nominal_frame_bits(length), n * worst_case_frame_bits(length)
        bits_actual, bits_nominal, bits_worst = bits_actual + actual, bits_nominal + nominal, bits_worst + worst
        name = NAME_OF.get(arb, f"0x{arb:03X}")
        per_id[name] = {
            "id": f"0x{arb:03X}",
            "direction": "controller→bike" if arb == CMD_ID else "bike→controller",
            "frames": n,
            "frames_per_s": n / window,
            "mean_stuffed_bits": actual / n if n else None,
            "max_stuffed_bits": max(stuffed, default=None),
        }
    total_frames = sum(len(v) for v in frames.values())
    load: dict[str, Any] = {"frames_per_s": total_frames / window, "mean_stuffed_bits": bits_actual / total_frames if total_frames else None}
    for bitrate in BITRATES:
        key = _kbit(bitrate)
        load[f"load_pct_{key}_actual_stuffing"] = _pct(bits_actual / window / bitrate)
        load[f"load_pct_{key}_nominal"] = _pct(bits_nominal / window / bitrate)
        load[f"load_pct_{key}_worst_case"] = _pct(bits_worst / window / bitrate)

    # latency: each command against the newest Encoders (and RiderTorque) frame it was computed from
    sent, enc_stamp, rt_stamp, enc_deq = tx["sent"][in_tx], tx["enc_stamp"][in_tx], tx["rt_stamp"][in_tx], tx["enc_deq"][in_tx]
    ok = np.isfinite(enc_stamp)
    latency: dict[str, Any] = {
        "encoders_sent_to_command_sent_us": _dist_us((sent - enc_stamp)[ok] * 1e6),
        "rider_torque_sent_to_command_sent_us": _dist_us((sent - rt_stamp)[np.isfinite(rt_stamp)] * 1e6),
        "encoders_sent_to_dequeued_by_canbike_us": _dist_us((enc_deq - enc_stamp)[ok] * 1e6),
        "encoders_dequeued_to_command_sent_us": _dist_us((sent - enc_deq)[ok] * 1e6),
        "command_socket_write_us": _dist_us(tx["write"][in_tx] * 1e6),
        "commands_without_sample": int((~ok).sum()),
        "negative_values": int(((sent - enc_stamp)[ok] < 0).sum()),
    }
    repeated = np.concatenate([[False], enc_stamp[1:] == enc_stamp[:-1]]) if enc_stamp.size else np.zeros(0, bool)
    latency["commands_from_an_already_used_sample"] = int(repeated.sum())
    latency["commands_from_a_fresh_sample_us"] = _dist_us((sent - enc_stamp)[ok & ~repeated] * 1e6)

    # the emulator's end: match commands by order, check by alive counter
    emulator = run["emulator"]
    if emulator is not None:
        received_t = np.asarray(emulator["command_t"], dtype=float)
        received_counter = np.asarray(emulator["command_counter"], dtype=np.int64)
        n = min(received_t.size, tx["sent"].size)
        sent_counter = ((tx["data"][:n] >> np.uint64(8 * COUNTER_BYTE)) & np.uint64(0x0F)).astype(np.int64)
        counter_mismatch = int((sent_counter != received_counter[:n]).sum())
        latency["emulator_matched_commands"] = n
        latency["emulator_counter_mismatches"] = counter_mismatch
        if counter_mismatch == 0 and n:
            sel = in_tx[:n] & np.isfinite(tx["enc_stamp"][:n])
            latency["encoders_sent_to_command_received_at_emulator_us"] = _dist_us((received_t[:n] - tx["enc_stamp"][:n])[sel] * 1e6)
            latency["command_sent_to_received_at_emulator_us"] = _dist_us((received_t[:n] - tx["sent"][:n])[sel] * 1e6)

    enc_stamps = np.sort(rx["stamp"][in_rx & (rx["id"] == ENC_ID)])
    cycle_gaps = np.diff(enc_stamps) * 1e6 if enc_stamps.size > 1 else np.zeros(0)
    status = run["status"]
    timing = status["timing"]
    since = timing["since_start"]
    us = lambda d: {k: (None if v is None else v * 1e6) for k, v in d.items()}  # noqa: E731
    loop = {
        "ticks": timing["ticks"],
        "overruns": timing["overruns"],
        "overrun_fraction": timing["overrun_fraction"],
        "late_ticks": timing["late_ticks"],
        "period_us": us(since["period_s"]),
        "lateness_us": us(since["lateness_s"]),
        "compute_us": us(since["compute_s"]),
        "command_interval_us": _dist_us(np.diff(sent) * 1e6 if sent.size > 1 else np.zeros(0)),
        "rt_priority": status.get("rt_priority"),
        "gc_frozen": run["gc_frozen"],
        "gc": status.get("gc"),
        "rt_priority_refused": any(e.get("kind") == "rt_priority_unavailable" for e in status.get("events", [])),
        "note": "period/lateness/compute: the runner's own LoopTiming (histogram, ~1 % bins), reset at the window start",
    }
    emu_counters = (emulator or {}).get("counters", {})
    errors = {
        "stale_samples": run["counters"].get("stale_samples", 0),
        "bad_checksum": run["counters"].get("bad_checksum", 0),
        "bad_counter": run["counters"].get("bad_counter", 0),
        "bus_errors": run["counters"].get("bus_errors", 0),
        "recv_errors": run["counters"].get("recv_errors", 0),
        "send_errors": run["counters"].get("send_errors", 0),
        "emulator_bad_checksum": emu_counters.get("bad_checksum"),
        "emulator_bad_counter": emu_counters.get("bad_counter"),
        "emulator_send_errors": emu_counters.get("send_errors"),
        "safe_state_entries": run["safe_state_entries"],
        "safe_state_at_end": status["safety"]["safe_state"],
        "safe_state_cause_at_end": status["safety"]["cause"],
    }
    return {
        "pacing": run["pacing"],
        "window_s": window,
        "load_avg_1m_start_end": run["load_avg_1m"],
        "per_id": per_id,
        "bus_load": load,
        "sensor_cycles_per_s": enc_stamps.size / window,
        "sensor_cycle_interval_us": _dist_us(cycle_gaps),
        "latency": latency,
        "loop": loop,
        "errors": errors,
        "backend_counters": run["counters"],
    }


# --- printing ---------------------------------------------------------------------------------


def _fmt(d: dict[str, Any] | None, keys: tuple[str, ...] = ("p50", "p99", "max")) -> str:
    if not d or d.get(keys[0]) is None:
        return "—"
    return " / ".join(f"{d[k]:.0f}" for k in keys) + " µs"


def print_computed(c: dict[str, Any]) -> None:
    print(f"## computed from the DBC at {c['control_hz']:.0f} Hz (load %: nominal / worst-case stuffing)")
    print(f"  {'frame':15s} {'id':6s} {'fr/s':>6s} {'bits':>8s} {'1 Mbit/s':>14s} {'500 kbit/s':>14s}")
    rows = list(c["per_frame"].items()) + [("total", None)]
    for name, e in rows:
        e = e or c["total"]
        bits = f"{e['bits_nominal']}/{e['bits_worst_case']}" if "bits_nominal" in e else ""
        print(f"  {name:15s} {e.get('id', ''):6s} {e['frames_per_s']:6.0f} {bits:>8s} "
              f"{e['load_pct_1000k_nominal']:6.2f}/{e['load_pct_1000k_worst_case']:6.2f} "
              f"{e['load_pct_500k_nominal']:6.2f}/{e['load_pct_500k_worst_case']:6.2f}")
    for label, cyc in c["wire_time_per_period"].items():
        print(f"  wire time of a {label.replace('_', ' ')} ({len(cyc['frames'])} frames): "
              f"1 Mbit/s {cyc['wire_us_1000k_nominal']:.0f}–{cyc['wire_us_1000k_worst_case']:.0f} µs, "
              f"500 kbit/s {cyc['wire_us_500k_nominal']:.0f}–{cyc['wire_us_500k_worst_case']:.0f} µs (period {PERIOD_US:.0f} µs)")


def print_measured(m: dict[str, Any]) -> None:
    print(f"## measured, emulator pacing '{m['pacing']}', {m['window_s']:.1f} s, load average {m['load_avg_1m_start_end']}")
    for name, e in m["per_id"].items():
        print(f"  {name:15s} {e['id']} {e['direction']:16s} {e['frames_per_s']:7.1f} frames/s, stuffed {e['mean_stuffed_bits']:.1f} bits mean")
    b = m["bus_load"]
    print(f"  total {b['frames_per_s']:.0f} frames/s, mean {b['mean_stuffed_bits']:.1f} bits; load % actual / nominal / worst case: "
          f"1 Mbit/s {b['load_pct_1000k_actual_stuffing']:.2f} / {b['load_pct_1000k_nominal']:.2f} / {b['load_pct_1000k_worst_case']:.2f}, "
          f"500 kbit/s {b['load_pct_500k_actual_stuffing']:.2f} / {b['load_pct_500k_nominal']:.2f} / {b['load_pct_500k_worst_case']:.2f}")
    lat = m["latency"]
    print(f"  latency p50 / p99 / max: Encoders sent → command sent {_fmt(lat['encoders_sent_to_command_sent_us'])}"
          f" (fresh samples only {_fmt(lat['commands_from_a_fresh_sample_us'])}, {lat['commands_from_an_already_used_sample']} commands reused a sample)")
    print(f"    of which sent → dequeued by CanBike {_fmt(lat['encoders_sent_to_dequeued_by_canbike_us'])},"
          f" dequeued → command sent {_fmt(lat['encoders_dequeued_to_command_sent_us'])}, socket write {_fmt(lat['command_socket_write_us'])}")
    if "encoders_sent_to_command_received_at_emulator_us" in lat:
        print(f"    Encoders sent → command received (emulator clock) {_fmt(lat['encoders_sent_to_command_received_at_emulator_us'])},"
              f" command leg {_fmt(lat['command_sent_to_received_at_emulator_us'])}")
    lp = m["loop"]
    print(f"  loop: {lp['ticks']} ticks, {lp['overruns']} overruns ({lp['overrun_fraction']:.2%}), period {_fmt(lp['period_us'])},"
          f" lateness {_fmt(lp['lateness_us'])}, compute {_fmt(lp['compute_us'])}; sensor cycles {m['sensor_cycles_per_s']:.0f}/s")
    er = m["errors"]
    print(f"  errors: stale {er['stale_samples']}, CRC {er['bad_checksum']}, counter {er['bad_counter']}, bus {er['bus_errors']};"
          f" emulator CRC {er['emulator_bad_checksum']}, counter {er['emulator_bad_counter']}; safe-state entries {er['safe_state_entries']}")


# --- main -------------------------------------------------------------------------------------


def main() -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="measured window, command-paced emulator (bars), s")
    ap.add_argument("--clock-seconds", type=float, default=10.0, help="measured window, clock-paced emulator (0 = skip), s")
    ap.add_argument("--rt-priority", type=int, default=None, help="SCHED_FIFO priority of the loop thread (as `serve --rt-priority`) and of the emulator child")
    ap.add_argument("--emulator-child", choices=("command", "clock"), default=None, help="(internal) run as the emulator child")
    ap.add_argument("--child-log", type=Path, default=None, help="(internal)")
    ap.add_argument("--child-duration", type=float, default=None, help="(internal)")
    ap.add_argument("--child-parent", type=int, default=None, help="(internal)")
    args = ap.parse_args()
    if args.emulator_child:
        return emulator_child(args.emulator_child, args.child_log, args.child_duration, args.child_parent, args.rt_priority)
    # python-can's socketcand client warns whenever a TCP read splits a frame's text; harmless here
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)

    started = now_utc()
    seconds = 2.0 if args.smoke else args.seconds
    clock_seconds = (1.0 if args.clock_seconds > 0 else 0.0) if args.smoke else args.clock_seconds
    warmup_s = 0.5 if args.smoke else 1.0
    computed = computed_load()
    print_computed(computed)

    runs: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="can_path_") as tmp:
        for pacing, secs in (("command", seconds), ("clock", clock_seconds)):
            if secs <= 0:
                continue
            runs[pacing] = analyse(run_loop(pacing, secs, warmup_s, args.rt_priority, Path(tmp)))
            print_measured(runs[pacing])

    primary = runs["command"]
    # the DBC rates at the measured mean stuffed length of each frame
    per_frame_measured_bits = {name: e["mean_stuffed_bits"] for name, e in primary["per_id"].items()}
    dbc_bits = sum(e["frames_per_s"] * per_frame_measured_bits.get(name, e["bits_worst_case"]) for name, e in computed["per_frame"].items())
    computed["total"]["bits_per_s_measured_stuffing"] = dbc_bits
    for bitrate in BITRATES:
        computed["total"][f"load_pct_{_kbit(bitrate)}_measured_stuffing"] = _pct(dbc_bits / bitrate)
    t = computed["total"]
    fits = {
        "worst_case_pct": t["load_pct_500k_worst_case"],
        "below_100_pct_worst_case": t["load_pct_500k_worst_case"] < 100.0,
        "within_50_pct_bar": t["load_pct_500k_worst_case"] <= BUS_LOAD_LIMIT_PCT,
        "slow_cycle_fits_one_period_worst_case": computed["wire_time_per_period"]["slow_cycle"]["wire_us_500k_worst_case"] <= PERIOD_US,
    }
    print(f"## DBC rates × measured stuffing: 1 Mbit/s {t['load_pct_1000k_measured_stuffing']:.2f} %, 500 kbit/s {t['load_pct_500k_measured_stuffing']:.2f} %")
    print(f"## 500 kbit/s: worst case {fits['worst_case_pct']:.1f} % — below 100 %: {fits['below_100_pct_worst_case']}, "
          f"within the 50 % bar: {fits['within_50_pct_bar']}, a 5-frame cycle within one period: {fits['slow_cycle_fits_one_period_worst_case']}")

    load_bar = max(t["load_pct_1000k_worst_case"], primary["bus_load"]["load_pct_1000k_worst_case"])
    latency_p99 = primary["latency"]["encoders_sent_to_command_sent_us"]["p99"]
    bars = [
        Bar("bus load at 1 Mbit/s (worst-case stuffing)", load_bar, BUS_LOAD_LIMIT_PCT, "<=", "%"),
        Bar("sensor→command latency p99", latency_p99, LATENCY_LIMIT_US, "<=", "µs"),
    ]
    figures = {
        "computed": computed,
        "measured": primary,
        "measured_clock_paced": runs.get("clock"),
        "bus_load_500k": fits,
        "summary": {
            "computed_load_pct_1000k_nominal": t["load_pct_1000k_nominal"],
            "computed_load_pct_1000k_worst_case": t["load_pct_1000k_worst_case"],
            "computed_load_pct_500k_nominal": t["load_pct_500k_nominal"],
            "computed_load_pct_500k_worst_case": t["load_pct_500k_worst_case"],
            "measured_frames_per_s": primary["bus_load"]["frames_per_s"],
            "measured_load_pct_1000k_actual_stuffing": primary["bus_load"]["load_pct_1000k_actual_stuffing"],
            "measured_load_pct_1000k_worst_case": primary["bus_load"]["load_pct_1000k_worst_case"],
            "measured_load_pct_500k_actual_stuffing": primary["bus_load"]["load_pct_500k_actual_stuffing"],
            "measured_load_pct_500k_worst_case": primary["bus_load"]["load_pct_500k_worst_case"],
            "latency_us": primary["latency"]["encoders_sent_to_command_sent_us"],
            "latency_end_to_end_us": primary["latency"].get("encoders_sent_to_command_received_at_emulator_us"),
            "latency_clock_paced_us": (runs.get("clock") or {}).get("latency", {}).get("encoders_sent_to_command_sent_us"),
            "loop_overrun_fraction": primary["loop"]["overrun_fraction"],
            "loop_period_p99_us": primary["loop"]["period_us"]["p99"],
        },
    }
    parameters = {
        "seconds": seconds,
        "clock_seconds": clock_seconds,
        "warmup_s": warmup_s,
        "rt_priority": args.rt_priority,
        "control_hz": CONTROL_HZ,
        "bitrates": list(BITRATES),
        "emulator": "hwio.emulator.BikeEmulator on hwio.socketcand_server.SocketcandServerBus, child process, 127.0.0.1, "
                    "SimBike mass 10 kg, spring B, alternating_30deg",
        "controller": "server.lifespan.build_runner(Settings(backend='can', can_interface='socketcand')) → LoopRunner 1 kHz → "
                      "CanBike defaults (rx_wait 2 ms, stale 5 ms) on python-can's socketcand client",
    }
    notes = [
        "Latency: 'Encoders sent → command sent' = the controller's time.time() when the command is handed to the socket write minus the "
        "msg.timestamp of the newest Encoders frame received before it (python-can's socketcand client takes msg.timestamp from the "
        "frame text, i.e. the emulator's time.time() when it wrote the frame). Both processes read the same kernel CLOCK_REALTIME; "
        "on one machine the difference is valid to a few µs. The end-to-end figure (Encoders sent → command received) is on the "
        "emulator's clock only; commands are matched by order and checked by alive counter.",
        "Command pacing (the bars): the emulator publishes cycle k+1 as soon as it has command k, so the sample waits in the socket "
        "until the loop's next 1 ms deadline; the latency is ≈ one period minus the round trip, an artefact of the lock-step "
        "emulator (a tick that finds no reply waits up to rx_wait_s = 2 ms in read(), so an emulator hiccup becomes an overrun). "
        "Clock pacing (a free-running drive, no bar): the drive's and the loop's deadlines are independent, so a sample waits for "
        "the loop's next deadline for a time set by the phase between the two. Both processes use the same clock here, so that "
        "phase is fixed per run by the start times (run-to-run p50 anywhere in 0…1 period); two real crystals drift, the phase "
        "sweeps the whole period and the p99 tends to one period plus read/compute. A loop woken by the Encoders frame instead of "
        "its own deadline would see only the 'dequeued → command sent' part.",
        "Measured bus load: every frame in the window (sensor frames by their emulator send time, commands by their send time), "
        "with the exact stuffed length of each frame (hwio.frames.frame_bits: bit stuffing over SOF…CRC with the real CRC-15), "
        "and also at nominal (111 bit) and worst-case (135 bit) length. The bus-load bar takes the larger of the DBC-computed "
        "and the measured worst case. Transmission time only: no arbitration wait, error frames or retransmissions.",
        "500 kbit/s doubles every load (same bits); see figures.bus_load_500k.",
        "The loop is the server's LoopRunner with normal scheduling unless --rt-priority; the machine is shared, see load averages.",
    ]
    finish("can_path", args, parameters, figures, bars, notes, started)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
