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


@pytest.mark.xfail(strict=True, reason="issue 13: with the default timeouts (10 s) a service "
                   "exits 7 (SETUP_FAILED) on a booting ArduCopter (origin ~20-28 s, LOCAL_POSITION_NED ~41-45 s)")  # fmt: skip
def test_ardupilot_cold_boot_with_default_timeouts(run: Run) -> None:
    assert run.state["default_timeout_exits"] == {}, run.state["default_timeout_exits"]


def test_ardupilot_crossing_from_cold_boot(run: Run) -> None:
    assert run.state["all_engaged"], run.debug()
    leg = run.leg("crossing")
    assert "error" not in leg.figures, leg.figures
    assert leg.settled, (leg.figures, run.debug())


def test_ardupilot_crossing_true_separation(run: Run) -> None:
    """With the observer inside its bound (docs/decisions.md R3; before: |y - r_hat| 7.5-16 m
    and true separations of 0.05 and 0.13 m in two of five crossings)."""
    leg = run.leg("crossing")
    assert leg.figures["min_separation_m"] >= LAW["d_m"], leg.figures


def test_ardupilot_crossing_arrivals_within_Delta_e(run: Run) -> None:
    errs = arrivals(run.leg("crossing"))
    assert max(errs.values()) <= LAW["Delta_e"], errs


def test_ardupilot_crossing_no_overshoot(run: Run) -> None:
    """docs/decisions.md R1-R3 (1.5-2.8 m before them: the law braked harder than ArduCopter's
    WPNAV_ACCEL-shaped velocity loop follows)."""
    o = overshoots(run.leg("crossing"))
    assert max(o.values()) <= 0.5, o


@pytest.mark.xfail(strict=True, reason="issue 13: heading not held (yaw NaN + yaw rate 0 in "
                   "every setpoint)")  # fmt: skip
def test_ardupilot_heading_held_through_crossing(run: Run) -> None:
    assert max_heading(run.leg("crossing")) <= 5.0, run.leg("crossing").figures


def test_ardupilot_observer_within_its_bound(run: Run) -> None:
    """docs/decisions.md R1, R3: the observer integrated the commanded acceleration the vehicle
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
    """docs/decisions.md R5 (4.4-9.4 m/s velocity and 0 -> 6-11 m/s^2 acceleration steps
    before: the rejoin started from zero while the vehicle still flew its last setpoint)."""
    if "rejoin" not in run.state:
        pytest.skip("the kill/restart leg did not run")
    check_rejoin(run.state["rejoin"])


def test_ardupilot_ctrl_c_hands_over_to_brake(run: Run) -> None:
    run.leg("crossing")
    out = ctrl_c_hold(run)
    assert set(out["rcs"].values()) == {0}, (out, run.debug())
    for vid, v in out["vehicles"].items():
        assert v["hold_mode"], (vid, v, run.debug())
        assert v["drift_m"] < 1.5, (vid, v)
