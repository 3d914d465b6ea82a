"""Issue 12, deliverable 2: the geofence on the actual position. A vehicle more than margin_m
outside the fence is flown back to the nearest point inside (the law's goal, so collision
avoidance stays on), flagged and counted, then resumes its goal; or handed to hold. Real
fts-guidance processes against fts-sim; the simulator's true position is the referee."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml

from guidance.exitcodes import ExitCode
from guidance.service.config import Geofence
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.single import final_counters, service, stop_service

ROOT = Path(__file__).resolve().parents[2]
FENCE = {"north_min_m": 20.0, "north_max_m": 300.0, "east_min_m": -300.0, "east_max_m": 300.0}
GOAL = (250.0, 250.0)


def test_return_point_and_distance() -> None:
    g = Geofence(**FENCE, margin_m=5.0)  # type: ignore[arg-type]
    assert g.outside_m(0.0, 0.0) == 20.0 and g.outside_m(100.0, 0.0) == 0.0
    assert g.return_point(0.0, 0.0) == (25.0, 0.0)
    assert g.return_point(400.0, 400.0) == (295.0, 295.0)
    tiny = Geofence(0.0, 4.0, 0.0, 4.0, margin_m=5.0)
    assert tiny.return_point(-50.0, 9.0) == (2.0, 2.0)  # the centre when too small


def fleet(tmp_path: Path, action: str) -> Path:
    cfg = yaml.safe_load((ROOT / "config" / "fleet-example.yaml").read_text())
    cfg["vehicles"] = [{"id": "v0", "altitude_m": 6.0, "goal_m": list(GOAL)}]
    cfg["records"] = {"dir": ""}
    cfg["fleet"]["geofence"] = {**FENCE, "margin_m": 5.0, "breach_action": action}
    p = tmp_path / "fleet.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def scenario() -> Scenario:  # the vehicle takes off 20 m south of the fence
    return Scenario(
        name="fence", duration_s=120.0, agents=(AgentSpec("v0", (0.0, 0.0), GOAL, 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip


def fleet_ne(v: Any) -> tuple[float, float]:
    return v.pos_ne[0] + v.home_ne_m[0], v.pos_ne[1] + v.home_ne_m[1]


@pytest.mark.slow
def test_outside_the_fence_the_vehicle_is_flown_straight_back_inside(tmp_path: Path) -> None:
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        proc = service(fleet(tmp_path, "return"), sim.endpoints()[0]["offboard"], "--arm-takeoff")
        try:
            wait_for(lambda: fleet_ne(v)[0] >= FENCE["north_min_m"], 60, "back inside")
            n, e = fleet_ne(v)
            # the shortest way in (due north), not the way to the goal (45 deg: e ~ 20 m here)
            assert abs(e) < 3.0, (n, e)
            wait_for(lambda: fleet_ne(v)[1] > 30.0, 30, "on to the goal once inside")
            assert v.mode == "OFFBOARD" and proc.poll() is None
            assert fleet_ne(v)[0] >= FENCE["north_min_m"] - 1.0  # it stays inside
        finally:
            out = stop_service(proc)
    assert proc.returncode == ExitCode.OK, out
    c = final_counters(out)
    assert c.get("geofence_breach", 0) == 1 and c.get("geofence_ticks", 0) > 0, c
    assert "outside the geofence" in out and "inside the geofence again" in out


@pytest.mark.slow
def test_outside_the_fence_with_action_hold_hands_the_vehicle_to_hold(tmp_path: Path) -> None:
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        proc = service(fleet(tmp_path, "hold"), sim.endpoints()[0]["offboard"], "--arm-takeoff")
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged")
            wait_for(lambda: v.mode == "LOITER", 30, "handed to hold")
            assert proc.poll() is None  # still running, in state held, not crashed
            assert math.hypot(*v.vel_ne) < 5.0
        finally:
            out = stop_service(proc)
    assert proc.returncode == ExitCode.OK, out
    assert "outside the geofence: handing the vehicle to hold" in out
