"""CAN path: bus load of the DBC frame set, and `powersteer serve --backend can` over the emulator under load.

    python benchmarks/can_path.py [--seconds 600] [--rate 50] [--view-clients 2] [--emulator-rt-priority 60]

1. Computed from hwio/powersteer.dbc (no run): frames/s and bus load of the frame set with the
   1 ms frames at 1 kHz, at 1 Mbit/s and 500 kbit/s, nominal (no stuff bits) and worst-case
   stuffing, per frame and total; the wire time of one control cycle.
2. Measured, as shipped: the bike emulator in a process of its own (benchmarks/can_emulator.py:
   `python -m hwio.emulator --pacing clock --rt-priority 60` with a frame log; its own 1 kHz clock,
   SCHED_FIFO where permitted) serving socketcand on 127.0.0.1, and `python -m server.cli serve
   --backend can --can-interface socketcand --can-channel can0 --backend-option host=127.0.0.1
   --backend-option port=P` (the loop process woken by the Encoders frame, SCHED_FIFO 50 where
   permitted), under the benchmark load (50 requests/s + 2 view clients, benchmarks/serve_load.py)
   for --seconds (the issue's 10 minutes), measured from a timing reset after the server left its
   start-up safe state (it starts latched: no frames yet). While it runs this process reads the
   loop's shared memory every 0.5 s: the raw CAN frames in and out (the frame ring the loop's
   CanBike tap fills) and the loop's per-tick timing (its LoopTiming ring).

Reported: safe-state entries (bar: none) and the loop's sensor gaps (GET /api/status); the
distribution of sensor-frame gaps as the loop sees them — per tick the age of the sample it read
(the frame pacer's lateness: from the emulator's send stamp of the newest Encoders/RiderTorque
frame to read() returning), the interval between wake-ups, and the stale episodes classified by
the server's SensorGapPolicy (hold ≤ hold_s < ramp ≤ latch_s < latch), with the emulator's own
send intervals beside them (a gap that starts at the source); sensor→command latency three ways:
the loop's own latency_s (sample age at read + read → command written), the frame ring's
Encoders sent → command sent (the loop's time.time() after the socket write), and, at the
emulator alone, Encoders sent → command received (its clock only; commands matched to the ring's
by payload sequence); the drive's own command timeouts (20 ms without a command); bus load from
the frames of the window's first 10 s. Both processes' stamps are CLOCK_REALTIME (time.time())
of one machine; the loop's timing is CLOCK_MONOTONIC.

`--smoke` (a few seconds) checks that the path still works; its figures mean nothing.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from benchmarks.can_analysis import align, counts_over, dist_us, gap_episodes, measured_bus_load, newest_stamp_before
from benchmarks.common import REPO, Bar, finish, now_utc, parser
from benchmarks.serve_load import LoadSpec, offered_load
from server.process_sessions import ServerProcess
from hwio.can_backend import CanBike
from hwio.frames import bus_load, load_database, nominal_frame_bits, worst_case_frame_bits
from server.loop.shm import FRAME_TX, LoopShm

BITRATES = (1_000_000, 500_000)
CONTROL_HZ = 1000.0
PERIOD_S = 1.0 / CONTROL_HZ
PERIOD_US = 1e6 / CONTROL_HZ
BUS_LOAD_LIMIT_PCT = 50.0
LATENCY_LIMIT_US = PERIOD_US
BUS_LOAD_SLICE_S = 10.0
"""Measured bus load: the frames of the window's first this many seconds (exact stuffing costs ~30 µs a frame)."""
GAP_THRESHOLDS_S = (0.0015, 0.002, 0.004, 0.010, 0.020)
"""Tail counts at: CanBike's stale limit, two periods, hold_s, 10 ms, latch_s (the shipped defaults)."""
STALE_AFTER_S = float(inspect.signature(CanBike).parameters["stale_after_s"].default)
"""A sample older than this is STALE (CanBike's default, which the server uses)."""
SAMPLE_EVERY_S = 0.5

