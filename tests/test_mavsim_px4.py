"""fts-sim, PX4 dialect, over real UDP sockets with pymavlink's mavutil as the client."""

from __future__ import annotations

import socket

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.mavsim.dialect_px4 import encode_custom_mode
from sim_bridge.mavsim.vehicle import sw_version

from .helpers import wait_for
from .mavsim_helpers import (
    VEL_ACC_YAWRATE,
    VEL_XY_ALT,
    client,
    command,
    px4_mode_params,
    running_sim,
    send_sp,
    stream_for,
    wait_msg,
)

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_heartbeat_ports_sysids_and_mode_names() -> None:
    with running_sim("px4", 2) as sim:
        eps = sim.endpoints()
        assert [e["sysid"] for e in eps] == [1, 2]
        base = sim.cfg.px4_offboard_remote_base
        assert eps[1]["offboard"] == f"udpin:127.0.0.1:{base + 1}"
        for i, e in enumerate(eps):
            with client(e["offboard"]) as c:
                hb = wait_msg(c, "HEARTBEAT", cond=lambda m, i=i: m.get_srcSystem() == 1 + i)
                assert hb.type == mavlink.MAV_TYPE_QUADROTOR
                assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
                assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER
                assert mavutil.mode_string_v10(hb) == "LOITER"
                assert c.mavlink20()  # MAVLink 2 on the wire
        # The GCS link: every vehicle sends to the one GCS port (PX4 SITL: 14550).
        with client(f"udpin:127.0.0.1:{sim.cfg.px4_gcs_remote_port}") as g:
            seen: set[int] = set()
            wait_msg(g, "HEARTBEAT", cond=lambda m: seen.add(m.get_srcSystem()) or seen == {1, 2})


def test_arm_takeoff_land_and_mode_names() -> None:
    with running_sim("px4", 1, ekf_delay_s=0.2, descent_rate_mps=3.0, disarm_land_s=1.0) as sim:
        with client(sim.endpoints()[0]["offboard"]) as c:
            wait_msg(c, "HEARTBEAT")
            wait_for(lambda: sim.t_s > 0.3, 5.0, "sim.t_s > 0.3")
            assert command(c, 1, ARM, 1) == ACCEPTED
            hb = wait_msg(c, "HEARTBEAT", cond=lambda m: m.base_mode & 128)
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            # NAV_TAKEOFF param7 is AMSL on PX4: home 488 m + 3 m.
            assert (
                command(c, 1, mavlink.MAV_CMD_NAV_TAKEOFF, *([float("nan")] * 6), 491.0) == ACCEPTED
            )
            wait_msg(
                c, "HEARTBEAT", cond=lambda m: mavutil.mode_string_v10(m) == "TAKEOFF", timeout_s=2
            )
            wait_msg(
                c, "HEARTBEAT", cond=lambda m: mavutil.mode_string_v10(m) == "LOITER", timeout_s=8
            )
            lp = wait_msg(c, "LOCAL_POSITION_NED")
            assert abs(lp.z + 3.0) < 0.2
            es = wait_msg(c, "EXTENDED_SYS_STATE")
            assert es.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
            assert command(c, 1, SET_MODE, *px4_mode_params("POSCTL")) == ACCEPTED
            wait_msg(c, "HEARTBEAT", cond=lambda m: mavutil.mode_string_v10(m) == "POSCTL")
            assert command(c, 1, mavlink.MAV_CMD_NAV_LAND) == ACCEPTED
            wait_msg(c, "HEARTBEAT", cond=lambda m: mavutil.mode_string_v10(m) == "LAND")
            # Lands, then auto-disarms after COM_DISARM_LAND.
            wait_msg(c, "HEARTBEAT", cond=lambda m: not m.base_mode & 128, timeout_s=10)


