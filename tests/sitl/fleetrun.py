"""One module's fleet run on real SITL: boot, services, legs flown, state shared by its tests."""

from __future__ import annotations

import math
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from guidance.exitcodes import ExitCode
from sim_bridge.scenario import check_assumptions, load_scenario
from tests.system.fleet import tool

from .conftest import LAW, RING_M
from .harness import (
    BOOT_TIMEOUTS,
    Leg,
    Services,
    SitlFleet,
    Vehicle,
    booted,
    fly_leg,
    hold_drift,
    kill9,
    nav_error,
    observer_error,
    rejoin_step,
    ring,
    wait_until,
    write_figures,
    yaw_at,
)

# PX4 arrivals judged by the SIH truth (test_px4.py, test_mixed.py; docs/sitl.md defect 5)
ARRIVAL_REASON = (
    "issue 13: PX4 arrivals by SIH truth end 0.07-1.3 m from the goal after A1-A6 (2 of 63 outside "
    "Delta_e = 0.88 m in 7 runs; A1-A5: 0.06-0.92 m, 1 of 27): the legs end when LOCAL_POSITION_NED "
    "is within Delta_e and the truth still, and PX4's EKF is 0.02-0.45 m off the truth there "
    "(0.45-0.6 m right after braking), which the service cannot see; intermittent, so not strict"
)


@dataclass
class Run:
    fleet: SitlFleet
    svc: Services
    legs: dict[str, Leg] = field(default_factory=dict)
    state: dict[str, Any] = field(default_factory=dict)

    @property
    def ids(self) -> list[str]:
        return list(self.fleet.vehicles)

    def v(self, vid: str) -> Vehicle:
        return self.fleet.vehicles[vid]

    def debug(self) -> str:
        lines = [self.svc.debug()]
        for vid, v in self.fleet.vehicles.items():
            texts = [t for _, t in v.t.texts][-15:]
            lines.append(f"--- {vid} ({v.kind} {v.instance}) modes {v.t.modes[-6:]} texts {texts}")
        return "\n".join(lines)

    def leg(self, name: str) -> Leg:
        if name not in self.legs:
            pytest.skip(f"leg {name!r} was not flown (an earlier test of this module failed)")
        return self.legs[name]


def check_geometry(
    tmp: Path, starts: dict[str, tuple[float, float]], goals: dict[str, tuple[float, float]]
) -> None:
    """The leg keeps the paper's assumptions (sim_bridge.scenario.check_assumptions: starts
    > d_s apart, goals >= 2 R_c apart; docs/decisions.md D16/D17), and the law validates."""
    sc = {
        "schema_version": 1, "name": "sitl-leg", "duration_s": 120.0,
        "agents": [{"id": v, "start": [float(x) for x in starts[v]], "goal": list(goals[v]),
                    "altitude_m": 10.0} for v in goals],
        "obstacles": [], "wind": {"kind": "constant"}, "sensing": {"model": "none"}, "law": LAW,
    }  # fmt: skip
    path = tmp / "leg-scenario.yaml"
    path.write_text(yaml.safe_dump(sc))
    scenario, warnings = load_scenario(path)
    assert warnings == [], warnings
    assert check_assumptions(scenario) == [], check_assumptions(scenario)


def rotate(p: tuple[float, float], deg: float) -> tuple[float, float]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return (round(c * p[0] - s * p[1], 3), round(s * p[0] + c * p[1], 3))


def crossing_vehicles(kinds: list[str], prefix: str) -> list[Vehicle]:
    """Homes on the ring, each goal opposite turned 30 deg: the paths pass ~10 m from the
    centre, inside one another's R_c. Exactly opposite goals (every path through the centre)
    let three ArduCopters stop for good ~9 m apart at the centre (a stable zero of the field,
    docs/decisions.md D17; measured: 150 s without progress)."""
    homes = ring(len(kinds), RING_M, phase_deg=10.0)
    return [
        Vehicle(f"{prefix}{k}", kind, home, 10.0 + 2.0 * k, rotate((-home[0], -home[1]), 30.0))
        for k, (kind, home) in enumerate(zip(kinds, homes, strict=True))
    ]


