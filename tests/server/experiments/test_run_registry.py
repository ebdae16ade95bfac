"""The run registry behind experiments, sweeps and identification: one id check for the three kinds,
the status on disk read back by a restarted server, and a run that server left running found
"interrupted" — on real status files in tmp_path written by the real run classes, through the three
managers and through a real server's REST routes."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any
from collections.abc import Callable

import pytest

from controller.conditions import named_condition
from server.experiments.engine import ExperimentManager
from server.experiments.identification import ID_PREFIX, IdentificationManager, IdentificationRun
from server.experiments.identification import STATUS_FILE as IDENTIFICATION_STATUS
from server.experiments.registry import FINAL, RunRegistry, write_status
from server.experiments.runs import STATUS_FILE as EXPERIMENT_STATUS
from server.experiments.runs import ExperimentRun
from server.experiments.sweeps import STATUS_FILE as SWEEP_STATUS
from server.experiments.sweeps import SWEEP_ID_PREFIX, Sweep, SweepManager
from tests.server.conftest import start_server, test_settings

STAMP = "20260101-120000-0a1b2c"
"""The time-and-random part of an id, as `RunRegistry.new_id` makes it."""
LOOP: Any = SimpleNamespace(period_s=0.001)
"""What the managers' disk paths need of a loop (none of them touches it)."""


@dataclass(frozen=True)
class Kind:
    """One kind of long run: where its runs live, how its real run class writes a status, its manager."""

    name: str
    prefix: str
    subdir: str
    status_file: str
    route: str
    write: Callable[[Path, str, str], Any]
    """(data_dir, run id, status) → the run object, its status file written by the run class itself."""
    manager: Callable[[Path], Any]


def _experiment(data_dir: Path, run_id: str, status: str) -> ExperimentRun:
    run = ExperimentRun(run_id=run_id, run_dir=data_dir / run_id, specs=[named_condition("1", duration_s=1.0)],
                        kind="condition", realtime=False, force=False, request={"conditions": ["1"]}, status=status,
                        engine="batch")
    run.write_status()
    return run


def _sweep(data_dir: Path, run_id: str, status: str) -> Sweep:
    points = [{"mass_kg": 0.0}, {"mass_kg": 10.0}]
    sweep = Sweep(run_id, data_dir / "sweeps" / run_id, named_condition("1", duration_s=1.0), {"mass_kg": [0.0, 10.0]},
                  points, 0, False, False, status=status, rows=[None, None])
    sweep.write()
    return sweep


def _identification(data_dir: Path, run_id: str, status: str) -> IdentificationRun:
    run = IdentificationRun(run_id, data_dir / "identification" / run_id, "spring", "batch", 10.0, 0, status=status)
    run.write()
    return run


KINDS = [
    Kind("experiment", "", "", EXPERIMENT_STATUS, "/api/experiments", _experiment,
         lambda d: ExperimentManager(LOOP, None, d)),  # type: ignore[arg-type]
    Kind("sweep", SWEEP_ID_PREFIX, "sweeps", SWEEP_STATUS, "/api/sweeps", _sweep,
         lambda d: SweepManager(LOOP, None, d)),  # type: ignore[arg-type]
    Kind("identification", ID_PREFIX, "identification", IDENTIFICATION_STATUS, "/api/identification", _identification,
         lambda d: IdentificationManager(LOOP, None, None, d)),  # type: ignore[arg-type]
]
BY_NAME = {kind.name: kind for kind in KINDS}


def _bad_ids(kind: Kind) -> list[str]:
    """Ids no server makes: traversal, a stray character, the wrong case, another kind's, a newline after a good one."""
    good = kind.prefix + STAMP
    other = "sweep-" if kind.prefix != "sweep-" else "ident-"
    return [
        "", ".", "..", "../" + good, good + "/../" + good, f"{good}/{kind.status_file}", "./" + good,
        good + "\n", " " + good, good + "0", good[:-1], good.upper(), kind.prefix + "notanid", other + STAMP,
        kind.prefix + STAMP.replace("-", "_"), kind.prefix + "2026010-1120000-0a1b2c",
    ]


