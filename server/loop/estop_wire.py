"""The e-stop wire: a socket of its own between the e-stop port process and the loop process.

An e-stop that waits behind the server's event loop and interpreter lock took 22–60 ms at p99
under the benchmark load, and a bare FastAPI request through uvicorn measured 1.6–4.5 ms at p99 on this VM, idle
(benchmarks/http_floor.py). So the e-stop has a second path that bypasses the server: the
e-stop port process (server/api/estop_port.py) takes the request and writes one packet here;
the loop process waits on this socket beside its command channel, applies the e-stop at once
(in its wait, writing 0 N·m to the drive then, or at the next tick's start) and, after the next
tick's write, answers with that tick (the first in the safe state) and the moment 0 N·m was
first written.

A `socket.socketpair(AF_UNIX, SOCK_SEQPACKET)`: one packet is one message, never split or
merged, and either end sees the other's end as end-of-file (the loop gone: the port answers
503; the port gone: nothing changes for the loop).

    request  (port → loop): u32 id, the cause (UTF-8, at most MAX_CAUSE_BYTES), NUL, the audit
             detail (JSON text, at most MAX_AUDIT_BYTES: who sent it; the loop records it as a
             "write" event, as the REST app's audit does for its routes)
    answer   (loop → port): u32 id, i64 tick, f64 applied CLOCK_MONOTONIC s
"""

from __future__ import annotations

import socket
import struct

MAX_CAUSE_BYTES = 1024
"""The cause recorded with the e-stop event (longer text is cut)."""
MAX_AUDIT_BYTES = 1024
_REQUEST = struct.Struct("<I")
_ANSWER = struct.Struct("<Iqd")
PACKET_BYTES = _REQUEST.size + MAX_CAUSE_BYTES + 1 + MAX_AUDIT_BYTES


def pair() -> tuple[socket.socket, socket.socket]:
    """(the loop's end, the port's end); each is passed to its process with `pass_fds`."""
    return socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)


def encode_request(request_id: int, cause: str, audit: str = "") -> bytes:
    def text(value: str, limit: int) -> bytes:
        return value.encode("utf-8", "replace").replace(b"\x00", b"")[:limit]

    return _REQUEST.pack(request_id & 0xFFFFFFFF) + text(cause, MAX_CAUSE_BYTES) + b"\x00" + text(audit, MAX_AUDIT_BYTES)


def decode_request(packet: bytes) -> tuple[int, str, str] | None:
    """(id, cause, audit detail), or None for a packet too short to be a request."""
    if len(packet) < _REQUEST.size:
        return None
    (request_id,) = _REQUEST.unpack_from(packet)
    cause, _, audit = packet[_REQUEST.size:].partition(b"\x00")
    return request_id, cause.decode("utf-8", "replace"), audit.decode("utf-8", "replace")


def encode_answer(request_id: int, tick: int, applied_mono_s: float) -> bytes:
    return _ANSWER.pack(request_id, tick, applied_mono_s)


def decode_answer(packet: bytes) -> tuple[int, int, float] | None:
    """(id, tick, applied CLOCK_MONOTONIC s), or None for a packet that is not an answer."""
    if len(packet) != _ANSWER.size:
        return None
    request_id, tick, applied = _ANSWER.unpack(packet)
    return int(request_id), int(tick), float(applied)


class LoopEnd:
    """The loop process's end: e-stop requests taken without blocking, answered after their write.

    `take()` never blocks and never raises; a closed peer (the port process gone) just stops
    the requests."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self.sock = sock
        self.open = True
        self._unanswered: list[int] = []

    def fileno(self) -> int:
        return self.sock.fileno()

    def take(self) -> list[tuple[str, str]]:
        """(cause, audit detail) of the e-stops waiting (their ids kept for `answer`)."""
        causes: list[tuple[str, str]] = []
        while self.open:
            try:
                packet = self.sock.recv(PACKET_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.open = False
                break
            if not packet:  # the port process is gone
                self.open = False
                break
            request = decode_request(packet)
            if request is not None:
                self._unanswered.append(request[0])
                causes.append((request[1], request[2]))
        return causes

    @property
    def pending(self) -> bool:
        return bool(self._unanswered)

    def answer(self, tick: int, applied_mono_s: float) -> None:
        """Answer every e-stop taken so far: applied at `tick`, whose write ended at `applied_mono_s`."""
        for request_id in self._unanswered:
            try:
                self.sock.send(encode_answer(request_id, tick, applied_mono_s))
            except OSError:  # full or closed: the port times out and says so
                pass
        self._unanswered.clear()

    def close(self) -> None:
        self.open = False
        self.sock.close()
