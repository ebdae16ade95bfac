"""Raw CAN traffic of an experiment on the CAN bike: python-can's logger on a second bus handle.

`hwio.can_backend.CanBike` reads its bus itself (`bus.recv` in the loop thread) and exposes
neither the bus nor a `Notifier`, so a Notifier on *its* handle would steal frames from the
loop. Instead the logger opens its own handle on the same interface/channel: socketcan and
python-can's `virtual` interface deliver every frame to every open handle (socketcan also
loops the frames one socket sends back to the host's other sockets), so the file sees both
directions. Other interfaces (a USB adapter with an exclusive driver) may refuse a second
handle; the run then goes on without can.asc and records a `can_log_unavailable` event.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import can

from server.recording import open_can_logger
from server.settings import Settings

PASSED_OPTIONS = ("host", "port", "receive_own_messages")
"""backend_options forwarded to the logger's bus (socketcand's host/port, …)."""


def can_logger_factory(settings: Settings) -> Callable[[Path], Callable[[], None]]:
    """run_dir → start logging into run_dir/can.asc; returns the stop function."""

    def start(run_dir: Path) -> Callable[[], None]:
        extra = {k: v for k, v in settings.backend_options.items() if k in PASSED_OPTIONS}
        bus = can.Bus(interface=settings.can_interface, channel=settings.can_channel, bitrate=settings.can_bitrate, **extra)
        try:
            notifier = can.Notifier(bus, [open_can_logger(run_dir)], timeout=0.1)
        except Exception:
            bus.shutdown()
            raise

        def stop() -> None:
            try:
                notifier.stop()  # stops the listener: flushes and closes can.asc
            finally:
                bus.shutdown()

        return stop

    return start
