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
            write_figures("px4_crossing", figures(r, r.legs["crossing"]))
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


@pytest.mark.xfail(strict=True, reason="issue 13: overshoot at every PX4 arrival (law brakes at "
                   "accel_max the velocity loop cannot follow)")  # fmt: skip
def test_px4_crossing_no_overshoot(run: Run) -> None:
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


# Not strict: the step shows only when PX4's RTL is flying home at the rejoin (the issue: ~4 m/s
# then 0, then 6.7-8 m/s); a rejoin during RTL's climb or at home has nothing to step from.
@pytest.mark.xfail(strict=False, reason="issue 13: rejoin starts from zero velocity, not the "
                   "vehicle's measured velocity")  # fmt: skip
def test_px4_rejoin_without_setpoint_step(run: Run) -> None:
    if "rejoin" not in run.state:
        pytest.skip("the kill/restart leg did not run")
    rj = run.state["rejoin"]
    assert rj["first_setpoint_error_mps"] <= LAW["accel_max"] * 0.02 + 0.5, rj
    assert rj["max_step_over_limit"] <= 1.1, rj


@pytest.mark.xfail(strict=True, reason="issue 13: a restarted service forgets the goal set "
                   "with fts-goal and flies to the config goal")  # fmt: skip
def test_px4_restart_resumes_runtime_goal(run: Run) -> None:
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
        assert v["drift_m"] < 1.5, (vid, v)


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
