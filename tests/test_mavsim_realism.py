"""fts-sim learns from the firmware (issue 13): each difference measured on the real PX4 SIH and
ArduCopter SITL builds (docs/mavsim.md, "Firmware vs fts-sim") reproduced, over real MAVLink
sockets with pymavlink as the client; the long ones (boot ``real`` on ArduCopter, the firmware
velocity loop's numbers, ArduPilot's spherical frame at 700 m) on the in-memory transport with a
manual clock, so they cost no wall time."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from guidance.errors import ConfigError
from guidance.geo import ned_to_geodetic
from guidance.ports import free_port, free_udp_base
from sim_bridge.mavsim.cli import sim_config as cli_sim_config
from sim_bridge.mavsim.config import VehicleOptions
from sim_bridge.mavsim.dialect_ardupilot import ap_offset
from sim_bridge.mavsim.dialect_px4 import px4_reproject
from sim_bridge.mavsim.server import SimServer, builtin_world

from .helpers import wait_for
from .mavsim_helpers import (
    VEL_ACC_YAWRATE,
    VEL_ONLY,
    VEL_XY_ALT,
    client,
    command,
    px4_mode_params,
    running_sim,
    send_sp,
    stream_for,
    wait_msg,
)
from .test_mavsim_firmware import MemSim

NAN = float("nan")
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
CUSTOM = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
YAW_SET = 0x0807  # velocity + acceleration + yaw (yaw rate ignored)


def ekf_ready(sim: Any, i: int) -> bool:
    return bool(sim.vehicles[i].ekf_ready(sim.t_s))


def from_sysid(sysid: int, m: Any) -> bool:
    return bool(m.get_srcSystem() == sysid)


def collect(c: Any, seconds: float) -> list[str]:
    """The types of every message heard for ``seconds``."""
    out: list[str] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = c.recv_match(blocking=True, timeout=0.05)
        if m is not None:
            out.append(m.get_type())
    return out


def drained_command(c: Any, sysid: int, cmd: int, *params: float) -> int:
    """``command`` after dropping what queued while the test waited (PX4's onboard streams
    run at 100 Hz; a loaded machine would otherwise read seconds of backlog first)."""
    while c.recv_match(blocking=False) is not None:
        pass
    return command(c, sysid, cmd, *params)


def px4_airborne(c: Any, sim: Any, i: int, alt_m: float = 5.0) -> None:
    sysid = 1 + i
    wait_msg(c, "HEARTBEAT")  # udpin: the client learns the vehicle's address from it
    wait_for(lambda: sim.vehicles[i].ekf_ready(sim.t_s), 10, "PX4 EKF")
    assert drained_command(c, sysid, ARM, 1) == ACCEPTED
    home = sim.vehicles[i].home.alt_m
    assert drained_command(c, sysid, TAKEOFF, 0, 0, 0, NAN, NAN, NAN, home + alt_m) == ACCEPTED
    wait_for(lambda: sim.vehicles[i].behaviour == "hold", 15, "take-off done")


def px4_offboard(c: Any, sysid: int, send: Any) -> None:
    stream_for(c, 0.5, send)
    assert drained_command(c, sysid, SET_MODE, *px4_mode_params("OFFBOARD")) == ACCEPTED


def test_mixed_fleet_in_one_process_each_on_its_port_convention() -> None:
    opts = {"2": VehicleOptions(dialect="ardupilot"), "3": VehicleOptions(dialect="ardupilot")}
    with running_sim("px4", 4, vehicles=opts, plant="autopilot") as sim:
        eps = sim.endpoints()
        assert [e["dialect"] for e in eps] == ["px4", "px4", "ardupilot", "ardupilot"]
        base = sim.cfg.px4_offboard_remote_base
        assert [e["offboard"] for e in eps[:2]] == [f"udpin:127.0.0.1:{base + i}" for i in (0, 1)]
        assert all(e["offboard"].startswith("tcp:127.0.0.1:") for e in eps[2:])
        kinds = {0: mavlink.MAV_AUTOPILOT_PX4, 3: mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}
        for i, ap in kinds.items():
            with client(eps[i]["offboard"]) as c:
                hb = wait_msg(c, "HEARTBEAT", cond=partial(from_sysid, 1 + i))
                assert hb.autopilot == ap
                if ap == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
                    wait_for(lambda: sim.vehicles[3].ekf_ready(sim.t_s), 5, "EKF")
                    assert drained_command(c, 4, SET_MODE, CUSTOM, 4.0) == ACCEPTED  # GUIDED
                    assert drained_command(c, 4, ARM, 1) == ACCEPTED
                    assert drained_command(c, 4, TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == ACCEPTED
                    wait_for(lambda: sim.vehicles[3].z_m < -2.5, 10, "ArduCopter take-off")
                else:
                    px4_airborne(c, sim, 0, 3.0)
        assert sim.vehicles[0].mode == "LOITER" and sim.vehicles[3].mode == "GUIDED"


def _tcp_base_free(offsets: list[int]) -> int:
    """A port base whose base + offset are all bindable on loopback (TCP)."""
    for _ in range(50):
        base = free_port() - 40
        socks = []
        try:
            for off in offsets:
                sk = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(sk)
                sk.bind(("127.0.0.1", base + off))
            return base
        except OSError:
            continue
        finally:
            for sk in socks:
                sk.close()
    raise AssertionError("no free TCP port base")


def test_mixed_fleet_from_a_sim_config_file_on_each_port_convention(tmp_path: Path) -> None:
    """``fts-sim --sim-config FILE``: per-vehicle dialects in a file; PX4 vehicle i on UDP
    base+i, ArduPilot vehicle i on TCP base+10i (SERIAL1 +2), i = the index in the scenario."""
    f = tmp_path / "sim.yaml"
    f.write_text("sim:\n  vehicles:\n    2: {dialect: ardupilot}\n    3: {dialect: ardupilot}\n")
    udp = free_udp_base(5)
    tcp = _tcp_base_free([20, 22, 30, 32])
    sets = [f"sim.px4_offboard_remote_base={udp}", f"sim.px4_gcs_remote_port={udp + 4}",
            "sim.px4_offboard_local_base=0", "sim.px4_gcs_local_base=0",
            f"sim.ap_tcp_base={tcp}", "sim.vehicles.3.rc=true"]  # fmt: skip
    cfg = cli_sim_config(sets, None, None, str(f))
    assert [cfg.dialect_for(i) for i in range(4)] == ["px4", "px4", "ardupilot", "ardupilot"]
    assert cfg.options_for(3).rc  # --set on top of the file, the file's dialect kept
    with SimServer(builtin_world(4, calm=True), cfg) as s:
        eps = s.endpoints()
        assert [e["offboard"] for e in eps] == [
            f"udpin:127.0.0.1:{udp}",
            f"udpin:127.0.0.1:{udp + 1}",
            f"tcp:127.0.0.1:{tcp + 20}",
            f"tcp:127.0.0.1:{tcp + 30}",
        ]
        assert [e["gcs"] for e in eps[2:]] == [
            f"tcp:127.0.0.1:{tcp + 22}",
            f"tcp:127.0.0.1:{tcp + 32}",
        ]
    bad = tmp_path / "bad.yaml"
    bad.write_text("sim: {}\nlaw: {mu: 1}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml"):
        cli_sim_config([], None, None, str(bad))
    with pytest.raises(ConfigError, match="must be px4 or ardupilot"):
        cli_sim_config(["sim.vehicles.0.dialect=betaflight"], None, None)


def test_px4_gps_global_origin_once_at_boot_then_only_on_request() -> None:
    opts = {"1": VehicleOptions(origin="stream")}
    with running_sim("px4", 2, ekf_delay_s=0.2, vehicles=opts) as sim:
        wait_for(lambda: sim.t_s > 0.6, 5, "the boot-time origin to have gone out")
        eps = sim.endpoints()
        with client(eps[0]["offboard"]) as c:
            seen = collect(c, 2.5)
            assert "LOCAL_POSITION_NED" in seen and "GPS_GLOBAL_ORIGIN" not in seen
            c.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 49, 0, 0, 0, 0, 0, 0)
            org = wait_msg(c, "GPS_GLOBAL_ORIGIN", timeout_s=3)
            assert abs(org.latitude - sim.vehicles[0].home.lat_deg * 1e7) <= 1
        with client(eps[1]["offboard"]) as c:  # origin=stream: the old 1 Hz stream
            wait_msg(c, "GPS_GLOBAL_ORIGIN", timeout_s=3)


def test_px4_takeoff_while_airborne_is_not_flown() -> None:
    with running_sim("px4", 1, climb_rate_mps=6.0) as sim:
        v = sim.vehicles[0]
        with client(sim.endpoints()[0]["offboard"]) as c:
            px4_airborne(c, sim, 0, 8.0)
            z = v.z_m
            home = v.home.alt_m
            while c.recv_match(blocking=False) is not None:
                pass
            c.mav.command_long_send(1, 1, TAKEOFF, 0, 0, 0, 0, NAN, NAN, NAN, home + 5.0)
            texts: list[str] = []

            def ack(m: Any) -> bool:
                if m.get_type() == "STATUSTEXT":
                    texts.append(m.text)
                return bool(m.get_type() == "COMMAND_ACK" and m.command == TAKEOFF)

            got = wait_msg(c, ["COMMAND_ACK", "STATUSTEXT"], timeout_s=3, cond=ack)
            assert got.result == ACCEPTED  # Commander accepts; Navigator will not go down
            assert any("Already higher than takeoff altitude" in t for t in texts)
            hb = wait_msg(c, "HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1)
            assert mavutil.mode_string_v10(hb) == "LOITER"
            stream_for(c, 1.0, lambda: None)
            assert abs(v.z_m - z) < 0.5 and v.stats["takeoff_airborne"] == 1


def test_px4_rtl_climbs_to_30_m_and_faces_home() -> None:
    with running_sim("px4", 1, climb_rate_mps=10.0, z_gain_per_s=3.0) as sim:
        v = sim.vehicles[0]
        with client(sim.endpoints()[0]["offboard"]) as c:
            px4_airborne(c, sim, 0, 5.0)
            east = lambda: send_sp(c, 1, VEL_ONLY, vx=0.0, vy=8.0, vz=0.0)  # noqa: E731
            px4_offboard(c, 1, east)
            stream_for(c, 2.0, east)
            assert math.hypot(*v.pos_ne) > 8.0
            assert drained_command(c, 1, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
            wait_for(lambda: v.rtl_phase == 1, 15, "RTL climb done")
            assert v.z_m == pytest.approx(-30.0, abs=0.6)  # RTL_RETURN_ALT measured: 30 m
            bearing_home = math.atan2(-v.pos_ne[1], -v.pos_ne[0])
            wait_for(lambda: abs(math.remainder(v.heading_rad - bearing_home, math.tau)) < 0.1,
                     5, "RTL to face home")  # fmt: skip


def test_ardupilot_loiter_without_rc_descends_and_lands_with_rc_holds() -> None:
    opts = {"1": VehicleOptions(rc=True)}
    with running_sim("ardupilot", 2, vehicles=opts, plant="autopilot") as sim:
        for i in (0, 1):
            with client(sim.endpoints()[i]["offboard"]) as c:
                wait_for(partial(ekf_ready, sim, i), 5, "EKF")
                assert drained_command(c, 1 + i, SET_MODE, CUSTOM, 4.0) == ACCEPTED
                assert drained_command(c, 1 + i, ARM, 1) == ACCEPTED
                assert drained_command(c, 1 + i, TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0) == ACCEPTED
        wait_for(lambda: all(v.behaviour == "hold" for v in sim.vehicles), 10, "take-offs")
        for i in (0, 1):
            with client(sim.endpoints()[i]["offboard"]) as c:
                assert drained_command(c, 1 + i, SET_MODE, CUSTOM, 5.0) == ACCEPTED  # LOITER
        v0, v1 = sim.vehicles
        wait_for(lambda: v0.landed and not v0.armed, 10, "no-RC LOITER to land and disarm")
        assert v0.stats["no_rc_descent"] == 1
        assert v1.z_m == pytest.approx(-4.0, abs=0.3) and v1.armed  # RC present: holds


def test_heading_drifts_with_yaw_rate_zero_held_with_yaw_and_px4_reyaws_in_loiter() -> None:
    with running_sim("px4", 2, yaw_drift_rate_deg_s=40.0, seed=2) as sim:
        eps = sim.endpoints()
        cs = [client(eps[i]["offboard"]) for i in (0, 1)]
        c0, c1 = (x.__enter__() for x in cs)
        try:
            px4_airborne(c0, sim, 0)
            px4_airborne(c1, sim, 1)
            h0 = [v.heading_rad for v in sim.vehicles]

            def both() -> None:
                send_sp(c0, 1, VEL_ACC_YAWRATE, vx=2.0, ax=1.0, yaw_rate=0.0)
                send_sp(c1, 2, YAW_SET, vx=2.0, ax=1.0, yaw=h0[1])

            px4_offboard(c0, 1, both)
            assert drained_command(c1, 2, SET_MODE, *px4_mode_params("OFFBOARD")) == ACCEPTED
            stream_for(c0, 3.0, both)
            d0 = abs(math.remainder(sim.vehicles[0].heading_rad - h0[0], math.tau))
            d1 = abs(math.remainder(sim.vehicles[1].heading_rad - h0[1], math.tau))
            assert d0 > math.radians(5.0)  # yaw NaN + yaw rate 0: the heading is not held
            assert d1 < math.radians(0.5)  # a yaw in the setpoint holds it
            # Entering LOITER from OFFBOARD, PX4 turns back to the navigator's yaw (take-off).
            assert drained_command(c0, 1, SET_MODE, *px4_mode_params("LOITER")) == ACCEPTED
            v0 = sim.vehicles[0]
            wait_for(lambda: abs(math.remainder(v0.heading_rad - h0[0], math.tau)) < 0.02,
                     5, "PX4 to re-yaw in LOITER")  # fmt: skip
        finally:
            for x in cs:
                x.__exit__(None, None, None)


def test_ardupilot_lean_limit_with_firmware_dynamics() -> None:
    opts = {"0": VehicleOptions(dynamics="firmware"), "1": VehicleOptions(dynamics="ideal")}
    with running_sim("ardupilot", 2, vehicles=opts, plant="autopilot") as sim:
        for i in (0, 1):
            with client(sim.endpoints()[i]["offboard"]) as c:
                wait_for(partial(ekf_ready, sim, i), 5, "EKF")
                assert drained_command(c, 1 + i, SET_MODE, CUSTOM, 4.0) == ACCEPTED
                assert drained_command(c, 1 + i, ARM, 1) == ACCEPTED
                assert drained_command(c, 1 + i, TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == ACCEPTED
        wait_for(lambda: all(v.behaviour == "hold" for v in sim.vehicles), 10, "take-offs")
        cs = [client(sim.endpoints()[i]["offboard"]) for i in (0, 1)]
        c0, c1 = (x.__enter__() for x in cs)
        try:

            def fast() -> None:  # 19 m/s, as the service commanded on real ArduCopter
                send_sp(c0, 1, VEL_ONLY, vx=19.0)
                send_sp(c1, 2, VEL_ONLY, vx=19.0)

            top = [0.0, 0.0]

            def fast_and_watch() -> None:
                fast()
                for k in (0, 1):
                    top[k] = max(top[k], math.hypot(*sim.vehicles[k].vel_ne))

            stream_for(c0, 6.0, fast_and_watch)
        finally:
            for x in cs:
                x.__exit__(None, None, None)
        assert top[1] > 18.0  # ideal: tracks the setpoint
        assert 8.0 < top[0] <= 10.7  # lean-angle limited against drag: measured at most 10.6 m/s


# ---------------------------------------------------------------- manual clock (no wall time)


def test_boot_real_ardupilot_origin_then_position_then_armable() -> None:
    m = MemSim(dialect="ardupilot", vehicles={"0": VehicleOptions(boot="real")})
    try:
        lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        m.run(1.5)  # the first HEARTBEAT: the firmware listens from now on
        assert m.cmd(0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 1e5) == ACCEPTED
        m.run(18.5)
        kinds = {x.get_type() for x in m.out()}
        assert "GPS_GLOBAL_ORIGIN" not in kinds and "LOCAL_POSITION_NED" not in kinds
        assert m.cmd(0, ARM, 1) == mavlink.MAV_RESULT_FAILED
        m.run(8.0)  # 28 s: the EKF origin is set (measured 20-28 s), no position yet
        kinds = {x.get_type() for x in m.out()}
        assert "GPS_GLOBAL_ORIGIN" in kinds and "LOCAL_POSITION_NED" not in kinds
        assert m.cmd(0, SET_MODE, CUSTOM, 4.0) == mavlink.MAV_RESULT_FAILED  # needs position
        m.run(17.0)  # 45 s: LOCAL_POSITION_NED streams (measured from 41-45 s)
        assert "LOCAL_POSITION_NED" in {x.get_type() for x in m.out()}
        assert m.cmd(0, SET_MODE, CUSTOM, 4.0) == ACCEPTED
        assert m.cmd(0, ARM, 1) == ACCEPTED
    finally:
        m.close()


def test_boot_real_px4_silent_then_armable_after_prearm() -> None:
    m = MemSim(dialect="px4", vehicles={"0": VehicleOptions(boot="real")})
    try:
        m.run(1.0)
        assert m.out() == []  # nothing before the MAVLink module runs (measured 1.4 s)
        m.run(1.0)
        kinds = [x.get_type() for x in m.out()]
        assert "HEARTBEAT" in kinds and "GPS_GLOBAL_ORIGIN" in kinds
        assert m.cmd(0, ARM, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        m.run(2.5)  # prearm healthy at 4.4 s
        assert m.cmd(0, ARM, 1) == ACCEPTED
    finally:
        m.close()


def _brake_after(m: MemSim, v_mps: float, cruise_s: float) -> tuple[float, float]:
    """PX4 OFFBOARD at v (1031, a = 0) for cruise_s, then v = 0: (distance, speed 12 s later)."""

    def sp(vx: float) -> Callable[[], None]:
        return lambda: m.sp(0, VEL_ACC_YAWRATE, vel=(vx, 0.0, 0.0))

    up = lambda: m.sp(0, VEL_XY_ALT, pos=(NAN, NAN, -10.0))  # noqa: E731
    m.run(0.5, 0.05, up)
    assert m.cmd(0, SET_MODE, 1, 6, 0) == 0 and m.cmd(0, ARM, 1) == 0
    m.run(8.0, 0.05, up)
    m.run(cruise_s, 0.05, sp(v_mps))
    x0 = m.v().pos_ne[0]
    m.run(12.0, 0.05, sp(0.0))
    return m.v().pos_ne[0] - x0, abs(m.v().vel_ne[0])


def test_px4_firmware_dynamics_integrator_windup_matches_sitl() -> None:
    # Measured on PX4 SIH (v_sp 8 m/s for 17 s, then 0, a = 0): 7.6 m/s reached, then 14.9 m
    # travelled and still 0.5 m/s after 12 s (the integrator held ~7 m/s^2 against drag).
    fw = MemSim(dialect="px4", plant="paper", vehicles={"0": VehicleOptions(dynamics="firmware")})
    ideal = MemSim(dialect="px4", plant="autopilot")
    try:
        dist, tail = _brake_after(fw, 8.0, 17.3)
        assert 11.0 < dist < 19.0 and 0.2 < tail < 0.8
        dist_i, tail_i = _brake_after(ideal, 8.0, 17.3)
        assert dist_i < 6.0 and tail_i < 0.05
    finally:
        fw.close()
        ideal.close()


@pytest.mark.parametrize("dialect", ["ardupilot", "px4"])
def test_local_frame_is_the_firmware_projection(dialect: str) -> None:
    """ArduPilot: spherical earth R = 6378100 m (Location::offset); PX4: azimuthal equidistant
    map projection R = 6371000 m (MapProjection). 700 m from home they differ from the WGS-84
    tangent plane (guidance.geo) by > 0.5 m."""
    m = MemSim(dialect=dialect, plant="autopilot", speed_max_mps=50.0, hold_gain_per_s=2.0)
    pos_only = 0b0000_1101_1111_1000

    def target() -> None:
        m.sp(0, pos_only, pos=(500.0, 500.0, -5.0))

    try:
        if dialect == "ardupilot":
            assert m.cmd(0, SET_MODE, CUSTOM, 4.0) == 0 and m.cmd(0, ARM, 1) == 0
            assert m.cmd(0, TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == 0
            m.run(8.0)
            target()
            m.run(40.0)
        else:
            m.run(0.5, 0.05, target)
            assert m.cmd(0, SET_MODE, 1, 6, 0) == 0 and m.cmd(0, ARM, 1) == 0
            m.run(40.0, 0.05, target)
        lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
        assert m.cmd(0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 1e5) == 0
        assert m.cmd(0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, gpi, 1e5) == 0
        if dialect == "px4":
            m.run(0.5, 0.05, target)  # PX4 needs the stream to stay in OFFBOARD
        else:
            m.run(0.5)
        out = m.out()
        lp = [x for x in out if x.get_type() == "LOCAL_POSITION_NED"][-1]
        gp = [x for x in out if x.get_type() == "GLOBAL_POSITION_INT"][-1]
        assert (lp.x, lp.y) == pytest.approx((500.0, 500.0), abs=0.05)
        home = m.v().home
        # the firmware's own conversion of its LOCAL_NED to lat/lon
        lat, lon = (ap_offset if dialect == "ardupilot" else px4_reproject)(home, lp.x, lp.y)
        assert gp.lat == pytest.approx(lat * 1e7, abs=1.5)
        assert gp.lon == pytest.approx(lon * 1e7, abs=1.5)
        wgs = ned_to_geodetic(lp.x, lp.y, 0.0, home)  # what a WGS-84 client would compute
        err_m = math.hypot((wgs.lat_deg - lat) * 111_000.0, (wgs.lon_deg - lon) * 75_000.0)
        assert err_m > 0.5  # 0.17 % (ArduPilot) / 0.3 % (PX4) at 700 m: the difference is real
    finally:
        m.close()
