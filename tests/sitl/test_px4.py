"""PX4 SIH (real PX4 firmware, lockstep SIH physics): three vehicles, three fts-guidance
processes, one Zenoh router. In order, on the same three instances: a crossing through the
centre from take-off, a goal change with fts-goal, a kill -9 and restart while moving, Ctrl-C ->
AUTO.LOITER. Every figure is the autopilot's own truth (HIL_STATE_QUATERNION of the SIH).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from .conftest import LAW, require
from .fleetrun import (
    ARRIVAL_REASON,
    PX4_HEADING_REASON,
    Run,
    arrivals,
    check_rejoin,
    crossing_vehicles,
    ctrl_c_hold,
    figures,
    fleet_run,
    goal_change,
    kill_restart,
    max_heading,
    overshoots,
)
from .harness import PX4_LOITER, PX4_RTL, write_figures


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    require("px4")
    tmp: Path = tmp_path_factory.mktemp("sitl-px4")
    with fleet_run(tmp, "sitl-px4", crossing_vehicles(["px4"] * 3, "p")) as r:
        if "crossing" in r.legs:
            fig = figures(r, r.legs["crossing"])
            fig["params_set"] = {vid: v.t.params_set for vid, v in r.fleet.vehicles.items()}
            write_figures("px4_crossing", fig)
        yield r


def test_px4_crossing_from_takeoff_is_safe(run: Run) -> None:
    assert run.state["all_engaged"], run.debug()
    leg = run.leg("crossing")
    assert "error" not in leg.figures, leg.figures
    assert leg.settled, (leg.figures, run.debug())
    assert leg.figures["min_separation_m"] >= LAW["d_m"], leg.figures


@pytest.mark.xfail(strict=False, reason=ARRIVAL_REASON)
def test_px4_crossing_arrivals_within_Delta_e(run: Run) -> None:
    errs = arrivals(run.leg("crossing"))
    assert max(errs.values()) <= LAW["Delta_e"], errs


# Not strict: by SIH truth PX4 overshoots 0-1.3 m after A1-A6 (19 of 63 arrivals > 0.5 m in 7
# runs; A1-A5: 9 of 27 in 3 runs; 1.5-2.3 m before A1-A3). A6 removed the limit cycle at the
# goal; what is left is PX4's own after braking: its EKF 0.45-0.6 m off the truth and the
# vehicle flying away from the goal for 1-3 s against the velocity setpoint (docs/sitl.md 3).
@pytest.mark.xfail(strict=False, reason="issue 13: PX4 SIH overshoot by truth 0-1.3 m after "
                   "A1-A6 (about 1 arrival in 3 > 0.5 m): after braking its EKF is 0.45-0.6 m "
                   "off the truth and it flies 1-3 s away from the goal against the setpoint")  # fmt: skip
def test_px4_crossing_no_overshoot(run: Run) -> None:
    """docs/decisions.md A1-A3, A6: the airframe's limits (MPC_*), the arrival braking profile,
    the measured velocity in the observer and the terminal zone (1.5-2.3 m before them)."""
    o = overshoots(run.leg("crossing"))
    assert max(o.values()) <= 0.5, o


@pytest.mark.xfail(strict=False, reason=PX4_HEADING_REASON)
def test_px4_heading_held_through_crossing(run: Run) -> None:
    """heading: hold (the default), in every setpoint (type_mask 2055); by SIH truth."""
    assert max_heading(run.leg("crossing")) <= 5.0, run.leg("crossing").figures


def test_px4_observer_within_its_bound(run: Run) -> None:
    run.leg("crossing")
    obs = figures(run, run.leg("crossing"))["observer"]
    assert all(o["max_y_minus_rhat_m"] < LAW["delta_e"] for o in obs.values()), obs


def test_px4_goal_change_with_fts_goal(run: Run) -> None:
    leg = goal_change(run, "goal_change")
    assert "error" not in leg.figures, leg.figures
    assert leg.settled, (leg.figures, run.debug())
    assert leg.figures["min_separation_m"] >= LAW["d_m"], leg.figures


@pytest.mark.xfail(strict=False, reason=ARRIVAL_REASON)
def test_px4_goal_change_arrivals_within_Delta_e(run: Run) -> None:
    errs = arrivals(run.leg("goal_change"))
    assert max(errs.values()) <= LAW["Delta_e"], errs


def test_px4_kill9_and_restart_while_moving(run: Run) -> None:
    leg = kill_restart(run, "p1", {PX4_RTL, PX4_LOITER}, after="goal_change")
    assert run.state["failsafe_mode_seen"], run.state["failsafe_modes"]
    assert "error" not in leg.figures, leg.figures
    assert leg.settled, (leg.figures, run.debug())
    assert leg.figures["min_separation_m"] >= LAW["d_m"], leg.figures


def test_px4_rejoin_without_setpoint_step(run: Run) -> None:
    """docs/decisions.md A5: the restarted service waits to engage streaming the vehicle's own
    velocity and starts its observer there; after engage the velocity setpoint moves by <= the
    configured accel_max x one control period per tick and the acceleration setpoint ramps
    (the issue: ~4 m/s then 0, then 6.7-8 m/s)."""
    if "rejoin" not in run.state:
        pytest.skip("the kill/restart leg did not run")
    check_rejoin(run.state["rejoin"])


def test_px4_restart_resumes_runtime_goal(run: Run) -> None:
    """The goal set with fts-goal before the kill survives it (state.dir, docs/decisions.md B3):
    the restarted service reports it and the leg flies to it without a second fts-goal."""
    if "restarted_goal" not in run.state:
        pytest.skip("the kill/restart leg did not run")
    assert run.state["restarted_goal"] == run.state["runtime_goal"], run.state


def test_px4_restart_with_arm_takeoff_while_airborne_skips_the_takeoff(run: Run) -> None:
    """PX4 refuses NAV_TAKEOFF when higher ("Already higher than takeoff altitude"): the
    restarted service skips it instead of waiting takeoff_s."""
    if "takeoff_skipped" not in run.state:
        pytest.skip("the kill/restart leg did not run")
    assert run.state["takeoff_skipped"], run.debug()


def test_px4_ctrl_c_hands_over_to_loiter(run: Run) -> None:
    run.leg("crossing")
    out = ctrl_c_hold(run)
    assert set(out["rcs"].values()) == {0}, (out, run.debug())
    for vid, v in out["vehicles"].items():
        assert v["hold_mode"], (vid, v, run.debug())
        # PX4 SIH holds its EKF's position: 0.1-1.0 m by truth from the hold's start in AUTO.LOITER
        # (the EKF 0.45-0.6 m off the truth after braking, converging; a hover wanders 0.03-0.25
        # m/s), 0.4-1.9 m from the SIGINT; what this must catch (RTL's 30 m climb, the last
        # setpoint flown on) is metres per second
        assert v["drift_m"] < 2.0, (vid, v)


def test_px4_heading_held_into_loiter(run: Run) -> None:
    """The issue saw PX4 re-yaw on entering AUTO.LOITER: over ~4 s of truth after the
    hand-over the heading stays within 5 deg of the heading at engage (AUTO.LOITER keeps the
    yaw it is entered with, and the setpoints held it)."""
    if "hold" not in run.state:
        pytest.skip("the hold test did not run")
    yaws = {vid: v["heading_change_deg"] for vid, v in run.state["hold"]["vehicles"].items()}
    assert max(yaws.values()) <= 5.0, yaws
    errs = {vid: v["heading_error_deg"] for vid, v in run.state["hold"]["vehicles"].items()}
    assert max(errs.values()) <= 5.0, errs
