"""The on-disk record of a run: MCAP (JSON messages, jsonschema schemas) and a CSV beside it.

Writing (`McapSink`) and reading (`read_mcap`) live together so the two cannot drift apart.

Layout of one MCAP file:

* topic ``/powersteer/tick``: one message per controller tick; fields are `FIELDS`
  (SI units as named), NaN is written as JSON ``null`` (JSON has no NaN) and read back as NaN.
  ``log_time`` = ``start_epoch_ns`` + the sample time ``t_s`` in ns.
* topic ``/powersteer/event``: ``{t_s, wall_time_s, kind, cause, detail}``; ``detail`` is text
  (a dict detail is stored as its JSON text).
* topic ``/powersteer/config``: ``{t_s, config: {...}}`` whenever the configuration changes.
* metadata record ``powersteer.run``: the run metadata, flattened to strings for viewers
  (``conditions.mass_kg`` → ``"72.0"``) plus the exact original under the key ``_json``.

Viewer compatibility: Foxglove derives its datatypes from the jsonschema and rejects type
unions such as ``["number", "null"]`` (packages/mcap-support/src/parseJsonSchema.ts), so every
number is declared ``"type": "number"`` and a NaN is still sent as ``null``; and every
``"type": "object"`` carries ``properties``. PlotJuggler reads the JSON messages directly.

The per-run CSV and `export_csv` are in server/recording/csv_file.py.

Crash safety: the writer is chunked and `McapSink.flush` closes the chunk in progress and
flushes the file, so after a kill the file ends at (or just after) a complete chunk. `read_mcap`
reads complete files through the index and files without a footer (crash, kill -9) by scanning
the record framing and stream-reading the complete prefix.
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any
from collections.abc import Iterable, Sequence

import numpy as np
import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from controller.telemetry import FIELDS
from server.plain import plain

_COMPRESSION = CompressionType.ZSTD  # what Foxglove and PlotJuggler expect most (zstandard is a dependency)
_TAIL_ERRORS: tuple[type[BaseException], ...] = (McapError, ValueError, struct.error, EOFError, zstandard.ZstdError)
"""What reading the torn tail of a killed run's file may raise."""

TICK_TOPIC = "/powersteer/tick"
EVENT_TOPIC = "/powersteer/event"
CONFIG_TOPIC = "/powersteer/config"
RUN_METADATA_NAME = "powersteer.run"
SUMMARY_METADATA_NAME = "powersteer.summary"
MCAP_PROFILE = ""  # no ROS profile: plain JSON messages
_MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
_FOOTER_OPCODE = 0x02

_FIELD_DESCRIPTIONS: dict[str, str] = {
    "t_s": "sample time since run start, s",
    "theta_h_rad": "handlebar angle, rad",
    "theta_m_rad": "motor angle, rad",
    "rider_torque_nm": "measured rider torque, N·m (null: no sensor)",
    "rider_torque_est_nm": "estimated rider torque, N·m",
    "assist_cmd_nm": "assist torque commanded by the law, N·m",
    "assist_torque_nm": "assist torque applied after the limiter, N·m",
    "roll_rad": "roll angle, rad (null: no IMU)",
    "roll_rate_rad_s": "roll rate, rad/s (null: no IMU)",
    "speed_m_s": "forward speed from the wheel-speed sensor, m/s (null: no sensor, or its frame stale)",
    "safe_state": "1 while in the safe state, else 0",
}

TICK_SCHEMA: dict[str, Any] = {
    "title": "powersteer.Tick",
    "description": "One controller tick; null = absent (NaN).",
    "type": "object",
    "properties": {name: {"type": "number", "description": _FIELD_DESCRIPTIONS.get(name, name)} for name in FIELDS},
}

EVENT_SCHEMA: dict[str, Any] = {
    "title": "powersteer.Event",
    "description": "Safe-state entries, faults, config changes, recorder notices.",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "sample time since run start, s"},
        "wall_time_s": {"type": "number", "description": "wall clock, s since the Unix epoch"},
        "kind": {"type": "string"},
        "cause": {"type": "string"},
        "detail": {"type": "string"},
    },
}


def _json_schema_of(value: Any) -> dict[str, Any] | None:
    """A Foxglove-parsable jsonschema for one JSON value (None for null/lists: left undeclared)."""
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, (int, float)):
        return {"type": "number"}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, dict):
        props = {str(k): s for k, v in value.items() if (s := _json_schema_of(v)) is not None}
        return {"type": "object", "properties": props}
    return None


