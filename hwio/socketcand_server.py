"""A one-client socketcand server as a python-can bus: the emulator's end of a TCP "CAN bus".

python-can ships a `socketcand` *client* interface (pure Python, TCP, no kernel module, no
extra package). This is the matching server side of the socketcand text protocol in raw
mode, just enough for it:

    server → "< hi >";  client → "< open BUS >";  server → "< ok >";
    client → "< rawmode >";  server → "< ok >"
    client → "< send ID DLC b0 b1 … >"          (a frame the client transmits)
    server → "< frame ID SEC.USEC HEXDATA >"     (a frame the client receives)

One client at a time; when it disconnects the server waits for the next one. A client that
connects first receives the latest frame of every ID sent so far (in the order they were
last sent, so the emulator's Encoders frame, which closes a cycle, comes last): like a node
joining a running bus, it gets the current state without waiting for the next cycle — which
a command-paced emulator would only send after the client's first command. python-can's
client reads each handshake reply with a single recv() and compares it exactly, so nothing
else may follow "< ok >" in the same TCP segment: those frames go out `HANDSHAKE_QUIET_S`
after the handshake.
"""

from __future__ import annotations

import collections
import select
import socket
import time
from typing import Any

import can

HANDSHAKE_QUIET_S = 0.1
HANDSHAKE_TIMEOUT_S = 5.0


class SocketcandServerBus(can.BusABC):
    """Serve one socketcand client on host:port (port 0 picks a free one: see `port`)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 29536, channel: str = "can0", **kwargs: Any) -> None:
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind((host, port))
        self._listener.listen(1)
        self.port: int = self._listener.getsockname()[1]
        self._client: socket.socket | None = None
        self._rx_text = ""
        self._rx_frames: collections.deque[can.Message] = collections.deque()
        self._latest_by_id: collections.OrderedDict[int, can.Message] = collections.OrderedDict()
        self._backlog: collections.deque[can.Message] = collections.deque()
        self._quiet_until = 0.0
        self.clients_served = 0
        self.channel_info = f"socketcand server {host}:{self.port} bus {channel}"
        super().__init__(channel=channel, **kwargs)

    # --- connection ----------------------------------------------------------------------

    def _accept(self, timeout: float | None) -> bool:
        ready, _, _ = select.select([self._listener], [], [], timeout)
        if not ready:
            return False
        client, _ = self._listener.accept()
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client.settimeout(HANDSHAKE_TIMEOUT_S)
        try:
            client.sendall(b"< hi >")
            self._expect(client, "< open ")
            client.sendall(b"< ok >")
            self._expect(client, "< rawmode >")
            client.sendall(b"< ok >")
        except (OSError, ValueError):
            client.close()
            return False
        client.settimeout(None)
        self._client, self._rx_text = client, ""
        self._backlog = collections.deque(self._latest_by_id.values())
        self._quiet_until = time.monotonic() + HANDSHAKE_QUIET_S
        self.clients_served += 1
        return True

    @staticmethod
    def _expect(client: socket.socket, prefix: str) -> None:
        text = client.recv(256).decode("ascii", errors="replace")
        if not text.startswith(prefix):
            raise ValueError(f"socketcand handshake: expected {prefix!r}, got {text!r}")

    def _drop_client(self) -> None:
        if self._client is not None:
            self._client.close()
        self._client = None

    def _flush_backlog(self) -> None:
        if self._client is None or not self._backlog or time.monotonic() < self._quiet_until:
            return
        while self._backlog:
            self._transmit(self._backlog.popleft())

    # --- frames --------------------------------------------------------------------------

    def _transmit(self, msg: can.Message) -> None:
        assert self._client is not None
        stamp = msg.timestamp or time.time()
        if msg.is_error_frame:  # socketcand's error message (python-can's client makes it an error frame)
            text = f"< error {msg.arbitration_id:08X} {stamp:.6f} >"
        else:
            text = f"< frame {msg.arbitration_id:03X} {stamp:.6f} {bytes(msg.data).hex().upper()} >"
        try:
            self._client.sendall(text.encode("ascii"))
        except OSError:
            self._drop_client()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not msg.is_error_frame:  # an error is news, not state: a client joining later is not sent it
            self._latest_by_id[msg.arbitration_id] = msg
            self._latest_by_id.move_to_end(msg.arbitration_id)
        if self._client is None:
            return  # the next client gets the latest of each ID after its handshake
        if time.monotonic() < self._quiet_until:
            self._backlog.append(msg)
            return
        self._flush_backlog()
        self._transmit(msg)

    def _parse(self) -> None:
        while True:
            start = self._rx_text.find("<")
            end = self._rx_text.find(">", start + 1)
            if start < 0 or end < 0:
                return
            command = self._rx_text[start + 1 : end].split()
            self._rx_text = self._rx_text[end + 1 :]
            if len(command) >= 3 and command[0] == "send":
                try:
                    can_id, dlc = int(command[1], 16), int(command[2], 16)
                    data = bytes(int(b, 16) for b in command[3 : 3 + dlc])
                except ValueError:
                    continue  # a malformed line is dropped, like socketcand does
                self._rx_frames.append(
                    can.Message(
                        timestamp=time.time(),
                        arbitration_id=can_id,
                        data=data,
                        is_extended_id=len(command[1]) > 3,
                        is_rx=True,
                    )
                )

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._rx_frames:
                return self._rx_frames.popleft(), False
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            if self._client is None:
                if not self._accept(remaining):
                    return None, False
                continue
            self._flush_backlog()
            wait = remaining
            if self._backlog:  # wake up when the handshake quiet time is over
                quiet = max(0.0, self._quiet_until - time.monotonic())
                wait = quiet if wait is None else min(wait, quiet)
            ready, _, _ = select.select([self._client], [], [], wait)
            if ready:
                try:
                    chunk = self._client.recv(4096)
                except OSError:
                    chunk = b""
                if not chunk:
                    self._drop_client()
                    continue
                self._rx_text += chunk.decode("ascii", errors="replace")
                self._parse()
                continue
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def shutdown(self) -> None:
        super().shutdown()
        self._drop_client()
        self._listener.close()
