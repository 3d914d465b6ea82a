"""Issue 13 deliverable 3 against fts-sim: the heading sent in every setpoint is flown. Real
fts-guidance, real fts-sim over real sockets; the referee is the simulator's own heading.

- ArduPilot, ``heading: hold`` (default): with yaw ignored ArduCopter's auto-yaw (and fts-sim's)
  turns the vehicle to face its travel (east here, 90 deg); held, it keeps the heading it had at
  engage (0 deg) through the flight and into BRAKE.
- PX4, ``heading: fixed`` 45 deg at 30 deg/s: it turns there at the rate limit and stays."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml

from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.single import fleet_yaml, service, stop_service


def scenario() -> Scenario:
    return Scenario(
        name="hdg", duration_s=120.0, agents=(AgentSpec("v0", (0.0, 0.0), (0.0, 40.0), 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip


def wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


@pytest.mark.slow
@pytest.mark.parametrize("dialect", ["ardupilot", "px4"])
def test_the_configured_heading_is_flown_through_the_flight_and_into_the_hold(
    tmp_path: Path, dialect: str
) -> None:
    path = fleet_yaml(tmp_path, (0.0, 40.0))  # fly east
    want_deg = 0.0
    if dialect == "px4":
        cfg = yaml.safe_load(path.read_text())
        cfg["vehicles"][0]["heading"] = {"mode": "fixed", "fixed_deg": 45.0, "rate_dps": 30.0}
        path.write_text(yaml.safe_dump(cfg))
        want_deg = 45.0
    engaged = "OFFBOARD" if dialect == "px4" else "GUIDED"
    hold = "LOITER" if dialect == "px4" else "BRAKE"
    with running_sim(dialect, 1, world=scenario(), plant="autopilot") as sim:
        v = sim.vehicles[0]
        proc = service(path, sim.endpoints()[0]["offboard"], "--arm-takeoff")
        errs: list[float] = []  # |heading - wanted| [deg] by the simulator, once turned
        turned = False
        try:
            wait_for(lambda: v.mode == engaged, 60, f"engaged in {engaged}")
            h0 = math.degrees(v.heading_rad)

            def flown() -> bool:
                nonlocal turned
                err = abs(wrap_deg(math.degrees(v.heading_rad) - want_deg))
                turned = turned or err < 1.0
                if turned:
                    errs.append(err)
                return math.hypot(v.pos_ne[0], v.pos_ne[1] - 40.0) < 1.0

            wait_for(flown, 60, "arrived at the goal east", every_s=0.05)
            assert proc.poll() is None
        finally:
            out = stop_service(proc)
        wait_for(lambda: v.mode == hold, 10, f"handed to {hold}")
        after = abs(wrap_deg(math.degrees(v.heading_rad) - want_deg))
    assert abs(wrap_deg(h0)) < 10.0  # it started north (PX4 turns from the first OFFBOARD tick)
    assert turned and len(errs) > 20, (errs, out[-2000:])
    assert max(errs) <= 5.0 and after <= 5.0, (max(errs), after)
    assert "heading" in out and "at engage" in out
