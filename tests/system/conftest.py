"""Fixtures of the system tests: a live fleet (``live_fleet``) and fts-swarm runs (``swarm``),
each cleaned up even when the test fails; on failure every process's log tail is printed."""

from __future__ import annotations

from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.system.fleet import LiveFleet, SwarmRun

CALL_FAILED = pytest.StashKey[bool]()  # set by the hook below: did the test's call phase fail?


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, Any, None]:
    outcome = yield
    rep: pytest.TestReport = outcome.get_result()
    if rep.when == "call":
        item.stash[CALL_FAILED] = rep.failed


@pytest.fixture
def live_fleet(
    tmp_path: Path, request: pytest.FixtureRequest
) -> Iterator[Callable[[str], LiveFleet]]:
    """``make(name)``: a new, empty LiveFleet under tmp_path/name (start_sim, write_config,
    spawn on it); all of them are closed at the end, their logs printed if the test failed."""
    made: list[LiveFleet] = []

    def make(name: str) -> LiveFleet:
        f = LiveFleet(tmp_path / name)
        made.append(f)
        return f

    try:
        yield make
    finally:
        if request.node.stash.get(CALL_FAILED, True):
            for f in made:
                print(f.procs.tails())
        for f in made:
            f.close()


@pytest.fixture
def swarm(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Callable[..., SwarmRun]]:
    """``start(scenario, *args)``: fts-swarm on a scenario file; stopped (SIGINT, then every
    process mentioning its output directory killed) at the end."""
    runs: list[SwarmRun] = []

    def start(scenario: Path, *args: str) -> SwarmRun:
        r = SwarmRun(tmp_path, scenario, *args)
        runs.append(r)
        return r

    try:
        yield start
    finally:
        if request.node.stash.get(CALL_FAILED, True):
            for r in runs:
                print(r.text()[-5000:])
        for r in runs:
            r.close()