def _plant(root: Path, name: str, status_file: str, body: str) -> None:
    """A status file where the id `name` would point, when that is a directory of root (so a lax check would find it)."""
    if not name or "/" in name or name in (".", ".."):
        return
    (root / name).mkdir(parents=True, exist_ok=True)
    (root / name / status_file).write_text(body)


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.name)
def test_every_kind_knows_only_ids_of_its_own_form_whatever_is_on_disk(kind: Kind, tmp_path: Path) -> None:
    good = kind.prefix + STAMP
    kind.write(tmp_path, good, "done")
    root = tmp_path / kind.subdir
    body = (root / good / kind.status_file).read_text()
    for name in _bad_ids(kind):
        _plant(root, name, kind.status_file, body)
    manager = kind.manager(tmp_path)
    assert manager.get(good)["status"] == "done" and manager.runs.run_dir(good) == root / good
    for name in _bad_ids(kind):
        assert not manager.runs.valid(name), repr(name)
        assert manager.get(name) is None, repr(name)
        assert manager.cancel(name) is None, repr(name)
        assert manager.runs.run_dir(name) is None, repr(name)
    assert [b["id"] for b in manager.list()] == [good]  # the planted directories are not runs


def test_the_three_kinds_check_ids_with_one_pattern(tmp_path: Path) -> None:
    """The same suffix is valid or not under every prefix: one check, not three."""
    registries: list[RunRegistry[Any]] = [RunRegistry(tmp_path, kind.prefix, kind.status_file) for kind in KINDS]
    suffixes = [STAMP, STAMP + "\n", STAMP.upper(), STAMP[:-1], "x" + STAMP, STAMP + "/..", "../" + STAMP]
    for suffix in suffixes:
        assert len({r.valid(r.prefix + suffix) for r in registries}) == 1, repr(suffix)
    for registry in registries:
        made = registry.new_id()
        assert registry.valid(made) and made.startswith(registry.prefix)
        assert all(not other.valid(made) for other in registries if other is not registry)


def test_a_status_file_is_written_whole_or_not_at_all(tmp_path: Path) -> None:
    write_status(tmp_path / "run", "status.json", {"status": "running", "progress": 0.5})
    write_status(tmp_path / "run", "status.json", {"status": "done", "progress": 1.0})
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["status.json"]  # no .tmp left behind
    assert json.loads((tmp_path / "run" / "status.json").read_text()) == {"status": "done", "progress": 1.0}
    with pytest.raises(ValueError):  # NaN is no JSON: refused, and the last good file stays
        write_status(tmp_path / "run", "status.json", {"status": "done", "progress": float("nan")})
    assert json.loads((tmp_path / "run" / "status.json").read_text())["progress"] == 1.0


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.name)
def test_a_restarted_server_serves_an_ended_run_as_its_own_server_did(kind: Kind, tmp_path: Path) -> None:
    run_id = kind.prefix + STAMP
    run = kind.write(tmp_path, run_id, "done")
    before = json.loads(json.dumps(run.status_dict(), default=str))  # what the API said while that server ran
    manager = kind.manager(tmp_path)  # a new server on the same data_dir
    assert manager.get(run_id) == before
    assert manager.cancel(run_id) == before  # nothing to cancel: the body
    (listed,) = manager.list()
    assert listed["id"] == run_id and listed["status"] == "done"


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.name)
def test_a_run_its_server_left_running_is_found_interrupted(kind: Kind, tmp_path: Path) -> None:
    run_id = kind.prefix + STAMP
    run = kind.write(tmp_path, run_id, "running")
    status_path = tmp_path / kind.subdir / run_id / kind.status_file
    manager = kind.manager(tmp_path)
    body = manager.get(run_id)
    assert body["status"] == "interrupted" and body["status"] in FINAL and body["id"] == run_id
    assert manager.list()[0]["status"] == "interrupted"
    assert manager.cancel(run_id)["status"] == "interrupted"
    assert manager.runs.run_dir(run_id) == status_path.parent  # its downloads are served (they are complete)
    assert json.loads(status_path.read_text())["status"] == "running"  # the file keeps what its server wrote
    if kind.name == "experiment":
        assert "server stopped" in body["error"] and body["files"] == {
            "data.csv": False, "data.mcap": False, "comparison.png": False, "frequency-response": False}
        assert "could not recover" in body["summary"]["error"]  # no run.mcap to recover from

    # the server that runs it: still running, and cancel reaches the run
    manager.runs.add(run_id, run)
    assert manager.get(run_id)["status"] == "running" and manager.list()[0]["status"] == "running"
    assert manager.cancel(run_id)["status"] == "running" and run.cancel.is_set()


