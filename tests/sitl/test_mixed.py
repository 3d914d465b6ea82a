"""A mixed fleet: two PX4 SIH and two ArduCopter SITL vehicles, one fleet config, one Zenoh bus,
four fts-guidance processes. PX4 is ready in seconds and ArduCopter only after ~45 s, so the
services take off with --no-engage and get the `engage` command together once all four are in
their bands; then they cross through the centre, PX4 and ArduCopter alternating on the ring.
Every figure is the autopilots' own truth.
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
    max_heading,
)
from .harness import write_figures


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    require("px4", "ardupilot")
    tmp: Path = tmp_path_factory.mktemp("sitl-mixed")
    kinds = ["px4", "ardupilot", "px4", "ardupilot"]
    with fleet_run(tmp, "sitl-mixed", crossing_vehicles(kinds, "m"), sync_engage=True) as r:
        if "crossing" in r.legs:
            write_figures("mixed_crossing", figures(r, r.legs["crossing"]))
        yield r


def test_mixed_fleet_crossing_is_safe(run: Run) -> None:
    assert run.state["all_engaged"], run.debug()
    autopilots = {vid: run.svc.status(vid).get("autopilot") for vid in run.ids}
    assert autopilots == {"m0": "px4", "m1": "ardupilot", "m2": "px4", "m3": "ardupilot"}
    leg = run.leg("crossing")
    assert "error" not in leg.figures, leg.figures
    assert leg.settled, (leg.figures, run.debug())
    assert leg.figures["min_separation_m"] >= LAW["d_m"], leg.figures


@pytest.mark.xfail(strict=False, reason=ARRIVAL_REASON)
def test_mixed_fleet_arrivals_within_Delta_e(run: Run) -> None:
    errs = arrivals(run.leg("crossing"))
    assert max(errs.values()) <= LAW["Delta_e"], errs


def test_mixed_fleet_heading_held_on_ardupilot(run: Run) -> None:
    kinds = {vid: run.v(vid).kind for vid in run.ids}
    leg = run.leg("crossing")
    assert max_heading(leg, "ardupilot", kinds) <= 5.0, leg.figures


@pytest.mark.xfail(strict=False, reason=PX4_HEADING_REASON)
def test_mixed_fleet_heading_held_on_px4(run: Run) -> None:
    kinds = {vid: run.v(vid).kind for vid in run.ids}
    leg = run.leg("crossing")
    assert max_heading(leg, "px4", kinds) <= 5.0, leg.figures


def test_mixed_fleet_ctrl_c_holds_each_in_its_mode(run: Run) -> None:
    run.leg("crossing")
    out = ctrl_c_hold(run)
    assert set(out["rcs"].values()) == {0}, (out, run.debug())
    for vid, v in out["vehicles"].items():
        assert v["hold_mode"], (vid, v, run.debug())
