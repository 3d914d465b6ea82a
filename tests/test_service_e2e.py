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
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh

from guidance.ports import free_port, free_udp_base
from guidance.service.records import load
from guidance.wire import goal_key, status_key
from sim_bridge.scenario import check_assumptions, load_scenario

ROOT = Path(__file__).resolve().parents[1]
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


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str, every_s: float = 0.1) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@dataclass
class Fleet:
    dialect: str
    plant: str
    tmp: Path
    w_av: tuple[float, float]
    procs: dict[str, subprocess.Popen[str]] = field(default_factory=dict)
    sim: subprocess.Popen[str] | None = None
    session: Any = None
    sim_sets: tuple[str, ...] = ()
    urls: dict[str, str] = field(default_factory=dict)
    gcs: dict[str, str] = field(default_factory=dict)
    sysid: dict[str, int] = field(default_factory=dict)
    zports: dict[str, int] = field(default_factory=dict)
    logs: dict[str, Path] = field(default_factory=dict)
    records: dict[str, list[Path]] = field(default_factory=dict)

    @property
    def fleet(self) -> str:
        return f"e2e-{self.dialect}-{self.plant}"

    @property
    def ids(self) -> list[str]:
        return [f"v{i}" for i in range(4)]

    def start(self) -> None:
        law = {**LAW, "w_av": list(self.w_av), "delta_w": 0.3}
        sim_zenoh = free_port()
        sets = [
            "sim.zenoh=true", f"sim.fleet={self.fleet}",
            f"sim.zenoh_listen=[tcp/127.0.0.1:{sim_zenoh}]", *self.sim_sets,
        ]  # fmt: skip
        if self.dialect == "px4":
            base = free_udp_base(5)
            sets += [f"sim.px4_offboard_remote_base={base}", f"sim.px4_gcs_remote_port={base + 4}",
                     "sim.px4_offboard_local_base=0", "sim.px4_gcs_local_base=0"]  # fmt: skip
        else:
            sets += ["sim.ap_tcp_base=0"]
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
        args = [sys.executable, "-m", "sim_bridge.mavsim.cli", "--scenario", str(scen),
                "--dialect", self.dialect, "--plant", self.plant, "--record",
                str(self.tmp / "sim")]  # fmt: skip
        for x in sets:
            args += ["--set", x]
        self.sim = subprocess.Popen(
            args, cwd=ROOT, stdout=subprocess.PIPE, stderr=(self.tmp / "sim.log").open("w"),
            text=True,
        )  # fmt: skip
        assert self.sim.stdout is not None
        urls: dict[str, str] = {}
        for line in self.sim.stdout:
            if line.strip() == "ready":
                break
            words = line.split()
            if words and words[0] == "vehicle":
                urls[words[1]] = words[words.index("mavlink") + 1]
                self.gcs[words[1]] = words[words.index("gcs") + 1]
                self.sysid[words[1]] = int(words[words.index("sysid") + 1])
        assert len(urls) == 4, f"fts-sim did not start: {(self.tmp / 'sim.log').read_text()}"
        self.urls = urls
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
        self.cfg_path = self.tmp / "fleet.yaml"
        self.cfg_path.write_text(yaml.safe_dump(cfg))
        self.sim_endpoint = f"tcp/127.0.0.1:{sim_zenoh}"
        for vid in self.ids:
            self.zports[vid] = free_port()
        for vid in self.ids:
            self.spawn(vid, arm=True)
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([self.sim_endpoint]))
        self.session = zenoh.open(conf)

    def spawn(self, vid: str, arm: bool) -> None:
        i = self.ids.index(vid)
        url = self.urls[vid]
        connect = [self.sim_endpoint] + [f"tcp/127.0.0.1:{self.zports[v]}" for v in self.ids[:i]]
        n = len(self.records.setdefault(vid, []))
        rec = self.tmp / f"{vid}-{n}.csv"
        self.records[vid].append(rec)
        log = self.tmp / f"{vid}-{n}.log"
        self.logs[vid] = log
        args = [sys.executable, "-m", "guidance.service.cli", "--config", str(self.cfg_path),
                "--vehicle", vid, "--mavlink", url, "--zenoh", ",".join(connect),
                "--listen", f"tcp/127.0.0.1:{self.zports[vid]}", "--record", str(rec)]  # fmt: skip
        if arm:
            args.append("--arm-takeoff")
        self.procs[vid] = subprocess.Popen(
            args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log.open("w"), text=True
        )

    def status(self, vid: str) -> dict[str, Any]:
        for reply in self.session.get(status_key(self.fleet, vid), timeout=1.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())  # type: ignore[no-any-return]
        return {}

    def goal(self, vid: str, n: float, e: float) -> dict[str, Any]:
        req = json.dumps({"north_m": n, "east_m": e})
        for reply in self.session.get(goal_key(self.fleet, vid), payload=req, timeout=2.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())  # type: ignore[no-any-return]
        return {}

    def stop(self) -> dict[str, Any]:
        rcs = {}
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for vid, p in self.procs.items():
            try:
                rcs[vid] = p.wait(20.0)
            except subprocess.TimeoutExpired:
                p.kill()
                rcs[vid] = p.wait(5.0)
        if self.sim is not None and self.sim.poll() is None:
            self.sim.send_signal(signal.SIGTERM)
            self.sim.wait(30.0)
        return rcs

    def close(self) -> None:
        for p in [*self.procs.values(), self.sim]:
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(5.0)
        if self.session is not None:
            self.session.close()
            self.session = None

    def all_near_goals(self, tol_m: float) -> bool:
        for vid in self.ids:
            st = self.status(vid)
            d = st.get("distance_to_goal_m")
            v = st.get("velocity_estimate_mps") or {"north": 9.0, "east": 9.0}
            if d is None or d > tol_m or np.hypot(v["north"], v["east"]) > 0.3:
                return False
        return True

    def debug(self) -> str:
        return "\n".join(f"--- {v}\n{self.logs[v].read_text()[-3000:]}" for v in self.ids)


