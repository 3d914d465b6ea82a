"""Issue 12, deliverable 3 (own position): the innovation gate on LOCAL_POSITION_NED. A sample
the vehicle cannot have reached since the last accepted one is rejected and counted; a short
glitch leaves the vehicle flying; a persistent one means the own position is unreliable: the
vehicle is handed to hold and the log says why. Real fts-guidance against fts-sim."""

from __future__ import annotations

from pathlib import Path

import pytest

from guidance.exitcodes import ExitCode
from guidance.law import Neighbours, make_law
from guidance.params import LawParams
from guidance.service.controller import Controller, PositionGate
from guidance.service.link import PositionSample
from sim_bridge.mavsim.config import VehicleFaults
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.single import final_counters, fleet_yaml, service, stop_service


def _no_neighbours(r_hat: tuple[float, float]) -> tuple[Neighbours, bool]:
    return Neighbours.empty(1), False


def test_gate_rejects_out_of_reach_then_declares_unreliable() -> None:
    gate = PositionGate(speed_mps=22.0, slack_m=5.0, unreliable_s=0.3)
    ctl = Controller(make_law(LawParams()), (0.0, 0.0), (0.0, 0.0, 0.0), -10.0, gate=gate)
    nb = _no_neighbours
    assert ctl.tick(PositionSample(0, 0.0, 0.0, -10.0), nb, False) is not None
    assert ctl.tick(PositionSample(20, 0.4, 0.0, -10.0), nb, False) is not None  # 0.4 m, 20 ms
    for k in range(2, 20):  # 2.9 km away for 0.36 s
        assert ctl.tick(PositionSample(20 * k, 2900.0, 0.0, -10.0), nb, False) is None
    assert ctl.counters["gate_jump"] == 18 and ctl.unreliable
    assert ctl.tick(PositionSample(400, 1.0, 0.0, -10.0), nb, False) is not None  # back: fine
    assert not ctl.unreliable


@pytest.mark.slow
def test_short_glitch_is_rejected_long_one_hands_the_vehicle_to_hold(tmp_path: Path) -> None:
    goal = (80.0, 0.0)
    sc = Scenario(
        name="pos", duration_s=120.0, agents=(AgentSpec("v0", (0.0, 0.0), goal, 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip
    faults = VehicleFaults(glitches=((20.0, 20.1, 2900.0, 0.0), (26.0, 36.0, 0.0, 60.0)))
    with running_sim(
        "px4", 1, world=sc, plant="autopilot", ekf_delay_s=0.5, faults={"0": faults}
    ) as sim:
        v = sim.vehicles[0]
        proc = service(fleet_yaml(tmp_path, goal), sim.endpoints()[0]["offboard"], "--arm-takeoff")
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")
            assert v.t_s < 20.0, "engaged too late for the test's glitch windows"
            wait_for(lambda: v.t_s > 21.0, 30, "past the short glitch")
            assert v.mode == "OFFBOARD" and proc.poll() is None  # flies on
            wait_for(lambda: v.mode == "LOITER", 20, "handed to hold in the long glitch")
            assert v.t_s < 28.0  # within a second or so of the spoofed 60 m offset
            assert proc.poll() is None
        finally:
            out = stop_service(proc)
    assert proc.returncode == ExitCode.OK, out
    c = final_counters(out)
    assert c.get("samples.gate_jump", 0) >= 5 and c.get("position_unreliable", 0) == 1, c
    assert "own position unreliable" in out and "handing the vehicle to hold" in out
