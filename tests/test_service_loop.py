"""The service end to end against a minimal autopilot over real UDP (in-process, MemoryBus).

Engage after streaming, fly to the goal, pilot override (stop commanding, report, re-engage only
on command), missing samples (brake), shutdown to the hold mode, both dialects.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from guidance.ports import free_port
from guidance.service.bus import MemoryBus, MemoryHub, cmd_key
from guidance.service.config import load_service_config
from guidance.service.fakeap import MiniAutopilot
from guidance.service.link import MavlinkLink
from guidance.service.modes import PX4_MAIN_POSCTL, px4_mode
from guidance.service.records import load
from guidance.service.service import Service
from guidance.wire import NeighbourState, goal_key, state_key, status_key

SMALL_LAW = [
    "law.w_av=[0, 0]",
    "law.delta_w=0.3",
    "law.d_m=1.0",
    "law.eps_s=0.5",
    "law.delta_e=0.5",
    "law.d_s=3.0",
    "law.R_c=10.0",
    "law.d_r=3.5",
    "law.k_1=3.0",
    "timeouts.engage_stream_s=1.1",
    "neighbours.max_speed_mps=5",
    "neighbours.latency_s=0.02",
    "sensing.model=none",
    "sensing.pos_bound_m=0",
    "sensing.vel_bound_mps=0",
    "fleet.geofence.north_max_m=100",
    "fleet.geofence.north_min_m=-100",
    "fleet.geofence.east_max_m=100",
    "fleet.geofence.east_min_m=-100",
    "vehicles=[{id: a, altitude_m: 20, goal_m: [8, 0]}, {id: b, altitude_m: 25, goal_m: [-40, 0]}]",
]
EXAMPLE = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Rig:
    def __init__(self, autopilot: str, tmp: Path, extra: list[str], version: tuple[int, int, int]):
        port = free_port(socket.SOCK_DGRAM)
        self.ap = MiniAutopilot(
            f"udpout:127.0.0.1:{port}",
            autopilot=autopilot,
            version=version,  # type: ignore[arg-type]
        ).start()
        cfg, _ = load_service_config(EXAMPLE, [*SMALL_LAW, *extra])
        self.hub = MemoryHub()
        self.bus = MemoryBus(self.hub)
        self.record = tmp / "run.csv"
        self.svc = Service(
            cfg, "a", MavlinkLink(f"udpin:127.0.0.1:{port}"), self.bus, record_path=self.record
        )
        self.rc: list[int] = []
        self.thread = threading.Thread(target=lambda: self.rc.append(self.svc.run()), daemon=True)
        self.thread.start()

    def query(self, key: str, req: dict[str, object]) -> dict[str, object]:
        (reply,) = self.bus.query(key, json.dumps(req).encode(), 1.0)
        return json.loads(reply)  # type: ignore[no-any-return]

    def stop(self) -> None:
        self.svc.stop_event.set()
        self.thread.join(15.0)
        self.ap.close()


@pytest.fixture
def rig_factory(tmp_path: Path) -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(autopilot: str = "px4", extra: tuple[str, ...] = (), version=(1, 14, 0)) -> Rig:  # type: ignore[no-untyped-def]
        r = Rig(autopilot, tmp_path, list(extra), version)
        rigs.append(r)
        return r

    try:
        yield make
    finally:
        for r in rigs:
            r.stop()


def test_px4_engage_fly_override_reengage_goal_and_hold(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory("px4")
    ap, svc = rig.ap, rig.svc
    wait_for(lambda: svc.active, 15.0, "OFFBOARD")
    # streamed > 1 s before the switch (PX4 rejects OFFBOARD otherwise)
    t_mode = next(t for t, c, p in ap.commands if c == 176 and p[1] == 6)
    assert t_mode - ap.setpoints[0][0] >= 1.0
    # before the switch: zero velocity, velocity only; then velocity + acceleration
    masks = [msg.type_mask for t, msg in ap.setpoints if t < t_mode]
    assert set(masks) == {3527}
    wait_for(lambda: ap.setpoints[-1][1].type_mask == 1031, 2.0, "commanding")
    wait_for(lambda: abs(ap.pos[0] - 8.0) < 0.5 and abs(ap.vel[0]) < 0.3, 20.0, "goal (8, 0)")
    assert ap.pos[2] == pytest.approx(-20.0, abs=0.5)
    # a new goal at run time is flown
    ack = rig.query(goal_key("demo", "a"), {"north_m": 2.0, "east_m": 4.0})
    assert ack["accepted"] is True
    wait_for(lambda: abs(ap.pos[0] - 2.0) < 0.5 and abs(ap.pos[1] - 4.0) < 0.5, 20.0, "new goal")
    # the pilot takes over: we stop commanding and say so
    ap.mode = px4_mode(PX4_MAIN_POSCTL)
    ap.heartbeat()
    wait_for(lambda: not svc.active, 5.0, "override detected")
    n = len(ap.setpoints)
    time.sleep(0.3)  # a quiet link is the assertion here: nothing may be sent for a while
    assert len(ap.setpoints) <= n + 1
    st = rig.query(status_key("demo", "a"), {})
    assert "pilot_override" in st["flags"] and st["mode"] == "POSCTL"  # type: ignore[operator]
    # ... and take over again only when told
    ack = rig.query(cmd_key("demo", "a"), {"cmd": "engage"})
    assert ack["accepted"] is True
    wait_for(lambda: svc.active and ap.mode == px4_mode(6), 10.0, "re-engaged")
    rig.svc.stop_event.set()
    rig.thread.join(15.0)
    assert rig.rc == [0]
    assert ap.mode == (4 << 16) | (3 << 24)  # AUTO.LOITER, which PX4 keeps without us
    n = len(ap.setpoints)
    time.sleep(0.2)
    assert len(ap.setpoints) == n  # streaming stopped
    rec = load(rig.record)
    assert len(rec["t_s"]) > 100 and set(rec["active"]) == {0.0, 1.0}
    assert (rec["t_s"][1:] > rec["t_s"][:-1]).all()


def test_ardupilot_old_firmware_velocity_only_and_brake_on_exit(
    rig_factory: Callable[..., Rig],
) -> None:
    rig = rig_factory("ardupilot", version=(4, 0, 7))
    ap, svc = rig.ap, rig.svc
    wait_for(lambda: svc.active, 15.0, "GUIDED")
    assert ap.mode == 4
    wait_for(lambda: ap.pos[0] > 4.0, 20.0, "flying north")
    assert {msg.type_mask for _, msg in ap.setpoints[-20:]} == {3527}
    svc.stop_event.set()
    rig.thread.join(15.0)
    assert rig.rc == [0] and ap.mode == 17  # BRAKE


def test_ardupilot_new_firmware_velocity_and_accel(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory("ardupilot", version=(4, 5, 1))
    wait_for(lambda: rig.svc.active, 15.0, "GUIDED")
    wait_for(lambda: rig.ap.setpoints[-1][1].type_mask == 1031, 5.0, "velocity + acceleration")


def test_missing_samples_brake_and_report(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory("px4")
    ap, svc = rig.ap, rig.svc
    wait_for(lambda: svc.active and ap.vel[0] > 1.0, 20.0, "moving")
    ap.send_positions = False
    wait_for(lambda: "no_position" in svc.status()["flags"], 3.0, "no_position reported")
    wait_for(lambda: svc.streamer.counters["stale_brake"] > 3, 3.0, "stale brake")
    last = ap.setpoints[-1][1]
    assert (last.vx, last.vy, last.vz) == (0.0, 0.0, 0.0)
    ap.send_positions = True
    wait_for(lambda: "no_position" not in svc.status()["flags"], 3.0, "recovered")


def test_neighbour_ahead_keeps_distance_and_malformed_payload_is_counted(
    rig_factory: Callable[..., Rig],
) -> None:
    rig = rig_factory("px4")
    ap, svc = rig.ap, rig.svc
    stop = threading.Event()

    def obstacle() -> None:  # a hovering body at (4, 0), published at 20 Hz
        seq = 0
        while not stop.is_set():
            seq += 1
            st = NeighbourState("b", 1, seq, time.time(), 4.0, 0.0, -25.0, 0.0, 0.0)
            rig.bus.publish(state_key("demo", "b"), st.encode())
            stop.wait(0.05)

    th = threading.Thread(target=obstacle, daemon=True)
    th.start()
    try:
        wait_for(lambda: svc.active, 15.0, "engaged")
        rig.bus.publish(state_key("demo", "b"), b"\x01garbage")
        min_d = 1e9
        deadline = time.monotonic() + 8.0
        while time.monotonic() < deadline:
            min_d = min(min_d, ((ap.pos[0] - 4.0) ** 2 + ap.pos[1] ** 2) ** 0.5)
            time.sleep(0.01)
        assert min_d >= 1.0  # d_m
        st = svc.status()
        assert st["counters"]["neighbours.rejected"] >= 1
        assert st["nearest_neighbour"]["id"] == "b"
    finally:
        stop.set()
        th.join(2.0)
