"""Issue 12, deliverable 6: the service's own faults. A record that cannot be written is a
flagged, counted degradation (the vehicle flies on); an unexpected exception in the control tick
brakes, hands the vehicle to hold and exits 70 with a one-line reason. Real fts-guidance
processes against fts-sim; the simulator's state is the referee."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from guidance.exitcodes import ExitCode
from guidance.service.config import load_service_config
from guidance.service.service import Service
from guidance.testing.fakelink import FakeLink
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.single import ROOT, final_counters, fleet_yaml, service, stop_service

GOAL, START = (40.0, 0.0), (0.0, 0.0)
# A bug injected from outside (the production code has no hook): the 100th engaged tick raises.
BUGGY = """
import sys
from guidance.service import controller
orig = controller.Controller.tick
n = [0]
def tick(self, s, nb, active, brake=False):
    if active:
        n[0] += 1
        if n[0] == 100:
            raise RuntimeError("injected bug in the tick")
    return orig(self, s, nb, active, brake)
controller.Controller.tick = tick
from guidance.service.cli import main
sys.exit(main(sys.argv[1:]))
"""


def scenario() -> Scenario:
    return Scenario(
        name="faults", duration_s=120.0, agents=(AgentSpec("v0", START, GOAL, 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip


def test_record_that_cannot_be_opened_is_a_flagged_degradation(tmp_path: Path) -> None:
    cfg, _ = load_service_config(ROOT / "config" / "fleet-example.yaml")
    svc = Service(cfg, "v0", FakeLink(), None, record_path=Path("/proc/no/such/dir/r.csv"))
    assert svc.loop.record is None
    st = svc.status()
    assert "record_failed" in st["flags"] and st["counters"]["record_error"] == 1


@pytest.mark.slow
def test_full_disk_record_is_a_degradation_and_the_vehicle_flies_on(tmp_path: Path) -> None:
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        proc = service(fleet_yaml(tmp_path, GOAL), sim.endpoints()[0]["offboard"],
                       "--arm-takeoff", "--record", "/dev/full")  # fmt: skip
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")

            def at_goal() -> bool:
                n, e = v.pos_ne[0] + v.home_ne_m[0], v.pos_ne[1] + v.home_ne_m[1]
                return math.hypot(n - GOAL[0], e - GOAL[1]) < 2.0

            wait_for(at_goal, 40, "at the goal despite the full disk")
            assert proc.poll() is None and v.mode == "OFFBOARD"
        finally:
            out = stop_service(proc)
    assert proc.returncode == ExitCode.OK, out
    assert "record /dev/full cannot be written" in out and "Traceback" not in out
    assert final_counters(out).get("record_error", 0) >= 1


@pytest.mark.slow
def test_bug_in_the_tick_brakes_holds_and_exits_70_with_one_line(tmp_path: Path) -> None:
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        cfg = fleet_yaml(tmp_path, GOAL)
        url = sim.endpoints()[0]["offboard"]
        proc = subprocess.Popen(
            [sys.executable, "-c", BUGGY, "--config", str(cfg), "--vehicle", "v0", "--mavlink",
             url, "--no-zenoh", "--arm-takeoff"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")
            wait_for(lambda: proc.poll() is not None, 30, "the service ends on its bug")
            mode, armed, landed, z_m = v.mode, v.armed, v.landed, v.z_m
        finally:
            out = stop_service(proc)
    assert mode == "LOITER", out  # handed to the firmware's hold, not left to the failsafe
    assert (
        armed and not landed and abs(z_m + 6.0) < 1.5
    )  # still flying, held    assert proc.returncode == ExitCode.INTERNAL == 70, out
    last = [ln for ln in out.splitlines() if "stopped on an internal error" in ln]
    assert len(last) == 1, out
    assert "RuntimeError in the control tick: injected bug in the tick" in last[0]
    assert "handed to hold" in last[0] and "exit 70" in last[0]