_DB = load_database()
ID_OF = {m.name: m.frame_id for m in _DB.messages}
NAME_OF = {m.frame_id: m.name for m in _DB.messages}
LENGTH_OF = {m.frame_id: m.length for m in _DB.messages}
CMD_ID = ID_OF["MotorTorqueCmd"]
ENC_ID = ID_OF["Encoders"]


def _kbit(bitrate: int) -> str:
    return f"{bitrate // 1000}k"


def _pct(fraction: float) -> float:
    return 100.0 * fraction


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



# --- 2. measured: the emulator and the server ------------------------------------------------


class Emulator:
    """benchmarks/can_emulator.py in a session of its own; `stop()` ends it and loads its frame log."""

    def __init__(self, work: Path, seconds: float, rt_priority: int | None) -> None:
        self.log = work / "emulator.npz"
        self.err = open(work / "emulator.err", "w")
        cmd = [sys.executable, "-m", "benchmarks.can_emulator", "--log", str(self.log), "--seconds", str(seconds)]
        if rt_priority is not None:
            cmd += ["--rt-priority", str(rt_priority)]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=self.err, text=True, start_new_session=True)
        assert self.proc.stdout is not None
        banner = self.proc.stdout.readline()
        found = re.search(r"socketcand on [\d.]+:(\d+)", banner)
        if not found:
            self.stop()
            raise RuntimeError(f"emulator did not start: {banner!r} {(work / 'emulator.err').read_text()[-2000:]}")
        self.port = int(found.group(1))

    def stop(self) -> dict[str, Any] | None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.err.close()
        if not self.log.exists():
            return None
        with np.load(self.log) as z:
            return {k: z[k] for k in z.files}


