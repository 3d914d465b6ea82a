"""Sim in the loop: the real fts-guidance service (a process) flies an fts-sim vehicle to its goal;
the simulator's ground truth is the referee. PX4 dialect, per-vehicle origin != fleet origin."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import yaml

from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.fleet import Processes

ROOT = Path(__file__).resolve().parents[2]
GOAL = (140.0, 10.0)
START = (100.0, 0.0)


@pytest.mark.slow
def test_service_flies_sim_vehicle_to_goal_and_hands_over_to_hold(tmp_path: Path) -> None:
    cfg = yaml.safe_load((ROOT / "config" / "fleet-example.yaml").read_text())
    cfg["vehicles"] = [
        {"id": "v0", "altitude_m": 6.0, "goal_m": list(GOAL), "origin_offset_m": None}
    ]
    cfg["records"] = {"dir": str(tmp_path / "svc")}
    (tmp_path / "fleet.yaml").write_text(yaml.safe_dump(cfg))
    sc = Scenario(
        name="e2e",
        duration_s=60.0,
        agents=(AgentSpec("v0", START, GOAL, 6.0),),
        sensing=SensingSpec(model="none"),
    )
    with running_sim("px4", 1, world=sc, plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        url = sim.endpoints()[0]["offboard"]
        procs = Processes(tmp_path)
        try:
            procs.start(
                "v0",
                [sys.executable, "-m", "guidance.service.cli", "--config",
                 str(tmp_path / "fleet.yaml"), "--vehicle", "v0", "--mavlink", url,
                 "--no-zenoh", "--arm-takeoff"],
            )  # fmt: skip

            def fleet_err() -> float:
                n = v.pos_ne[0] + v.home_ne_m[0]
                e = v.pos_ne[1] + v.home_ne_m[1]
                return math.hypot(n - GOAL[0], e - GOAL[1])

            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")
            wait_for(lambda: fleet_err() < 1.5 and math.hypot(*v.vel_ne) < 0.5, 40, "at the goal")
            assert abs(v.z_m + 6.0) < 1.0
            rc = procs.stop(timeout_s=15.0)["v0"]
            assert rc == 0, procs.tails()
        except BaseException:
            print(procs.tails())
            raise
        finally:
            procs.close()
        # On shutdown the service hands the vehicle to Hold before its stream stops: no RTL.
        wait_for(lambda: v.mode == "LOITER", 5, "AUTO.LOITER after the service exits")
        assert v.stats["offboard_lost"] == 0
        assert v.stats["sp_ignored_invalid"] == 0 and v.stats["misaddressed"] == 0
