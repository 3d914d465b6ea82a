"""One simulated vehicle's firmware: modes, arming, commands, streams, setpoint tracking.

``VehicleBase`` holds what PX4 and ArduPilot share (command dispatch, stream scheduling, message
building, the flight behaviours hold / takeoff / land / RTL / brake / track); the dialect
subclasses (``dialect_px4.Px4Vehicle``, ``dialect_ardupilot.ArduCopterVehicle``) decide mode
encoding, which setpoints are accepted and the failsafes.

Frames: the vehicle's LOCAL_NED has its origin at the vehicle's own home (its EKF origin, like
each SITL instance); the server keeps the true horizontal state in the fleet frame and converts
with ``home_ne_m`` (fleet = local + home_ne_m, guidance.geo.origin_offset_ned). Horizontal commands
go to ``sim_bridge.plant.Plant`` through a velocity setpoint and an acceleration (the fields
SET_POSITION_TARGET_LOCAL_NED carries); altitude is a first-order loop kept here.
"""

from __future__ import annotations

import logging
import math
import random
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from guidance.geo import GeoPoint, ned_to_geodetic

from .config import SimConfig, VehicleFaults
from .link import LinkBase

log = logging.getLogger(__name__)

NAN = float("nan")
COMPID: int = int(mavlink.MAV_COMP_ID_AUTOPILOT1)
PARAM_INT_TYPES = (
    mavlink.MAV_PARAM_TYPE_UINT8,
    mavlink.MAV_PARAM_TYPE_INT8,
    mavlink.MAV_PARAM_TYPE_UINT16,
    mavlink.MAV_PARAM_TYPE_INT16,
    mavlink.MAV_PARAM_TYPE_UINT32,
    mavlink.MAV_PARAM_TYPE_INT32,
)

# Behaviours (what the position controller is doing; modes map onto these).
GROUND, HOLD, TAKEOFF, LAND, RTL, TRACK, BRAKE = (
    "ground",
    "hold",
    "takeoff",
    "land",
    "rtl",
    "track",
    "brake",
)

ACCEPTED: int = int(mavlink.MAV_RESULT_ACCEPTED)
TEMP_REJECTED: int = int(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
DENIED: int = int(mavlink.MAV_RESULT_DENIED)
UNSUPPORTED: int = int(mavlink.MAV_RESULT_UNSUPPORTED)
FAILED: int = int(mavlink.MAV_RESULT_FAILED)

SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
)
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK

# type_mask bits (POSITION_TARGET_TYPEMASK)
TM_X: int = mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
TM_Y: int = mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
TM_Z: int = mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
TM_VX: int = mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
TM_VY: int = mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
TM_VZ: int = mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
TM_AX: int = mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
TM_AY: int = mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
TM_AZ: int = mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
TM_FORCE: int = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET
TM_YAW: int = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
TM_YAW_RATE: int = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
TM_POS = TM_X | TM_Y | TM_Z
TM_VEL = TM_VX | TM_VY | TM_VZ
TM_ACC = TM_AX | TM_AY | TM_AZ


def msg_name(msg_id: int) -> str | None:
    cls = mavlink.mavlink_map.get(int(msg_id))
    return None if cls is None else str(cls.msgname)


def msg_id(name: str) -> int | None:
    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message", None)
    return None if cls is None else int(cls.id)


def sw_version(major: int, minor: int, patch: int, fw_type: int = 255) -> int:
    """flight_sw_version as PX4 and ArduPilot encode it (type 255 = FIRMWARE_VERSION_TYPE_OFFICIAL)."""
    return (major << 24) | (minor << 16) | (patch << 8) | fw_type


@dataclass
class Setpoint:
    """An external setpoint in the vehicle's LOCAL_NED frame; None = that part not controlled."""

    pos_ne: tuple[float, float] | None = None
    vel_ne: tuple[float, float] | None = None
    acc_ne: tuple[float, float] | None = None
    z_m: float | None = None  # down
    vz_mps: float | None = None  # down
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    type_mask: int = 0
    frame: int = mavlink.MAV_FRAME_LOCAL_NED


