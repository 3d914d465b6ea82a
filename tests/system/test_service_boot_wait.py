"""Issue 13 deliverable 2 against fts-sim: a service started with a booting autopilot waits for
it past its origin timeout while the autopilot makes progress, and gives up (exit 7, saying
why) when it does not. fts-sim's EKF gets its position ``ekf_delay_s`` (15 s here) after its start (no origin,
no LOCAL_POSITION_NED before); its HEARTBEAT says MAV_STATE_BOOT until then."""

from __future__ import annotations

from pathlib import Path

import pytest

from guidance.exitcodes import ExitCode
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.single import final_counters, fleet_yaml, run_service, service, stop_service


def scenario() -> Scenario:
    return Scenario(
        name="boot", duration_s=120.0, agents=(AgentSpec("v0", (0.0, 0.0), (30.0, 0.0), 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_a_booting_autopilot_is_waited_for_past_the_origin_timeout(
    tmp_path: Path, dialect: str
) -> None:
    with running_sim(dialect, 1, world=scenario(), plant="autopilot", ekf_delay_s=15.0) as sim:
        v = sim.vehicles[0]
        proc = service(fleet_yaml(tmp_path, (30.0, 0.0)), sim.endpoints()[0]["offboard"],
                       "--arm-takeoff", "--set", "timeouts.origin_s=1",
                       "--set", "timeouts.progress_s=30")  # fmt: skip
        try:
            wait_for(lambda: v.mode in ("OFFBOARD", "GUIDED"), 90, "engaged")
            assert proc.poll() is None
        finally:
            out = stop_service(proc)
    assert proc.returncode == ExitCode.OK, out
    assert final_counters(out).get("boot_wait_extended") == 1, out
    assert "but the autopilot is still booting" in out and "waiting for the EKF origin" in out


def test_an_autopilot_without_progress_ends_the_setup_with_exit_7(tmp_path: Path) -> None:
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=60.0) as sim:
        r = run_service(fleet_yaml(tmp_path, (30.0, 0.0)), sim.endpoints()[0]["offboard"],
                        "--set", "timeouts.origin_s=1", "--set", "timeouts.progress_s=1")  # fmt: skip
    assert r.returncode == ExitCode.SETUP_FAILED, r.stderr
    assert "no GPS_GLOBAL_ORIGIN / HOME_POSITION within 1 s" in r.stderr
    assert "made no progress for" in r.stderr and "Traceback" not in r.stderr
