"""The always-on triggered capture: the window around a safe-state entry, a fault, a loop death
or a user trigger (POST /api/capture), saved from the loop's telemetry ring.

A `CaptureBuffer` (server/recording/capture.py) reads the shared telemetry ring by index;
triggers come from the loop client's notifier thread (events) or from a request thread, both
non-blocking. A death of its writer process is an event of the loop client's log
("capture_writer_died"). Files go to data_dir/captures/<session>/capture-NNN-<cause>.mcap, one session
directory per server start so that a restarted server never overwrites earlier captures.
"""

from __future__ import annotations

from datetime import datetime, UTC
from pathlib import Path
from typing import Any
from collections.abc import Callable

from server.loop.client import LoopClient
from server.recording.capture import CaptureBuffer

TRIGGER_KINDS = frozenset({"safe_state_entered", "loop_died"})
UNCAPTURED_CAUSES = frozenset({"sim_rest"})
"""Safe-state causes that are no incident: the simulated bike put at rest on purpose (test fixtures do it often)."""
"""Event kinds that save a capture (every fault enters the safe state, so this covers faults)."""


class CaptureService:
    """One CaptureBuffer on the loop's ring plus the event trigger.

    Args:
        loop: the loop client.
        captures_dir: data_dir/captures.
        seconds: history before a trigger, s.
        post_s: default time after a trigger, s.
    """

    def __init__(self, loop: LoopClient, captures_dir: Path, seconds: float = 10.0, post_s: float = 1.0) -> None:
        self.loop = loop
        self.root = Path(captures_dir)
        self.session_dir = self.root / datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
        self.post_s = post_s
        self.buffer = CaptureBuffer(
            loop.telemetry, seconds, 1.0 / loop.period_s, self.session_dir,
            metadata={"backend": loop.backend_name, "session": self.session_dir.name},
            max_post_s=max(post_s, 5.0), writer_process=True, on_event=loop.events.add,
        )
        self._unsubscribe: Callable[[], None] | None = None

    def start(self) -> None:
        self.buffer.start()
        self._unsubscribe = self.loop.subscribe(self._on_notice)

    def close(self) -> list[Path]:
        if self._unsubscribe is not None:
            self._unsubscribe()
        return self.buffer.close()

    def _latest_t(self) -> float:
        row = self.loop.telemetry.latest()
        t = row["t_s"] if row is not None else 0.0
        return t if t == t else 0.0

    def _on_notice(self, kind: str, payload: dict[str, Any]) -> None:
        if kind == "event" and payload.get("kind") in TRIGGER_KINDS and payload.get("cause") not in UNCAPTURED_CAUSES:
            t = payload.get("sample_t_s")
            post = 0.0 if payload.get("kind") == "loop_died" else self.post_s  # a dead loop writes no more rows
            self.buffer.trigger(t if isinstance(t, float) else self._latest_t(), f"{payload.get('kind')}-{payload.get('cause')}", post)

    def trigger(self, note: str = "user", post_s: float | None = None) -> dict[str, Any]:
        """A user trigger: save the window around now; the body of POST /api/capture."""
        post = self.post_s if post_s is None else post_s
        t = self._latest_t()
        accepted = self.buffer.trigger(t, f"user-{note}" if note != "user" else "user", post)
        return {"accepted": accepted, "trigger_t_s": t, "post_s": post, "directory": str(self.session_dir)}

    def list(self) -> list[dict[str, Any]]:
        """Every capture under data_dir/captures (all sessions), newest first."""
        out = []
        if self.root.is_dir():
            for path in self.root.rglob("*.mcap"):
                st = path.stat()
                stem = path.stem.split("-", 2)
                out.append({
                    "name": path.relative_to(self.root).as_posix(),
                    "bytes": st.st_size,
                    "modified": datetime.fromtimestamp(st.st_mtime, UTC).isoformat(timespec="seconds"),
                    "cause": stem[2] if len(stem) == 3 else None,
                })
        return sorted(out, key=lambda c: (c["modified"], c["name"]), reverse=True)

    def path_of(self, name: str) -> Path | None:
        """The file of a capture name from `list` (None if unknown or outside the captures dir)."""
        path = (self.root / name).resolve()
        root = self.root.resolve()
        if root not in path.parents or path.suffix != ".mcap" or not path.is_file():
            return None
        return path
