"""ArduCopter behaviour of a simulated vehicle.

References (ArduPilot, Copter 4.0 .. 4.5): ``ArduCopter/mode.h`` (mode numbers: GUIDED = 4, BRAKE
= 17 ...), ``ArduCopter/GCS_Mavlink.cpp`` ``handle_message_set_position_target_local_ned`` (only in
a guided mode, else the message is dropped; frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED,
BODY_OFFSET_NED; a vector is ignored if any of its three bits is set; force with acceleration is
dropped; 4.1+: position / velocity (+acceleration) / acceleration alone; 4.0: velocity or position
with the acceleration ignored, anything else stops the vehicle), ``ArduCopter/mode_guided.cpp``
(GUID_TIMEOUT: velocity / acceleration targets older than the timeout are brought to zero, the
vehicle brakes and holds, still GUIDED; with yaw ignored the default auto-yaw faces the direction
of travel; takeoff only when armed), ``libraries/GCS_MAVLink/GCS_Common.cpp`` (SET_MESSAGE_INTERVAL
per channel, REQUEST_MESSAGE, AUTOPILOT_VERSION; GPS_GLOBAL_ORIGIN / HOME_POSITION sent when set)
and the SRn_* stream parameters (Copter default 0: nothing but HEARTBEAT until asked).
Refusals answer MAV_RESULT_FAILED, as ArduPilot does.
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common as mavlink

from guidance.geo import GeoPoint, geodetic_to_ned, ned_to_geodetic

from .config import SimConfig, parse_version
from .vehicle import (
    ACCEPTED,
    BRAKE,
    FAILED,
    GROUND,
    LAND,
    RTL,
    TAKEOFF,
    TM_ACC,
    TM_FORCE,
    TM_POS,
    TM_VEL,
    TM_YAW,
    TM_YAW_RATE,
    TRACK,
    Command,
    Setpoint,
    VehicleBase,
    ideal_limits,
    sw_version,
)

MODES: dict[str, int] = {
    "STABILIZE": apm.COPTER_MODE_STABILIZE,
    "ACRO": apm.COPTER_MODE_ACRO,
    "ALT_HOLD": apm.COPTER_MODE_ALT_HOLD,
    "AUTO": apm.COPTER_MODE_AUTO,
    "GUIDED": apm.COPTER_MODE_GUIDED,
    "LOITER": apm.COPTER_MODE_LOITER,
    "RTL": apm.COPTER_MODE_RTL,
    "CIRCLE": apm.COPTER_MODE_CIRCLE,
    "LAND": apm.COPTER_MODE_LAND,
    "POSHOLD": apm.COPTER_MODE_POSHOLD,
    "BRAKE": apm.COPTER_MODE_BRAKE,
}
_BY_NUMBER = {v: k for k, v in MODES.items()}
_NEEDS_POSITION = ("AUTO", "GUIDED", "LOITER", "RTL", "CIRCLE", "POSHOLD", "BRAKE")
_NOT_ARMABLE = ("RTL", "LAND", "CIRCLE", "BRAKE", "AUTO")
_HOLD_LIKE = ("STABILIZE", "ACRO", "ALT_HOLD", "LOITER", "POSHOLD", "CIRCLE")
# Modes whose climb rate is the pilot's throttle stick (no RC: throttle 1000, minimum).
_PILOT_THROTTLE = ("STABILIZE", "ACRO", "ALT_HOLD", "LOITER", "POSHOLD")
# SRn_* defaults on Copter: 0. HEARTBEAT is not a stream: always 1 Hz.
STREAMS_DEFAULT = {"HEARTBEAT": 1.0}
RTL_ALT_M = 15.0  # RTL_ALT 1500 cm
# REQUEST_DATA_STREAM groups (ArduCopter/GCS_Mavlink.cpp STREAM_*_msgs), simulated messages only.
DATA_STREAMS: dict[int, tuple[str, ...]] = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "EXTENDED_SYS_STATE"),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
}


# ArduPilot's Location (libraries/AP_Common/Location.cpp): a spherical earth, R = 6378100 m
# (AP_Math/definitions.h RADIUS_OF_EARTH, the R behind LATLON_TO_M; not WGS-84's 6378137);
# LOCATION_SCALING_FACTOR = 0.011131884502145034 m per 1e-7 deg, longitude scaled by
# cos(latitude) at the midpoint of the offset (offset_latlng).
AP_RADIUS_M = 6378100.0


def ap_offset(home: GeoPoint, n: float, e: float) -> tuple[float, float]:
    """ArduPilot's Location::offset: (lat, lon) [deg] of home + (n, e) m."""
    dlat = math.degrees(n / AP_RADIUS_M)
    scale = max(0.01, math.cos(math.radians(home.lat_deg + dlat / 2.0)))
    return home.lat_deg + dlat, home.lon_deg + math.degrees(e / (AP_RADIUS_M * scale))


