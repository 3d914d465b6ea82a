"""The service's setup on fts-sim reads every autopilot parameter it asks for (airframe limits and
failsafe), on both dialects: no ``failsafe_unknown``, no parameter wait running out, the law's
limits as configured (the ideal plant's parameters do not lower them)."""

from __future__ import annotations

from pathlib import Path

import pytest

from guidance.service.airframe import ARDUPILOT_PARAMS, PX4_PARAMS
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.single import fleet_yaml, service, stop_service

ENGAGED = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
NAMES = {
    "px4": (*PX4_PARAMS, "COM_OF_LOSS_T", "COM_OBL_RC_ACT"),
    "ardupilot": (*ARDUPILOT_PARAMS, "GUID_TIMEOUT", "FS_GCS_ENABLE"),
}


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_setup_reads_every_parameter_and_raises_no_failsafe_unknown(
    dialect: str, tmp_path: Path
) -> None:
    world = Scenario(
        name="params", duration_s=120.0, agents=(AgentSpec("v0", (0.0, 0.0), (40.0, 0.0), 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip
    with running_sim(dialect, 1, world=world, plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        proc = service(fleet_yaml(tmp_path, (40.0, 0.0)), sim.endpoints()[0]["offboard"],
                       "--arm-takeoff")  # fmt: skip
        try:
            wait_for(lambda: v.mode == ENGAGED[dialect] and v.armed, 60, "engaged")
        finally:
            out = stop_service(proc)
        assert v.stats["param_unknown"] == 0, out  # nothing asked that fts-sim does not serve
        assert v.stats["param_read"] >= len(NAMES[dialect]), out
    assert "failsafe_unknown" not in out and "not answered within" not in out, out
    assert "not read within" not in out and "unknown" not in out.split("airframe (")[0][-200:]
    line = next(ln for ln in out.splitlines() if "airframe (" in ln)
    for name in NAMES[dialect][: len(NAMES[dialect]) - 2]:
        assert f"{name}=" in line, line  # the airframe limits were read ...
    # ... and the law's limits stay as configured (config/fleet-example.yaml).
    for what in ("speed_max", "velocity_max", "accel_max"):
        before, after = line.split(f"{what} ")[1].split(" m/s")[0].split(" -> ")
        assert before == after, line
    # The failsafe parameters read: PX4's default Return set to Hold, ArduPilot's GCS loss off.
    said = {"px4": "COM_OBL_RC_ACT = 3 (Return)", "ardupilot": "GCS loss -> FS_GCS_ENABLE = 0"}
    assert said[dialect] in out, out
