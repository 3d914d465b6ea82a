"""Sim-in-the-loop: fts-sim (its own process) with 4 vehicles and 2 obstacles, 4 fts-guidance
processes, Zenoh between them. The simulator is the referee: goals reached and the true minimum
separation >= d_m, from its ground truth (trajectories.npz / metrics.json).

All four dialect x plant combinations: PX4 + autopilot plant (with a goal changed mid-run and a
guidance process killed mid-run: PX4's offboard-loss failsafe takes the vehicle (RTL), a restarted
process takes over without a jump), ArduPilot + paper plant with wind (kill and restart), and the
other two in parallel (ArduCopter 4.0.7: velocity-only setpoints).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from guidance.service.bus import ZenohBus
from guidance.service.controller import FLAG_RAMP
from guidance.service.records import load
from guidance.wire import goal_key, status_key
from guidance.zenoh_session import ZenohConfig
from sim_bridge.scenario import check_assumptions, load_scenario
from tests.helpers import wait_for
from tests.system.fleet import LiveFleet

ROOT = Path(__file__).resolve().parents[2]
# (id, start, goal, altitude band) in the fleet frame [m]: a head-on pair in lanes 20 m apart and
# a crossing pair in lanes 16 m apart, through each other's lanes; a static obstacle within d_s of
# one lane of each pair (2.5 m and 2 m off). Every assumption of the paper holds (checked below:
# goals >= 2 R_c apart, obstacles > 2 d_s apart and >= R_c + delta_e from every goal). A tighter
# field (half this size, an obstacle 7.8 m from a goal) stalled vehicles for good at stable zeros
# of the blended field (6) that two or three bodies in range make, which rule (7) does not leave
# (docs/decisions.md D17, test_batch.py::test_assumption5_trap_is_a_stable_zero).
AGENTS = (
    ("v0", (-30.0, -10.0), (30.0, -10.0), 5.0),
    ("v1", (30.0, 10.0), (-30.0, 10.0), 6.0),
    ("v2", (8.0, 36.0), (8.0, -36.0), 7.0),
    ("v3", (-8.0, -36.0), (-8.0, 36.0), 8.0),
)
OBSTACLES = (("o1", (0.0, -7.5)), ("o2", (1.0, 12.0)))
LAW = {
    "d_m": 1.0, "eps_s": 0.5, "delta_e": 0.5, "d_s": 3.0, "R_c": 10.0, "d_r": 3.5,
    "k_1": 4.0, "Delta_e": 0.3, "speed_max": 8.0, "velocity_max": 10.0, "accel_max": 6.0,
}  # fmt: skip


class Fleet:
    """The 4-vehicle scenario on a LiveFleet: fts-sim publishing on Zenoh, four fts-guidance
    processes (--arm-takeoff, recording), a bus of the test's own for status and goals."""

    def __init__(
        self, live: LiveFleet, dialect: str, plant: str, w_av: tuple[float, float],
        sim_sets: tuple[str, ...] = (),
    ) -> None:  # fmt: skip
        self.live, self.dialect, self.plant, self.w_av = live, dialect, plant, w_av
        self.tmp = live.tmp
        self.sim_sets = sim_sets
        self.bus: ZenohBus | None = None

    @property
    def fleet(self) -> str:
        return f"e2e-{self.dialect}-{self.plant}"

    @property
    def ids(self) -> list[str]:
        return [f"v{i}" for i in range(4)]

    def start(self) -> None:
        law = {**LAW, "w_av": list(self.w_av), "delta_w": 0.3}
        agents = [
            {"id": vid, "start": list(s), "goal": list(g), "altitude_m": alt}
            for vid, s, g, alt in AGENTS
        ]
        self.agents = agents
        scenario = {
            "schema_version": 1, "name": "service-e2e", "duration_s": 3600.0, "agents": agents,
            "obstacles": [{"id": o, "motion": "constant", "start": list(p)} for o, p in OBSTACLES],
            "wind": {"kind": "constant"}, "sensing": {"model": "none"}, "law": law,
        }  # fmt: skip
        scen = self.tmp / "scenario.yaml"
        scen.write_text(yaml.safe_dump(scenario))
        assert check_assumptions(load_scenario(scen)[0]) == []
        links = self.live.start_sim(
            scen, self.dialect, 4, zenoh_fleet=self.fleet, sets=self.sim_sets,
            args=("--plant", self.plant, "--record", str(self.tmp / "sim")),
        )  # fmt: skip
        self.gcs = {v: e["gcs"] for v, e in links.items()}
        self.sysid = {v: int(e["sysid"]) for v, e in links.items()}
        cfg = {
            "schema_version": 1,
            "fleet": {"name": self.fleet, "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594,
                                                 "alt_m": 488.0},
                      "geofence": {"north_min_m": -80, "north_max_m": 80, "east_min_m": -80,
                                   "east_max_m": 80}},
            "vehicles": [{"id": a["id"], "altitude_m": a["altitude_m"], "goal_m": a["goal"]}
                         for a in agents],
            "neighbours": {"max_speed_mps": 10.0, "latency_s": 0.02},
            "sensing": {"model": "uniform", "pos_bound_m": 0.2, "vel_bound_mps": 0.2},
            "records": {"dir": ""},
            "law": law,
        }  # fmt: skip
        self.live.write_config(cfg)
        for vid in self.ids:
            self.live.zenoh_endpoint(vid)  # the peering order: v0 first
        for vid in self.ids:
            self.spawn(vid, arm=True)
        assert self.live.sim_endpoint is not None
        self.bus = ZenohBus(ZenohConfig(connect=(self.live.sim_endpoint,)))

    def spawn(self, vid: str, arm: bool) -> None:
        self.live.spawn(vid, *(["--arm-takeoff"] if arm else []), record=True)

    def kill(self, vid: str) -> None:
        p = self.live.guidance(vid)
        p.kill()
        p.wait(5.0)

    def status(self, vid: str) -> dict[str, Any]:
        assert self.bus is not None
        for reply in self.bus.query(status_key(self.fleet, vid), b"", 1.0):
            return json.loads(reply)  # type: ignore[no-any-return]
        return {}

    def goal(self, vid: str, n: float, e: float) -> dict[str, Any]:
        assert self.bus is not None
        req = json.dumps({"north_m": n, "east_m": e}).encode()
        for reply in self.bus.query(goal_key(self.fleet, vid), req, 2.0):
            return json.loads(reply)  # type: ignore[no-any-return]
        return {}

    def stop(self) -> dict[str, int]:
        return self.live.stop()

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()
            self.bus = None

    def all_near_goals(self, tol_m: float) -> bool:
        for vid in self.ids:
            st = self.status(vid)
            d = st.get("distance_to_goal_m")
            v = st.get("velocity_estimate_mps") or {"north": 9.0, "east": 9.0}
            if d is None or d > tol_m or np.hypot(v["north"], v["east"]) > 0.3:
                return False
        return True


