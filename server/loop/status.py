"""The loop process's status snapshot: one typed definition for the three that handle it.

The loop process (server/loop/engine.py `publish_status`) writes a `LoopStatus` into shared
memory after a tick's write; the server's client (server/loop/client.py) reads it back for GET
/api/status; the response schema (server/api/schemas.py `StatusOut`) declares its parts with these
same types, so a field renamed or retyped in one place is a type error (mypy) or a schema change
in the others, not a silent `None`. Before the loop's first publish the snapshot is empty: the
client reads every field with its default (`total=False`).
"""

from __future__ import annotations

from typing import Any

from typing_extensions import TypedDict

from controller.assist import BicycleLawState


class MissedPeriods(TypedDict):
    """A simulated bike's missed periods (overruns): caught up (ticks run late, back to back), and
    dropped (those of stalls beyond `LoopEngine.catch_up_periods`, lost to the bike's time)."""

    caught_up: int
    dropped: int


class LoopStatus(TypedDict, total=False):
    """What the loop process publishes of itself (units as named; GET /api/status shows it)."""

    pid: int
    running_config: dict[str, Any]
    """What the process runs, in GET /api/config's terms without the guard's verdict."""
    backend: str
    safety: dict[str, Any]
    sensor_gaps: dict[str, Any]
    supervisor_gaps: int
    gap_policy: dict[str, Any]
    nonfinite_resets: int
    saturated_ticks: int
    sim_missed_periods: MissedPeriods
    bicycle_law: BicycleLawState | None
    backend_counters: dict[str, Any]
    last_unusable_detail: str
    loop_error: str | None
    free_run: bool
    free_run_stopped_at_t_s: float | None
    excitation_active: bool
    scheduling: dict[str, Any]
    gc: dict[str, Any] | None
    ticks: int
