"""Fixtures of the hwio tests: every python-can bus a test opens must be shut down by it."""

from __future__ import annotations

import weakref
from collections.abc import Iterator

import can
import pytest


@pytest.fixture(autouse=True)
def buses_must_be_closed(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[weakref.ref[can.BusABC]]]:
    """Fail the test that leaves a python-can bus open (a leaked adapter handle on a real rig)."""
    opened: list[weakref.ref[can.BusABC]] = []
    original_init = can.BusABC.__init__

    def tracking_init(self: can.BusABC, *args: object, **kwargs: object) -> None:
        original_init(self, *args, **kwargs)
        opened.append(weakref.ref(self))

    monkeypatch.setattr(can.BusABC, "__init__", tracking_init)
    yield opened
    leaked = [bus for ref in opened if (bus := ref()) is not None and not getattr(bus, "_is_shutdown", True)]
    for bus in leaked:
        bus.shutdown()
    if leaked:
        pytest.fail(f"test left {len(leaked)} CAN bus(es) open: {[b.channel_info for b in leaked]}")
