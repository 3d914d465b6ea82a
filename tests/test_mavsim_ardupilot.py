"""fts-sim, ArduPilot dialect, over real TCP (SITL ports 5760+10i style) with pymavlink mavutil."""

from __future__ import annotations

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.mavsim.vehicle import sw_version

from .helpers import wait_for
from .mavsim_helpers import (
    VEL_ACC_YAWRATE,
    VEL_ONLY,
    client,
    command,
    running_sim,
    send_sp,
    wait_msg,
)

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
FAILED = mavlink.MAV_RESULT_FAILED
CUSTOM = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
GUIDED = 4.0


def test_heartbeat_guided_ekf_gate_arm_takeoff_and_streams() -> None:
    with running_sim("ardupilot", 2, ekf_delay_s=2.0, plant="autopilot") as sim:
        eps = sim.endpoints()
        assert eps[0]["offboard"].startswith("tcp:127.0.0.1:")
        with client(eps[1]["offboard"]) as c:
            hb = wait_msg(c, "HEARTBEAT")
            assert hb.get_srcSystem() == 2
            assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert hb.type == mavlink.MAV_TYPE_QUADROTOR
            assert mavutil.mode_string_v10(hb) == "STABILIZE"
            # Before the EKF has a position: GUIDED and arming refused.
            if sim.t_s < 1.5:
                assert command(c, 2, SET_MODE, CUSTOM, GUIDED) == FAILED
                assert command(c, 2, ARM, 1) == FAILED
            # The origin is announced once set.
            org = wait_msg(c, "GPS_GLOBAL_ORIGIN", timeout_s=3)
            assert abs(org.latitude - sim.vehicles[1].home.lat_deg * 1e7) <= 1
            # Nothing but HEARTBEAT is streamed until asked (SRn_* = 0).
            seen: list[str] = []
            for _ in range(2):
                wait_msg(c, "HEARTBEAT", cond=lambda m: seen.append(m.get_type()) is None)
            n_hb = 0
            while n_hb < 2:
                m = c.recv_match(blocking=True, timeout=2)
                assert m is not None
                assert m.get_type() in ("HEARTBEAT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"), (
                    m.get_type()
                )
                n_hb += m.get_type() == "HEARTBEAT"
            # Takeoff refused while disarmed / not GUIDED; then the normal sequence.
            assert command(c, 2, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == FAILED
            assert command(c, 2, ARM, 1) == ACCEPTED
            assert command(c, 2, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == FAILED
            c.mav.set_mode_send(2, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # SET_MODE (11)
            ack = wait_msg(c, "COMMAND_ACK", cond=lambda m: m.command == 11)
            assert ack.result == ACCEPTED
            wait_msg(c, "HEARTBEAT", cond=lambda m: mavutil.mode_string_v10(m) == "GUIDED")
            assert command(c, 2, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == ACCEPTED
            # Ask for LOCAL_POSITION_NED at 50 Hz on this link, measure.
            lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
            assert command(c, 2, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 20000) == ACCEPTED
            ts = [wait_msg(c, "LOCAL_POSITION_NED").time_boot_ms for _ in range(60)]
            rate = 59 / ((ts[-1] - ts[0]) / 1000.0)
            assert 45.0 < rate < 55.0, rate
            wait_for(lambda: sim.vehicles[1].behaviour == "hold", 10, "takeoff to 5 m")
            assert abs(sim.vehicles[1].z_m + 5.0) < 0.2
            hb = wait_msg(c, "HEARTBEAT")
            assert mavutil.mode_string_v10(hb) == "GUIDED"
            # Velocity + acceleration (1031) accepted on 4.1+: moves north.
            for _ in range(10):
                send_sp(c, 2, VEL_ACC_YAWRATE, vx=3.0)
            wait_for(lambda: sim.vehicles[1].vel_ne[0] > 2.0, 5, "moving north")
            # The GCS port (5762+10i) is a second link with its own stream settings.
            with client(eps[1]["gcs"]) as g:
                wait_msg(g, "HEARTBEAT")
                assert command(g, 2, mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
                av = wait_msg(g, "AUTOPILOT_VERSION")
                assert av.flight_sw_version == sw_version(4, 5, 7)
                assert g.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.5) is None


def test_setpoints_dropped_outside_guided_and_old_firmware() -> None:
    with running_sim("ardupilot", 1, ekf_delay_s=0.0, ardupilot_version="4.0.7") as sim:
        v = sim.vehicles[0]
        with client(sim.endpoints()[0]["offboard"]) as c:
            wait_msg(c, "HEARTBEAT")
            send_sp(c, 1, VEL_ONLY, vx=1.0)  # STABILIZE: dropped silently
            wait_for(
                lambda: v.stats["sp_dropped_mode"] == 1, 5.0, "v.stats['sp_dropped_mode'] == 1"
            )
            assert command(c, 1, SET_MODE, CUSTOM, GUIDED) == ACCEPTED
            send_sp(c, 1, VEL_ONLY, vx=1.0)  # velocity only: fine on 4.0
            wait_for(lambda: v.stats["sp_accepted"] == 1, 5.0, "v.stats['sp_accepted'] == 1")
            send_sp(c, 1, VEL_ACC_YAWRATE, vx=1.0)  # velocity + acceleration: not on 4.0
            wait_for(
                lambda: v.stats["sp_stop_invalid"] == 1, 5.0, "v.stats['sp_stop_invalid'] == 1"
            )
            assert command(c, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
            av = wait_msg(c, "AUTOPILOT_VERSION")
            assert av.flight_sw_version >> 8 == (4 << 16) | (0 << 8) | 7
            # Mis-addressed: counted, ignored. Garbage on the TCP stream: counted, link survives.
            c.mav.command_long_send(7, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
            wait_for(lambda: v.stats["misaddressed"] == 1, 5.0, "v.stats['misaddressed'] == 1")
            assert not v.armed
            c.write(b"\xfd\x05\x00\x00\x00\x01\x01\x4c\x00\x00hello-garbage" + bytes(64))
            wait_for(
                lambda: v.links[0].stats["malformed"] >= 1,
                5.0,
                "v.links[0].stats['malformed'] >= 1",
            )
            assert command(c, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
