"""Issue 12, deliverable 3 (neighbour states): gates on receipt. Stamp within the clock skew,
speed within the class bound, position within fence + R_c, moves within reach of the held state,
a per-id rate cap, a bounded table. A rejected state never removes a body (it ages through the
staleness rule). Unit tests on the table, then a real fts-guidance process flying an fts-sim
vehicle while a Zenoh peer sends future-stamped and absurd states."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from guidance.ports import free_port
from guidance.service.bus import ZenohBus
from guidance.service.neighbours import Gates, NeighbourTable, StaleRule
from guidance.wire import KIND_OBSTACLE, KIND_VEHICLE, NeighbourState, state_key, status_key
from guidance.zenoh_session import ZenohConfig
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.fleet import LiveFleet
from tests.system.single import ROOT, final_counters, fleet_yaml, stop_service

GATES = Gates(
    clock_skew_s=1.0, vehicle_speed_mps=22.0, obstacle_speed_mps=12.0,
    fence_m=(-100.0, 100.0, -100.0, 100.0), jump_slack_m=5.0, max_rate_hz=100.0, max_bodies=4,
)  # fmt: skip


def table() -> NeighbourTable:
    return NeighbourTable("me", 50.0, StaleRule(0.3, 2.0, 60.0, 20.0), None, GATES)


def st(vid: str, t: float, n: float = 0.0, e: float = 0.0, vn: float = 0.0, seq: int = 1,
       kind: int = KIND_VEHICLE) -> bytes:  # fmt: skip
    return NeighbourState(vid, kind, seq, t, n, e, 0.0, vn, 0.0).encode()


def test_future_stamps_never_block_the_real_states() -> None:
    tb = table()
    for i in range(5):
        tb.offer(st("n1", 1000.0 + 1e6, seq=i), 1000.0)  # far in the future
    tb.offer(st("n1", 1000.0, 10.0, 0.0, seq=9), 1000.0)
    tb.offer(st("n1", 1000.1, 11.0, 0.0, seq=10), 1000.1)
    assert tb.counters["gate_future"] == 5 and tb.counters["accepted"] == 2
    snap = tb.snapshot((0.0, 0.0), 1000.1)
    assert snap.ids == ("n1",) and math.isclose(snap.nearest_m, 11.0)


def test_speed_position_and_past_gates_count_and_drop() -> None:
    tb = table()
    tb.offer(st("v", 10.0, vn=3000.0), 10.0)  # a vehicle at 3 km/s
    tb.offer(st("o", 10.0, vn=15.0, kind=KIND_OBSTACLE), 10.0)  # over the obstacle bound
    tb.offer(st("o", 10.0, vn=15.0, kind=KIND_VEHICLE), 10.0)  # fine for a vehicle
    tb.offer(st("far", 10.0, n=400.0), 10.0)  # beyond fence + R_c
    tb.offer(st("old", 5.0), 10.0)  # stamped 5 s ago, skew 1 s
    assert tb.counters["gate_speed"] == 2 and tb.counters["gate_outside"] == 1
    assert tb.counters["gate_past"] == 1 and tb.counters["accepted"] == 1


def test_a_rejected_jump_keeps_the_body_and_it_ages_to_lost_and_brakes() -> None:
    tb = table()
    tb.offer(st("n1", 0.0, 20.0, 0.0, seq=1), 0.0)
    tb.offer(st("n1", 0.1, 90.0, 0.0, seq=2), 0.1)  # 70 m in 0.1 s: out of reach
    assert tb.counters["gate_jump"] == 1
    snap = tb.snapshot((0.0, 0.0), 0.1)
    assert snap.ids == ("n1",) and math.isclose(snap.nearest_m, 20.0)  # held where it was
    # the same far state keeps coming (a spoofer): the held state ages, is inflated, then lost
    for k in range(3, 10):
        tb.offer(st("n1", 0.1 * k, 90.0, 0.0, seq=k), 0.1 * k)
    snap = tb.snapshot((0.0, 0.0), 2.5)
    assert snap.lost_near == ("n1",)  # the vehicle brakes: worst case, never ignored
    # once it could have got there (20 m/s + slack over the time), the state is accepted
    tb.offer(st("n1", 3.0, 90.0, 0.0, seq=30), 3.0)
    assert tb.counters["accepted"] == 2


def test_rate_cap_by_stamp_and_bounded_table_evicts_the_longest_silent() -> None:
    tb = table()
    tb.offer(st("a", 1.0, seq=1), 1.0)
    tb.offer(st("a", 1.001, seq=2), 1.001)  # 1000 Hz > 100 Hz cap
    assert tb.counters["gate_rate"] == 1
    for i, vid in enumerate(("b", "c", "d")):
        tb.offer(st(vid, 1.1 + i * 0.1), 1.1 + i * 0.1)
    tb.offer(st("e", 1.5), 1.5)  # 5th id, max_bodies 4: "a" (heard at 1.0) goes
    assert tb.counters["evicted"] == 1 and "table_full" in tb.flags
    assert set(tb.ages(1.5)) == {"b", "c", "d", "e"}


def _zenoh(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(conf)


def _status(s: zenoh.Session, key: str) -> dict[str, object]:
    for reply in s.get(key, timeout=1.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())  # type: ignore[no-any-return]
    return {}


@pytest.mark.slow
def test_hostile_neighbour_states_neither_freeze_nor_blind_the_vehicle(tmp_path: Path) -> None:
    goal = (120.0, 0.0)
    sc = Scenario(
        name="gates", duration_s=120.0, agents=(AgentSpec("v0", (0.0, 0.0), goal, 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip
    port = free_port(socket.SOCK_STREAM)
    z = _zenoh(port)
    cfg = fleet_yaml(tmp_path, goal)
    try:
        with running_sim("px4", 1, world=sc, plant="autopilot", ekf_delay_s=0.5) as sim:
            v = sim.vehicles[0]
            proc = subprocess.Popen(
                [sys.executable, "-m", "guidance.service.cli", "--config", str(cfg), "--vehicle",
                 "v0", "--mavlink", sim.endpoints()[0]["offboard"], "--zenoh",
                 f"tcp/127.0.0.1:{port}", "--arm-takeoff"],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            )  # fmt: skip
            try:
                wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")
                real = z.declare_publisher(state_key("demo", "n1"))
                ghost = z.declare_publisher(state_key("demo", "x1"))
                seq = [0]

                def put_real() -> None:  # a real vehicle 300 m east: outside R_c, but known
                    seq[0] += 1
                    real.put(NeighbourState("n1", KIND_VEHICLE, seq[0], time.time(), 0.0, 300.0,
                                            -6.0, 0.0, 0.0).encode())  # fmt: skip

                for _ in range(5):
                    put_real()
                    real.put(NeighbourState("n1", KIND_VEHICLE, 10**6, time.time() + 1e4, 0.0,
                                            300.0, -6.0, 0.0, 0.0).encode())  # fmt: skip
                    ghost.put(NeighbourState("x1", KIND_VEHICLE, seq[0], time.time(), 10.0, 0.0,
                                             -6.0, 3000.0, 0.0).encode())  # fmt: skip
                n_start = v.pos_ne[0] + v.home_ne_m[0]
                key = status_key("demo", "v0")

                def real_fresh_and_moving() -> bool:
                    put_real()
                    link = _status(z, key).get("link_age_s", {})
                    ages = link.get("neighbours", {}) if isinstance(link, dict) else {}
                    age = ages.get("n1") if isinstance(ages, dict) else None
                    moved = v.pos_ne[0] + v.home_ne_m[0] - n_start
                    return age is not None and float(age) < 0.5 and moved > 20.0

                wait_for(real_fresh_and_moving, 30, "the real neighbour fresh, the vehicle moving")
                stt = _status(z, key)
                assert "neighbour_lost" not in stt["flags"]  # type: ignore[operator]
                assert v.mode == "OFFBOARD" and proc.poll() is None
            finally:
                out = stop_service(proc)
    finally:
        z.close()  # type: ignore[no-untyped-call]
    assert proc.returncode == 0, out
    c = final_counters(out)
    assert c.get("neighbours.gate_future", 0) >= 5 and c.get("neighbours.gate_speed", 0) >= 5, c


@pytest.mark.slow
def test_a_hostile_peer_during_a_crossing(live_fleet: Callable[[str], LiveFleet]) -> None:
    """Issue 12 with two real vehicles crossing (fts-sim, two fts-guidance processes): a hostile
    Zenoh peer on the bus publishes a body at 3 km/s, states stamped 3 h ahead on both vehicles'
    keys, a state speaking for v1 on another key, and a plausible phantom standing next to v0's
    path. By fts-sim's truth: true separation >= d_m, both inside the fence, the true speed and
    every recorded setpoint within the limits, both arrive; the counters that saw each attack."""
    from guidance.service.records import load
    from tests.system.fleet import (
        CROSSING,
        CROSSING_FENCE,
        CROSSING_LAW,
        start_crossing_pair,
        status_of,
    )

    fleet = "hostile"
    live = live_fleet("hostile")
    bus = start_crossing_pair(live, fleet)
    assert live.sim_endpoint is not None
    rogue = ZenohBus(ZenohConfig(connect=(live.sim_endpoint,)))
    seq = [0]

    def attack() -> None:
        seq[0] += 1
        now, k = time.time(), seq[0]
        for vid in ("v0", "v1"):  # far-future stamps on the real vehicles' keys
            rogue.publish(
                state_key(fleet, vid),
                NeighbourState(
                    vid, KIND_VEHICLE, 10**6 + k, now + 1e4, 0.0, 0.0, -5.0, 0.0, 0.0
                ).encode(),
            )
        rogue.publish(
            state_key(fleet, "x1"),
            NeighbourState(  # absurd velocity
                "x1", KIND_VEHICLE, k, now, 0.0, 5.0, -5.0, 3000.0, 0.0
            ).encode(),
        )
        rogue.publish(
            state_key(fleet, "x2"),
            NeighbourState(  # spoofed id
                "v1", KIND_VEHICLE, k, now, -10.0, 0.0, -5.0, 0.0, 0.0
            ).encode(),
        )
        rogue.publish(state_key(fleet, "ph1"), NeighbourState(  # a phantom by v0's path
            "ph1", KIND_VEHICLE, k, now, 20.0, 2.0, -5.0, 0.0, 0.0).encode())  # fmt: skip

    try:
        wait_for(lambda: all(status_of(bus, fleet, v).get("active") for v in ("v0", "v1")),
                 90.0, "both engaged")  # fmt: skip

        def arrived() -> bool:
            attack()
            for vid, *_ in CROSSING:
                st = status_of(bus, fleet, vid)
                v = st.get("velocity_estimate_mps") or {"north": 9.0, "east": 9.0}
                d = st.get("distance_to_goal_m")
                if d is None or d > 0.5 or math.hypot(v["north"], v["east"]) > 0.3:
                    return False
            return True

        wait_for(arrived, 90.0, "both at their goals under attack", every_s=0.05)
        counters = {v: status_of(bus, fleet, v)["counters"] for v in ("v0", "v1")}
    finally:
        rogue.close()
        bus.close()
    rcs = live.stop()
    assert rcs == {"v0": 0, "v1": 0}, rcs
    for vid, c in counters.items():
        assert c.get("neighbours.gate_future", 0) >= 5, (vid, c)  # the other's key, stamped ahead
        assert c.get("neighbours.gate_speed", 0) >= 5, (vid, c)
        assert c.get("neighbours.id_mismatch", 0) >= 5, (vid, c)
    metrics = json.loads((live.tmp / "sim" / "metrics.json").read_text())
    assert metrics["min_separation_m"] >= CROSSING_LAW["d_m"], metrics
    tr = np.load(live.tmp / "sim" / "trajectories.npz")
    pos, vel = tr["pos_a_m"], tr["vel_a_mps"]
    assert (np.abs(pos) <= CROSSING_FENCE).all()  # inside the fence, always
    v_max, a_max = float(CROSSING_LAW["velocity_max"]), float(CROSSING_LAW["accel_max"])
    assert np.hypot(vel[..., 0], vel[..., 1]).max() <= 1.05 * v_max
    for i, (vid, _, goal, _) in enumerate(CROSSING):
        assert np.hypot(*(pos[-1, i] - np.array(goal))) < 1.0, (vid, pos[-1, i])
        rec = load(live.record_path(vid, 0))
        assert np.hypot(rec["vsp_n_mps"], rec["vsp_e_mps"]).max() <= v_max + 1e-3
        assert np.hypot(rec["asp_n_mps2"], rec["asp_e_mps2"]).max() <= a_max + 1e-3
    # the phantom was taken as present: v0 kept away from it (its recorded position)
    rec0 = load(live.record_path("v0", 0))
    assert np.hypot(rec0["y_n_m"] - 20.0, rec0["y_e_m"] - 2.0).min() >= CROSSING_LAW["d_m"]