def test_close_cancels_only_the_runs_still_going(tmp_path: Path) -> None:
    manager = BY_NAME["sweep"].manager(tmp_path)
    going = _sweep(tmp_path, SWEEP_ID_PREFIX + STAMP, "running")
    ended = _sweep(tmp_path, SWEEP_ID_PREFIX + "20260101-120001-0a1b2c", "done")
    manager.runs.add(going.sweep_id, going)
    manager.runs.add(ended.sweep_id, ended)
    manager.close()
    assert going.cancel.is_set() and not ended.cancel.is_set()


def test_a_real_server_restarted_on_a_data_dir_serves_interrupted_runs_and_404s_malformed_ids(tmp_path: Path) -> None:
    """Through the routes, unchanged: every kind's run left running is interrupted, a planted look-alike is not a run."""
    for kind in KINDS:
        kind.write(tmp_path, kind.prefix + STAMP, "running")
        good = tmp_path / kind.subdir / (kind.prefix + STAMP) / kind.status_file
        _plant(tmp_path / kind.subdir, kind.prefix + "notanid", kind.status_file, good.read_text())
    live, stop = start_server(test_settings(data_dir=tmp_path, captures_enabled=False))
    try:
        for kind in KINDS:
            run_id = kind.prefix + STAMP
            response = live.client.get(f"{kind.route}/{run_id}")
            assert response.status_code == 200 and response.json()["status"] == "interrupted", (kind.name, response.text)
            assert [b["id"] for b in live.client.get(kind.route).json()] == [run_id], kind.name
            for bad in (kind.prefix + "notanid", f"{run_id}%0A", "..%2F" + run_id):
                assert live.client.get(f"{kind.route}/{bad}").status_code == 404, (kind.name, bad)
    finally:
        stop()


def test_at_most_max_unfinished_runs_of_a_kind_and_a_refused_one_is_not_admitted(tmp_path: Path) -> None:
    """The run limit: MAX_UNFINISHED unfinished runs admitted, the next refused with Busy (503) naming
    them, nothing admitted; a run that ended or was withdrawn frees its place."""
    from server.errors import Busy
    from server.experiments.registry import MAX_UNFINISHED

    registry: RunRegistry[Any] = RunRegistry(tmp_path, "sweep-", "sweep.json", what="sweeps")
    runs = [SimpleNamespace(status="running", cancel=None, thread=None) for _ in range(MAX_UNFINISHED + 1)]
    ids = [f"sweep-20261224-0600{i:02d}-abcdef" for i in range(len(runs))]
    for run_id, run in zip(ids[:-1], runs[:-1]):
        registry.add(run_id, run)
    with pytest.raises(Busy) as refused:
        registry.add(ids[-1], runs[-1])
    assert refused.value.detail["unfinished"] == sorted(ids[:-1]) and "sweeps" in refused.value.detail["message"]
    assert registry.running(ids[-1]) is None
    runs[0].status = "done"
    registry.add(ids[-1], runs[-1])
    registry.withdraw(ids[-1])
    assert registry.running(ids[-1]) is None
    registry.add(ids[-1], runs[-1])  # the withdrawn place is free again