def in_band(st: dict[str, Any], v: Vehicle) -> bool:
    pos = st.get("position") or {}
    return bool(st.get("armed")) and abs(pos.get("down_m", 1e9) + v.altitude_m) < 1.0


@contextmanager
def fleet_run(
    tmp: Path, name: str, vehicles: list[Vehicle], sync_engage: bool = False
) -> Iterator[Run]:
    """Boot every SITL at once, start one fts-guidance per vehicle with --arm-takeoff; the
    services get the defaults first, and a service that exits 7 (SETUP_FAILED: setup timed out on a booting
    autopilot, issue 13) is started again with BOOT_TIMEOUTS; the crossing leg is flown.
    ``sync_engage``: the services take off with --no-engage and get the `engage` command
    together once every vehicle is in its band (a mixed fleet boots at two speeds)."""
    check_geometry(tmp, {v.vid: v.home_m for v in vehicles}, {v.vid: v.goal_m for v in vehicles})
    with booted(vehicles, tmp) as fleet:
        svc = Services(name, fleet, LAW)
        run = Run(fleet, svc)
        extra = ("--no-engage",) if sync_engage else ()
        try:
            for vid in run.ids:
                svc.spawn(vid, arm_takeoff=True, sets=(), extra=extra)
            exits: dict[str, int] = {}
            engage_sent = False

            def engaged_or_restarted() -> bool:
                svc.poll_engaged()
                for vid in run.ids:
                    rc = svc.procs[vid].poll()
                    if rc is not None and vid not in exits:
                        exits[vid] = rc
                        if rc == ExitCode.SETUP_FAILED:
                            svc.spawn(vid, arm_takeoff=True, sets=BOOT_TIMEOUTS, extra=extra)
                assert not fleet.failed(), fleet.failed()
                nonlocal engage_sent
                if sync_engage and not engage_sent:
                    if all(in_band(svc.status(vid), run.v(vid)) for vid in run.ids):
                        for vid in run.ids:
                            svc.command(vid, "engage")
                        engage_sent = True
                return len(svc.engaged_wall_s) == len(run.ids)

            run.state["all_engaged"] = wait_until(engaged_or_restarted, 200.0, 0.3)
            run.state["default_timeout_exits"] = exits
            run.state["start_to_engaged_s"] = {
                vid: round(t - fleet.vehicles[vid].started_wall_s, 1)
                for vid, t in svc.engaged_wall_s.items()
            }
            if run.state["all_engaged"]:
                t0 = min(svc.engaged_wall_s.values())
                goals = {v.vid: v.goal_m for v in vehicles}
                run.state["engage_yaw"] = {vid: yaw_at(fleet.vehicles[vid].t, t)
                                           for vid, t in svc.engaged_wall_s.items()}  # fmt: skip
                leg = Leg("crossing", goals, t0, ref_wall_s=dict(svc.engaged_wall_s))
                run.legs["crossing"] = fly_leg(fleet, svc, leg, LAW, 150.0)
            yield run
        finally:
            try:
                svc.close()
            finally:
                fleet.sup.stop_all(10.0)


def figures(run: Run, leg: Leg) -> dict[str, Any]:
    out = dict(leg.figures)
    out["observer"] = {vid: observer_error(run.svc.records[vid], leg.t0, leg.t1) for vid in run.ids}
    for vid in run.ids:
        out["vehicles"][vid]["nav_error_m"] = nav_error(run.svc.records[vid], run.v(vid).t, leg.t1)
    out["start_to_engaged_s"] = run.state.get("start_to_engaged_s")
    return out


def set_goals(run: Run, goals: dict[str, tuple[float, float]]) -> Leg:
    """fts-goal --file: every goal at once; the services' acks are the tool's exit code."""
    starts = {vid: run.v(vid).t.position() for vid in goals}
    assert all(p is not None for p in starts.values()), "no truth position"
    check_geometry(
        run.svc.dir,
        {k: (float(p[0]), float(p[1])) for k, p in starts.items() if p is not None},
        goals,
    )
    path = run.svc.dir / f"goals-{len(run.legs)}.yaml"
    path.write_text(yaml.safe_dump({"goals": {k: list(v) for k, v in goals.items()}}))
    t0 = time.time()
    r = tool("goal", "--config", str(run.svc.cfg_path), "--zenoh", run.svc.router,
             "--file", str(path), timeout_s=30.0)  # fmt: skip
    assert r.returncode == 0, (r.stdout, r.stderr)
    return Leg(f"goals-{len(run.legs)}", goals, t0)