def _restart_and_arrive(f: Fleet, vid: str = "v3") -> Any:
    """Restart ``vid``'s killed service (the vehicle armed and flying: it takes over); every
    vehicle reaches its goal, separation kept, every service exits 0 (the simulator's truth).
    Returns the truth record."""
    f.spawn(vid, arm=False)
    wait_for(lambda: bool(f.status(vid).get("active")), 40.0, f"{vid} re-engaged")
    wait_for(lambda: f.all_near_goals(0.5), 90.0, "every vehicle at its goal")
    rcs = f.stop()
    assert set(rcs.values()) == {0}, rcs
    metrics, tr = truth(f)
    assert metrics["min_separation_m"] >= LAW["d_m"], metrics
    pos = tr["pos_a_m"][-1]
    for i, a in enumerate(f.agents):
        assert np.hypot(*(pos[i] - np.array(a["goal"]))) < 1.0, (i, pos[i], a["goal"])
    return tr


@pytest.fixture
def fleet_factory(live_fleet: Callable[[str], LiveFleet]) -> Iterator[Callable[..., Fleet]]:
    made: list[Fleet] = []

    def make(
        dialect: str, plant: str, w_av: tuple[float, float], sim_sets: tuple[str, ...] = ()
    ) -> Fleet:
        f = Fleet(live_fleet(f"{dialect}-{plant}"), dialect, plant, w_av, sim_sets=sim_sets)
        made.append(f)
        f.start()
        return f

    try:
        yield make
    finally:
        for f in made:
            f.close()