@dataclass
class Command:
    """A COMMAND_LONG or COMMAND_INT, normalised (params 5-7 as floats)."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    src_system: int
    src_component: int


def _f(x: float | None) -> float:
    return NAN if x is None else float(x)


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class VehicleBase:
    """Firmware state machine of one vehicle (dialect specifics in the subclasses)."""

    autopilot: int = mavlink.MAV_AUTOPILOT_GENERIC
    dialect: str = "generic"
    boot_mode: str = "HOLD"

    def __init__(
        self,
        index: int,
        vehicle_id: str,
        cfg: SimConfig,
        home: GeoPoint,
        home_ne_m: tuple[float, float],
        faults: VehicleFaults,
    ) -> None:
        self.index = index
        self.id = vehicle_id
        self.sysid = 1 + index
        self.cfg = cfg
        self.home = home
        self.home_ne_m = home_ne_m
        self.faults = faults
        self.rng = random.Random(cfg.seed * 1000 + index)
        self.options = cfg.options_for(index)
        # (first HEARTBEAT, EKF origin, position valid) [s]: sim.vehicles.<i>.boot fast | real
        self.boot_heartbeat_s, self.boot_origin_s, self.boot_position_s = cfg.boot_times_s(index)
        self.yaw_drift_rad_s = 0.0  # heading drift rate while rate-controlled (OU process)
        self.nav_yaw_rad = 0.0  # the heading the firmware's own modes hold (takeoff, hold)
        self.links: list[LinkBase] = []
        self.stats: Counter[str] = Counter()
        # Firmware state.
        self.mode = self.boot_mode
        self.armed = False
        self.armed_at_s = 0.0
        self.has_flown = False
        self.landed = True
        self.landed_since_s = 0.0
        self.behaviour = GROUND
        self.sp: Setpoint | None = None
        self.sp_time_s = -math.inf
        self.sp_stream: deque[float] = deque(maxlen=64)
        self.hold_ne = (0.0, 0.0)
        self.hold_z_m = 0.0
        self.takeoff_z_m = -2.5
        self.brake_vel_ne = (0.0, 0.0)
        self.rtl_phase = 0
        # True state (written by the server every tick), vehicle LOCAL_NED.
        self.pos_ne = (0.0, 0.0)
        self.vel_ne = (0.0, 0.0)
        self.z_m = 0.0
        self.vz_mps = 0.0
        self.heading_rad = 0.0
        self.t_s = 0.0
        # Output of the last control step: velocity setpoint, acceleration, direct-accel flag.
        self.cmd_vel_ne = (0.0, 0.0)
        self.cmd_acc_ne = (0.0, 0.0)
        self.cmd_direct = False
        self._builders: dict[str, Callable[[float], Any]] = {
            "HEARTBEAT": self._heartbeat,
            "SYS_STATUS": self._sys_status,
            "EXTENDED_SYS_STATE": self._extended_sys_state,
            "LOCAL_POSITION_NED": self._local_position_ned,
            "GLOBAL_POSITION_INT": self._global_position_int,
            "GPS_RAW_INT": self._gps_raw_int,
            "GPS_GLOBAL_ORIGIN": self._gps_global_origin,
            "HOME_POSITION": self._home_position,
            "ATTITUDE": self._attitude,
            "POSITION_TARGET_LOCAL_NED": self._position_target_local_ned,
            "TIMESYNC": self._timesync_request,
            "AUTOPILOT_VERSION": self._autopilot_version,
        }
        self._handlers: dict[str, Callable[[Any, LinkBase, float], None]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local_ned,
            "TIMESYNC": self._on_timesync,
            # Explicit no-ops: seen from every GCS / SDK, nothing to do.
            "HEARTBEAT": _noop,
            "SYSTEM_TIME": _noop,
            # The parameter protocol (docs/mavsim.md "Parameters"): the dialect's table.
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_REQUEST_LIST": _noop,
            "REQUEST_DATA_STREAM": _noop,
            "MANUAL_CONTROL": _noop,
            "COMMAND_ACK": _noop,
            "PING": _noop,
        }
        self._commands: dict[int, Callable[[Command, LinkBase, float], int]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_do_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }
        self._tick_cache: dict[str, Any] = {}
        self._after_ack: list[Any] = []
        # Parameters served over the parameter protocol (name -> (value, MAV_PARAM_TYPE)).
        self.params: dict[str, tuple[float, int]] = self.param_table()

    # ------------------------------------------------------------------ dialect hooks
    def custom_mode(self) -> int:
        raise NotImplementedError

    def base_mode_extra(self) -> int:
        return 0

    def mav_type(self) -> int:
        return int(mavlink.MAV_TYPE_QUADROTOR)

    def flight_sw_version(self) -> int:
        raise NotImplementedError

    def default_streams(self, link_kind: str) -> dict[str, float]:
        raise NotImplementedError

    def mode_from_custom(self, base_mode: int, custom_mode: int) -> str | None:
        raise NotImplementedError

    def set_mode(self, mode: str, t_s: float) -> int:
        raise NotImplementedError

    def accept_setpoint(self, msg: Any, t_s: float) -> None:
        raise NotImplementedError

    def failsafes(self, t_s: float) -> None:
        raise NotImplementedError

    def arm_refusal(self, t_s: float) -> int | None:
        """MAV_RESULT if arming must be refused now, None if armable."""
        raise NotImplementedError

    def takeoff(self, cmd: Command, t_s: float) -> int:
        raise NotImplementedError

    def on_takeoff_done(self, t_s: float) -> None:
        self.enter_hold(t_s)
        self.hold_z_m = self.takeoff_z_m

    def on_landed_disarm(self, t_s: float) -> None:
        pass

    def rtl_cruise_mps(self) -> float:
        """RTL return speed (PX4 MPC_XY_CRUISE 5 m/s, measured; ArduCopter WPNAV_SPEED 10 m/s)."""
        return 10.0

    def descent_rate_mps(self) -> float:
        """Descent rate of the LAND behaviour."""
        return self.cfg.descent_rate_mps

    def yaw_free(self) -> float | None:
        """Heading to turn to when no yaw or yaw rate is commanded (None: keep)."""
        return None

    def refusal_result(self) -> int:
        return TEMP_REJECTED

    def rtl_alt_m(self) -> float:
        return self.cfg.px4_rtl_return_alt_m

    # ------------------------------------------------------------------ state helpers
    def ekf_ready(self, t_s: float) -> bool:
        """The EKF has a position: LOCAL_POSITION_NED, position modes, arming."""
        return t_s >= self.boot_position_s

    def origin_ready(self, t_s: float) -> bool:
        """The EKF origin is set: GPS_GLOBAL_ORIGIN / HOME_POSITION can be sent."""
        return t_s >= self.boot_origin_s

    def booted(self, t_s: float) -> bool:
        """The firmware runs its MAVLink module: nothing in or out before this."""
        return t_s >= self.boot_heartbeat_s

    def armable(self, t_s: float) -> bool:
        return not self.armed and self.arm_refusal(t_s) is None

    def enter_hold(self, t_s: float) -> None:
        # Hold at the stopping point p + v / k: v = k (p_hold - p) starts at the current velocity.
        k = self.cfg.hold_gain_per_s
        self.hold_ne = (self.pos_ne[0] + self.vel_ne[0] / k, self.pos_ne[1] + self.vel_ne[1] / k)
        self.hold_z_m = self.z_m
        self.behaviour = GROUND if self.landed else HOLD

    def enter_brake(self, t_s: float) -> None:
        self.brake_vel_ne = self.vel_ne
        self.hold_z_m = self.z_m
        self.behaviour = BRAKE

    def disarm(self, t_s: float, reason: str) -> None:
        if self.armed:
            log.info("%s: disarmed (%s)", self.id, reason)
        self.armed = False
        self.has_flown = False

    # ------------------------------------------------------------------ parameters
    # AUTOPILOT_VERSION's parameter encoding: ArduPilot C-cast (the value as a float); PX4
    # overrides it with bytewise.
    param_encoding: int = mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST

    def param_table(self) -> dict[str, tuple[float, int]]:
        """The dialect's parameters, name -> (value, MAV_PARAM_TYPE), in index order."""
        return {}

    def param_wire(self, value: float, ptype: int) -> float:
        """PARAM_VALUE.param_value of a parameter (ArduPilot: the value as a float)."""
        return float(value)

    def param_from_wire(self, wire: float, ptype: int) -> float:
        """A PARAM_SET value as the parameter's own type stores it (ArduPilot rounds integers)."""
        return float(round(wire)) if ptype in PARAM_INT_TYPES else float(wire)

    def param(self, name: str) -> float:
        return self.params[name][0]

    def param_reply_index(self, name: str, requested: int | None) -> int:
        """PARAM_VALUE.param_index of a reply to a read by ``requested`` (None: a set's echo or
        the list). PX4: the parameter's index, always."""
        return list(self.params).index(name)

    def _param_value_msg(self, name: str, requested: int | None = None) -> Any:
        value, ptype = self.params[name]
        return mavlink.MAVLink_param_value_message(
            name.encode(),
            self.param_wire(value, ptype),
            ptype,
            len(self.params),
            self.param_reply_index(name, requested),
        )

    def _on_param_request_read(self, msg: Any, link: LinkBase, t_s: float) -> None:
        # PX4 MavlinkParametersManager / ArduPilot GCS_Param: a negative param_index looks the name up,
        # any other index is the parameter at that index; an unknown one is not answered.
        names = list(self.params)
        idx = int(msg.param_index)
        name = str(msg.param_id).rstrip("\x00") if idx < 0 else (
            names[idx] if 0 <= idx < len(names) else "")  # fmt: skip
        if name not in self.params:
            self.stats["param_unknown"] += 1
            return
        self.stats["param_read"] += 1
        link.send_msg(self._param_value_msg(name, idx), t_s)

    def _on_param_request_list(self, msg: Any, link: LinkBase, t_s: float) -> None:
        self.stats["param_list"] += 1
        for name in self.params:
            link.send_msg(self._param_value_msg(name, list(self.params).index(name)), t_s)

    def _on_param_set(self, msg: Any, link: LinkBase, t_s: float) -> None:
        # Both firmwares: an unknown name or a non-finite value changes nothing and is not
        # answered; a set is echoed as PARAM_VALUE on every link (param-change notification).
        name = str(msg.param_id).rstrip("\x00")
        if name not in self.params:
            self.stats["param_unknown"] += 1
            return
        _, ptype = self.params[name]
        value = self.param_from_wire(float(msg.param_value), ptype)
        if not math.isfinite(value):
            self.stats["param_rejected"] += 1
            return
        self.params[name] = (value, ptype)
        self.stats["param_set"] += 1
        log.info("%s: parameter %s = %g", self.id, name, value)
        m = self._param_value_msg(name)
        for lk in self.links or [link]:
            lk.send_msg(m, t_s)

    # ------------------------------------------------------------------ inbound
    def handle(self, msg: Any, link: LinkBase, t_s: float) -> None:
        """Dispatch one inbound message: filter by target first, one try per handler."""
        name = msg.get_type()
        if not self.booted(t_s):
            self.stats["in_booting"] += 1
            return
        tsys = getattr(msg, "target_system", 0)
        tcomp = getattr(msg, "target_component", 0)
        if (tsys not in (0, self.sysid)) or (
            name != "TIMESYNC" and tcomp not in (0, COMPID) and hasattr(msg, "target_component")
        ):
            self.stats["misaddressed"] += 1
            return
        handler = self._handlers.get(name)
        if handler is None:
            self.stats["unhandled"] += 1
            return
        try:
            handler(msg, link, t_s)
        except Exception:  # a bad message must never kill the loop (counted and logged)
            self.stats["handler_errors"] += 1
            log.exception("%s: handler for %s failed", self.id, name)

    def _on_command_long(self, msg: Any, link: LinkBase, t_s: float) -> None:
        cmd = Command(
            int(msg.command),
            (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7),
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )
        self._run_command(cmd, link, t_s)

    def _on_command_int(self, msg: Any, link: LinkBase, t_s: float) -> None:
        cmd = Command(
            int(msg.command),
            (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z),
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )
        self._run_command(cmd, link, t_s)

    def _run_command(self, cmd: Command, link: LinkBase, t_s: float) -> None:
        self.stats["commands"] += 1
        fn = self._commands.get(cmd.command)
        self._after_ack = []
        try:
            result = UNSUPPORTED if fn is None else fn(cmd, link, t_s)
        except (ValueError, OverflowError):  # NaN / inf where a number is needed: refused
            self.stats["bad_params"] += 1
            self._after_ack = []
            result = DENIED
        log.debug("%s: command %d %s -> %d", self.id, cmd.command, cmd.params, result)
        self.ack(link, cmd.command, result, cmd.src_system, cmd.src_component, t_s)
        for msg in self._after_ack:  # the requested message follows its COMMAND_ACK
            link.send_msg(msg, t_s)

    def ack(
        self, link: LinkBase, command: int, result: int, sysid: int, compid: int, t: float
    ) -> None:
        link.send_msg(mavlink.MAVLink_command_ack_message(command, result, 0, 0, sysid, compid), t)

    def _on_set_mode(self, msg: Any, link: LinkBase, t_s: float) -> None:
        mode = self.mode_from_custom(int(msg.base_mode), int(msg.custom_mode))
        result = DENIED if mode is None else self.set_mode(mode, t_s)
        # ArduPilot and PX4 answer SET_MODE with a COMMAND_ACK whose command is the message id.
        self.ack(
            link,
            mavlink.MAVLINK_MSG_ID_SET_MODE,
            result,
            msg.get_srcSystem(),
            msg.get_srcComponent(),
            t_s,
        )

    def _on_set_position_target_local_ned(self, msg: Any, link: LinkBase, t_s: float) -> None:
        self.accept_setpoint(msg, t_s)

    def _on_timesync(self, msg: Any, link: LinkBase, t_s: float) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock (ns), echoing ts1
            link.send_msg(mavlink.MAVLink_timesync_message(self.clock_ns(t_s), msg.ts1), t_s)

    # ------------------------------------------------------------------ commands
    def _cmd_arm_disarm(self, cmd: Command, link: LinkBase, t_s: float) -> int:
        arm = cmd.params[0] >= 0.5
        force = abs(cmd.params[1] - 21196.0) < 0.5
        if arm:
            if self.armed:
                return ACCEPTED
            refusal = None if force else self.arm_refusal(t_s)
            if refusal is not None:
                self.stats["arm_refused"] += 1
                return refusal
            self.armed = True
            self.armed_at_s = t_s
            self.has_flown = False
            self.landed_since_s = t_s
            self.hold_ne, self.hold_z_m = self.pos_ne, self.z_m
            log.info("%s: armed in %s", self.id, self.mode)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not self.landed and not force:
            return self.refusal_result()
        self.disarm(t_s, "command")
        return ACCEPTED

    def _cmd_do_set_mode(self, cmd: Command, link: LinkBase, t_s: float) -> int:
        base = int(cmd.params[0])
        custom = self.custom_from_command(cmd)
        mode = self.mode_from_custom(base, custom)
        return DENIED if mode is None else self.set_mode(mode, t_s)

    def custom_from_command(self, cmd: Command) -> int:
        return int(cmd.params[1])

    def _cmd_takeoff(self, cmd: Command, link: LinkBase, t_s: float) -> int:
        return self.takeoff(cmd, t_s)

    def _cmd_land(self, cmd: Command, link: LinkBase, t_s: float) -> int:
        return self.set_mode("LAND", t_s)

    def _cmd_rtl(self, cmd: Command, link: LinkBase, t_s: float) -> int:
        return self.set_mode("RTL", t_s)

    def _cmd_set_message_interval(self, cmd: Command, link: LinkBase, t_s: float) -> int:
        name = msg_name(int(cmd.params[0]))
        if name is None or name not in self._builders:
            return DENIED
        interval_us = cmd.params[1]
        if not math.isfinite(interval_us):
            return DENIED
        if interval_us < 0:  # -1: disable
            link.streams.set_rate(name, 0.0, t_s)
        elif interval_us == 0:  # 0: the default rate
            link.streams.reset(name, t_s)
        else:
            link.streams.set_rate(name, 1e6 / interval_us, t_s)
        return ACCEPTED

    def _cmd_get_message_interval(self, cmd: Command, link: LinkBase, t_s: float) -> int:
        mid = int(cmd.params[0])
        name = msg_name(mid)
        if name is None or name not in self._builders:
            return DENIED
        hz = link.streams.rate_hz(name)
        self._after_ack.append(
            mavlink.MAVLink_message_interval_message(mid, int(1e6 / hz) if hz > 0 else -1)
        )
        return ACCEPTED

    def _cmd_request_message(self, cmd: Command, link: LinkBase, t_s: float) -> int:
        name = msg_name(int(cmd.params[0]))
        builder = None if name is None else self._builders.get(name)
        if builder is None:
            return DENIED
        msg = builder(t_s)
        if msg is None:
            return TEMP_REJECTED
        self._after_ack.append(msg)
        return ACCEPTED

    def _cmd_request_capabilities(self, cmd: Command, link: LinkBase, t_s: float) -> int:
        self._after_ack.append(self._autopilot_version(t_s))
        return ACCEPTED

    # ------------------------------------------------------------------ control
    def airborne_allowed(self) -> bool:
        return self.armed

    def control(self, t_s: float, dt_s: float) -> None:
        """One control step: failsafes, behaviour transitions, commands for the plant, altitude."""
        self.t_s = t_s
        self.failsafes(t_s)
        self._auto_disarm(t_s)
        c = self.cfg
        px, py = self.pos_ne
        _vx, _vy = self.vel_ne
        k = c.hold_gain_per_s
        acc = (0.0, 0.0)
        direct = False
        b = self.behaviour if self.armed else GROUND
        vz_cmd: float = 0.0
        if b == GROUND:
            v = (0.0, 0.0)
            # Disarmed in the air (a forced disarm): it drops.
            vz_cmd = c.descent_rate_mps * 3.0 if not self.landed else 0.0
        elif b == HOLD:
            v = (k * (self.hold_ne[0] - px), k * (self.hold_ne[1] - py))
            vz_cmd = c.z_gain_per_s * (self.hold_z_m - self.z_m)
        elif b == TAKEOFF:
            v = (k * (self.hold_ne[0] - px), k * (self.hold_ne[1] - py))
            vz_cmd = c.z_gain_per_s * (self.takeoff_z_m - self.z_m)
            if abs(self.z_m - self.takeoff_z_m) < 0.1:
                self.on_takeoff_done(t_s)
        elif b == LAND:
            v = (k * (self.hold_ne[0] - px), k * (self.hold_ne[1] - py))
            vz_cmd = self.descent_rate_mps()
        elif b == BRAKE:
            bn, be = self.brake_vel_ne
            s = math.hypot(bn, be)
            ds = c.ap_brake_decel_mps2 * dt_s
            if s <= ds:
                self.brake_vel_ne = (0.0, 0.0)
                self.enter_hold(t_s)
                v = (0.0, 0.0)
            else:
                f = (s - ds) / s
                self.brake_vel_ne = (bn * f, be * f)
                v = self.brake_vel_ne
            vz_cmd = c.z_gain_per_s * (self.hold_z_m - self.z_m)
        elif b == RTL:
            v, vz_cmd = self._rtl_step(t_s)
        else:  # TRACK
            v, acc, direct, vz_cmd = self._track_step()
        s = math.hypot(v[0], v[1])
        if s > c.speed_max_mps:
            v = (v[0] * c.speed_max_mps / s, v[1] * c.speed_max_mps / s)
        self.cmd_vel_ne, self.cmd_acc_ne, self.cmd_direct = v, acc, direct
        self._vertical(vz_cmd, dt_s, t_s)
        self._yaw(dt_s)
        self._tick_cache.clear()

    def _track_step(self) -> tuple[tuple[float, float], tuple[float, float], bool, float]:
        c = self.cfg
        sp = self.sp
        px, py = self.pos_ne
        k = c.hold_gain_per_s
        acc = (0.0, 0.0)
        direct = False
        if sp is None:
            v = (k * (self.hold_ne[0] - px), k * (self.hold_ne[1] - py))
        elif sp.pos_ne is not None:
            v = (k * (sp.pos_ne[0] - px), k * (sp.pos_ne[1] - py))
            if sp.vel_ne is not None:
                v = (v[0] + sp.vel_ne[0], v[1] + sp.vel_ne[1])
            if sp.acc_ne is not None:
                acc = sp.acc_ne
        elif sp.vel_ne is not None:
            v = sp.vel_ne
            if sp.acc_ne is not None:
                acc = sp.acc_ne
                direct = True  # the law's (v_sp, a_sp): the paper plant integrates a (eq. 1)
        elif sp.acc_ne is not None:
            v = self.vel_ne
            acc = sp.acc_ne
            direct = True
        else:
            v = (k * (self.hold_ne[0] - px), k * (self.hold_ne[1] - py))
        if sp is not None and sp.z_m is not None:
            vz = c.z_gain_per_s * (sp.z_m - self.z_m) + (sp.vz_mps or 0.0)
        elif sp is not None and sp.vz_mps is not None:
            vz = sp.vz_mps
            self.hold_z_m = self.z_m
        else:
            vz = c.z_gain_per_s * (self.hold_z_m - self.z_m)
        return v, acc, direct, vz

    def _rtl_step(self, t_s: float) -> tuple[tuple[float, float], float]:
        c = self.cfg
        px, py = self.pos_ne
        k = c.hold_gain_per_s
        rtl_z = -self.rtl_alt_m()
        if self.rtl_phase == 0:  # climb to the return altitude, holding position
            target_z = min(rtl_z, self.hold_z_m)
            if abs(self.z_m - target_z) < 0.5:
                self.rtl_phase = 1
            return (k * (self.hold_ne[0] - px), k * (self.hold_ne[1] - py)), c.z_gain_per_s * (
                target_z - self.z_m
            )
        if self.rtl_phase == 1:  # return home at the altitude reached
            d = math.hypot(px, py)
            if d < 1.0:
                self.rtl_phase = 2
                self.hold_ne = (0.0, 0.0)
            cruise = min(self.rtl_cruise_mps(), c.speed_max_mps)
            sc = min(cruise, k * d) / max(d, 1e-9)
            return (-px * sc, -py * sc), c.z_gain_per_s * (self.hold_z_m - self.z_m) * 0.0
        return (k * (0.0 - px), k * (0.0 - py)), c.descent_rate_mps

    def _vertical(self, vz_cmd: float, dt_s: float, t_s: float) -> None:
        c = self.cfg
        vz_cmd = max(-c.climb_rate_mps, min(c.descent_rate_mps * 3.0, vz_cmd))
        if self.landed and (not self.armed or vz_cmd >= 0.0 or not self.airborne_allowed()):
            self.vz_mps = 0.0
            self.z_m = 0.0
            return
        alpha = 1.0 - math.exp(-dt_s / c.vz_tau_s)
        self.vz_mps += alpha * (vz_cmd - self.vz_mps)
        self.z_m += self.vz_mps * dt_s
        if self.z_m < -0.3:
            if self.landed:
                self.landed = False
                self.has_flown = True
        elif self.z_m >= 0.0:
            self.z_m = 0.0
            self.vz_mps = 0.0
            if not self.landed:
                self.landed = True
                self.landed_since_s = t_s
                self.on_touchdown(t_s)

    def on_touchdown(self, t_s: float) -> None:
        self.behaviour = GROUND

    def _auto_disarm(self, t_s: float) -> None:
        if not (self.armed and self.landed):
            return
        c = self.cfg
        if self.has_flown and c.disarm_land_s > 0 and t_s - self.landed_since_s > c.disarm_land_s:
            self.disarm(t_s, "landed")
            self.on_landed_disarm(t_s)
        elif (
            not self.has_flown
            and c.disarm_preflight_s > 0
            and t_s - self.armed_at_s > c.disarm_preflight_s
        ):
            self.disarm(t_s, "no takeoff")

    def _yaw(self, dt_s: float) -> None:
        sp = self.sp if self.behaviour == TRACK else None
        step = self.cfg.yaw_rate_max_rad_s * dt_s
        target: float | None = None
        if sp is not None and sp.yaw_rad is not None:
            target = sp.yaw_rad
        elif sp is not None and sp.yaw_rate_rad_s is not None:
            r = max(
                -self.cfg.yaw_rate_max_rad_s, min(self.cfg.yaw_rate_max_rad_s, sp.yaw_rate_rad_s)
            )
            # Rate control only (yaw unset): no heading is held, the airframe's yaw torque
            # disturbances integrate (measured on both firmwares: 50-185 deg per crossing).
            if not self.landed:
                r += self._yaw_drift(dt_s)
            self.heading_rad = wrap_pi(self.heading_rad + r * dt_s)
            return
        elif not self.landed:
            target = self.yaw_free()
        if target is not None:
            err = wrap_pi(target - self.heading_rad)
            self.heading_rad = wrap_pi(self.heading_rad + max(-step, min(step, err)))

    def _yaw_drift(self, dt_s: float) -> float:
        """The drift rate [rad/s]: an Ornstein-Uhlenbeck process (std ``sim.yaw_drift_rate_deg_s``,
        time constant ``sim.yaw_drift_tau_s``), scaled by the horizontal acceleration commanded
        (tilt) and the speed, so a vehicle hovering still drifts little."""
        c = self.cfg
        sigma = math.radians(c.yaw_drift_rate_deg_s)
        if sigma <= 0.0:
            return 0.0
        a = math.exp(-dt_s / c.yaw_drift_tau_s)
        self.yaw_drift_rad_s = a * self.yaw_drift_rad_s + sigma * math.sqrt(
            1.0 - a * a
        ) * self.rng.gauss(0.0, 1.0)
        speed = math.hypot(*self.vel_ne)
        load = min(1.0, 0.05 + speed / 80.0 + math.hypot(*self.cmd_acc_ne) / 4.0)
        return self.yaw_drift_rad_s * load

    # ------------------------------------------------------------------ outbound
    def clock_ns(self, t_s: float) -> int:
        return int(t_s * 1e9) + 1_000_000_000

    def boot_ms(self, t_s: float) -> int:
        return int(t_s * 1000.0) & 0xFFFFFFFF

    def emit_streams(self, t_s: float) -> None:
        if not self.booted(t_s):
            return
        cache = self._tick_cache
        for link in self.links:
            for name in link.streams.due(t_s):
                msg = cache.get(name)
                if msg is None:
                    msg = self._builders[name](t_s)
                    if msg is None:
                        continue
                    cache[name] = msg
                link.send_msg(msg, t_s)

    def to_firmware_frame(self, n: float, e: float) -> tuple[float, float]:
        """The simulator's local (north, east) (WGS-84 tangent plane at home) as the firmware's
        LOCAL_NED reports it (identity here; PX4: its map projection, ArduPilot: its spherical
        earth; ``sim.vehicles.<i>.frame=wgs84``: identity)."""
        return n, e

    def from_firmware_frame(self, n: float, e: float) -> tuple[float, float]:
        """Inverse of ``to_firmware_frame`` (position setpoints)."""
        return n, e

    def reported_position(self, t_s: float) -> tuple[float, float, float]:
        """(north, east, down) the EKF reports: truth + glitch + bounded noise (local NED)."""
        n, e = self.to_firmware_frame(*self.pos_ne)
        f = self.faults
        if f.glitches:
            gn, ge = f.glitch_m(t_s)
            n, e = n + gn, e + ge
        a = self.cfg.position_noise_m
        if a > 0.0:
            n += self.rng.uniform(-a, a)
            e += self.rng.uniform(-a, a)
        return n, e, self.z_m

    def base_mode(self) -> int:
        b: int = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | self.base_mode_extra()
        if self.armed:
            b |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return b

    def system_status(self) -> int:
        if self.armed:
            return int(mavlink.MAV_STATE_ACTIVE)
        ready = self.ekf_ready(self.t_s)
        return int(mavlink.MAV_STATE_STANDBY if ready else mavlink.MAV_STATE_BOOT)

    def _heartbeat(self, t_s: float) -> Any:
        return mavlink.MAVLink_heartbeat_message(
            self.mav_type(),
            self.autopilot,
            self.base_mode(),
            self.custom_mode(),
            self.system_status(),
            3,
        )

    def _sys_status(self, t_s: float) -> Any:
        health = SENSORS | (PREARM if self.armable(t_s) or self.armed else 0)
        present = SENSORS | PREARM
        return mavlink.MAVLink_sys_status_message(
            present, present, health, 250, 12150, -1, 90, 0, 0, 0, 0, 0, 0
        )

    def _extended_sys_state(self, t_s: float) -> Any:
        if self.landed:
            ls = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self.behaviour == TAKEOFF:
            ls = mavlink.MAV_LANDED_STATE_TAKEOFF
        elif self.behaviour == LAND or (self.behaviour == RTL and self.rtl_phase == 2):
            ls = mavlink.MAV_LANDED_STATE_LANDING
        else:
            ls = mavlink.MAV_LANDED_STATE_IN_AIR
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, ls)

    def _local_position_ned(self, t_s: float) -> Any:
        if not self.ekf_ready(t_s):
            return None
        n, e, d = self.reported_position(t_s)
        vn, ve = self.vel_ne
        vd = self.vz_mps
        if self.faults.nan_windows and self.faults.nan_at(t_s):
            n = e = d = vn = ve = vd = NAN
            self.stats["nan_injected"] += 1
        return mavlink.MAVLink_local_position_ned_message(self.boot_ms(t_s), n, e, d, vn, ve, vd)

    def _global_position_int(self, t_s: float) -> Any:
        if not self.ekf_ready(t_s):
            return None
        n, e, d = self.reported_position(t_s)
        n, e = self.from_firmware_frame(n, e)
        g = ned_to_geodetic(n, e, d, self.home)
        vn, ve = self.vel_ne
        hdg = round(math.degrees(self.heading_rad) % 360.0 * 100.0) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self.boot_ms(t_s),
            round(g.lat_deg * 1e7),
            round(g.lon_deg * 1e7),
            round(g.alt_m * 1000.0),
            round(-d * 1000.0),
            _clip16(vn * 100.0),
            _clip16(ve * 100.0),
            _clip16(self.vz_mps * 100.0),
            hdg,
        )

    def _gps_raw_int(self, t_s: float) -> Any:
        n, e, d = self.reported_position(t_s)
        n, e = self.from_firmware_frame(n, e)
        g = ned_to_geodetic(n, e, d, self.home)
        vn, ve = self.vel_ne
        cog = round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0) % 36000
        return mavlink.MAVLink_gps_raw_int_message(
            int(t_s * 1e6),
            mavlink.GPS_FIX_TYPE_3D_FIX,
            round(g.lat_deg * 1e7),
            round(g.lon_deg * 1e7),
            round(g.alt_m * 1000.0),
            70,
            90,
            round(math.hypot(vn, ve) * 100.0) & 0xFFFF,
            cog,
            12,
        )

    def _gps_global_origin(self, t_s: float) -> Any:
        if not self.origin_ready(t_s):
            return None
        h = self.home
        return mavlink.MAVLink_gps_global_origin_message(
            round(h.lat_deg * 1e7),
            round(h.lon_deg * 1e7),
            round(h.alt_m * 1000.0),
            int(t_s * 1e6),
        )

    def _home_position(self, t_s: float) -> Any:
        if not self.origin_ready(t_s):
            return None
        h = self.home
        return mavlink.MAVLink_home_position_message(
            round(h.lat_deg * 1e7),
            round(h.lon_deg * 1e7),
            round(h.alt_m * 1000.0),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(t_s * 1e6),
        )

    def _attitude(self, t_s: float) -> Any:
        return mavlink.MAVLink_attitude_message(
            self.boot_ms(t_s), 0.0, 0.0, self.heading_rad, 0.0, 0.0, 0.0
        )

    def _position_target_local_ned(self, t_s: float) -> Any:
        sp = self.sp if self.behaviour == TRACK else None
        if sp is None:
            hn, he = self.hold_ne
            return mavlink.MAVLink_position_target_local_ned_message(
                self.boot_ms(t_s),
                mavlink.MAV_FRAME_LOCAL_NED,
                TM_VEL | TM_ACC | TM_YAW_RATE,
                hn,
                he,
                self.hold_z_m,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                self.heading_rad,
                0.0,
            )
        pn, pe = sp.pos_ne if sp.pos_ne is not None else (NAN, NAN)
        vn, ve = sp.vel_ne if sp.vel_ne is not None else (NAN, NAN)
        an, ae = sp.acc_ne if sp.acc_ne is not None else (NAN, NAN)
        return mavlink.MAVLink_position_target_local_ned_message(
            self.boot_ms(t_s),
            mavlink.MAV_FRAME_LOCAL_NED,
            sp.type_mask,
            pn,
            pe,
            _f(sp.z_m),
            vn,
            ve,
            _f(sp.vz_mps),
            an,
            ae,
            NAN,
            _f(sp.yaw_rad),
            _f(sp.yaw_rate_rad_s),
        )

    def _timesync_request(self, t_s: float) -> Any:
        return mavlink.MAVLink_timesync_message(0, self.clock_ns(t_s))

    def _autopilot_version(self, t_s: float) -> Any:
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | self.param_encoding
        )
        return mavlink.MAVLink_autopilot_version_message(
            caps,
            self.flight_sw_version(),
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            1000 + self.sysid,
        )