@pytest.fixture
def fleet_factory(tmp_path: Path) -> Iterator[Callable[..., Fleet]]:
    made: list[Fleet] = []

    def make(
        dialect: str, plant: str, w_av: tuple[float, float], sim_sets: tuple[str, ...] = ()
    ) -> Fleet:
        f = Fleet(dialect, plant, tmp_path / f"{dialect}-{plant}", w_av, sim_sets=sim_sets)
        f.tmp.mkdir()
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
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcSystem() == sysid and msg.custom_mode == custom_mode:
                return
    finally:
        conn.close()
    raise AssertionError(f"vehicle {sysid} never reported custom_mode {custom_mode}")


PX4_RTL = (4 << 16) | (5 << 24)
PX4_LOITER = (4 << 16) | (3 << 24)


def test_px4_autopilot_plant_goal_change_kill_restart(fleet_factory: Callable[..., Fleet]) -> None:
    f = fleet_factory("px4", "autopilot", (0.0, 0.0))
    try:
        wait_for(lambda: all(f.status(v).get("active") for v in f.ids), 60.0, "all engaged")
        # mid-run: v1 gets a new goal (fleet frame); it flies it
        new_goal = [-36.0, -20.0]
        ack = f.goal("v1", *new_goal)
        assert ack.get("accepted") is True, ack
        f.agents[1]["goal"] = new_goal
        wait_for(
            lambda: (f.status("v2").get("distance_to_goal_m") or 999) < 60.0, 20.0, "v2 moving"
        )
        # mid-run: v2's guidance dies; PX4's offboard-loss failsafe takes the vehicle: Hold, which
        # the service set at setup (COM_OBL_RC_ACT: PX4's no-RC default RTL flies blind)
        f.procs["v2"].kill()
        f.procs["v2"].wait(5.0)
        wait_heartbeat_mode(f.gcs["v2"], f.sysid["v2"], PX4_LOITER, 15.0)
        f.spawn("v2", arm=False)  # restarted: the vehicle is armed and flying; it takes over
        wait_for(lambda: bool(f.status("v2").get("active")), 40.0, "v2 re-engaged")
        wait_for(lambda: f.all_near_goals(0.5), 90.0, "every vehicle at its goal")
        rcs = f.stop()
    except BaseException:
        print(f.debug())
        raise
    assert set(rcs.values()) == {0}, rcs
    metrics, tr = truth(f)
    assert metrics["min_separation_m"] >= LAW["d_m"], metrics
    pos = tr["pos_a_m"][-1]
    for i, a in enumerate(f.agents):
        assert np.hypot(*(pos[i] - np.array(a["goal"]))) < 1.0, (i, pos[i], a["goal"])
    assert not (tr["custom_mode"][:, 2] == PX4_RTL).any()  # never flown home through the fleet
    assert (tr["custom_mode"][-1] == PX4_LOITER).all()  # handed to AUTO.LOITER on SIGTERM
    _no_jump(f.records["v2"][1])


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
    try:
        wait_for(lambda: all(f.status(v).get("active") for v in f.ids), 60.0, "all engaged")
        st = f.status("v0")
        assert st["autopilot"] == "ardupilot" and st["mode"] == "GUIDED"
        wait_for(
            lambda: (f.status("v3").get("distance_to_goal_m") or 999) < 64.0, 20.0, "v3 moving"
        )
        f.procs["v3"].kill()  # mid-run: GUID_TIMEOUT (3 s) brakes the vehicle, still GUIDED
        f.procs["v3"].wait(5.0)
        f.spawn("v3", arm=False)
        wait_for(lambda: bool(f.status("v3").get("active")), 40.0, "v3 re-engaged")
        wait_for(lambda: f.all_near_goals(0.5), 90.0, "every vehicle at its goal")
        rcs = f.stop()
    except BaseException:
        print(f.debug())
        raise
    assert set(rcs.values()) == {0}, rcs
    metrics, tr = truth(f)
    assert metrics["min_separation_m"] >= LAW["d_m"], metrics
    pos = tr["pos_a_m"][-1]
    for i, a in enumerate(f.agents):
        assert np.hypot(*(pos[i] - np.array(a["goal"]))) < 1.0
    assert (tr["custom_mode"][-1] == 17).all()  # BRAKE after the clean shutdown
    _no_jump(f.records["v3"][1])