def config_schema(example: dict[str, Any]) -> dict[str, Any]:
    """Schema of ``/powersteer/config`` derived from the first configuration recorded.

    Keys that appear only later are still in the messages, just not declared.
    """
    inner = _json_schema_of(plain(example)) or {"type": "object", "properties": {}}
    return {
        "title": "powersteer.Config",
        "type": "object",
        "properties": {"t_s": {"type": "number", "description": "sample time since run start, s"}, "config": inner},
    }


_TICK_KEYS: tuple[str, ...] = tuple(json.dumps(name) + ":" for name in FIELDS)


def encode_tick(row: Sequence[float | None]) -> bytes:
    """One tick as compact JSON bytes. ``repr(float)`` round-trips exactly; NaN/±inf/None → null."""
    parts = []
    for key, v in zip(_TICK_KEYS, row):
        f = math.nan if v is None else float(v)
        parts.append(key + (repr(f) if math.isfinite(f) else "null"))
    return ("{" + ",".join(parts) + "}").encode()


_TICK_FORMAT = "{" + ",".join(key + "%r" for key in _TICK_KEYS) + "}"


def encode_ticks(rows: np.ndarray) -> list[bytes]:
    """`encode_tick` of every row of a (n, len(FIELDS)) float array, the same bytes, ≈ 3–10× faster:
    each row is one %-format (``%r`` of a float is its repr); in a row with NaN/±inf the tokens
    ``nan``/``inf``/``-inf`` (each right after a key's colon) become ``null``. A capture of a
    safe-state entry is 11 000 such rows, encoded beside the API under one interpreter lock."""
    finite = np.isfinite(rows).all(axis=1).tolist()
    fmt = _TICK_FORMAT
    out = []
    for row, ok in zip(rows.tolist(), finite):
        text = fmt % tuple(row)
        if not ok:
            text = text.replace(":nan", ":null").replace(":inf", ":null").replace(":-inf", ":null")
        out.append(text.encode())
    return out


def decode_tick(data: bytes) -> tuple[float, ...]:
    """Inverse of `encode_tick`: a row in `FIELDS` order, null or missing → NaN."""
    msg = json.loads(data)
    return tuple(math.nan if msg.get(name) is None else float(msg[name]) for name in FIELDS)


