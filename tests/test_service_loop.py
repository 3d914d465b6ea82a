"""The service end to end against a minimal autopilot over real UDP (in-process, MemoryBus).

Engage after streaming, fly to the goal, pilot override (stop commanding, report, re-engage only
on command), missing samples (brake), shutdown to the hold mode, both dialects; and the failure
paths with the autopilot refusing (engage refused, arm refused, hold not confirmed, link lost):
each ends in the state, status flags, log line and exit code docs/service.md gives.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from guidance.exitcodes import ExitCode
from guidance.ports import free_port
from guidance.service.config import load_service_config
from guidance.service.link import MavlinkLink
from guidance.service.modes import PX4_MAIN_POSCTL, px4_mode
from guidance.service.records import load
from guidance.service.service import Service, State
from guidance.testing.fakeap import MiniAutopilot
from guidance.testing.memorybus import MemoryBus, MemoryHub
from guidance.wire import NeighbourState, cmd_key, goal_key, state_key, status_key

from .helpers import wait_for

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


class Rig:
    def __init__(
        self,
        autopilot: str,
        tmp: Path,
        extra: list[str],
        version: tuple[int, int, int],
        ap_armed: bool = True,
        ap_setup: Callable[[MiniAutopilot], None] | None = None,
        arm_takeoff: bool = False,
    ):
        port = free_port(socket.SOCK_DGRAM)
        self.ap = MiniAutopilot(
            f"udpout:127.0.0.1:{port}",
            autopilot=autopilot,  # type: ignore[arg-type]
            version=version,
            armed=ap_armed,
        )
        if ap_setup is not None:
            ap_setup(self.ap)
        self.ap.start()
        cfg, _ = load_service_config(EXAMPLE, [*SMALL_LAW, *extra])
        self.hub = MemoryHub()
        self.bus = MemoryBus(self.hub)
        self.record = tmp / "run.csv"
        self.svc = Service(
            cfg,
            "a",
            MavlinkLink(f"udpin:127.0.0.1:{port}"),
            self.bus,
            record_path=self.record,
            arm_takeoff=arm_takeoff,
        )
        self.rc: list[int] = []
        self.thread = threading.Thread(target=lambda: self.rc.append(self.svc.run()), daemon=True)
        self.thread.start()

    def query(self, key: str, req: dict[str, object]) -> dict[str, object]:
        (reply,) = self.bus.query(key, json.dumps(req).encode(), 1.0)
        return json.loads(reply)  # type: ignore[no-any-return]

    def status(self) -> dict[str, Any]:
        """The status over the bus; before setup has joined the bus, no answer: no flags."""
        replies = self.bus.query(status_key("demo", "a"), b"{}", 1.0)
        return json.loads(replies[0]) if replies else {"flags": [], "state": None}  # type: ignore[no-any-return]

    def finish(self) -> int:
        """Stop the service as SIGTERM does in the CLI; its return code."""
        self.svc.stop_event.set()
        self.thread.join(15.0)
        assert not self.thread.is_alive()
        (rc,) = self.rc
        return rc

    def stop(self) -> None:
        self.svc.stop_event.set()
        self.thread.join(15.0)
        self.ap.close()


@pytest.fixture
def rig_factory(tmp_path: Path) -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(  # type: ignore[no-untyped-def]
        autopilot: str = "px4", extra: tuple[str, ...] = (), version=(1, 14, 0), **kw
    ) -> Rig:
        r = Rig(autopilot, tmp_path, list(extra), version, **kw)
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
    time.sleep(0.2)  # a quiet link is the assertion: nothing is sent after the shutdown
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
        deadline = time.monotonic() + 8.0  # the closest approach over 8 s is the assertion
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


# --- failure paths: the autopilot refuses ----------------------------------------------------

FAST_ACK = ("timeouts.mode_ack_s=0.6",)
OFFBOARD = px4_mode(6)
AUTO_LOITER = (4 << 16) | (3 << 24)


def mode_commands(ap: MiniAutopilot, custom_mode: int) -> int:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    return sum(1 for _, c, p in ap.commands if c == 176 and (p[1], p[2]) == (main, sub))


def test_engage_refused_waits_for_a_command_and_streams_nothing(
    rig_factory: Callable[..., Rig], caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(ap: MiniAutopilot) -> None:
        ap.refuse_modes = True

    rig = rig_factory("px4", extra=FAST_ACK, ap_setup=refuse)
    ap = rig.ap
    wait_for(lambda: "engage_failed" in rig.status()["flags"], 20.0, "engage refused")
    st = rig.status()
    assert st["state"] == State.WAITING_ENGAGE.value and st["active"] is False
    assert st["streaming"] is False and st["mode"] == "POSCTL"
    assert mode_commands(ap, OFFBOARD) == 3  # three tries within timeouts.mode_ack_s
    assert "the vehicle did not switch to OFFBOARD" in caplog.text
    n = len(ap.setpoints)
    ap.poll(0.3)  # a quiet link is the assertion: nothing may be sent after the refusal
    assert len(ap.setpoints) <= n + 1
    # once the autopilot accepts, the command engage takes over
    ap.refuse_modes = False
    assert rig.query(cmd_key("demo", "a"), {"cmd": "engage"})["accepted"] is True
    wait_for(lambda: rig.status()["state"] == State.ENGAGED.value, 10.0, "engaged on command")
    assert "engage_failed" not in rig.status()["flags"] and ap.mode == OFFBOARD
    assert rig.finish() == ExitCode.OK


def test_arm_refused_never_engages(
    rig_factory: Callable[..., Rig], caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(ap: MiniAutopilot) -> None:
        ap.refuse_arm = True

    rig = rig_factory(
        "px4", extra=(*FAST_ACK, "timeouts.arm_s=1.5"), ap_armed=False, ap_setup=refuse,
        arm_takeoff=True,
    )  # fmt: skip
    ap = rig.ap
    wait_for(lambda: "arm_failed" in rig.status()["flags"], 20.0, "arm refused")
    wait_for(lambda: "waiting_for_arm" in rig.status()["flags"], 5.0, "waiting for arm")
    st = rig.status()
    assert st["state"] == State.WAITING_ENGAGE.value and st["armed"] is False
    assert st["active"] is False and st["streaming"] is False
    assert "the vehicle did not arm" in caplog.text
    assert any(c == 400 for _, c, _ in ap.commands)  # it asked ...
    assert mode_commands(ap, OFFBOARD) == 0 and not any(c == 22 for _, c, _ in ap.commands)
    assert ap.setpoints == [] and ap.armed is False  # ... and never took off nor commanded
    assert rig.finish() == ExitCode.OK


def test_hold_not_confirmed_at_shutdown_is_logged_and_streaming_stops(
    rig_factory: Callable[..., Rig], caplog: pytest.LogCaptureFixture
) -> None:
    rig = rig_factory("px4", extra=FAST_ACK)
    ap, svc = rig.ap, rig.svc
    wait_for(lambda: svc.state is State.ENGAGED, 15.0, "OFFBOARD")
    ap.refuse_modes = True  # the autopilot will not leave OFFBOARD
    assert rig.finish() == ExitCode.OK
    assert mode_commands(ap, AUTO_LOITER) == 3 and ap.mode == OFFBOARD
    assert "hold mode not confirmed; the autopilot failsafe will act" in caplog.text
    assert svc.state is State.STOPPED and not svc.streamer.streaming
    n = len(ap.setpoints)
    ap.poll(0.3)  # stopped means stopped: the autopilot's offboard-loss failsafe takes it
    assert len(ap.setpoints) == n


def test_link_lost_is_reported_the_stream_brakes_and_shutdown_ends(
    rig_factory: Callable[..., Rig], caplog: pytest.LogCaptureFixture
) -> None:
    rig = rig_factory("px4", extra=(*FAST_ACK, "timeouts.link_lost_s=0.5"))
    ap, svc = rig.ap, rig.svc
    wait_for(lambda: svc.state is State.ENGAGED and ap.vel[0] > 0.5, 20.0, "flying")
    ap.send_heartbeats = False  # the autopilot falls silent: no heartbeat, no position
    ap.send_positions = False
    wait_for(lambda: {"link_lost", "no_position"} <= set(rig.status()["flags"]), 5.0, "link lost")
    assert "no autopilot heartbeat for > 0.5 s" in caplog.text
    assert rig.status()["state"] == State.ENGAGED.value  # still ours: nobody changed the mode
    wait_for(lambda: svc.streamer.counters["stale_brake"] > 3, 5.0, "stale brake")
    last = ap.setpoints[-1][1]
    assert (last.vx, last.vy, last.vz) == (0.0, 0.0, 0.0)
    # the link comes back: reported clear
    ap.send_heartbeats = True
    ap.send_positions = True
    wait_for(lambda: "link_lost" not in rig.status()["flags"], 5.0, "link back")
    # lost again at shutdown: the hold cannot be confirmed (the mode change is not heard)
    ap.send_heartbeats = False
    assert rig.finish() == ExitCode.OK
    assert "hold mode not confirmed" in caplog.text and svc.state is State.STOPPED
