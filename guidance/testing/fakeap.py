"""A minimal MAVLink autopilot peer over a real socket, for tests and the loop benchmark.

Not a simulator (``fts-sim`` is): a point mass whose velocity follows the last velocity
setpoint with a first-order lag, PX4 or ArduPilot heartbeat and mode numbers, and the few
services the guidance service uses (DO_SET_MODE, ARM, TAKEOFF, SET_MESSAGE_INTERVAL,
REQUEST_MESSAGE for AUTOPILOT_VERSION / GPS_GLOBAL_ORIGIN / HOME_POSITION). It follows
setpoints only in OFFBOARD / GUIDED, and holds position otherwise. ``step_once`` lets a test or
benchmark drive it by hand; ``start`` runs it in a thread at ``rate_hz``.

Failure on demand: ``refuse_modes`` (DO_SET_MODE answered DENIED, the mode unchanged),
``refuse_arm`` (ARM answered DENIED), ``send_heartbeats`` / ``send_positions`` False (silent).
A test double (``guidance.testing``): the service never imports it.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from ..geo import GeoPoint
from ..service.modes import (
    APM_GUIDED,
    APM_LOITER,
    PX4_MAIN_POSCTL,
    Autopilot,
    engage_mode,
    px4_mode,
)

DEFAULT_ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)


class MiniAutopilot:
    def __init__(
        self,
        url: str,
        autopilot: Autopilot = "px4",
        sysid: int = 1,
        origin: GeoPoint = DEFAULT_ORIGIN,
        pos_ned_m: tuple[float, float, float] = (0.0, 0.0, -20.0),
        version: tuple[int, int, int] = (1, 14, 0),
        rate_hz: float = 50.0,
        tau_s: float = 0.3,
        armed: bool = True,
    ) -> None:
        from pymavlink import mavutil

        self.conn: Any = mavutil.mavlink_connection(
            url, source_system=sysid, source_component=1, autoreconnect=False
        )
        self.mav = self.conn.mav
        self.params: dict[str, int] = {"COM_OBL_RC_ACT": 5, "FS_GCS_ENABLE": 0}  # Hold; none
        # REAL32 parameters: the offboard / guided loss timeouts
        self.float_params: dict[str, float] = {"COM_OF_LOSS_T": 1.0, "GUID_TIMEOUT": 3.0}
        # the airframe's limits (guidance.service.airframe), answered like an autopilot does, so
        # a setup never waits airframe.param_s: values that lower none of the default law's
        # limits (this peer follows any setpoint; the same choice as fts-sim's ideal dynamics)
        self.float_params.update(
            {"MPC_XY_VEL_MAX": 40.0, "MPC_ACC_HOR": 12.0, "MPC_ACC_HOR_MAX": 13.34,
             "MPC_TILTMAX_AIR": 89.0, "MPC_JERK_AUTO": 24.0, "WPNAV_SPEED": 4000.0,
             "WPNAV_ACCEL": 1334.0, "ANGLE_MAX": 8000.0, "PSC_JERK_XY": 24.0}
        )  # fmt: skip
        self.autopilot = autopilot
        self.origin = origin
        self.pos = list(pos_ned_m)
        self.vel = [0.0, 0.0, 0.0]
        self.version = version
        self.rate_hz = rate_hz
        self.tau_s = tau_s
        self.armed = armed
        self.mode = px4_mode(PX4_MAIN_POSCTL) if autopilot == "px4" else APM_LOITER
        self.sp: Any = None
        self.sp_t = -1e9
        self.setpoints: list[tuple[float, Any]] = []
        self.commands: list[tuple[float, int, tuple[float, ...]]] = []
        self.send_positions = True
        self.send_heartbeats = True
        self.t_ms = 1000
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.refuse_modes = False
        self.refuse_arm = False
        self.on_setpoint: Any = None

    # -- MAVLink out -------------------------------------------------------------------------
    def heartbeat(self) -> None:
        if not self.send_heartbeats:
            return
        code = (
            mavlink.MAV_AUTOPILOT_PX4
            if self.autopilot == "px4"
            else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        )
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        )
        with self.lock:
            self.mav.heartbeat_send(
                mavlink.MAV_TYPE_QUADROTOR, code, base, self.mode, mavlink.MAV_STATE_ACTIVE
            )

    def send_position(self) -> None:
        with self.lock:
            self.mav.local_position_ned_send(self.t_ms, *self.pos, *self.vel)

    def _send_message(self, msg_id: int) -> None:
        o = self.origin
        with self.lock:
            if msg_id == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
                self.mav.gps_global_origin_send(
                    int(o.lat_deg * 1e7), int(o.lon_deg * 1e7), int(o.alt_m * 1e3), 0
                )
            elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
                self.mav.home_position_send(
                    int(o.lat_deg * 1e7), int(o.lon_deg * 1e7), int(o.alt_m * 1e3),
                    0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                )  # fmt: skip
            elif msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                major, minor, patch = self.version
                v = (major << 24) | (minor << 16) | (patch << 8) | 255
                self.mav.autopilot_version_send(
                    0, v, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 0
                )

    # -- MAVLink in --------------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.conn.recv_match(blocking=timeout_s > 0, timeout=max(timeout_s, 0.001))
            if msg is None:
                if time.monotonic() >= deadline:
                    return
                continue
            self._handle(msg)
            timeout_s = 0.0

    def _handle(self, msg: Any) -> None:
        t = msg.get_type()
        if t in ("PARAM_REQUEST_READ", "PARAM_SET"):  # PX4's offboard-loss action, bytewise INT32
            name = str(msg.param_id).rstrip("\x00")
            if t == "PARAM_SET":
                self.params[name] = struct.unpack("<i", struct.pack("<f", msg.param_value))[0]
            if name in self.params:
                wire = struct.unpack("<f", struct.pack("<i", self.params[name]))[0]
                self.mav.param_value_send(name.encode(), wire, mavlink.MAV_PARAM_TYPE_INT32, 1, 0)
            elif name in self.float_params:
                self.mav.param_value_send(name.encode(), self.float_params[name],
                                          mavlink.MAV_PARAM_TYPE_REAL32, 1, 0)  # fmt: skip
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            now = time.monotonic()
            self.sp, self.sp_t = msg, now
            self.setpoints.append((now, msg))
            if self.on_setpoint is not None:
                self.on_setpoint(now, msg)
        elif t == "COMMAND_LONG":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                      msg.param7)  # fmt: skip
            self.commands.append((time.monotonic(), msg.command, params))
            result = mavlink.MAV_RESULT_ACCEPTED
            if msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                if self.refuse_modes:
                    result = mavlink.MAV_RESULT_DENIED
                elif self.autopilot == "px4":
                    self.mode = px4_mode(int(msg.param2), int(msg.param3))
                else:
                    self.mode = int(msg.param2)
            elif msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                if self.refuse_arm:
                    result = mavlink.MAV_RESULT_DENIED
                else:
                    self.armed = msg.param1 > 0.5
            elif msg.command == mavlink.MAV_CMD_NAV_TAKEOFF:  # PX4: param7 AMSL; ArduPilot: home
                alt = float(msg.param7)
                self.pos[2] = -(alt - self.origin.alt_m if self.autopilot == "px4" else alt)
            elif msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                self._send_message(int(msg.param1))
            with self.lock:
                self.mav.command_ack_send(msg.command, result)
            if msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                self.heartbeat()

    # -- physics -------------------------------------------------------------------------------
    def following(self) -> bool:
        return self.mode == engage_mode(self.autopilot) or (
            self.autopilot == "ardupilot" and self.mode == APM_GUIDED
        )

    def step_once(self, dt_s: float) -> None:
        target = [0.0, 0.0, 0.0]
        if self.following() and self.sp is not None and time.monotonic() - self.sp_t < 1.0:
            target = [self.sp.vx, self.sp.vy, self.sp.vz]
        a = 1.0 - math.exp(-dt_s / self.tau_s)
        for i in range(3):
            self.vel[i] += a * (target[i] - self.vel[i])
            self.pos[i] += dt_s * self.vel[i]
        self.t_ms += round(dt_s * 1000)

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        next_hb = next_t
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.heartbeat()
                next_hb += 1.0
            if now >= next_t:
                self.step_once(period)
                if self.send_positions:
                    self.send_position()
                next_t += period
            self.poll(max(0.0, min(next_t, next_hb) - time.monotonic()))

    def start(self) -> MiniAutopilot:
        th = threading.Thread(target=self._loop, name="mini-autopilot", daemon=True)
        th.start()
        self._threads.append(th)
        return self

    def close(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(2.0)
        self.conn.close()

    def __enter__(self) -> MiniAutopilot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