def test_offboard_refused_without_stream_then_engaged_arm_rules_and_loss_rtl() -> None:
    with running_sim("px4", 1, ekf_delay_s=0.2) as sim:
        with client(sim.endpoints()[0]["offboard"]) as c:
            wait_msg(c, "HEARTBEAT")
            wait_for(lambda: sim.t_s > 0.3, 5.0, "sim.t_s > 0.3")
            # No setpoints: OFFBOARD refused, mode unchanged.
            assert command(c, 1, SET_MODE, *px4_mode_params("OFFBOARD")) == REJECTED
            hb = wait_msg(c, "HEARTBEAT")
            assert mavutil.mode_string_v10(hb) == "LOITER"

            # Stream setpoints at 20 Hz (climb to 5 m, hold there).
            def stream(seconds: float, vx: float = 0.0) -> None:
                stream_for(c, seconds, lambda: send_sp(c, 1, VEL_XY_ALT, z=-5.0, vx=vx))

            stream(1.2)
            assert command(c, 1, SET_MODE, *px4_mode_params("OFFBOARD")) == ACCEPTED
            hb = wait_msg(c, "HEARTBEAT")
            assert mavutil.mode_string_v10(hb) == "OFFBOARD"
            # Disarmed in OFFBOARD with the stream stopped: arming refused.
            wait_for(
                lambda: sim.t_s - sim.vehicles[0].sp_time_s > 1.1,
                3,
                "1.1 s since the last setpoint",
            )
            assert command(c, 1, ARM, 1) == REJECTED
            stream(1.2)
            assert command(c, 1, ARM, 1) == ACCEPTED
            stream(3.0, vx=2.0)
            v = sim.vehicles[0]
            assert v.z_m < -2.0 and v.pos_ne[0] > 1.0
            # Stop streaming: after COM_OF_LOSS_T the vehicle goes to RTL and climbs.
            z_before = v.z_m
            wait_msg(
                c, "HEARTBEAT", cond=lambda m: mavutil.mode_string_v10(m) == "RTL", timeout_s=4
            )
            wait_for(lambda: v.z_m < z_before - 3.0, 6, "RTL climb")
            assert v.stats["offboard_lost"] == 1


def test_type_masks_frames_force_and_nan() -> None:
    with running_sim("px4", 1, ekf_delay_s=0.1) as sim:
        v = sim.vehicles[0]
        with client(sim.endpoints()[0]["offboard"]) as c:
            wait_msg(c, "HEARTBEAT")
            # 1031 (velocity + acceleration + yaw rate) accepted.
            send_sp(c, 1, VEL_ACC_YAWRATE, vx=1.0)
            wait_for(lambda: v.stats["sp_accepted"] == 1, 5.0, "v.stats['sp_accepted'] == 1")
            # vz left out (velocity partly enabled, no z): ignored but keeps the signal alive.
            send_sp(c, 1, 3527 | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE, vx=1.0)
            # vy left out: ignored too.
            send_sp(c, 1, 3527 | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE, vx=1.0)
            wait_for(
                lambda: v.stats["sp_ignored_invalid"] == 2,
                5.0,
                "v.stats['sp_ignored_invalid'] == 2",
            )
            # NaN in an enabled velocity field = not set -> the same rule: ignored.
            send_sp(c, 1, 3527, vx=1.0, vy=float("nan"))
            wait_for(
                lambda: v.stats["sp_ignored_invalid"] == 3,
                5.0,
                "v.stats['sp_ignored_invalid'] == 3",
            )
            # Frame 7 (LOCAL_OFFSET_NED) rejected; force with acceleration rejected.
            send_sp(c, 1, 3527, frame=7, vx=1.0)
            send_sp(c, 1, VEL_ACC_YAWRATE | mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET, vx=1.0)
            wait_for(
                lambda: v.stats["sp_rejected_frame"] == 1 and v.stats["sp_rejected_force"] == 1,
                5.0,
                "frame 7 and the force bit rejected",
            )
            # BODY_NED accepted.
            send_sp(c, 1, 3527, frame=8, vx=1.0)
            wait_for(lambda: v.stats["sp_accepted"] == 2, 5.0, "v.stats['sp_accepted'] == 2")
            # Velocity partly enabled but z position given: valid (every axis has a setpoint).
            send_sp(c, 1, VEL_XY_ALT, z=-3.0, vx=1.0)
            wait_for(lambda: v.stats["sp_accepted"] == 3, 5.0, "v.stats['sp_accepted'] == 3")