# guidance.service.airframe.AirframeOptions.accel_fraction's default: the service gives the law
# this share of the autopilot's acceleration (a margin for a velocity loop's error).
SERVICE_ACCEL_FRACTION = 0.9


@dataclass(frozen=True)
class IdealLimits:
    """The horizontal limits the ideal plant (``dynamics: ideal``) serves as parameters."""

    speed_mps: float
    accel_mps2: float
    jerk_mps3: float


def ideal_limits(cfg: SimConfig) -> IdealLimits:
    """What the ideal plant follows, as the limits the service reads (docs/mavsim.md
    "Parameters"): it tracks every acceleration up to ``sim.accel_max_mps2`` exactly, so the
    acceleration is that over the service's loop margin (rounded up to 0.01 m/s^2: the law keeps
    all of it); it integrates the acceleration with no speed limit of its own (``sim.speed_max_mps``
    clips velocity setpoints only), so twice that (the service takes the wind off it); the jerk
    is the service's own default ramp, accel_max / 0.5 s."""
    return IdealLimits(
        speed_mps=2.0 * cfg.speed_max_mps,
        accel_mps2=math.ceil(cfg.accel_max_mps2 / SERVICE_ACCEL_FRACTION * 100.0) / 100.0,
        jerk_mps3=cfg.accel_max_mps2 / 0.5,
    )


def _noop(msg: Any, link: LinkBase, t_s: float) -> None:
    return None


def _clip16(x: float) -> int:
    if not math.isfinite(x):
        return 0
    return max(-32768, min(32767, round(x)))
