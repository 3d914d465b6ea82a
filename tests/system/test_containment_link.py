"""Issue 12, deliverable 4: MAVLink link discipline, with real fts-guidance processes, fts-sim
and a hostile MAVLink peer on real UDP sockets.

- the autopilot's identity and UDP address are locked at its first valid HEARTBEAT: a spoofed
  HEARTBEAT from another sysid (showing POSCTL) is an alarm, not an override; one with the
  autopilot's own sysid/compid from another address is dropped; datagrams from hundreds of
  source ports get nothing back (no growing client set);
- MAVLink 2 signing: with the same key on both sides the vehicle is flown (the simulator drops
  every unsigned frame); with a wrong key nothing is accepted and the service says so (exit 3).
"""

from __future__ import annotations

import math
import select
import socket
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from guidance.exitcodes import ExitCode
from guidance.service.modes import PX4_MAIN_POSCTL, px4_mode
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.single import final_counters, fleet_yaml, run_service, service, stop_service

GOAL, START = (150.0, 0.0), (0.0, 0.0)  # far: still flying while the spoofer talks
PX4_POSCTL = px4_mode(PX4_MAIN_POSCTL)
KEY = "a5" * 32
OTHER_KEY = "5a" * 32


def scenario() -> Scenario:
    return Scenario(
        name="link", duration_s=120.0, agents=(AgentSpec("v0", START, GOAL, 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip


def spoof_heartbeat(sysid: int, compid: int, custom_mode: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    msg = mav.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
        custom_mode, mavlink.MAV_STATE_ACTIVE,
    )  # fmt: skip
    return bytes(msg.pack(mav))


def udp_port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


@pytest.mark.slow
def test_spoofed_heartbeats_and_source_port_flood_do_not_take_the_vehicle(
    tmp_path: Path,
) -> None:
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        url = sim.endpoints()[0]["offboard"]
        target = ("127.0.0.1", udp_port(url))
        received: list[float] = []
        accept = v.accept_setpoint

        def spy(msg: Any, t_s: float) -> None:
            received.append(t_s)
            accept(msg, t_s)

        v.accept_setpoint = spy  # type: ignore[method-assign]
        proc = service(fleet_yaml(tmp_path, GOAL), url, "--arm-takeoff")
        socks: list[socket.socket] = []
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")
            for _ in range(300):  # 300 source ports, each says hello with a foreign heartbeat
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", 0))
                s.setblocking(False)
                socks.append(s)
            other = spoof_heartbeat(99, 1, PX4_POSCTL)  # a second "autopilot", in POSCTL
            ours = spoof_heartbeat(v.sysid, 1, PX4_POSCTL)  # our autopilot's id, spoofed
            n0 = len(received)
            for i, s in enumerate(socks):
                s.sendto(other if i % 2 else ours, target)

            def answered() -> bool:
                return bool(select.select(socks, [], [], 0)[0])

            # the service flies on (60 more setpoints reach the vehicle) and answers no spoofer
            wait_for(lambda: len(received) > n0 + 60 or answered(), 20, "setpoints flow")
            assert not answered(), "the service wrote to a spoofer's address"
            for s in socks[:20]:  # and once more, now that it has had time to react
                s.sendto(other, target)
                s.sendto(ours, target)
            n1 = len(received)
            wait_for(lambda: len(received) > n1 + 60, 20, "setpoints still flow")
            assert not answered()
            assert v.mode == "OFFBOARD" and proc.poll() is None  # no override, no crash
            n, e = v.pos_ne[0] + v.home_ne_m[0], v.pos_ne[1] + v.home_ne_m[1]
            assert math.hypot(n - GOAL[0], e - GOAL[1]) < math.hypot(*GOAL)  # heading there
        finally:
            for s in socks:
                s.close()
            out = stop_service(proc)
    assert proc.returncode == ExitCode.OK, out
    c = final_counters(out)
    assert c.get("overrides", 0) == 0, c
    assert c.get("link.udp_foreign", 0) >= 160, c  # every spoofed datagram dropped at the socket
    assert "sysid 1 compid 1 on" in out and "locked (first valid HEARTBEAT" in out


@pytest.mark.slow
def test_second_autopilot_heard_before_the_lock_is_an_alarm_not_a_switch(tmp_path: Path) -> None:
    """A second autopilot identity from the autopilot's own address (a MAVLink router that
    merges two vehicles, say): counted and flagged, its heartbeat never an override."""
    with running_sim("px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5) as sim:
        v = sim.vehicles[0]
        url = sim.endpoints()[0]["offboard"]
        proc = service(fleet_yaml(tmp_path, GOAL), url, "--arm-takeoff")
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")
            link = next(lk for lk in v.links if lk.kind == "offboard")
            n0 = link.stats["out_pkts"]
            # the simulator's own socket sends another identity's HEARTBEAT in POSCTL
            for _ in range(5):
                link.send_bytes(spoof_heartbeat(77, 1, PX4_POSCTL), sim.t_s)
            wait_for(lambda: link.stats["out_pkts"] > n0 + 100, 20, "time passes on the link")
            assert v.mode == "OFFBOARD" and proc.poll() is None
        finally:
            out = stop_service(proc)
    assert proc.returncode == ExitCode.OK, out
    c = final_counters(out)
    assert c.get("link.second_autopilot", 0) >= 5 and c.get("overrides", 0) == 0, c
    assert "second autopilot identity sysid 77 compid 1" in out


def _key_file(tmp_path: Path, hexkey: str) -> Path:
    p = tmp_path / "signing.key"
    p.write_text(hexkey + "\n")
    return p


@pytest.mark.slow
def test_signed_link_flies_and_a_wrong_key_is_refused(tmp_path: Path) -> None:
    cfg = fleet_yaml(tmp_path, (30.0, 0.0))
    with running_sim(
        "px4", 1, world=scenario(), plant="autopilot", ekf_delay_s=0.5, signing_key=KEY
    ) as sim:
        v = sim.vehicles[0]
        url = sim.endpoints()[0]["offboard"]
        link = next(lk for lk in v.links if lk.kind == "offboard")
        # an unsigned service hears the (signed) vehicle, but the simulator refuses all it says:
        # it never arms
        proc = service(cfg, url, "--arm-takeoff")
        try:
            wait_for(lambda: link.stats["signing_rejected"] > 20, 20, "unsigned frames refused")
            assert not v.armed and v.mode != "OFFBOARD"
        finally:
            stop_service(proc)
        # a wrong key: both sides refuse, and the service says why
        wrong = _key_file(tmp_path, OTHER_KEY)
        r = run_service(cfg, url, "--set", f"mavlink.signing_key_file={wrong}",
                        "--set", "timeouts.heartbeat_s=3")  # fmt: skip
        assert r.returncode == ExitCode.UNREACHABLE, r.stderr
        assert "refused by MAVLink 2 signing" in r.stderr and "wrongly signed" in r.stderr
        assert OTHER_KEY not in r.stderr  # the secret is never printed
        # the right key: signed both ways, flown
        good = _key_file(tmp_path, KEY)
        rejected = link.stats["signing_rejected"]
        proc = service(cfg, url, "--arm-takeoff", "--set", f"mavlink.signing_key_file={good}")
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD over a signed link")
            n = link.stats["in_msgs"]
            wait_for(lambda: link.stats["in_msgs"] > n + 50, 10, "signed setpoints flow")
            assert link.stats["signing_rejected"] == rejected  # nothing of ours refused
            # unsigned frames with the autopilot's own identity, from its own address, showing
            # POSCTL: refused by signing, counted, no override
            for _ in range(5):
                link.send_bytes(spoof_heartbeat(v.sysid, 1, PX4_POSCTL), sim.t_s)
            n = link.stats["in_msgs"]
            wait_for(lambda: link.stats["in_msgs"] > n + 100, 10, "time passes on the link")
            assert v.mode == "OFFBOARD" and proc.poll() is None
        finally:
            out = stop_service(proc)
    assert proc.returncode == ExitCode.OK, out
    assert "signed)" in out
    c = final_counters(out)
    assert c.get("link.signing_rejected", 0) >= 5 and c.get("link.signing_unsigned", 0) >= 5, c
    assert c.get("overrides", 0) == 0, c
