"""PX4 (multicopter) behaviour of a simulated vehicle.

References (PX4-Autopilot, v1.14/1.15): ``src/modules/commander/px4_custom_mode.h`` (custom_mode =
main_mode << 16 | sub_mode << 24), ``src/modules/mavlink/mavlink_main.cpp``
``configure_streams_to_default`` (stream rates: the offboard link runs the ``onboard`` profile,
the GCS link the ``normal`` one), ``mavlink_receiver.cpp``
``handle_message_set_position_target_local_ned`` (frames LOCAL_NED and BODY_NED only; ignored bit
or NaN = not set; force with acceleration refused; an all-NaN setpoint is not published),
``PositionControl::_inputValid`` (every axis needs a setpoint, x/y in pairs, else the controller
holds: no message, OFFBOARD stays), Commander (OFFBOARD needs the offboard signal, loss after
COM_OF_LOSS_T -> COM_OBL_RC_ACT, with no RC: RTL; arming denied in OFFBOARD without signal;
refusals answer MAV_RESULT_TEMPORARILY_REJECTED), ROMFS ``px4-rc.mavlink`` (ports).
"""

from __future__ import annotations

import itertools
import math
import struct
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from guidance.geo import GeoPoint, geodetic_to_ned, ned_to_geodetic

from .config import SimConfig, parse_version
from .vehicle import (
    ACCEPTED,
    GROUND,
    HOLD,
    LAND,
    RTL,
    TAKEOFF,
    TEMP_REJECTED,
    TM_AX,
    TM_AY,
    TM_AZ,
    TM_FORCE,
    TM_VX,
    TM_VY,
    TM_VZ,
    TM_X,
    TM_Y,
    TM_YAW,
    TM_YAW_RATE,
    TM_Z,
    TRACK,
    Command,
    Setpoint,
    VehicleBase,
    ideal_limits,
    sw_version,
)

# px4_custom_mode.h, as pymavlink's mavutil names them
MAIN_MANUAL: int = mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL
MAIN_ALTCTL: int = mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL
MAIN_POSCTL: int = mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL
MAIN_AUTO: int = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
MAIN_ACRO: int = mavutil.PX4_CUSTOM_MAIN_MODE_ACRO
MAIN_OFFBOARD: int = mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD
MAIN_STABILIZED: int = mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED
SUB_TAKEOFF: int = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF
SUB_LOITER: int = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER
SUB_MISSION: int = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION
SUB_RTL: int = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL
SUB_LAND: int = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND

# Names are pymavlink mavutil's (interpret_px4_mode): AUTO.LOITER is "LOITER".
MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (MAIN_MANUAL, 0),
    "ALTCTL": (MAIN_ALTCTL, 0),
    "POSCTL": (MAIN_POSCTL, 0),
    "TAKEOFF": (MAIN_AUTO, SUB_TAKEOFF),
    "LOITER": (MAIN_AUTO, SUB_LOITER),
    "MISSION": (MAIN_AUTO, SUB_MISSION),
    "RTL": (MAIN_AUTO, SUB_RTL),
    "LAND": (MAIN_AUTO, SUB_LAND),
    "ACRO": (MAIN_ACRO, 0),
    "OFFBOARD": (MAIN_OFFBOARD, 0),
    "STABILIZED": (MAIN_STABILIZED, 0),
}
_BY_CODE = {v: k for k, v in MODES.items()}

# mavlink_main.cpp configure_streams_to_default, restricted to the messages simulated.
# "unlimited" (GPS_RAW_INT on onboard) is the SITL GPS rate, 10 Hz here.
STREAMS_ONBOARD = {
    "HEARTBEAT": 1.0,
    "TIMESYNC": 10.0,
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE": 100.0,
    "EXTENDED_SYS_STATE": 5.0,
    "GLOBAL_POSITION_INT": 50.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "GPS_RAW_INT": 10.0,
    "HOME_POSITION": 0.5,
    "POSITION_TARGET_LOCAL_NED": 10.0,
    "SYS_STATUS": 5.0,
}
STREAMS_NORMAL = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 15.0,
    "EXTENDED_SYS_STATE": 1.0,
    "GLOBAL_POSITION_INT": 5.0,
    "GPS_GLOBAL_ORIGIN": 0.1,
    "GPS_RAW_INT": 1.0,
    "HOME_POSITION": 0.5,
    "LOCAL_POSITION_NED": 1.0,
    "POSITION_TARGET_LOCAL_NED": 1.5,
    "SYS_STATUS": 1.0,
}