def ap_ne(home: GeoPoint, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """ArduPilot's Location::get_distance_NE (inverse of ``ap_offset``)."""
    n = math.radians(lat_deg - home.lat_deg) * AP_RADIUS_M
    scale = max(0.01, math.cos(math.radians((lat_deg + home.lat_deg) / 2.0)))
    return n, math.radians(lon_deg - home.lon_deg) * AP_RADIUS_M * scale


# ArduCopter defaults of the limits the service reads (AC_WPNav.cpp, AC_PosControl.cpp,
# Parameters.cpp), with their AP_Param types: what ``dynamics: firmware`` serves (its loop,
# sim_bridge.mavsim.dynamics.AP_COPTER, shapes at the same 250 cm/s^2, 5 m/s^3, 30 deg).
AP_COPTER_PARAMS: dict[str, tuple[float, int]] = {
    "WPNAV_SPEED": (1000.0, mavlink.MAV_PARAM_TYPE_REAL32),  # cm/s
    "WPNAV_ACCEL": (250.0, mavlink.MAV_PARAM_TYPE_REAL32),  # cm/s^2
    "ANGLE_MAX": (3000.0, mavlink.MAV_PARAM_TYPE_INT16),  # cdeg
    "PSC_JERK_XY": (5.0, mavlink.MAV_PARAM_TYPE_REAL32),  # m/s^3
}


def ap_ideal_params(cfg: SimConfig) -> dict[str, tuple[float, int]]:
    """The same limits for the ideal plant (``dynamics: ideal``; docs/mavsim.md "Parameters")."""
    lim = ideal_limits(cfg)
    return {
        "WPNAV_SPEED": (round(lim.speed_mps * 100.0), mavlink.MAV_PARAM_TYPE_REAL32),
        "WPNAV_ACCEL": (round(lim.accel_mps2 * 100.0), mavlink.MAV_PARAM_TYPE_REAL32),
        "ANGLE_MAX": (8000.0, mavlink.MAV_PARAM_TYPE_INT16),  # the parameter's maximum
        "PSC_JERK_XY": (lim.jerk_mps3, mavlink.MAV_PARAM_TYPE_REAL32),
    }


class ArduCopterVehicle(VehicleBase):
    autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    dialect = "ardupilot"
    boot_mode = "STABILIZE"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.version = parse_version(self.cfg.ardupilot_version)
        self.velaccel_target = False  # the current GUIDED target times out (velocity / accel)
        self._origin_announced = False
        self.no_rc_descent = False
        self._handlers["REQUEST_DATA_STREAM"] = self._on_request_data_stream

    # --- parameters (GCS_Param.cpp; docs/mavsim.md "Parameters"): values sent as floats ---
    def param_table(self) -> dict[str, tuple[float, int]]:
        table: dict[str, tuple[float, int]] = {
            # mode_guided.cpp's timeout: modelled (failsafes below reads it).
            "GUID_TIMEOUT": (self.cfg.guid_timeout_s, mavlink.MAV_PARAM_TYPE_REAL32),
            # Ground-station failsafe, default 0 (off): not modelled (no GCS-loss failsafe here).
            "FS_GCS_ENABLE": (0.0, mavlink.MAV_PARAM_TYPE_INT8),
        }
        table.update(
            AP_COPTER_PARAMS if self.options.dynamics == "firmware" else ap_ideal_params(self.cfg)
        )
        return table

    def param_reply_index(self, name: str, requested: int | None) -> int:
        # GCS_Param.cpp: a read's reply carries the index asked for (-1, 65535 on the wire, for a
        # read by name); a set's echo (GCS::send_parameter_value) carries -1.
        if requested is None or requested < 0:
            return 0xFFFF
        return requested

    def _on_request_data_stream(self, msg: Any, link: Any, t_s: float) -> None:
        """Legacy stream groups (MAVProxy, QGC on ArduPilot): set the SRn_* rate of a group."""
        sid = int(msg.req_stream_id)
        groups = list(DATA_STREAMS) if sid == 0 else [sid]
        hz = float(msg.req_message_rate) if msg.start_stop else 0.0
        for g in groups:
            for name in DATA_STREAMS.get(g, ()):
                link.streams.set_rate(name, hz, t_s)

    def custom_mode(self) -> int:
        return MODES[self.mode]

    def base_mode_extra(self) -> int:
        flags: int = (
            mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        if self.mode in ("GUIDED", "AUTO", "RTL"):
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        return flags

    def flight_sw_version(self) -> int:
        return sw_version(*self.version)

    def default_streams(self, link_kind: str) -> dict[str, float]:
        return dict(STREAMS_DEFAULT)

    def mode_from_custom(self, base_mode: int, custom_mode: int) -> str | None:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return _BY_NUMBER.get(custom_mode)

    def to_firmware_frame(self, n: float, e: float) -> tuple[float, float]:
        # The truth (WGS-84 tangent plane at home) as ArduPilot's EKF reports it: spherical.
        if self.options.frame == "wgs84":
            return n, e
        g = ned_to_geodetic(n, e, 0.0, self.home)
        return ap_ne(self.home, g.lat_deg, g.lon_deg)

    def from_firmware_frame(self, n: float, e: float) -> tuple[float, float]:
        if self.options.frame == "wgs84":
            return n, e
        lat, lon = ap_offset(self.home, n, e)
        gn, ge, _ = geodetic_to_ned(GeoPoint(lat, lon, self.home.alt_m), self.home)
        return gn, ge

    def rtl_alt_m(self) -> float:
        return RTL_ALT_M

    def set_mode(self, mode: str, t_s: float) -> int:
        if mode in _NEEDS_POSITION and not self.ekf_ready(t_s):
            return FAILED  # "requires position"
        if mode == "AUTO":
            return FAILED  # no mission loaded
        self.mode = mode
        self.sp = None
        self.velaccel_target = False
        self.enter_hold(t_s)
        if mode in _PILOT_THROTTLE and not self.options.rc and not self.landed:
            # No RC: the throttle channel reads 1000 (measured on SITL: LOITER without RC
            # descends 20 m in 10 s, lands, disarms). sim.vehicles.<i>.rc=true: sticks centred.
            self.stats["no_rc_descent"] += 1
            self.behaviour = LAND
            self.no_rc_descent = True
        elif mode == "BRAKE" and not self.landed:
            self.enter_brake(t_s)
        elif mode == "LAND":
            self.behaviour = GROUND if self.landed else LAND
        elif mode == "RTL" and not self.landed:
            self.behaviour = RTL
            self.rtl_phase = 0
        return ACCEPTED

    def takeoff(self, cmd: Command, t_s: float) -> int:
        # mode.cpp do_user_takeoff: armed, in a mode with user takeoff (GUIDED), on the ground.
        if not self.armed or self.mode != "GUIDED" or not self.landed:
            self.stats["takeoff_refused"] += 1
            return FAILED
        rel = cmd.params[6]  # ArduPilot: altitude relative to home
        if not (math.isfinite(rel) and rel > 0.0):
            return FAILED
        self.takeoff_z_m = -rel
        self.hold_ne = self.pos_ne
        self.behaviour = TAKEOFF
        return ACCEPTED

    def on_takeoff_done(self, t_s: float) -> None:
        self.enter_hold(t_s)  # GUIDED, holding at the takeoff altitude
        self.hold_z_m = self.takeoff_z_m

    def arm_refusal(self, t_s: float) -> int | None:
        if not self.ekf_ready(t_s):
            return FAILED  # PreArm: EKF / GPS not ready
        if self.mode in _NOT_ARMABLE:
            return FAILED  # "Mode not armable"
        return None

    def refusal_result(self) -> int:
        return FAILED

    def airborne_allowed(self) -> bool:
        return self.armed and self.behaviour != GROUND

    def yaw_free(self) -> float | None:
        # auto_yaw default in GUIDED with yaw ignored: look ahead (face the direction of travel).
        if self.mode != "GUIDED" or self.behaviour not in (TRACK, BRAKE):
            return None
        vn, ve = self.cmd_vel_ne
        if math.hypot(vn, ve) < 0.5:
            return None
        return math.atan2(ve, vn)

    def failsafes(self, t_s: float) -> None:
        if not self._origin_announced and self.origin_ready(t_s) and self.booted(t_s):
            # GCS_Common: GPS_GLOBAL_ORIGIN and HOME_POSITION are sent once set, on every link.
            self._origin_announced = True
            for link in self.links:
                for name in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION"):
                    m = self._builders[name](t_s)
                    if m is not None:
                        link.send_msg(m, t_s)
        if (
            self.mode == "GUIDED"
            and self.behaviour == TRACK
            and self.velaccel_target
            and t_s - self.sp_time_s > self.param("GUID_TIMEOUT")
        ):
            self.stats["guid_timeout"] += 1
            self.velaccel_target = False
            self.sp = None
            self.enter_brake(t_s)

    def accept_setpoint(self, msg: Any, t_s: float) -> None:
        if self.mode != "GUIDED":
            self.stats["sp_dropped_mode"] += 1
            return
        frame = int(msg.coordinate_frame)
        if frame not in (
            mavlink.MAV_FRAME_LOCAL_NED,
            mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
            mavlink.MAV_FRAME_BODY_NED,
            mavlink.MAV_FRAME_BODY_OFFSET_NED,
        ):
            self.stats["sp_dropped_frame"] += 1
            return
        if self.behaviour == TAKEOFF:
            self.stats["sp_dropped_takeoff"] += 1
            return
        tm = int(msg.type_mask)
        pos_ignore = bool(tm & TM_POS)
        vel_ignore = bool(tm & TM_VEL)
        acc_ignore = bool(tm & TM_ACC)
        if tm & TM_FORCE and not acc_ignore:
            self.stats["sp_dropped_force"] += 1
            return
        body = frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
        offset = frame != mavlink.MAV_FRAME_LOCAL_NED
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)

        def vec(x: float, y: float, z: float, rotate: bool) -> tuple[float, float, float] | None:
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                return None
            if rotate:
                x, y = c * x - s * y, s * x + c * y
            return float(x), float(y), float(z)

        pos = None if pos_ignore else vec(msg.x, msg.y, msg.z, body)
        vel = None if vel_ignore else vec(msg.vx, msg.vy, msg.vz, body)
        acc = None if acc_ignore else vec(msg.afx, msg.afy, msg.afz, body)
        if (
            (not pos_ignore and pos is None)
            or (not vel_ignore and vel is None)
            or (not acc_ignore and acc is None)
        ):
            self._stop(t_s, "sp_stop_nan")  # simplification: a NaN in a used vector stops
            return
        if pos is not None and offset:
            pos = (pos[0] + self.pos_ne[0], pos[1] + self.pos_ne[1], pos[2] + self.z_m)
        elif pos is not None:
            pn, pe = self.from_firmware_frame(pos[0], pos[1])  # LOCAL_NED: ArduPilot's frame
            pos = (pn, pe, pos[2])
        new41 = self.version >= (4, 1, 0)
        if new41:
            ok = (
                (pos is not None)  # position (+ velocity (+ acceleration))
                or (vel is not None)  # velocity (+ acceleration)
                or (acc is not None)  # acceleration alone
            )
        else:
            # 4.0: posvel, velocity or position, each with the acceleration ignored.
            ok = acc is None and (pos is not None or vel is not None)
        if not ok:
            self._stop(t_s, "sp_stop_invalid")
            return
        yaw = None if tm & TM_YAW or not math.isfinite(msg.yaw) else float(msg.yaw)
        yaw_rate = (
            None if tm & TM_YAW_RATE or not math.isfinite(msg.yaw_rate) else float(msg.yaw_rate)
        )
        if yaw is not None and body:
            yaw = self.heading_rad + yaw
        sp = Setpoint(
            pos_ne=None if pos is None else (pos[0], pos[1]),
            vel_ne=None if vel is None else (vel[0], vel[1]),
            acc_ne=None if acc is None else (acc[0], acc[1]),
            z_m=None if pos is None else pos[2],
            vz_mps=None if vel is None else vel[2],
            yaw_rad=yaw,
            yaw_rate_rad_s=yaw_rate,
            type_mask=tm,
            frame=frame,
        )
        self.stats["sp_accepted"] += 1
        self.sp = sp
        self.sp_time_s = t_s
        self.velaccel_target = pos is None
        if self.armed and not self.landed:
            if self.behaviour != TRACK:
                self.hold_z_m = self.z_m
            self.behaviour = TRACK

    def _stop(self, t_s: float, stat: str) -> None:
        """``mode_guided.init(true)``: drop the target and hold at the stopping point."""
        self.stats[stat] += 1
        self.sp = None
        self.velaccel_target = False
        if not self.landed and self.behaviour not in (BRAKE,):
            self.enter_hold(t_s)

    def descent_rate_mps(self) -> float:
        if self.behaviour == LAND and self.no_rc_descent:
            return self.cfg.ap_no_rc_descent_mps
        return self.cfg.descent_rate_mps

    def on_touchdown(self, t_s: float) -> None:
        self.behaviour = GROUND
        self.no_rc_descent = False
        if self.mode in ("LAND", "RTL"):
            self.landed_since_s = t_s - self.cfg.disarm_land_s  # LAND disarms at touchdown
