"""ArduCopter SITL (real ArduCopter 4.7 firmware, built-in "+" quad physics) from a cold boot:
three vehicles, three fts-guidance processes started together with the SITL (each SITL boots
only once its SERIAL0 is connected: the service's link), one Zenoh router. In order, on the
same three instances: the crossing from take-off, a kill -9 and restart while moving, Ctrl-C ->
BRAKE. Every figure is the SITL physics' own truth (SIMSTATE on SERIAL1).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from .conftest import LAW, require
from .fleetrun import (
    Run,
    arrivals,
    check_rejoin,
    crossing_vehicles,
    ctrl_c_hold,
    figures,
    fleet_run,
    kill_restart,
    max_heading,
    overshoots,
)
from .harness import AP_BRAKE, AP_GUIDED, write_figures


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    require("ardupilot")
    tmp: Path = tmp_path_factory.mktemp("sitl-ap")
    with fleet_run(tmp, "sitl-ap", crossing_vehicles(["ardupilot"] * 3, "a")) as r:
        if "crossing" in r.legs:
            fig = figures(r, r.legs["crossing"])
            fig["default_timeout_exits"] = r.state["default_timeout_exits"]
            write_figures("ardupilot_crossing", fig)
        yield r


def test_ardupilot_cold_boot_with_default_timeouts(run: Run) -> None:
    """With the default timeouts a service waits for a booting ArduCopter (origin ~20-28 s,
    LOCAL_POSITION_NED ~41-45 s after boot) and never exits (it did: exit 7 twice, issue 13)."""
    assert run.state["default_timeout_exits"] == {}, run.state["default_timeout_exits"]
    assert run.state["all_engaged"], run.debug()


def test_ardupilot_crossing_from_cold_boot(run: Run) -> None:
    assert run.state["all_engaged"], run.debug()
    leg = run.leg("crossing")
    assert "error" not in leg.figures, leg.figures
    assert leg.settled, (leg.figures, run.debug())


def test_ardupilot_crossing_true_separation(run: Run) -> None:
    """With the observer inside its bound (docs/decisions.md A3; before: |y - r_hat| 7.5-16 m
    and true separations of 0.05 and 0.13 m in two of five crossings)."""
    leg = run.leg("crossing")
    assert leg.figures["min_separation_m"] >= LAW["d_m"], leg.figures


def test_ardupilot_crossing_arrivals_within_Delta_e(run: Run) -> None:
    errs = arrivals(run.leg("crossing"))
    assert max(errs.values()) <= LAW["Delta_e"], errs


def test_ardupilot_crossing_no_overshoot(run: Run) -> None:
    """docs/decisions.md A1-A3 (1.5-2.8 m before them: the law braked harder than ArduCopter's
    WPNAV_ACCEL-shaped velocity loop follows)."""
    o = overshoots(run.leg("crossing"))
    assert max(o.values()) <= 0.5, o


def test_ardupilot_heading_held_through_crossing(run: Run) -> None:
    """heading: hold (the default): the heading at engage, in every setpoint (type_mask 2055);
    by SIMSTATE yaw, from each vehicle's engage to its arrival."""
    leg = run.leg("crossing")
    truth = max(v["heading_drift_deg"] for v in leg.figures["vehicles"].values())
    assert truth <= 5.0, leg.figures  # by SIMSTATE alone
    assert max_heading(leg) <= 5.0, leg.figures


def test_ardupilot_observer_within_its_bound(run: Run) -> None:
    """docs/decisions.md A1, A3: the observer integrated the commanded acceleration the vehicle
    lagged by ~1 s (|y - r_hat| 7.5-16 m against delta_e = 4 m before)."""
    run.leg("crossing")
    obs = figures(run, run.leg("crossing"))["observer"]
    assert all(o["max_y_minus_rhat_m"] < LAW["delta_e"] for o in obs.values()), obs


def test_ardupilot_kill9_and_restart_while_moving(run: Run) -> None:
    # GUID_TIMEOUT (3 s without setpoints) stops the vehicle; it stays in GUIDED
    leg = kill_restart(run, "a1", {AP_GUIDED, AP_BRAKE}, after="crossing")
    assert "error" not in leg.figures, leg.figures
    assert leg.settled, (leg.figures, run.debug())
    assert leg.figures["min_separation_m"] >= LAW["d_m"], leg.figures


def test_ardupilot_rejoin_without_setpoint_step(run: Run) -> None:
    """docs/decisions.md A5 (4.4-9.4 m/s velocity and 0 -> 6-11 m/s^2 acceleration steps
    before: the rejoin started from zero while the vehicle still flew its last setpoint)."""
    if "rejoin" not in run.state:
        pytest.skip("the kill/restart leg did not run")
    check_rejoin(run.state["rejoin"])


def test_ardupilot_restart_with_arm_takeoff_while_airborne_skips_the_takeoff(run: Run) -> None:
    if "takeoff_skipped" not in run.state:
        pytest.skip("the kill/restart leg did not run")
    assert run.state["takeoff_skipped"], run.debug()


def test_ardupilot_ctrl_c_hands_over_to_brake(run: Run) -> None:
    run.leg("crossing")
    out = ctrl_c_hold(run)
    assert set(out["rcs"].values()) == {0}, (out, run.debug())
    for vid, v in out["vehicles"].items():
        assert v["hold_mode"], (vid, v, run.debug())
        assert v["drift_m"] < 1.5, (vid, v)


def test_ardupilot_heading_held_into_brake(run: Run) -> None:
    """Into BRAKE (the hold without RC): the heading stays within 5 deg of the heading at
    engage, by SIMSTATE yaw over ~5 s after the hand-over."""
    if "hold" not in run.state:
        pytest.skip("the hold test did not run")
    errs = {vid: v["heading_error_truth_deg"] for vid, v in run.state["hold"]["vehicles"].items()}
    assert max(errs.values()) <= 5.0, errs