# Modes that hold position here (no RC in the simulator: sticks centred).
_HOLD_LIKE = ("LOITER", "POSCTL", "ALTCTL")
_NEEDS_RC = ("MANUAL", "STABILIZED", "ACRO")


def encode_custom_mode(mode: str) -> int:
    main, sub = MODES[mode]
    return (main << 16) | (sub << 24)


# COM_OBL_RC_ACT (offboard loss, no RC): PX4's enum; the sim flies 3 RTL, 4 LAND, else hold.
OBL_ACTIONS = {"rtl": 3, "land": 4, "hold": 5}


# PX4 main defaults of the multicopter limits the service reads (mc_pos_control_params.c,
# multicopter_autonomous_params.c; the SIH airframe keeps them): what ``dynamics: firmware``
# serves (its velocity loop, sim_bridge.mavsim.dynamics.PX4_SIH, flies the same 45 deg, 12 m/s).
PX4_SIH_PARAMS: dict[str, float] = {
    "MPC_XY_VEL_MAX": 12.0,  # m/s
    "MPC_ACC_HOR": 3.0,  # m/s^2, auto modes
    "MPC_ACC_HOR_MAX": 5.0,  # m/s^2
    "MPC_TILTMAX_AIR": 45.0,  # deg
    "MPC_JERK_AUTO": 4.0,  # m/s^3
}


def px4_ideal_params(cfg: SimConfig) -> dict[str, float]:
    """The same limits for the ideal plant (``dynamics: ideal``), from what it tracks
    (``ideal_limits``; docs/mavsim.md "Parameters")."""
    lim = ideal_limits(cfg)
    return {
        "MPC_XY_VEL_MAX": lim.speed_mps,
        "MPC_ACC_HOR": cfg.accel_max_mps2,
        "MPC_ACC_HOR_MAX": lim.accel_mps2,
        "MPC_TILTMAX_AIR": 89.0,  # the parameter's maximum: no lean limit
        "MPC_JERK_AUTO": lim.jerk_mps3,
    }


def _param_float(value: int) -> float:
    """PX4 encodes INT32 parameters bytewise in PARAM_VALUE's float (PARAM_ENCODE_BYTEWISE)."""
    return float(struct.unpack("<f", struct.pack("<i", value))[0])