class ShmSampler(threading.Thread):
    """Reads the loop's frame ring and timing ring every SAMPLE_EVERY_S, keeping every frame and tick.

    Frames: t (rx: the emulator's send stamp; tx: the loop's time.time() after the write), id, TX
    flag, payload (uint64), and for a command the stamp of the newest Encoders frame before it in
    the ring (the sample it was computed from). Ticks: the LoopTiming ring's rows (t monotonic,
    period, lateness, compute, latency, missed); the newest row of each read is left for the next
    (the loop may be writing it).
    """

    def __init__(self, shm: LoopShm) -> None:
        super().__init__(daemon=True, name="shm-sampler")
        self.shm = shm
        self.frame_index = shm.frames.count  # from now: what went before the sampler started is not counted as lost
        self.frames_lost = 0
        self._enc_carry = math.nan
        self._chunks: dict[str, list[np.ndarray]] = {k: [] for k in ("t", "id", "tx", "data", "enc_t")}
        self._ticks: list[np.ndarray] = []
        self._last_tick_t = -math.inf
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.wait(SAMPLE_EVERY_S):
            self.sample()

    def sample(self) -> None:
        block, self.frame_index, lost = self.shm.frames.since(self.frame_index)
        self.frames_lost += lost
        if block.size:
            ids = block["arbitration_id"].astype(np.int64)
            tx = (block["flags"] & FRAME_TX) != 0
            enc_t, self._enc_carry = newest_stamp_before(~tx & (ids == ENC_ID), block["t"], self._enc_carry)
            for key, value in (("t", block["t"]), ("id", ids), ("tx", tx), ("enc_t", enc_t),
                               ("data", np.ascontiguousarray(block["data"]).view("<u8").ravel())):
                self._chunks[key].append(np.array(value))
        ring = self.shm.timing.recent_ticks()  # columns: controller.timing.RING_COLUMNS
        rows = ring[np.isfinite(ring[:, 0]) & (ring[:, 0] > self._last_tick_t)]
        if rows.shape[0] > 1:
            rows = rows[:-1]  # the newest may be half written
            self._ticks.append(rows)
            self._last_tick_t = float(rows[-1, 0])

    def finish(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Stop sampling (after one last read); everything read, frames by column and ticks as rows."""
        if not self._done.is_set():
            self._done.set()
            self.join(5.0)
            self.sample()
        frames = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in self._chunks.items()}
        ticks = np.concatenate(self._ticks) if self._ticks else np.zeros((0, 6))
        return frames, ticks


def _delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: v - before.get(k, 0) for k, v in after.items() if v - before.get(k, 0)}


def run_measured(seconds: float, spec: LoadSpec, emulator_rt: int | None, work: Path) -> dict[str, Any]:
    """The emulator, the server on it, the load; raw frames, ticks and the status at both ends."""
    emulator = Emulator(work, seconds + 600.0, emulator_rt)
    server = None
    sampler = None
    marks: dict[str, Any] = {}
    try:
        server = ServerProcess(["--backend", "can", "--can-interface", "socketcand", "--can-channel", "can0",
                                "--backend-option", "host=127.0.0.1", "--backend-option", f"port={emulator.port}"], work)
        sampler = ShmSampler(server.shm())
        sampler.start()
        startup = server.assist()

        async def begin(http: Any) -> None:
            marks.update(status0=(await http.post("/api/status/timing/reset")).json(), load0=os.getloadavg()[0])

        async def end(http: Any) -> None:
            marks.update(status1=(await http.get("/api/status")).json(), load1=os.getloadavg()[0])

        load = asyncio.run(offered_load(server, LoadSpec(spec.rate, spec.view_clients, seconds, spec.settle_s), begin, end))
        frames, ticks = sampler.finish()
    finally:
        if sampler is not None and sampler.is_alive():
            sampler.finish()
        if server is not None:
            server.stop()
        log = emulator.stop()
    return {"startup": startup, "load": load, "frames": frames, "ticks": ticks, "frames_lost": sampler.frames_lost if sampler else None,
            "emulator": log, "wall_minus_mono_s": time.time() - time.monotonic(), **marks}


def analyse(run: dict[str, Any]) -> dict[str, Any]:
    s0, s1 = run["status0"], run["status1"]
    # the window is the loop's own: from the first tick after the timing reset to the last tick the
    # final status counts (CLOCK_MONOTONIC), and the same span on the wall clock the frames carry
    mono0, mono1 = s1["timing"]["first_tick_s"], s1["timing"]["last_tick_s"]
    t0, t1 = mono0 + run["wall_minus_mono_s"], mono1 + run["wall_minus_mono_s"]
    window = t1 - t0
    policy = s1["gap_policy"]
    frames, ticks, emu = run["frames"], run["ticks"], run["emulator"]

    # the loop's view, tick by tick (timing ring rows inside the window)
    ticks = ticks[(ticks[:, 0] >= mono0) & (ticks[:, 0] <= mono1)]
    age, period, compute, latency = ticks[:, 2], ticks[:, 1], ticks[:, 3], ticks[:, 4]
    loop_view = {
        "ticks": int(ticks.shape[0]),
        "sample_age_at_read_us": dist_us(age),
        "sample_age_over": counts_over(age, GAP_THRESHOLDS_S),
        "wake_interval_us": dist_us(period),
        "wake_interval_over": counts_over(period[np.isfinite(period)], GAP_THRESHOLDS_S),
        "frames_taken_late": int(ticks[:, 5].sum()),
        "stale_episodes": gap_episodes(age, STALE_AFTER_S, policy["hold_s"], policy["latch_s"]),
        "stale_after_s": STALE_AFTER_S,
        "gap_policy": policy,
        "compute_us": dist_us(compute),
        "latency_us": dist_us(latency),
    }

    # frames: rx by the emulator's send stamp, tx by the loop's send time, both inside the window
    inside = (frames["t"] >= t0) & (frames["t"] < t1)
    tx = inside & frames["tx"].astype(bool)
    cmd_sent, cmd_from = frames["t"][tx], frames["enc_t"][tx]
    from_sample = np.isfinite(cmd_from)
    repeated = np.concatenate([[False], cmd_from[1:] == cmd_from[:-1]]) if cmd_from.size else np.zeros(0, bool)
    latency_frames = {
        "encoders_sent_to_command_sent_us": dist_us((cmd_sent - cmd_from)[from_sample]),
        "commands": int(tx.sum()),
        "commands_without_sample": int((~from_sample).sum()),
        "commands_from_an_already_used_sample": int(repeated.sum()),
    }

    # the emulator's own clock: Encoders sent → the command computed from it received
    emulator: dict[str, Any] = {"log": emu is not None}
    if emu is not None:
        all_tx = frames["tx"].astype(bool)
        sent_data, sent_from, sent_t = frames["data"][all_tx].astype(np.uint64), frames["enc_t"][all_tx], frames["t"][all_tx]
        received_t, received_data = emu["rx_t"], emu["rx_data"].astype(np.uint64)
        offset = align(sent_data, received_data)
        emulator["matched"] = offset is not None
        if offset is not None:
            i = np.arange(max(0, -offset), min(sent_data.size, received_data.size - offset))
            same = sent_data[i] == received_data[i + offset]
            keep = same & (sent_t[i] >= t0) & (sent_t[i] < t1) & np.isfinite(sent_from[i])
            emulator["payload_mismatches"] = int((~same).sum())
            emulator["encoders_sent_to_command_received_us"] = dist_us(received_t[i + offset][keep] - sent_from[i][keep])
            emulator["command_sent_to_received_us"] = dist_us(received_t[i + offset][keep] - sent_t[i][keep])
        enc_sent = emu["tx_t"][(emu["tx_id"] == ENC_ID) & (emu["tx_t"] >= t0) & (emu["tx_t"] < t1)]
        emulator["encoders_send_interval_us"] = dist_us(np.diff(enc_sent))
        emulator["encoders_send_interval_over"] = counts_over(np.diff(enc_sent), GAP_THRESHOLDS_S)
        rx_in = received_t[(received_t >= t0) & (received_t < t1)]
        emulator["command_receive_interval_us"] = dist_us(np.diff(rx_in))
        emulator["drive_command_timeout_ticks"] = int(((emu["timeout_t"] >= t0) & (emu["timeout_t"] < t1)).sum())
        emulator["log_overflow"] = int(emu["overflow"])
        emulator["fifo"] = int(emu["fifo"]) if int(emu["fifo"]) >= 0 else None
        emulator["counters"] = json.loads(str(emu["counters"]))

    # bus load from the frames of the first BUS_LOAD_SLICE_S of the window
    first = inside & (frames["t"] < t0 + min(BUS_LOAD_SLICE_S, window))
    measured = measured_bus_load(frames["id"][first].astype(np.int64), frames["data"][first].astype(np.uint64),
                                 LENGTH_OF, NAME_OF, CMD_ID, min(BUS_LOAD_SLICE_S, window))

    timing = s1["timing"]
    us = lambda d: {k: (None if v is None else 1e6 * v) for k, v in d.items()}  # noqa: E731
    gaps0, gaps1 = s0.get("sensor_gaps") or {}, s1.get("sensor_gaps") or {}
    load = run["load"]
    return {
        "window_s": window,
        "load_avg_1m_start_end": [round(run["load0"], 2), round(run["load1"], 2)],
        "startup_safety": {k: run["startup"].get(k) for k in ("safe_state", "cause", "detail")},
        "safe_state_entries": _delta(s1["fault_counts"], s0["fault_counts"]),
        "safe_state_at_end": s1["safety"]["safe_state"],
        "safe_cause_at_end": s1["safety"]["cause"],
        "sensor_gaps": {**{k: gaps1.get(k, 0) - gaps0.get(k, 0) for k in ("gaps", "ramped", "latched", "stale_ticks")},
                        "longest_s_since_start": gaps1.get("longest_s")},
        "loop_timing": {
            "ticks": timing["ticks"], "overruns": timing["overruns"], "late_ticks": timing["late_ticks"],
            "latency_us": us(timing["since_start"]["latency_s"]), "compute_us": us(timing["since_start"]["compute_s"]),
            "lateness_us": us(timing["since_start"]["lateness_s"]), "period_us": us(timing["since_start"]["period_s"]),
            "note": "the loop's LoopTiming since the reset (histogram, ~1 % bins); with the frame pacer lateness = the sample's age",
        },
        "loop": {k: s1["loop"][k] for k in ("pid", "rt_priority", "cpu", "memory_locked", "scheduling_refused", "gc_mode")},
        "backend_counters": s1.get("backend_counters"),
        "loop_view": loop_view,
        "latency_frames": latency_frames,
        "emulator": emulator,
        "frames_lost_from_ring": run["frames_lost"],
        **measured,
        "load": {k: load[k] for k in ("requests", "request_errors", "view_bytes_per_s", "server_cpu_cores",
                                      "loop_process_cpu_cores", "requests_not_offered", "wall_s")},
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
    print(f"## measured: server on the CAN backend over the clock-paced emulator, {m['window_s']:.1f} s under load, "
          f"load average {m['load_avg_1m_start_end']}")
    print(f"  loop: rt {m['loop']['rt_priority']}, memory locked {m['loop']['memory_locked']}, refused {m['loop']['scheduling_refused']}; "
          f"started latched: {m['startup_safety']['cause']} ({m['startup_safety']['detail']})")
    print(f"  safe-state entries {m['safe_state_entries'] or 'none'}; sensor gaps {m['sensor_gaps']}")
    lv = m["loop_view"]
    print(f"  sample age at read {_fmt(lv['sample_age_at_read_us'], ('p50', 'p99', 'p999', 'p9999', 'max'))}; over {lv['sample_age_over']}")
    print(f"  wake interval {_fmt(lv['wake_interval_us'], ('p50', 'p99', 'p999', 'p9999', 'max'))}; over {lv['wake_interval_over']}")
    ep = lv["stale_episodes"]
    print(f"  stale episodes {ep['episodes']}: held {ep['held']}, ramped {ep['ramped']}, latched {ep['latched']}, longest "
          f"{1e3 * ep['longest_s']:.2f} ms (policy {lv['gap_policy']})")
    print(f"  latency: loop latency_s {_fmt(m['loop_timing']['latency_us'], ('p50', 'p99', 'p999', 'max'))}; "
          f"Encoders sent → command sent {_fmt(m['latency_frames']['encoders_sent_to_command_sent_us'], ('p50', 'p99', 'p999', 'max'))}")
    emu = m["emulator"]
    if emu.get("matched"):
        print(f"  emulator clock: Encoders sent → command received {_fmt(emu['encoders_sent_to_command_received_us'], ('p50', 'p99', 'p999', 'max'))}"
              f" (payload mismatches {emu['payload_mismatches']}); its Encoders send interval "
              f"{_fmt(emu['encoders_send_interval_us'], ('p50', 'p99', 'p999', 'max'))}; drive command timeouts {emu['drive_command_timeout_ticks']}")
    b = m["bus_load"]
    print(f"  first {b['window_s']:.0f} s: {b['frames_per_s']:.0f} frames/s, mean {b['mean_stuffed_bits']:.1f} bits; load % actual / "
          f"nominal / worst case at 1 Mbit/s {b['load_pct_1000k_actual_stuffing']:.2f} / {b['load_pct_1000k_nominal']:.2f} / "
          f"{b['load_pct_1000k_worst_case']:.2f}")


# --- main -------------------------------------------------------------------------------------


def main() -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="measured window under load, s (the issue's 10 minutes)")
    ap.add_argument("--rate", type=float, default=50.0, help="requests/s of the benchmark load")
    ap.add_argument("--view-clients", type=int, default=2)
    ap.add_argument("--emulator-rt-priority", type=int, default=60, help="the emulator's SCHED_FIFO priority (where permitted)")
    args = ap.parse_args()
    started = now_utc()
    seconds = 5.0 if args.smoke else args.seconds
    spec = LoadSpec(args.rate, args.view_clients, seconds, settle_s=1.0 if args.smoke else 3.0)
    computed = computed_load()
    print_computed(computed)
    with tempfile.TemporaryDirectory(prefix="can_path_") as tmp:
        measured = analyse(run_measured(seconds, spec, args.emulator_rt_priority, Path(tmp)))
    print_measured(measured)

    # the DBC rates at the measured mean stuffed length of each frame
    per_frame_measured_bits = {name: e["mean_stuffed_bits"] for name, e in measured["per_id"].items()}
    dbc_bits = sum(e["frames_per_s"] * (per_frame_measured_bits.get(name) or e["bits_worst_case"]) for name, e in computed["per_frame"].items())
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

    load_bar = max(t["load_pct_1000k_worst_case"], measured["bus_load"]["load_pct_1000k_worst_case"])
    emu_latency = (measured["emulator"].get("encoders_sent_to_command_received_us") or {}).get("p99")
    bars = [
        Bar("bus load at 1 Mbit/s (worst-case stuffing)", load_bar, BUS_LOAD_LIMIT_PCT, "<=", "%"),
        Bar(f"safe-state entries in {seconds:g} s under load", float(sum(measured["safe_state_entries"].values())), 0.0, "<="),
        Bar("sensor→command latency p99 (loop's latency_s)", measured["loop_timing"]["latency_us"]["p99"], LATENCY_LIMIT_US, "<=", "µs"),
        Bar("sensor→command latency p99 (emulator's clock, end to end)", emu_latency, LATENCY_LIMIT_US, "<=", "µs"),
    ]
    figures = {
        "computed": computed,
        "measured": measured,
        "bus_load_500k": fits,
        "summary": {
            "computed_load_pct_1000k_nominal": t["load_pct_1000k_nominal"],
            "computed_load_pct_1000k_worst_case": t["load_pct_1000k_worst_case"],
            "computed_load_pct_500k_worst_case": t["load_pct_500k_worst_case"],
            "safe_state_entries": measured["safe_state_entries"],
            "sensor_gaps": measured["sensor_gaps"],
            "stale_episodes": measured["loop_view"]["stale_episodes"],
            "sample_age_at_read_us": measured["loop_view"]["sample_age_at_read_us"],
            "latency_loop_us": measured["loop_timing"]["latency_us"],
            "latency_frames_us": measured["latency_frames"]["encoders_sent_to_command_sent_us"],
            "latency_emulator_us": measured["emulator"].get("encoders_sent_to_command_received_us"),
        },
    }
    parameters = {
        "seconds": seconds, "rate": args.rate, "view_clients": args.view_clients, "emulator_rt_priority": args.emulator_rt_priority,
        "control_hz": CONTROL_HZ, "bitrates": list(BITRATES), "stale_after_s": STALE_AFTER_S,
        "emulator": "benchmarks/can_emulator.py = hwio.emulator.BikeEmulator (clock pacing) on hwio.socketcand_server with a frame log, "
                    "SimBike 10 kg, spring B, alternating_30deg, own process and session",
        "server": "python -m server.cli serve --backend can --can-interface socketcand --can-channel can0 --backend-option host=… port=…",
    }
    notes = [
        "sample age at read = the loop's frame-pacer lateness: time.time() at read() minus the emulator's send stamp of the oldest "
        "1 kHz value (CanBike's age_s); the loop's latency_s adds read → command written (LoopTiming)",
        "Encoders sent → command sent: frame ring (the loop's CanBike tap): the tx frame's time.time() after the socket write minus "
        "the send stamp of the newest Encoders frame the ring holds before it; the emulator figure uses the emulator's clock only, "
        "commands matched to the ring's tx frames by their payload sequence (TCP keeps order)",
        "stale episodes: runs of ticks whose sample was older than CanBike's stale limit, by their oldest sample, against the "
        "server's SensorGapPolicy (hold_s, latch_s); the emulator's Encoders send interval says whether a gap began at the source",
        "safe-state entries: GET /api/status fault_counts between the window's ends (the start-up latch — no frames yet — is before)",
        f"bus load measured on the window's first {BUS_LOAD_SLICE_S:g} s (exact stuffed length per frame); transmission time only",
    ]
    finish("can_path", args, parameters, figures, bars, notes, started)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