def flatten_metadata(metadata: dict[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested dict → ``{"a.b": "value"}`` strings, for viewers that show metadata as a table."""
    out: dict[str, str] = {}
    for key, value in metadata.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten_metadata(value, name + "."))
        elif isinstance(value, str):
            out[name] = value
        else:
            out[name] = json.dumps(plain(value))
    return out


def ns_of(start_epoch_ns: int, t_s: float) -> int:
    """MCAP log_time of sample time `t_s` (s since run start); clamped to ≥ 0 (MCAP times are u64)."""
    if not math.isfinite(t_s):
        return start_epoch_ns
    return max(0, start_epoch_ns + round(t_s * 1e9))


class McapSink:
    """One MCAP file being written: schemas and channels registered, then ticks/events/configs.

    Not thread-safe: one writer thread owns it. `flush` bounds what a crash can lose.
    """

    def __init__(self, path: Path, start_epoch_ns: int, metadata: dict[str, Any], chunk_size: int = 4 * 1024 * 1024) -> None:
        self.path = path
        self.start_epoch_ns = start_epoch_ns
        # A large user-space buffer so bytes reach the OS only at flush(): the file on disk then
        # always ends at a chunk boundary unless a flush itself is interrupted.
        self._fh: IO[bytes] = open(path, "wb", buffering=1 << 20)
        # Chunks are closed by flush() (every ~0.5 s) long before chunk_size is reached.
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=_COMPRESSION)
        self._writer.start(profile=MCAP_PROFILE, library="powersteer-recorder")
        tick_schema = self._writer.register_schema("powersteer.Tick", "jsonschema", json.dumps(TICK_SCHEMA).encode())
        self._tick_ch = self._writer.register_channel(TICK_TOPIC, "json", tick_schema, {"fields": ",".join(FIELDS)})
        event_schema = self._writer.register_schema("powersteer.Event", "jsonschema", json.dumps(EVENT_SCHEMA).encode())
        self._event_ch = self._writer.register_channel(EVENT_TOPIC, "json", event_schema)
        self._config_ch: int | None = None  # registered with the first config (its schema follows it)
        self._seq = 0
        meta = flatten_metadata(metadata)
        meta["_json"] = json.dumps(plain(metadata), sort_keys=True)
        meta["start_epoch_ns"] = str(start_epoch_ns)
        self._writer.add_metadata(RUN_METADATA_NAME, meta)
        self.flush()  # header, schemas, metadata on disk before the first tick

    def tick(self, row: Sequence[float | None]) -> None:
        """Append one tick (values in `FIELDS` order)."""
        t = ns_of(self.start_epoch_ns, math.nan if row[0] is None else float(row[0]))
        self._writer.add_message(self._tick_ch, log_time=t, data=encode_tick(row), publish_time=t, sequence=self._seq)
        self._seq += 1

    def ticks(self, rows: np.ndarray) -> None:
        """Append a block of ticks ((n, len(FIELDS)) float array), as `tick` each row."""
        t0 = self.start_epoch_ns
        add, ch, seq = self._writer.add_message, self._tick_ch, self._seq
        for t_s, data in zip(rows[:, 0].tolist(), encode_ticks(rows)):
            t = ns_of(t0, t_s)
            add(ch, log_time=t, data=data, publish_time=t, sequence=seq)
            seq += 1
        self._seq = seq

    def event(self, t_s: float | None, kind: str, cause: str, detail: str, wall_time_s: float) -> None:
        """Append one event (sample time `t_s`, s since run start; wall clock `wall_time_s`)."""
        t_s = math.nan if t_s is None else float(t_s)
        body = {"t_s": plain(t_s), "wall_time_s": plain(float(wall_time_s)), "kind": str(kind), "cause": str(cause), "detail": str(detail)}
        t = ns_of(self.start_epoch_ns, t_s)
        self._writer.add_message(self._event_ch, log_time=t, data=json.dumps(body, allow_nan=False).encode(), publish_time=t)

    def config(self, t_s: float, config: dict[str, Any]) -> None:
        """Append the configuration in force from sample time `t_s` on."""
        safe = plain(config)
        t_s = math.nan if t_s is None else float(t_s)
        if self._config_ch is None:
            schema = self._writer.register_schema("powersteer.Config", "jsonschema", json.dumps(config_schema(safe)).encode())
            self._config_ch = self._writer.register_channel(CONFIG_TOPIC, "json", schema)
        t = ns_of(self.start_epoch_ns, t_s)
        data = json.dumps({"t_s": plain(float(t_s)), "config": safe}, allow_nan=False).encode()
        self._writer.add_message(self._config_ch, log_time=t, data=data, publish_time=t)

    def metadata(self, name: str, values: dict[str, Any]) -> None:
        """Add a metadata record (values flattened to strings, exact JSON under ``_json``)."""
        meta = flatten_metadata(values)
        meta["_json"] = json.dumps(plain(values), sort_keys=True)
        self._writer.add_metadata(name, meta)

    def flush(self) -> None:
        """Close the chunk in progress and push everything to the OS (survives a process kill,
        not a power cut: no fsync here — see `finish`)."""
        self._writer.flush()

    @property
    def bytes_flushed(self) -> int:
        """File size after the last flush, bytes."""
        return self._fh.tell()

    def finish(self) -> None:
        """Write the summary, index and footer; fsync; close."""
        self._writer.finish()
        self._fh.flush()
        try:
            os.fsync(self._fh.fileno())
        finally:
            self._fh.close()


# --- reading -----------------------------------------------------------------------------


@dataclass
class McapRecording:
    """What `read_mcap` found. `rows` is (n, len(FIELDS)) float64, NaN where absent."""

    rows: np.ndarray
    events: list[dict[str, Any]]
    configs: list[dict[str, Any]]
    """Each ``{"t_s": float, "config": dict}``."""
    metadata: dict[str, Any]
    """``{record name: original dict}`` (from the exact ``_json`` copy when present)."""
    complete: bool
    """True if the file has its footer (closed properly); False for a crashed/truncated file."""
    notes: list[str] = field(default_factory=list)
    """Why reading stopped early, if it did."""


class _Prefix(io.RawIOBase):
    """Read-only view of the first `limit` bytes of a file (so the stream reader sees a clean end)."""

    def __init__(self, fh: IO[bytes], limit: int) -> None:
        self._fh = fh
        self._left = limit

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        n = min(len(b), self._left)
        if n <= 0:
            return 0
        data = self._fh.read(n)
        b[: len(data)] = data
        self._left -= len(data)
        return len(data)


def _complete_prefix(fh: IO[bytes], size: int) -> tuple[int, bool]:
    """Bytes of whole records from the start (by the framing opcode u8 + length u64), and whether
    the footer was among them. Stops at a record that runs past the end or at opcode 0
    (zero-filled tail after a crash)."""
    fh.seek(0)
    head = fh.read(8)
    if len(head) < 8 and _MAGIC.startswith(head):
        return 0, False  # killed before the header reached the disk: an empty recording
    if head != _MAGIC:
        raise McapError("not an MCAP file (bad magic)")
    pos = 8
    while pos + 9 <= size:
        fh.seek(pos)
        opcode, length = struct.unpack("<BQ", fh.read(9))
        end = pos + 9 + length
        if opcode == 0 or end > size:
            break
        pos = end
        if opcode == _FOOTER_OPCODE:
            return (pos + 8 if pos + 8 <= size else pos), True
    return pos, False


def _collect(messages: Iterable[tuple[Channel, Message]], out: McapRecording) -> None:
    rows: list[tuple[float, ...]] = []
    for channel, message in messages:
        if channel.topic == TICK_TOPIC:
            rows.append(decode_tick(message.data))
        elif channel.topic == EVENT_TOPIC:
            ev = json.loads(message.data)
            ev["t_s"] = math.nan if ev.get("t_s") is None else ev["t_s"]
            out.events.append(ev)
        elif channel.topic == CONFIG_TOPIC:
            out.configs.append(json.loads(message.data))
    if rows:
        out.rows = np.vstack([out.rows, np.array(rows, dtype=np.float64)])


def _add_metadata(record: Metadata, out: McapRecording) -> None:
    raw = record.metadata
    out.metadata[record.name] = json.loads(raw["_json"]) if "_json" in raw else dict(raw)


def _read_stream(fh: IO[bytes], limit: int, out: McapRecording) -> None:
    """Sequential read of the first `limit` bytes; a bad tail (e.g. a chunk failing its CRC)
    ends the read with a note instead of an exception."""
    channels: dict[int, Channel] = {}
    pending: list[tuple[Channel, Message]] = []
    fh.seek(0)
    reader = StreamReader(_Prefix(fh, limit), validate_crcs=True)
    try:
        for record in reader.records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                pending.append((channels[record.channel_id], record))
            elif isinstance(record, Metadata):
                _add_metadata(record, out)
            elif isinstance(record, Footer):
                break
    except _TAIL_ERRORS as exc:
        # EndOfFile at the clean end of the prefix is the normal way a crashed file ends.
        if not isinstance(exc, EndOfFile):
            out.notes.append(f"stopped at a damaged record: {exc!r}")
    _collect(pending, out)


def read_mcap(path: Path | str) -> McapRecording:
    """Read a recording (complete, or cut short by a crash) back into arrays and dicts."""
    out = McapRecording(np.empty((0, len(FIELDS))), [], [], {}, complete=False)
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as fh:
        limit, has_footer = _complete_prefix(fh, size)
        if has_footer:
            try:
                fh.seek(0)
                reader = make_reader(fh, validate_crcs=True)
                summary = reader.get_summary()
                if summary is not None:
                    # Indexed path; file order (not log-time order) so rows come back as offered.
                    _collect(((c, m) for _s, c, m in reader.iter_messages(log_time_order=False)), out)
                    for record in reader.iter_metadata():
                        _add_metadata(record, out)
                    out.complete = True
                    return out
            except _TAIL_ERRORS as exc:  # a damaged index: fall back to the sequential read
                out = McapRecording(np.empty((0, len(FIELDS))), [], [], {}, complete=False, notes=[f"index unusable: {exc!r}"])
        else:
            out.notes.append(f"no footer: read the first {limit} of {size} bytes sequentially")
        if limit > 0:
            _read_stream(fh, limit, out)
    return out


def read_mcap_rows(path: Path | str) -> tuple[np.ndarray, list[dict[str, Any]], list[dict[str, Any]], dict[str, Any]]:
    """``(rows, events, configs, metadata)`` of a recording; see `read_mcap` / `McapRecording`."""
    rec = read_mcap(path)
    return rec.rows, rec.events, rec.configs, rec.metadata