def goal_change(run: Run, name: str) -> Leg:
    """Every vehicle back to its home, set with fts-goal while they hover at their goals."""
    run.leg("crossing")
    leg = set_goals(run, {vid: run.v(vid).home_m for vid in run.ids})
    leg.name = name
    for vid in run.ids:
        st = run.svc.status(vid)
        assert st["goal"] == {"north_m": run.v(vid).home_m[0], "east_m": run.v(vid).home_m[1]}
    run.legs[name] = fly_leg(run.fleet, run.svc, leg, LAW, 150.0)
    write_figures(name, figures(run, run.legs[name]))
    return run.legs[name]


def kill_restart(run: Run, victim: str, failsafe_modes: set[int], after: str) -> Leg:
    """Goals rotated 60 deg about the fleet origin from where the vehicles are (not the victim's
    config goal, and not its home: its RTL does not park on a neighbour's goal), set with fts-goal; the
    victim's service is SIGKILLed while its vehicle flies > 2 m/s, the autopilot's own failsafe
    takes over, and a new service rejoins, started with --arm-takeoff as after the first start
    (airborne, it skips the take-off: issue 13 deliverable 6); the
    runtime goal is sent again (a restarted service starts from the config goal, issue 13)."""
    run.leg(after)
    goals = {vid: rotate(run.legs[after].goals[vid], 60.0) for vid in run.ids}
    leg = set_goals(run, goals)
    leg.name = "kill_restart"
    truth, home = run.v(victim).t, np.array(run.v(victim).home_m)

    def far_and_fast() -> bool:  # far from home: PX4's RTL then flies back at speed
        p = truth.position()
        return p is not None and np.hypot(*(p - home)) > 25.0 and truth.speed_mps(0.5) > 2.0

    assert wait_until(far_and_fast, 60.0), "the victim never got 25 m from home at > 2 m/s"
    t_kill = time.time()
    kill9(run.svc, victim)
    got = wait_until(lambda: (truth.mode() or (0, False))[0] in failsafe_modes, 15.0)
    run.state["failsafe_mode_seen"] = got
    run.state["failsafe_modes"] = [m for t, m, _ in truth.modes if t >= t_kill]
    # rejoin while the failsafe moves the vehicle (PX4 RTL flies home after its climb); an
    # ArduCopter GUID_TIMEOUT stops it, so this wait ends without motion there
    run.state["moving_at_restart"] = wait_until(lambda: truth.speed_mps(0.5) > 2.0, 25.0)
    run.svc.spawn(victim, arm_takeoff=True)  # airborne: the take-off is skipped (issue 13 6c)
    assert wait_until(lambda: bool(run.svc.status(victim).get("active")), 60.0), run.debug()
    run.state.setdefault("engage_yaw", {})[victim] = yaw_at(truth, time.time())
    run.state["takeoff_skipped"] = "take-off skipped" in run.svc.log_text(victim)
    st = run.svc.status(victim)
    run.state["restarted_goal"] = st.get("goal")
    run.state["runtime_goal"] = {"north_m": goals[victim][0], "east_m": goals[victim][1]}
    # the runtime goal is resumed from the service's state dir (issue 13 6b): not sent again
    run.legs["kill_restart"] = fly_leg(run.fleet, run.svc, leg, LAW, 150.0)
    # after the leg: the record is streamed, and right at engage it holds only the first few
    # ticks (CI once checked 14 of the 250)
    run.state["rejoin"] = rejoin_step(run.svc.records[victim][-1], truth, LAW["accel_max"])
    fig = figures(run, run.legs["kill_restart"])
    fig["rejoin"] = run.state["rejoin"]
    fig["failsafe_modes"] = run.state["failsafe_modes"]
    fig["moving_at_restart"] = run.state["moving_at_restart"]
    write_figures("kill_restart", fig)
    return run.legs["kill_restart"]


