"""Issue 12, deliverable 5 (first half): the autopilot's own offboard-loss action. PX4 SITL's
default with no RC is Return (COM_OBL_RC_ACT = 3): killed, the service's vehicle would fly
straight home through the fleet. At setup the service reads it and sets Hold (5), or refuses
(exit 7). Real fts-guidance against fts-sim (which serves COM_OBL_RC_ACT / COM_OF_LOSS_T over
the parameter protocol and acts on them); the simulator's mode after a SIGKILL is the referee."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from guidance.exitcodes import ExitCode
from sim_bridge.mavsim.dialect_px4 import Px4Vehicle
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.single import final_counters, fleet_yaml, run_service, service, stop_service


def scenario() -> Scenario:
    return Scenario(
        name="fs", duration_s=120.0, agents=(AgentSpec("v0", (0.0, 0.0), (60.0, 0.0), 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip


@pytest.mark.slow
def test_return_on_offboard_loss_is_set_to_hold_and_a_killed_service_leaves_it_holding(
    tmp_path: Path,
) -> None:
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        assert isinstance(v, Px4Vehicle)
        assert v.params["COM_OBL_RC_ACT"][0] == 3  # PX4's default without RC: Return
        proc = service(fleet_yaml(tmp_path, (60.0, 0.0)), sim.endpoints()[0]["offboard"],
                       "--arm-takeoff")  # fmt: skip
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")
            assert v.params["COM_OBL_RC_ACT"][0] == 5  # Hold, written at setup
            proc.send_signal(signal.SIGKILL)  # the service dies: the autopilot's failsafe acts
            proc.wait(10)
            wait_for(lambda: v.stats["offboard_lost"] > 0, 10, "offboard loss")
            assert v.mode == "LOITER" and v.armed and not v.landed  # held, not flown home
        finally:
            out = stop_service(proc)
    assert "COM_OBL_RC_ACT = 3 (Return)" in out and "set to 5 (Hold)" in out


def test_refuse_policy_ends_the_setup_with_exit_7(tmp_path: Path) -> None:
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        assert isinstance(v, Px4Vehicle)
        r = run_service(fleet_yaml(tmp_path, (60.0, 0.0)), sim.endpoints()[0]["offboard"],
                        "--set", "failsafe.offboard_loss=refuse")  # fmt: skip
        assert v.params["COM_OBL_RC_ACT"][0] == 3  # untouched
    assert r.returncode == ExitCode.SETUP_FAILED, r.stderr
    assert "COM_OBL_RC_ACT = 3 (Return)" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_a_stalled_service_re_engages_after_the_failsafe_of_its_own_stall(tmp_path: Path) -> None:
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        proc = service(fleet_yaml(tmp_path, (60.0, 0.0)), sim.endpoints()[0]["offboard"],
                       "--arm-takeoff")  # fmt: skip
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")
            # the service takes itself as engaged once it has the mode change's ack: 2 s of the
            # simulator's clock later it surely has (else a stall mid-engage is a retry)
            t_engaged = v.t_s
            wait_for(lambda: v.t_s > t_engaged + 2.0, 10, "2 s in OFFBOARD")
            proc.send_signal(signal.SIGSTOP)  # the whole process stalls (GC pause, swap ...)
            try:
                wait_for(lambda: v.mode == "LOITER", 10, "the autopilot's offboard-loss hold")
            finally:
                proc.send_signal(signal.SIGCONT)
            wait_for(lambda: v.mode == "OFFBOARD", 20, "re-engaged by itself")
            assert proc.poll() is None
        finally:
            out = stop_service(proc)
    assert proc.returncode == ExitCode.OK, out
    c = final_counters(out)
    # >= 1: on a loaded machine the resumed process may stall once more by itself
    assert c.get("stall_failsafes", 0) >= 1 and c.get("overrides", 0) == 0, out
    assert "after our setpoint stream stalled" in out