def _param_int(value: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", value))[0])


# PX4's MapProjection (src/lib/geo/geo.cpp project / reproject): azimuthal equidistant on a
# sphere of CONSTANTS_RADIUS_OF_EARTH = 6371000 m, referenced at the EKF origin.
PX4_RADIUS_M = 6371000.0


def px4_project(ref: GeoPoint, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """MapProjection::project: (lat, lon) -> (x north, y east) [m]."""
    rlat, rlon = math.radians(ref.lat_deg), math.radians(ref.lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    cos_d_lon = math.cos(lon - rlon)
    arg = math.sin(rlat) * math.sin(lat) + math.cos(rlat) * math.cos(lat) * cos_d_lon
    c = math.acos(max(-1.0, min(1.0, arg)))
    k = c / math.sin(c) if abs(c) > 0.0 else 1.0
    x = k * (math.cos(rlat) * math.sin(lat) - math.sin(rlat) * math.cos(lat) * cos_d_lon)
    y = k * math.cos(lat) * math.sin(lon - rlon)
    return x * PX4_RADIUS_M, y * PX4_RADIUS_M


def px4_reproject(ref: GeoPoint, x_m: float, y_m: float) -> tuple[float, float]:
    """MapProjection::reproject: (x north, y east) [m] -> (lat, lon) [deg]."""
    rlat, rlon = math.radians(ref.lat_deg), math.radians(ref.lon_deg)
    xr, yr = x_m / PX4_RADIUS_M, y_m / PX4_RADIUS_M
    c = math.hypot(xr, yr)
    if c == 0.0:
        return ref.lat_deg, ref.lon_deg
    sc, cc = math.sin(c), math.cos(c)
    lat = math.asin(cc * math.sin(rlat) + xr * sc * math.cos(rlat) / c)
    lon = rlon + math.atan2(yr * sc, c * math.cos(rlat) * cc - xr * math.sin(rlat) * sc)
    return math.degrees(lat), math.degrees(lon)


class Px4Vehicle(VehicleBase):
    autopilot = mavlink.MAV_AUTOPILOT_PX4
    dialect = "px4"
    boot_mode = "LOITER"
    param_encoding = mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._origin_announced = False

    # --- parameters (mavlink_parameters.cpp; docs/mavsim.md "Parameters") ---
    def param_table(self) -> dict[str, tuple[float, int]]:
        real, int32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
        table: dict[str, tuple[float, int]] = {
            # Commander's offboard loss: modelled (failsafes below reads them).
            "COM_OBL_RC_ACT": (float(OBL_ACTIONS[self.cfg.px4_offboard_loss_action]), int32),
            "COM_OF_LOSS_T": (self.cfg.px4_offboard_loss_s, real),
        }
        limits = (
            PX4_SIH_PARAMS if self.options.dynamics == "firmware" else px4_ideal_params(self.cfg)
        )
        table.update({k: (v, real) for k, v in limits.items()})
        return table

    def param_wire(self, value: float, ptype: int) -> float:
        return _param_float(int(value)) if ptype == mavlink.MAV_PARAM_TYPE_INT32 else float(value)

    def param_from_wire(self, wire: float, ptype: int) -> float:
        # PX4 reads the float field as the parameter's own type (bytewise for INT32).
        return float(_param_int(wire)) if ptype == mavlink.MAV_PARAM_TYPE_INT32 else float(wire)

    def to_firmware_frame(self, n: float, e: float) -> tuple[float, float]:
        # The truth (WGS-84 tangent plane at home) as PX4's EKF reports it: its map projection.
        if self.options.frame == "wgs84":
            return n, e
        g = ned_to_geodetic(n, e, 0.0, self.home)
        return px4_project(self.home, g.lat_deg, g.lon_deg)

    def from_firmware_frame(self, n: float, e: float) -> tuple[float, float]:
        if self.options.frame == "wgs84":
            return n, e
        lat, lon = px4_reproject(self.home, n, e)
        gn, ge, _ = geodetic_to_ned(GeoPoint(lat, lon, self.home.alt_m), self.home)
        return gn, ge

    def custom_mode(self) -> int:
        return encode_custom_mode(self.mode)

    def base_mode_extra(self) -> int:
        # PX4 commander: STABILIZE | GUIDED | AUTO flags for auto/offboard modes, MANUAL_INPUT off.
        flags: int = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in ("OFFBOARD", "TAKEOFF", "LOITER", "MISSION", "RTL", "LAND"):
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        return flags

    def flight_sw_version(self) -> int:
        return sw_version(*parse_version(self.cfg.px4_version))

    def default_streams(self, link_kind: str) -> dict[str, float]:
        rates = dict(STREAMS_ONBOARD if link_kind == "offboard" else STREAMS_NORMAL)
        if self.options.origin == "firmware":
            # PX4's GPS_GLOBAL_ORIGIN stream sends only when the EKF origin changes: once at
            # boot (heard only by a client already listening), then on request (measured).
            rates.pop("GPS_GLOBAL_ORIGIN")
        return rates

    def custom_from_command(self, cmd: Command) -> int:
        return (int(cmd.params[1]) << 16) | (int(cmd.params[2]) << 24)

    def mode_from_custom(self, base_mode: int, custom_mode: int) -> str | None:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        if main != MAIN_AUTO:
            sub = 0
        return _BY_CODE.get((main, sub))

    # --- offboard signal ---
    def offboard_signal(self, t_s: float) -> bool:
        """True if setpoints stream at more than ``px4_offboard_min_rate_hz`` (2 Hz).

        Over the last second no gap between setpoints (nor since the last one) may reach the
        period 1 / 2 Hz. PX4's Commander itself only checks the age of the last
        offboard_control_mode against COM_OF_LOSS_T; the 2 Hz rule is PX4's documented
        requirement. A stream that has just started counts (one setpoint 50 ms ago is a live
        stream): that is MAVSDK's "set a first setpoint, then start()", which works on SITL.
        """
        period = 1.0 / self.cfg.px4_offboard_min_rate_hz
        recent = [r for r in self.sp_stream if t_s - r <= 1.0]
        if not recent or t_s - recent[-1] >= period:
            return False
        return all(b - a < period for a, b in itertools.pairwise(recent))

    def set_mode(self, mode: str, t_s: float) -> int:
        if mode in _NEEDS_RC or mode == "MISSION":
            return TEMP_REJECTED  # no manual control / no mission in the simulator
        if not self.ekf_ready(t_s):
            return TEMP_REJECTED
        if mode == "OFFBOARD":
            if not self.offboard_signal(t_s):
                self.stats["offboard_refused"] += 1
                return TEMP_REJECTED
            self.mode = mode
            self.enter_hold(t_s)
            if self.sp is not None and self.armed:
                self.behaviour = TRACK
            return ACCEPTED
        if mode == "LOITER" and (
            self.mode != "OFFBOARD" or (self.sp is not None and self.sp.yaw_rad is not None)
        ):
            # the heading now: entering from another mode, or from OFFBOARD setpoints that
            # carried an absolute yaw (measured on SIH: with the service's yaw in every
            # setpoint, LOITER keeps the engage heading within 1.1-1.9 deg, docs/sitl.md);
            # only after yaw-free OFFBOARD setpoints does LOITER turn back to the navigator's
            # last yaw (the "re-yaws on entering LOITER")
            self.nav_yaw_rad = self.heading_rad
        self.mode = mode
        if mode in _HOLD_LIKE:
            self.enter_hold(t_s)
        elif mode == "TAKEOFF":
            self._start_takeoff(t_s)
        elif mode == "LAND":
            self.enter_hold(t_s)
            self.behaviour = GROUND if self.landed else LAND
        elif mode == "RTL":
            self.enter_hold(t_s)
            if not self.landed:
                self.behaviour = RTL
                self.rtl_phase = 0
        return ACCEPTED

    def _start_takeoff(self, t_s: float) -> None:
        self.nav_yaw_rad = self.heading_rad  # Navigator's take-off yaw: the heading now
        self.enter_hold(t_s)
        if self.armed:
            self.behaviour = TAKEOFF

    def takeoff(self, cmd: Command, t_s: float) -> int:
        if not self.ekf_ready(t_s):
            return TEMP_REJECTED
        alt_amsl = cmd.params[6]
        rel = self.cfg.px4_takeoff_alt_m
        if math.isfinite(alt_amsl):
            rel = max(1.0, alt_amsl - self.home.alt_m)  # param7 is AMSL on PX4
        if not self.landed:
            # Airborne (measured on PX4 SITL): Commander accepts and switches to AUTO.TAKEOFF
            # (out of OFFBOARD), Navigator will not go down: "Already higher than takeoff
            # altitude"; the vehicle stays at its altitude and ends in LOITER. No climb comes.
            self.stats["takeoff_airborne"] += 1
            if -self.z_m >= rel:
                self.statustext("Already higher than takeoff altitude", t_s)
            self.mode = "LOITER"
            self.enter_hold(t_s)
            return ACCEPTED
        self.takeoff_z_m = -rel
        self.mode = "TAKEOFF"
        self._start_takeoff(t_s)
        return ACCEPTED

    def on_takeoff_done(self, t_s: float) -> None:
        self.mode = "LOITER"
        self.enter_hold(t_s)
        self.hold_z_m = self.takeoff_z_m

    def arm_refusal(self, t_s: float) -> int | None:
        if not self.ekf_ready(t_s):
            return TEMP_REJECTED
        if self.mode == "OFFBOARD" and not self.offboard_signal(t_s):
            return TEMP_REJECTED
        return None

    def airborne_allowed(self) -> bool:
        return self.armed

    def rtl_cruise_mps(self) -> float:
        return 5.0  # MPC_XY_CRUISE (measured on SITL: ~4-5 m/s home)

    def yaw_free(self) -> float | None:
        # Navigator's modes command a yaw (measured: PX4 re-yaws on entering LOITER after
        # OFFBOARD, RTL yaws towards home): LOITER / TAKEOFF hold the navigator's yaw (the
        # heading at take-off or at the last LOITER entry not from OFFBOARD), RTL's return leg
        # faces home. OFFBOARD with neither yaw nor yaw rate keeps the heading.
        if self.mode in ("LOITER", "TAKEOFF") and self.behaviour in (HOLD, TAKEOFF):
            return self.nav_yaw_rad
        if self.mode == "RTL" and self.behaviour == RTL and self.rtl_phase == 1:
            px, py = self.pos_ne
            if math.hypot(px, py) > 2.0:
                return math.atan2(-py, -px)
        return None

    def failsafes(self, t_s: float) -> None:
        if not self._origin_announced and self.origin_ready(t_s) and self.booted(t_s):
            self._origin_announced = True
            if self.options.origin == "firmware":
                m = self._gps_global_origin(t_s)  # once, when the EKF origin is set
                for link in self.links:
                    link.send_msg(m, t_s)
        if self.mode == "TAKEOFF" and self.armed and self.behaviour == GROUND:
            self.behaviour = TAKEOFF
        if self.mode == "OFFBOARD" and self.armed and self.behaviour in (GROUND, HOLD, TRACK):
            if t_s - self.sp_time_s > self.param("COM_OF_LOSS_T"):
                self.stats["offboard_lost"] += 1
                action = int(self.param("COM_OBL_RC_ACT"))
                mode = {3: "RTL", 4: "LAND"}.get(action, "LOITER")
                self.mode = "OFFBOARD"  # set_mode from OFFBOARD to the failsafe mode
                self.set_mode(mode, t_s)

    # --- SET_POSITION_TARGET_LOCAL_NED (mavlink_receiver.cpp) ---
    def accept_setpoint(self, msg: Any, t_s: float) -> None:
        frame = int(msg.coordinate_frame)
        tm = int(msg.type_mask)
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            self.stats["sp_rejected_frame"] += 1
            return

        def val(bit: int, x: float) -> float | None:
            return None if (tm & bit) or not math.isfinite(x) else float(x)

        px, py, pz = val(TM_X, msg.x), val(TM_Y, msg.y), val(TM_Z, msg.z)
        vx, vy, vz = val(TM_VX, msg.vx), val(TM_VY, msg.vy), val(TM_VZ, msg.vz)
        ax = val(TM_AX, msg.afx)
        ay = val(TM_AY, msg.afy)
        az = val(TM_AZ, msg.afz)
        if frame == mavlink.MAV_FRAME_LOCAL_NED and px is not None and py is not None:
            px, py = self.from_firmware_frame(px, py)  # LOCAL_NED: PX4's map projection
        if frame == mavlink.MAV_FRAME_BODY_NED:
            # Body frame: velocity and acceleration rotated by the heading; no position.
            px = py = pz = None
            c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
            if vx is not None and vy is not None:
                vx, vy = c * vx - s * vy, s * vx + c * vy
            if ax is not None and ay is not None:
                ax, ay = c * ax - s * ay, s * ax + c * ay
        has_pos = any(v is not None for v in (px, py, pz))
        has_vel = any(v is not None for v in (vx, vy, vz))
        has_acc = any(v is not None for v in (ax, ay, az))
        if has_acc and tm & TM_FORCE:
            self.stats["sp_rejected_force"] += 1
            self.statustext("SET_POSITION_TARGET_LOCAL_NED force not supported", t_s)
            return
        if not (has_pos or has_vel or has_acc):
            self.stats["sp_rejected_empty"] += 1
            return
        # Published as offboard_control_mode: keeps the offboard signal alive.
        self.sp_time_s = t_s
        self.sp_stream.append(t_s)
        valid = (
            all(
                p is not None or v is not None or a is not None
                for p, v, a in ((px, vx, ax), (py, vy, ay), (pz, vz, az))
            )
            and (px is None) == (py is None)
            and (vx is None) == (vy is None)
            and (ax is None) == (ay is None)
        )
        if not valid:
            # PositionControl::_inputValid fails: the vehicle holds, OFFBOARD stays, no message.
            self.stats["sp_ignored_invalid"] += 1
            if self.mode == "OFFBOARD" and self.behaviour == TRACK:
                self.sp = None
                self.enter_hold(t_s)
                self.behaviour = HOLD if not self.landed else GROUND
            return
        sp = Setpoint(
            pos_ne=(px, py) if px is not None and py is not None else None,
            vel_ne=(vx, vy) if vx is not None and vy is not None else None,
            acc_ne=(ax, ay) if ax is not None and ay is not None else None,
            z_m=pz,
            vz_mps=vz,
            yaw_rad=val(TM_YAW, msg.yaw),
            yaw_rate_rad_s=val(TM_YAW_RATE, msg.yaw_rate),
            type_mask=tm,
            frame=frame,
        )
        self.stats["sp_accepted"] += 1
        if self.mode == "OFFBOARD":
            self.sp = sp
            self.behaviour = (
                TRACK if self.armed and (not self.landed or self._lifts(sp)) else GROUND
            )
        else:
            self.sp = sp  # remembered: used once OFFBOARD is engaged

    def _lifts(self, sp: Setpoint) -> bool:
        if sp.z_m is not None:
            return sp.z_m < self.z_m - 0.1
        return (sp.vz_mps is not None and sp.vz_mps < -0.05) or sp.acc_ne is not None

    def on_touchdown(self, t_s: float) -> None:
        self.behaviour = GROUND

    def statustext(self, text: str, t_s: float) -> None:
        msg = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_CRITICAL, text.encode()[:50])
        for link in self.links:
            link.send_msg(msg, t_s)
