"""MavlinkLink over real loopback sockets against a minimal autopilot peer (guidance.testing.fakeap)."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from guidance.ports import free_port
from guidance.service.link import (
    TYPE_MASK_VEL_ACCEL,
    TYPE_MASK_VEL_ONLY,
    Heartbeat,
    LinkError,
    LocalSetpoint,
    MavlinkLink,
    Origin,
    PositionSample,
    Version,
)
from guidance.testing.fakeap import MiniAutopilot
from tests.helpers import wait_for


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(params=["px4", "ardupilot"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[MiniAutopilot, MavlinkLink]]:
    port = free_port(socket.SOCK_DGRAM)
    ap = MiniAutopilot(f"udpout:127.0.0.1:{port}", autopilot=request.param, sysid=3).start()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}")
    try:
        yield ap, link
    finally:
        link.close()
        ap.close()


def next_event(link: MavlinkLink, kind: type, timeout_s: float = 5.0) -> Any:
    def received() -> Any:
        ev = link.recv(0.1)
        return ev if isinstance(ev, kind) else None

    return wait_for(received, timeout_s, f"a {kind.__name__} event", every_s=0.0)


def test_detects_dialect_version_origin_and_positions(
    pair: tuple[MiniAutopilot, MavlinkLink],
) -> None:
    ap, link = pair
    info = link.open(5.0)
    assert info.autopilot == ap.autopilot and info.sysid == 3 and info.compid == 1
    hb = next_event(link, Heartbeat)
    assert hb.autopilot == ap.autopilot and hb.armed
    link.request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert next_event(link, Version).triple == ap.version
    link.request_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    o = next_event(link, Origin)
    assert abs(o.point.lat_deg - ap.origin.lat_deg) < 1e-7
    link.request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    s = next_event(link, PositionSample)
    assert s.down_m == pytest.approx(-20.0, abs=0.5)
    link.set_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0)
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL

    def commanded() -> bool:
        link.recv(0.05)
        return any(c == interval for _, c, _ in ap.commands)

    wait_for(commanded, 5.0, "MAV_CMD_SET_MESSAGE_INTERVAL at the autopilot", every_s=0.0)
    (_, _, params) = next(c for c in ap.commands if c[1] == interval)
    assert params[0] == 32 and params[1] == pytest.approx(20000.0)  # LOCAL_POSITION_NED, in us


def test_setpoint_on_the_wire(pair: tuple[MiniAutopilot, MavlinkLink]) -> None:
    ap, link = pair
    link.open(5.0)
    link.send_setpoint(LocalSetpoint((1.5, -2.0, 0.25), (0.5, 0.0, 0.0), TYPE_MASK_VEL_ACCEL))
    wait_for(lambda: ap.setpoints, 5.0, "a setpoint at the autopilot")
    msg = ap.setpoints[0][1]
    assert msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert msg.type_mask == 1031 == 0x0407  # ignore x y z (bits 0-2) and yaw (bit 10)
    assert (msg.vx, msg.vy, msg.vz) == pytest.approx((1.5, -2.0, 0.25))
    assert (msg.afx, msg.afy, msg.afz) == pytest.approx((0.5, 0.0, 0.0))
    assert msg.target_system == 3 and msg.target_component == 1
    assert msg.get_srcComponent() == mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
    assert msg.get_srcSystem() == 3  # an onboard computer takes its vehicle's sysid
    with pytest.raises(ValueError, match="non-finite"):
        link.send_setpoint(LocalSetpoint((float("nan"), 0.0, 0.0), (0.0, 0.0, 0.0)))


def test_type_mask_bits() -> None:
    vel_only = 0b1101_1100_0111  # ignore pos (0-2), accel (6-8), yaw (10), yaw rate (11)
    assert TYPE_MASK_VEL_ONLY == vel_only == 3527
    for bit in (3, 4, 5):  # velocity x, y, z all used: PX4 needs all three
        assert not TYPE_MASK_VEL_ACCEL & (1 << bit) and not TYPE_MASK_VEL_ONLY & (1 << bit)


def test_golden_heartbeat_bytes() -> None:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = mav.heartbeat_encode(18, 8, 0, 0, 4)
    raw = msg.pack(mav)
    assert raw[:10].hex() == "fd09000000" + "01bf" + "000000"  # v2, len 9, sys 1, comp 191, id 0
    assert raw[10:19] == bytes(
        [0, 0, 0, 0, 18, 8, 0, 4, 3]
    )  # custom_mode, type, ap, base, state, ver


def test_dispatch_filters_foreign_and_counts_malformed(
    pair: tuple[MiniAutopilot, MavlinkLink],
) -> None:
    _ap, link = pair
    link.open(5.0)
    other = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
    raw = other.local_position_ned_encode(1, 1.0, 2.0, 3.0, 0, 0, 0).pack(other)
    msg = mavlink.MAVLink(None).decode(bytearray(raw))
    assert link.dispatch(msg) is None and link.counters["foreign"] >= 1

    class Broken:
        def get_type(self) -> str:
            return "LOCAL_POSITION_NED"

        def get_srcSystem(self) -> int:
            return 3

        def get_srcComponent(self) -> int:
            return 1

    assert link.dispatch(Broken()) is None
    assert link.counters["handler_error:LOCAL_POSITION_NED"] == 1


def test_unreachable_tcp_is_a_clear_error() -> None:
    url = f"tcp:127.0.0.1:{free_tcp_port()}"
    with pytest.raises(LinkError, match=url):
        MavlinkLink(url).open(2.0)


def test_silent_udp_times_out_naming_the_url() -> None:
    url = f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    with pytest.raises(LinkError, match=r"no autopilot heartbeat within 0\.5 s") as ei:
        MavlinkLink(url).open(0.5)
    assert url in str(ei.value)


def test_bad_url_is_a_link_error() -> None:
    with pytest.raises(LinkError, match="cannot open"):
        MavlinkLink("tcp:nonsense").open(0.5)
