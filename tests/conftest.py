"""Suite-wide settings: the Hypothesis profile of the property tests, and one temporary root.

Temporary files: every `tempfile` directory the suite makes (servers' data directories, browser
profiles, emulator status files — in this process and, through TMPDIR, in the processes it
starts) goes under one root per session, removed when the session ends. A run used to leave
≈ 200 directories in /tmp.

Markers (pyproject.toml): `browser` is set here on every test that uses the `page` or `browser`
fixture; `slow` on each test of ten seconds or more (measured with `--durations`, which `make test`
prints; tests/benchmarks, the benchmarks run whole, all of them). `make test-fast` runs the rest.

A verdict must never depend on the machine's speed or load, nor on luck: no per-example
deadline (Hypothesis' default 200 ms is a timing assertion), and derandomised, so every run
tries the same examples (the ones the property tests were checked against, mutants included).
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest
from hypothesis import HealthCheck, settings

SESSION_TMP = tempfile.mkdtemp(prefix="powersteer-tests-")
tempfile.tempdir = SESSION_TMP
os.environ["TMPDIR"] = SESSION_TMP


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if {"page", "browser"} & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.browser)
        if item.path.parent.name == "benchmarks":  # every benchmark run whole, with --smoke
            item.add_marker(pytest.mark.slow)


def pytest_sessionfinish(session: object, exitstatus: int) -> None:
    shutil.rmtree(SESSION_TMP, ignore_errors=True)


settings.register_profile(
    "powersteer",
    deadline=None,
    derandomize=True,
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("powersteer")