def test_invalid_mask_in_offboard_holds_silently() -> None:
    with running_sim("px4", 1, ekf_delay_s=0.1) as sim:
        v = sim.vehicles[0]
        with client(sim.endpoints()[0]["offboard"]) as c:
            wait_msg(c, "HEARTBEAT")
            climb = lambda: send_sp(c, 1, VEL_XY_ALT, z=-5.0, vx=3.0)  # noqa: E731
            stream_for(c, 1.2, climb)
            assert command(c, 1, SET_MODE, *px4_mode_params("OFFBOARD")) == ACCEPTED
            assert command(c, 1, ARM, 1) == ACCEPTED
            stream_for(c, 2.0, climb)
            assert v.vel_ne[0] > 1.0
            # Now vz left out: hold, stay in OFFBOARD, no STATUSTEXT.
            texts: list[object] = []
            c.mav.set_callback(lambda m: texts.append(m) if m.get_type() == "STATUSTEXT" else None)
            bad = lambda: send_sp(c, 1, 3527 | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE, vx=3.0)  # noqa: E731
            stream_for(c, 2.0, bad)
            assert texts == []
            assert abs(v.vel_ne[0]) < 0.3
            hb = wait_msg(c, "HEARTBEAT")
            assert mavutil.mode_string_v10(hb) == "OFFBOARD"


def test_stream_rates_set_message_interval_and_request_message() -> None:
    with running_sim("px4", 1, ekf_delay_s=0.0) as sim:
        with client(sim.endpoints()[0]["gcs"]) as g:
            wait_msg(g, "HEARTBEAT")
            lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED

            def rate(n: int = 40) -> float:
                ts = [wait_msg(g, "LOCAL_POSITION_NED").time_boot_ms for _ in range(n)]
                return (n - 1) / ((ts[-1] - ts[0]) / 1000.0)

            assert 0.7 < rate(3) < 1.4  # PX4 "normal" link default: 1 Hz
            assert command(g, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 20000) == ACCEPTED
            g.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.1)
            r = rate()
            assert 45.0 < r < 55.0, r
            # The offboard link was not changed (onboard profile: 30 Hz).
            with client(sim.endpoints()[0]["offboard"]) as c:
                ts = [wait_msg(c, "LOCAL_POSITION_NED").time_boot_ms for _ in range(31)]
                assert 25.0 < 30 / ((ts[-1] - ts[0]) / 1000.0) < 35.0
            # Disable, REQUEST_MESSAGE, AUTOPILOT_VERSION.
            assert command(g, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1) == ACCEPTED
            assert command(g, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
            av = wait_msg(g, "AUTOPILOT_VERSION")
            assert av.flight_sw_version == sw_version(1, 15, 0)
            assert command(g, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 242) == ACCEPTED  # HOME_POSITION
            hp = wait_msg(g, "HOME_POSITION")
            assert abs(hp.latitude - sim.vehicles[0].home.lat_deg * 1e7) <= 1


def test_malformed_and_misaddressed_are_counted_not_fatal() -> None:
    with running_sim("px4", 2, ekf_delay_s=0.0) as sim:
        v0 = sim.vehicles[0]
        ep = sim.endpoints()[0]
        with client(ep["offboard"]) as c:
            wait_msg(c, "HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1)
            raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                port = ep["offboard_local_port"]
                raw.sendto(
                    b"\xfd\x09\x00\x00\x00\xff\xbe\x4c\x00\x00garbage-not-mavlink",
                    ("127.0.0.1", port),
                )
                good = c.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(c.mav)
                corrupt = bytearray(good)
                corrupt[-1] ^= 0xFF  # bad CRC
                raw.sendto(bytes(corrupt), ("127.0.0.1", port))
                raw.sendto(b"\x00" * 300, ("127.0.0.1", port))
            finally:
                raw.close()
            # Addressed to system 2 on vehicle 1's link: ignored and counted.
            c.mav.command_long_send(2, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
            send_sp(c, 99, 3527, vx=1.0)
            wait_for(lambda: v0.stats["misaddressed"] >= 2, 5.0, "v0.stats['misaddressed'] >= 2")
            wait_for(
                lambda: v0.links[0].stats["malformed"] >= 1,
                5.0,
                "v0.links[0].stats['malformed'] >= 1",
            )
            assert not v0.armed and not sim.vehicles[1].armed
            # Still alive and answering.
            assert command(c, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
            assert command(c, 1, 31999) == mavlink.MAV_RESULT_UNSUPPORTED


def test_custom_mode_encoding() -> None:
    assert encode_custom_mode("OFFBOARD") == 6 << 16
    assert encode_custom_mode("LOITER") == (4 << 16) | (3 << 24)
    assert encode_custom_mode("POSCTL") == 3 << 16