def truth(f: Fleet) -> tuple[dict[str, Any], Any]:
    metrics = json.loads((f.tmp / "sim" / "metrics.json").read_text())
    return metrics, np.load(f.tmp / "sim" / "trajectories.npz")


def wait_heartbeat_mode(url: str, sysid: int, custom_mode: int, timeout_s: float) -> None:
    """Watch the vehicle's ground-station link (as a GCS would) until it reports custom_mode."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(url, source_system=250, source_component=190)

    def reported() -> bool:
        msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        return msg is not None and msg.get_srcSystem() == sysid and msg.custom_mode == custom_mode

    try:
        wait_for(reported, timeout_s, f"vehicle {sysid} to report custom_mode {custom_mode}", 0.0)
    finally:
        conn.close()


PX4_RTL = (4 << 16) | (5 << 24)
PX4_LOITER = (4 << 16) | (3 << 24)


def test_px4_autopilot_plant_goal_change_kill_restart(fleet_factory: Callable[..., Fleet]) -> None:
    f = fleet_factory("px4", "autopilot", (0.0, 0.0))
    wait_for(lambda: all(f.status(v).get("active") for v in f.ids), 60.0, "all engaged")
    # mid-run: v1 gets a new goal (fleet frame); it flies it
    new_goal = [-36.0, -20.0]
    ack = f.goal("v1", *new_goal)
    assert ack.get("accepted") is True, ack
    f.agents[1]["goal"] = new_goal
    wait_for(lambda: (f.status("v2").get("distance_to_goal_m") or 999) < 60.0, 20.0, "v2 moving")
    # mid-run: v2's guidance dies; PX4's offboard-loss failsafe takes the vehicle: Hold, which
    # the service set at setup (COM_OBL_RC_ACT: PX4's no-RC default RTL flies blind)
    f.kill("v2")
    wait_heartbeat_mode(f.gcs["v2"], f.sysid["v2"], PX4_LOITER, 15.0)
    tr = _restart_and_arrive(f, "v2")
    assert not (tr["custom_mode"][:, 2] == PX4_RTL).any()  # never flown home through the fleet
    assert (tr["custom_mode"][-1] == PX4_LOITER).all()  # handed to AUTO.LOITER on SIGTERM
    _no_jump(f.live.record_path("v2", 1))


def _no_jump(path: Path) -> None:
    """The restarted process takes over without a jump: its first commanded velocity matches the
    vehicle's measured velocity (failsafe hover, or still flying its last command), and then
    changes by about accel_max dt per tick at most."""
    rec = load(path)
    active = rec["active"] > 0.5
    assert active.any()
    k = int(np.argmax(active))
    assert k >= 10
    t, yn, ye = rec["t_s"], rec["y_n_m"], rec["y_e_m"]
    v_meas = np.array([yn[k] - yn[k - 10], ye[k] - ye[k - 10]]) / (t[k] - t[k - 10])
    v_first = np.array([rec["vsp_n_mps"][k], rec["vsp_e_mps"][k]])
    assert np.hypot(*(v_first - v_meas)) < 0.5, (v_first, v_meas)
    dt = np.diff(t[k:])
    dv = np.hypot(np.diff(rec["vsp_n_mps"][k:]), np.diff(rec["vsp_e_mps"][k:]))
    # u_hat' = a + k_4 e|e|^(alpha_2 - 1) (eq. 18b): a <= accel_max plus a small observer term;
    # the CSV keeps 4 decimals
    assert (dv <= 1.1 * LAW["accel_max"] * dt + 2e-3).all(), dv.max()


def test_ardupilot_paper_plant_wind_kill_restart(fleet_factory: Callable[..., Fleet]) -> None:
    f = fleet_factory("ardupilot", "paper", (0.4, 0.2))
    wait_for(lambda: all(f.status(v).get("active") for v in f.ids), 60.0, "all engaged")
    st = f.status("v0")
    assert st["autopilot"] == "ardupilot" and st["mode"] == "GUIDED"
    wait_for(lambda: (f.status("v3").get("distance_to_goal_m") or 999) < 64.0, 20.0, "v3 moving")
    f.kill("v3")  # mid-run: GUID_TIMEOUT (3 s) brakes the vehicle, still GUIDED
    tr = _restart_and_arrive(f)
    assert (tr["custom_mode"][-1] == 17).all()  # BRAKE after the clean shutdown
    _no_jump(f.live.record_path("v3", 1))


def test_ardupilot_rejoin_while_moving_has_no_setpoint_step(
    fleet_factory: Callable[..., Fleet],
) -> None:
    """Issue 13, 6a (docs/decisions.md A5): GUID_TIMEOUT set to 30 s, so after its service is
    killed the vehicle keeps flying its last setpoint; the restarted service engages while it
    moves (> 2 m/s by the record's own positions). Waiting to engage it streams the vehicle's
    measured velocity, then the velocity setpoint moves by <= accel_max x dt per tick from it
    and the acceleration setpoint ramps in (before: zero velocity, then the law's acceleration
    at once). Then every vehicle reaches its goal, separation kept (the simulator's truth)."""
    f = fleet_factory("ardupilot", "autopilot", (0.0, 0.0), sim_sets=("sim.guid_timeout_s=30",))
    wait_for(lambda: all(f.status(v).get("active") for v in f.ids), 60.0, "all engaged")

    def fast() -> bool:
        v = f.status("v3").get("velocity_estimate_mps") or {"north": 0.0, "east": 0.0}
        return bool(np.hypot(v["north"], v["east"]) > 3.0)

    wait_for(fast, 30.0, "v3 flying > 3 m/s")
    f.kill("v3")  # the vehicle flies on at its last setpoint (GUID_TIMEOUT 30 s)
    _restart_and_arrive(f)
    rec = load(f.live.record_path("v3", 1))
    k = int(np.argmax(rec["active"] > 0.5))
    t, yn, ye = rec["t_s"], rec["y_n_m"], rec["y_e_m"]
    speed = np.hypot(yn[k] - yn[k - 10], ye[k] - ye[k - 10]) / (t[k] - t[k - 10])
    assert speed > 2.0, speed  # it was moving when the service engaged
    _no_jump(f.live.record_path("v3", 1))
    # the acceleration setpoint starts from the measured acceleration and moves by <= jerk x dt
    # per tick while it ramps (controller FLAG_RAMP; fts-sim serves no PSC_JERK_XY: accel_max /
    # 0.5 s); here the vehicle flew the law's own cruise, so the law's first command is close
    acc = np.stack([rec["asp_n_mps2"], rec["asp_e_mps2"]], 1)
    ramp = (rec["flags"][k:].astype(np.int64) & FLAG_RAMP) != 0
    n = int(np.argmin(ramp)) if not ramp.all() else len(ramp)
    steps = np.hypot(*np.diff(acc[k : k + max(n, 10) + 1], axis=0).T)
    assert steps.max() <= LAW["accel_max"] / 0.5 * 0.031 + 2e-3, steps.max()  # dt <= 31 ms


def test_other_two_combinations_in_parallel(fleet_factory: Callable[..., Fleet]) -> None:
    """PX4 on the paper plant with wind, and ArduCopter 4.0 (velocity-only setpoints, the
    pre-4.1 GUIDED rules) on the autopilot plant: two fleets at once, each to its goals."""
    fleets = [
        fleet_factory("px4", "paper", (0.4, 0.2)),
        fleet_factory("ardupilot", "autopilot", (0.0, 0.0), ("sim.ardupilot_version=4.0.7",)),
    ]
    for f in fleets:
        wait_for(lambda f=f: all(f.status(v).get("active") for v in f.ids), 60.0, "engaged")
    for f in fleets:
        wait_for(lambda f=f: f.all_near_goals(0.5), 90.0, f"{f.fleet} at its goals")
    rcs = [f.stop() for f in fleets]
    assert all(set(r.values()) == {0} for r in rcs), rcs
    for f in fleets:
        metrics, tr = truth(f)
        assert metrics["min_separation_m"] >= LAW["d_m"], metrics
        pos = tr["pos_a_m"][-1]
        for i, a in enumerate(f.agents):
            assert np.hypot(*(pos[i] - np.array(a["goal"]))) < 1.0, (f.fleet, i, pos[i])
    rec = load(fleets[1].live.record_path("v0", 0))
    assert rec["active"].any()
    assert "velocity-only setpoints (type_mask 3527)" in fleets[1].live.log("v0").read_text()