def test_other_two_combinations_in_parallel(fleet_factory: Callable[..., Fleet]) -> None:
    """PX4 on the paper plant with wind, and ArduCopter 4.0 (velocity-only setpoints, the
    pre-4.1 GUIDED rules) on the autopilot plant: two fleets at once, each to its goals."""
    fleets = [
        fleet_factory("px4", "paper", (0.4, 0.2)),
        fleet_factory("ardupilot", "autopilot", (0.0, 0.0), ("sim.ardupilot_version=4.0.7",)),
    ]
    try:
        for f in fleets:
            wait_for(lambda f=f: all(f.status(v).get("active") for v in f.ids), 60.0, "engaged")
        for f in fleets:
            wait_for(lambda f=f: f.all_near_goals(0.5), 90.0, f"{f.fleet} at its goals")
        rcs = [f.stop() for f in fleets]
    except BaseException:
        for f in fleets:
            print(f.debug())
        raise
    assert all(set(r.values()) == {0} for r in rcs), rcs
    for f in fleets:
        metrics, tr = truth(f)
        assert metrics["min_separation_m"] >= LAW["d_m"], metrics
        pos = tr["pos_a_m"][-1]
        for i, a in enumerate(f.agents):
            assert np.hypot(*(pos[i] - np.array(a["goal"]))) < 1.0, (f.fleet, i, pos[i])
    rec = load(fleets[1].records["v0"][0])
    assert rec["active"].any()
    assert "velocity-only setpoints (type_mask 3527)" in fleets[1].logs["v0"].read_text()
