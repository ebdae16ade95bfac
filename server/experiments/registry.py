"""The run registry: ids, status files and restarts of the long runs (experiments, identification, sweeps).

The three kinds of long run have the same life outside what they compute: an id made of the kind's
prefix, the UTC start time and six random hex digits (`ident-20261212-110512-a1b2c3`; experiments
have no prefix), a directory root/<id>/ whose status file the run rewrites atomically while it runs
and when it ends, a thread of its own with a cancel flag. A `RunRegistry` per kind keeps this
server's runs in memory and finds earlier ones on disk, so a run is served the same after a restart:
one whose status on disk is not final was being run by a server that stopped, and is "interrupted".

The id is checked here, once, against the whole pattern before it names a path: anything else (a
path, "..", a trailing newline, another kind's id) is unknown — a 404 — for every kind alike.

At most `MAX_UNFINISHED` runs of a kind are unfinished (queued, running or analysing) at once: each
is a thread of the server and work for the simulation workers, which run every run's jobs in turn
(an experiment holds its rows in memory until its recording is written, ≈ 50 MB per 600 s
condition), so a script that started hundreds would make every run wait and the server's memory
grow. The next start is refused with `Busy` (503, Retry-After), nothing started, until one ends or
is cancelled.
"""

from __future__ import annotations

import json
import re
import secrets
import threading
from datetime import datetime, UTC
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar
from collections.abc import Callable

from server.errors import Busy

FINAL = ("done", "failed", "cancelled", "interrupted")
"""Statuses after which a run changes no more (its files are complete)."""

MAX_UNFINISHED = 4
"""Unfinished runs of one kind at most (module docstring); the next start is refused (Busy)."""


class Run(Protocol):
    """What the registry needs of a run: its status, its thread and cancel flag, its status body."""

    status: str
    cancel: threading.Event
    thread: threading.Thread | None

    def status_dict(self) -> dict[str, Any]: ...


R = TypeVar("R", bound=Run)


def write_status(run_dir: Path, name: str, body: dict[str, Any]) -> None:
    """run_dir/name as JSON, atomically (a reader, or a server started after a crash, never sees half a file)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / (name + ".tmp")
    tmp.write_text(json.dumps(body, indent=1, allow_nan=False, default=str))
    tmp.replace(run_dir / name)


class RunRegistry(Generic[R]):
    """One kind's runs: this server's in memory, earlier ones read from root/<id>/<status_file>.

    Args:
        root: the directory holding the kind's run directories.
        prefix: the kind's id prefix ("" for experiments, whose directories sit in data_dir itself).
        status_file: the status file's name in a run directory.
        restore: what the kind adds to a body read from disk, called with the run's directory, the
            body and whether the registry has just found it interrupted (experiments: the files that
            exist, an interrupted run's cause and the summary its recording kept).
        what: the kind's runs in a refusal ("experiments").
    """

    def __init__(self, root: Path, prefix: str, status_file: str,
                 restore: Callable[[Path, dict[str, Any], bool], None] | None = None, what: str = "runs") -> None:
        self.root = Path(root)
        self.what = what
        self.prefix = prefix
        self.status_file = status_file
        self._restore = restore
        self._id = re.compile(re.escape(prefix) + r"[0-9]{8}-[0-9]{6}-[0-9a-f]{6}")
        self._runs: dict[str, R] = {}
        self._lock = threading.Lock()

    def new_id(self) -> str:
        """A fresh id: the prefix, the UTC time to the second, 24 random bits."""
        return f"{self.prefix}{datetime.now(UTC):%Y%m%d-%H%M%S}-{secrets.token_hex(3)}"

    def valid(self, run_id: str) -> bool:
        """True for an id of this kind's form (the only check an id gets before it names a path)."""
        return self._id.fullmatch(run_id) is not None

    def add(self, run_id: str, run: R) -> None:
        """Admit a run about to start; Busy (nothing admitted) while MAX_UNFINISHED runs of this kind
        are unfinished."""
        with self._lock:
            unfinished = sorted(i for i, r in self._runs.items() if r.status not in FINAL)
            if len(unfinished) >= MAX_UNFINISHED:
                raise Busy({"message": f"{len(unfinished)} {self.what} are unfinished, at most {MAX_UNFINISHED} at once: "
                            "retry when one has ended, or cancel one", "unfinished": unfinished})
            self._runs[run_id] = run

    def withdraw(self, run_id: str) -> None:
        """Forget a run admitted by `add` that did not start after all (its start was refused)."""
        with self._lock:
            self._runs.pop(run_id, None)

    def running(self, run_id: str) -> R | None:
        """This server's run of that id (None: not started by this server)."""
        return self._runs.get(run_id)

    def get(self, run_id: str) -> dict[str, Any] | None:
        """The run's status body, from memory or disk (None if unknown or the id is malformed)."""
        run = self._runs.get(run_id)
        if run is not None:
            return run.status_dict()
        return self._from_disk(run_id)

    def list(self, brief: Callable[[dict[str, Any]], dict[str, Any]]) -> list[dict[str, Any]]:
        """`brief` of every run, this server's and those on disk, newest first."""
        with self._lock:
            mine = dict(self._runs)
        bodies = {run_id: run.status_dict() for run_id, run in mine.items()}
        if self.root.is_dir():
            for path in self.root.iterdir():
                if path.name not in bodies and (body := self._from_disk(path.name)) is not None:
                    bodies[path.name] = body
        return [brief(bodies[run_id]) for run_id in sorted(bodies, reverse=True)]

    def run_dir(self, run_id: str) -> Path | None:
        """The run's directory if the id is well-formed and the run known (memory or disk)."""
        if not self.valid(run_id):
            return None
        path = self.root / run_id
        return path if run_id in self._runs or (path / self.status_file).is_file() else None

    def cancel(self, run_id: str, wait_s: float) -> dict[str, Any] | None:
        """Ask this server's run to stop and wait up to wait_s for it; the status body (None if unknown)."""
        run = self._runs.get(run_id)
        if run is None:
            return self._from_disk(run_id)
        run.cancel.set()
        if run.thread is not None:
            run.thread.join(wait_s)
        return run.status_dict()

    def close(self, wait_s: float) -> None:
        """Cancel every run still going, then wait up to wait_s for each."""
        with self._lock:
            runs = list(self._runs.values())
        for run in runs:
            if run.status not in FINAL:
                run.cancel.set()
        for run in runs:
            if run.thread is not None:
                run.thread.join(wait_s)

    def _from_disk(self, run_id: str) -> dict[str, Any] | None:
        if not self.valid(run_id):
            return None
        run_dir = self.root / run_id
        try:
            body = json.loads((run_dir / self.status_file).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(body, dict):
            return None
        interrupted = body.get("status") not in FINAL and run_id not in self._runs
        if interrupted:  # the server that ran it stopped mid-run
            body["status"] = "interrupted"
        if self._restore is not None:
            self._restore(run_dir, body, interrupted)
        return body
