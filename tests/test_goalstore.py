"""The latest accepted goal survives a restart (issue 13.6b): the store (atomic, strict, a
degradation never a crash) and the service's resume rules (the config's goal unchanged, the goal
rules still accepting it), on the real Service with an honest fake link."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from guidance.service.config import ServiceConfig, load_service_config
from guidance.service.goalstore import GoalStore, GoalStoreError
from guidance.service.service import Service
from guidance.testing.fakelink import FakeLink

EXAMPLE = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"


def test_round_trip_atomic_and_nothing_left_behind(tmp_path: Path) -> None:
    s = GoalStore(tmp_path / "state", "demo", "v0")
    assert s.load() is None  # no file yet: nothing to resume
    s.save((12.5, -3.0), (40.0, 0.0), 1.7e9)
    s.save((13.5, -4.0), (40.0, 0.0), 1.7e9 + 1)
    got = s.load()
    assert got is not None and got.goal_m == (13.5, -4.0) and got.config_goal_m == (40.0, 0.0)
    assert [p.name for p in (tmp_path / "state").iterdir()] == ["demo.v0.goal.json"]


@pytest.mark.parametrize(
    "text, why",
    [
        ("{not json", "Expecting"),
        ('{"schema_version": 1, "fleet": "demo", "id": "v9", "north_m": 1, "east_m": 2, '
         '"config_goal_m": [0, 0], "accepted_at_s": 1}', "not this vehicle"),
        ('{"schema_version": 1, "fleet": "demo", "id": "v0", "north_m": true, "east_m": 2, '
         '"config_goal_m": [0, 0], "accepted_at_s": 1}', "finite numbers"),
        ('{"schema_version": 1, "fleet": "demo", "id": "v0", "north_m": 1, "east_m": 2, '
         '"config_goal_m": [0, 0, 5], "accepted_at_s": 1}', "finite numbers"),
        ("x" * 5000, "at most"),
    ],
)  # fmt: skip
def test_an_unusable_file_is_an_error_naming_it(tmp_path: Path, text: str, why: str) -> None:
    s = GoalStore(tmp_path, "demo", "v0")
    s.path.write_text(text)
    with pytest.raises(GoalStoreError, match=why) as ei:
        s.load()
    assert str(s.path) in str(ei.value)


def test_an_unwritable_directory_is_an_error_not_a_crash(tmp_path: Path) -> None:
    (tmp_path / "blocked").write_text("a file where the directory should be")
    with pytest.raises(GoalStoreError, match="cannot be written"):
        GoalStore(tmp_path / "blocked", "demo", "v0").save((1.0, 2.0), (0.0, 0.0), 1.0)


def _cfg(tmp_path: Path, **state: str) -> ServiceConfig:
    cfg, _ = load_service_config(EXAMPLE)
    return dataclasses.replace(
        cfg, state=dataclasses.replace(cfg.state, dir=str(tmp_path), **state)
    )


def test_an_accepted_goal_is_saved_and_a_restart_resumes_it(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    vid = cfg.vehicles[0].id
    first = Service(cfg, vid, FakeLink(), None)
    assert first.status()["goal_source"] == "config"
    ok, _ = first.set_goal(11.0, 7.0)
    assert ok and first.status()["goal_source"] == "request"
    again = Service(cfg, vid, FakeLink(), None)  # the restarted process
    st = again.status()
    assert st["goal"] == {"north_m": 11.0, "east_m": 7.0} and st["goal_source"] == "resumed"
    assert "goal_resumed" in st["flags"] and st["counters"]["goal_resumed"] == 1


def test_not_resumed_when_the_config_goal_changed_or_the_rules_refuse(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    vid = cfg.vehicles[0].id
    Service(cfg, vid, FakeLink(), None).set_goal(11.0, 7.0)
    moved = dataclasses.replace(cfg.vehicles[0], goal_m=(cfg.vehicles[0].goal_m[0] + 1.0,
                                                          cfg.vehicles[0].goal_m[1]))  # fmt: skip
    cfg2 = dataclasses.replace(cfg, vehicles=(moved, *cfg.vehicles[1:]))
    st = Service(cfg2, vid, FakeLink(), None).status()
    assert st["goal_source"] == "config" and st["goal"]["north_m"] == moved.goal_m[0]
    # the saved goal (11, 7) is now outside a smaller geofence: refused, counted, config goal
    near = dataclasses.replace(cfg.vehicles[0], goal_m=(5.0, 0.0))
    base = dataclasses.replace(cfg, vehicles=(near, *cfg.vehicles[1:]))
    Service(base, vid, FakeLink(), None).set_goal(11.0, 7.0)
    g = dataclasses.replace(cfg.fleet.geofence, north_max_m=10.0)
    small = dataclasses.replace(base, fleet=dataclasses.replace(cfg.fleet, geofence=g))
    st = Service(small, vid, FakeLink(), None).status()
    assert st["goal_source"] == "config" and st["goal"]["north_m"] == 5.0
    assert st["counters"]["goal_resume_refused"] == 1


def test_a_broken_state_file_flies_the_config_goal_and_says_so(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    vid = cfg.vehicles[0].id
    GoalStore(tmp_path, cfg.fleet.name, vid).path.write_text(json.dumps([1, 2]))
    st = Service(cfg, vid, FakeLink(), None).status()
    assert st["goal_source"] == "config" and "state_failed" in st["flags"]
    assert st["counters"]["state_error"] == 1