def ctrl_c_hold(run: Run) -> dict[str, Any]:
    """SIGINT every service; each hands its vehicle to the hold mode and exits 0; the truth
    then shows the vehicle in that mode, still, for ~5 s of samples from the moment the truth
    link first reports the hold mode (``drift_m``; ``handover_s``: SIGINT to that moment). The
    drift before it is the service's own last setpoints, not the hold's: from the SIGINT it is
    ``drift_from_sigint_m`` (PX4 SIH: 0.4-1.5 m when a vehicle still circled its goal)."""
    t0 = time.time()
    rcs = {vid: run.svc.signal(vid, signal.SIGINT) for vid in run.ids}
    out: dict[str, Any] = {"rcs": rcs, "vehicles": {}}
    for vid in run.ids:
        v = run.v(vid)
        in_hold = wait_until(lambda v=v: (v.t.mode() or (0, False))[0] == v.hold_mode, 10.0)
        t_hold = next((t for t, m, _ in list(v.t.modes) if t >= t0 and m == v.hold_mode), t0)
        yaw_ref = run.state.get("engage_yaw", {}).get(vid, (math.nan, math.nan))
        from_sigint = hold_drift(v.t, t0, 100, yaw_ref)["drift_m"]
        out["vehicles"][vid] = {"hold_mode": in_hold, "mode": v.t.mode(),
                                "handover_s": round(t_hold - t0, 2),
                                "drift_from_sigint_m": from_sigint,
                                **hold_drift(v.t, t_hold, 100, yaw_ref)}  # fmt: skip
    write_figures("ctrl_c_hold", out)
    run.state["hold"] = out
    return out


def check_rejoin(rj: dict[str, Any]) -> None:
    """No setpoint step at a rejoin (issue 13, 6a; harness.rejoin_step): the first velocity
    setpoint is the vehicle's velocity (within one tick's accel_max x dt plus 0.5 m/s between
    the EKF's velocity and the truth's), every per-tick change after it within the configured
    accel_max x dt (5 % for the record's rounding), and the acceleration setpoint ramps in
    (a step to the law's acceleration was 6-11 m/s^2)."""
    assert rj["ticks_checked"] >= 25, rj
    assert rj["first_setpoint_error_mps"] <= LAW["accel_max"] * 0.02 + 0.5, rj
    assert rj["max_step_over_limit"] <= 1.05, rj
    assert rj["max_accel_step_mps2"] <= 0.25 * LAW["accel_max"], rj


# PX4 SIH heading by truth (test_px4.py, test_mixed.py; docs/sitl.md defect 2)
PX4_HEADING_REASON = (
    "issue 13: PX4 SIH holds the commanded heading by its own estimate (ATTITUDE) within ~2.5 deg "
    "except transients of 6-14 deg for < 1 s at the law's acceleration steps (yaw is "
    "deprioritised while the tilt saturates): control part 0.9-9.3 deg in 12 runs; its EKF yaw is "
    "4.1-22 deg off the truth in the crossing, an error born in AUTO.TAKEOFF's climb that no "
    "parameter tried removed (EKF2_MAG_TYPE=1, CAL_MAG1_PRIO=0; docs/sitl.md 2); intermittent"
)


def max_heading(leg: Leg, kind: str | None = None, kinds: dict[str, str] | None = None) -> float:
    """The largest heading error of the leg by truth, less the autopilot's own yaw-estimate
    error at that instant (``heading_control_error_deg``; the raw truth figure is
    ``heading_drift_deg``, the estimator's ``ekf_yaw_error_deg``)."""
    vs = leg.figures["vehicles"]
    return float(max(v["heading_control_error_deg"] for vid, v in vs.items()
                     if kind is None or kinds is None or kinds[vid] == kind))  # fmt: skip


def arrivals(leg: Leg) -> dict[str, float]:
    return {vid: v["goal_error_m"] for vid, v in leg.figures["vehicles"].items()}


def overshoots(leg: Leg) -> dict[str, float]:
    return {vid: v["overshoot_m"] for vid, v in leg.figures["vehicles"].items()}


def nan_to_none(x: float) -> float | None:
    return None if math.isnan(x) else x
