"""The autopilot link: a narrow ``Link`` port and its pymavlink implementation.

Inbound MAVLink goes through a dispatch table (one handler per message type, explicit no-ops,
filtered by the autopilot's sysid/compid first, one try per handler so a bad message never
kills the loop) and comes out as typed events. Outbound: HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER),
SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED), COMMAND_LONG (set mode, arm, take off,
SET_MESSAGE_INTERVAL, REQUEST_MESSAGE). Sends are serialised by a lock: the streamer,
the heartbeat and the control thread share one connection.

Type masks (SET_POSITION_TARGET_LOCAL_NED): ``TYPE_MASK_VEL_ACCEL`` = 1031 (0x0407: ignore
x, y, z position and yaw; use velocity, acceleration and yaw rate = 0) where the firmware takes
it (PX4; ArduCopter >= 4.1); ``TYPE_MASK_VEL_ONLY`` = 3527 for ArduCopter < 4.1, which drops a
velocity + acceleration setpoint silently. With a heading (``with_yaw``, the streamer does it for
every setpoint sent, docs/service.md "Heading") the yaw bit is cleared and the yaw-rate bit set:
velocity + acceleration + yaw = 2055 (0x0807), velocity + yaw = 2503 (0x09C7). PX4's
mavlink_receiver takes ``yaw`` unless YAW_IGNORE (0x400) and ``yaw_rate`` unless YAW_RATE_IGNORE
(0x800); ArduCopter's GCS_Mavlink reads the same two bits (yaw absolute in MAV_FRAME_LOCAL_NED).
All three velocity axes are always present (PX4 ignores a mask that leaves vy or vz out). Every MAVLink number here is pymavlink's name
(``mavlink.MAV_CMD_...``, ``MAVLINK_MSG_ID_...``); the in-memory fake is ``guidance.testing``.
"""

from __future__ import annotations

import logging
import math
import select
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink

from ..errors import GuidanceError
from ..geo import GeoPoint
from .mavframe import codec_version, finish_send, pack_setpoint, parse_position
from .modes import Autopilot, do_set_mode_params

log = logging.getLogger(__name__)

# SET_POSITION_TARGET_LOCAL_NED type masks, from pymavlink's POSITION_TARGET_TYPEMASK bits.
_IGNORE_POSITION = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_IGNORE_ACCEL = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
# velocity + acceleration, yaw rate 0: 1031 (0x0407)
TYPE_MASK_VEL_ACCEL: int = _IGNORE_POSITION | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
# velocity only, yaw rate ignored too: 3527 (0x0DC7)
TYPE_MASK_VEL_ONLY: int = (
    _IGNORE_POSITION
    | _IGNORE_ACCEL
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
YAW_IGNORE: int = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE  # 0x400
YAW_RATE_IGNORE: int = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE  # 0x800
# velocity + acceleration + yaw (absolute), yaw rate ignored: 2055 (0x0807)
TYPE_MASK_VEL_ACCEL_YAW: int = _IGNORE_POSITION | YAW_RATE_IGNORE


class LinkError(GuidanceError, ConnectionError):
    """The autopilot cannot be reached, or stopped answering; names the connection URL."""


# --------------------------------------------------------------------------------------------
# Events (inbound) and commands (outbound)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PositionSample:
    """LOCAL_POSITION_NED: the vehicle's own local frame [m], its boot time [ms], and the
    autopilot's velocity estimate [m/s] (NaN: not given; controller.py R3/R5 use it)."""

    time_boot_ms: int
    north_m: float
    east_m: float
    down_m: float
    rx_t: float = 0.0  # time.perf_counter() when its bytes arrived (latency accounting)
    vn_mps: float = math.nan
    ve_mps: float = math.nan
    vd_mps: float = math.nan


@dataclass(frozen=True)
class Heartbeat:
    autopilot: Autopilot
    custom_mode: int
    armed: bool
    system_status: int


@dataclass(frozen=True)
class Origin:
    """GPS_GLOBAL_ORIGIN or HOME_POSITION: the geodetic origin of the vehicle's LOCAL_NED."""

    point: GeoPoint
    source: str


@dataclass(frozen=True)
class Version:
    flight_sw_version: int

    @property
    def triple(self) -> tuple[int, int, int]:
        v = self.flight_sw_version
        return (v >> 24) & 0xFF, (v >> 16) & 0xFF, (v >> 8) & 0xFF


@dataclass(frozen=True)
class Attitude:
    """ATTITUDE: the vehicle's heading [rad, from north, clockwise: the LOCAL_NED yaw]."""

    yaw_rad: float


@dataclass(frozen=True)
class Progress:
    """The autopilot is still booting and getting on: one of SYS_STATUS's sensor health bits,
    GPS_RAW_INT's fix type / satellite count, EKF_STATUS_REPORT's or ESTIMATOR_STATUS's flags, or
    the HEARTBEAT's system status changed, or it said something (STATUSTEXT). ``what`` says
    which, for the setup's wait log."""

    what: str


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int


@dataclass(frozen=True)
class ParamValue:
    """PARAM_VALUE: an autopilot parameter (PX4's INT32 decoded from its bytewise float)."""

    name: str
    value: float


Event = (
    PositionSample | Heartbeat | Origin | Version | CommandAck | ParamValue | Attitude | Progress
)


@dataclass(frozen=True)
class LocalSetpoint:
    """SET_POSITION_TARGET_LOCAL_NED content, in the vehicle's LOCAL_NED [m/s, m/s^2]."""

    vel_ned_mps: tuple[float, float, float]
    acc_ned_mps2: tuple[float, float, float]
    type_mask: int = TYPE_MASK_VEL_ACCEL
    yaw_rad: float = 0.0  # heading [rad, LOCAL_NED]; used only without YAW_IGNORE in type_mask

    def finite(self) -> bool:
        yaw = 0.0 if self.type_mask & YAW_IGNORE else self.yaw_rad
        (vn, ve, vd), (an, ae, ad) = self.vel_ned_mps, self.acc_ned_mps2
        # x * 0 is 0 for every finite x and NaN for inf and NaN: one expression, no overflow
        return (vn * 0.0 + ve * 0.0 + vd * 0.0 + an * 0.0 + ae * 0.0 + ad * 0.0 + yaw * 0.0) == 0.0


def with_yaw(sp: LocalSetpoint, yaw_rad: float) -> LocalSetpoint:
    """The same setpoint with an absolute heading: YAW_IGNORE cleared, YAW_RATE_IGNORE set
    (1031 -> 2055, 3527 -> 2503). A non-finite yaw leaves the setpoint as it was."""
    if not math.isfinite(yaw_rad):
        return sp
    yaw = math.remainder(yaw_rad, 2.0 * math.pi)
    mask = (sp.type_mask & ~YAW_IGNORE) | YAW_RATE_IGNORE
    return LocalSetpoint(sp.vel_ned_mps, sp.acc_ned_mps2, mask, yaw)


# Zero velocity, velocity only: the firmware's own velocity loop stops the vehicle. (A zero
# acceleration feed-forward would be a command too: on a plant that integrates the commanded
# acceleration, eq. 1, it would hold the current velocity instead of braking.)
BRAKE = LocalSetpoint((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), TYPE_MASK_VEL_ONLY)


@dataclass(frozen=True)
class AutopilotInfo:
    sysid: int
    compid: int
    autopilot: Autopilot


class Link(Protocol):
    """What the service needs of an autopilot link (pymavlink below; ``guidance.testing.fakelink.FakeLink``
    in tests)."""

    url: str
    tx_t: float  # perf_counter() when the last setpoint was handed to the write (latency)

    def open(self, timeout_s: float, cancel: threading.Event | None = None) -> AutopilotInfo:
        """Wait for the autopilot's heartbeat; raise LinkError naming the URL if none (or if
        ``cancel`` is set meanwhile)."""
        ...

    def recv(self, timeout_s: float) -> Event | None:
        """The next inbound event, or None after timeout_s."""
        ...

    def send_setpoint(self, sp: LocalSetpoint) -> None: ...

    def send_heartbeat(self) -> None: ...

    def set_mode(self, custom_mode: int) -> None: ...

    def arm(self) -> None: ...

    def takeoff(self, altitude_m: float) -> None: ...

    def request_message(self, msg_id: int) -> None: ...

    def set_message_interval(self, msg_id: int, rate_hz: float) -> None: ...

    def request_param(self, name: str) -> None: ...

    def set_param(self, name: str, value: float, integer: bool) -> None: ...

    def close(self) -> None: ...


UDP_PRELOCK_PEERS = 4  # udpin before the autopilot is locked: answer this many senders at most


def _refuse_unsigned(mav: Any, msg_id: int) -> bool:
    """MAVLink 2 signing: no unsigned frame is accepted (pymavlink counts the refusals)."""
    return False


def _is_autopilot(msg: Any) -> bool:
    return bool(
        msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        and msg.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
    )


def autopilot_kind(code: int) -> Autopilot:
    if code == mavlink.MAV_AUTOPILOT_PX4:
        return "px4"
    if code == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    return "other"


# --------------------------------------------------------------------------------------------
# pymavlink implementation
# --------------------------------------------------------------------------------------------


class MavlinkLink:
    """pymavlink connection (``udpin:0.0.0.0:14540``, ``tcp:127.0.0.1:5760``, serial)."""

    def __init__(
        self,
        url: str,
        target_system: int = 0,
        source_system: int = 0,
        *,
        target_component: int = 0,
        signing_key: bytes | None = None,
    ) -> None:
        self.url = url
        self._target_system = target_system
        self._target_component = target_component
        self._source_system = source_system
        self._signing_key = signing_key
        self.flags: set[str] = set()  # link alarms for the status (second_autopilot)
        self._other_autopilots: set[tuple[int, int]] = set()
        # udpin: the autopilot's address, locked with its identity; datagrams from any other
        # address are dropped (pymavlink's own udpin keeps every sender in a growing set and
        # writes every packet to each of them)
        self.udp_peer: tuple[str, int] | None = None
        self._udp_last: tuple[str, int] | None = None
        self._conn: Any = None
        self._send_lock = threading.Lock()
        self._boot = time.monotonic()
        self.info: AutopilotInfo | None = None
        self.counters: Counter[str] = Counter()
        self._pending: list[Event] = []
        # the tick's two messages framed by hand (mavframe.py): the codec they were framed for
        self.fast_frames = True
        self._codec: Any = None
        self._codec_version = 2
        self.rx_t = 0.0
        self.tx_t = 0.0  # perf_counter() when the last setpoint was handed to the write
        self._dispatch: dict[str, Callable[[Any], Event | None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "LOCAL_POSITION_NED": self._on_local_position,
            "GPS_GLOBAL_ORIGIN": self._on_origin,
            "HOME_POSITION": self._on_home,
            "AUTOPILOT_VERSION": self._on_version,
            "COMMAND_ACK": self._on_ack,
            "STATUSTEXT": self._on_statustext,
            "PARAM_VALUE": self._on_param_value,
            "ATTITUDE": self._on_attitude,
            "SYS_STATUS": self._on_sys_status,
            "GPS_RAW_INT": self._on_gps_raw,
            "EKF_STATUS_REPORT": self._on_ekf_status,
            "ESTIMATOR_STATUS": self._on_estimator_status,
        }
        self._progress: dict[str, tuple[int, ...]] = {}  # last value of each progress signal
        for ignored in (
            "ATTITUDE_QUATERNION",
            "GLOBAL_POSITION_INT",
            "VFR_HUD",
            "ALTITUDE",
            "EXTENDED_SYS_STATE",
            "POSITION_TARGET_LOCAL_NED",
            "BATTERY_STATUS",
            "TIMESYNC",
            "SYSTEM_TIME",
            "BAD_DATA",
        ):
            self._dispatch[ignored] = self._noop

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self, timeout_s: float, cancel: threading.Event | None = None) -> AutopilotInfo:
        from pymavlink import mavutil

        try:
            self._conn = mavutil.mavlink_connection(
                self.url,
                source_system=self._source_system or 1,
                source_component=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                autoreconnect=False,
                retries=0,
            )
        except OSError as exc:
            raise LinkError(f"{self.url}: cannot open MAVLink connection ({exc})") from None
        except Exception as exc:  # pymavlink raises bare Exception / SerialException for bad URLs
            raise LinkError(f"{self.url}: cannot open MAVLink connection ({exc})") from None
        if self._signing_key is not None:
            # MAVLink 2 signing: every frame we send is signed; an incoming frame unsigned or
            # wrongly signed is refused by the parser (BAD_DATA, counted in dispatch). pymavlink
            # starts in MAVLink 1 and replaces its codec (and so its signing state) at the first
            # MAVLink 2 byte: switch to MAVLink 2 now, then set the key.
            if self._conn.WIRE_PROTOCOL_VERSION != "2.0":
                self._conn.auto_mavlink_version(b"\xfd")
            self._conn.setup_signing(
                self._signing_key, sign_outgoing=True, allow_unsigned_callback=_refuse_unsigned
            )
        self._guard_udp()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cancel is not None and cancel.is_set():
                self.close()
                raise LinkError(f"{self.url}: cancelled while waiting for the heartbeat")
            # An udpin link learns its peer from the first packet: say hello so a udpout
            # autopilot or simulator that waits for us also starts.
            self._heartbeat_raw()
            msg = self._raw_recv(min(0.2, max(deadline - time.monotonic(), 0.01)))
            if msg is None or msg.get_type() != "HEARTBEAT":
                continue
            sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
            if not _is_autopilot(msg):
                continue
            if self._target_system and sysid != self._target_system:
                continue
            if self._target_component and compid != self._target_component:
                continue
            self.info = AutopilotInfo(sysid, compid, autopilot_kind(msg.autopilot))
            self._lock_udp_peer()
            first = self._on_heartbeat(msg)
            if first is not None:
                self._pending.append(first)
            if not self._source_system:
                self._conn.mav.srcSystem = sysid  # an onboard computer shares its vehicle's id
            log.info(
                "autopilot %s sysid %d compid %d on %s locked (%s%s%s)",
                self.info.autopilot,
                sysid,
                compid,
                self.url,
                "from the config" if self._target_system else "first valid HEARTBEAT",
                f", address {self.udp_peer[0]}:{self.udp_peer[1]}" if self.udp_peer else "",
                ", signed" if self._signing_key is not None else "",
            )
            return self.info
        refused = self._refused_text()
        self.close()
        raise LinkError(f"{self.url}: no autopilot heartbeat within {timeout_s:g} s{refused}")

    def _refused_text(self) -> str:
        """What signing refused while we waited (a key mismatch looks like silence)."""
        conn = self._conn
        if self._signing_key is None or conn is None:
            return ""
        sg = conn.mav.signing
        if not sg.reject_count:
            return ""
        return (f" ({sg.reject_count} frames refused by MAVLink 2 signing: "
                f"{sg.badsig_count} wrongly signed, {sg.reject_count - sg.badsig_count} unsigned;"
                " check mavlink.signing_key_file)")  # fmt: skip

    def _guard_udp(self) -> None:
        """udpin: replace pymavlink's ``recv`` by one that keeps one peer once it is locked."""
        from pymavlink import mavutil

        conn = self._conn
        if not isinstance(conn, mavutil.mavudp) or not conn.udp_server:
            return
        port = conn.port

        def recv(n: int | None = None) -> bytes | str:
            try:
                data, addr = port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
            except BlockingIOError:
                return ""
            except ConnectionRefusedError:
                return ""
            peer = self.udp_peer
            if peer is not None:
                if addr != peer:
                    self.counters["udp_foreign"] += 1
                    return ""
            else:  # before the lock: answer the latest few senders only (the hello heartbeat)
                conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()
                while len(conn.clients) > UDP_PRELOCK_PEERS:
                    oldest = min(conn.clients, key=lambda a: conn.clients_last_alive.get(a, 0.0))
                    conn.clients.discard(oldest)
                    conn.clients_last_alive.pop(oldest, None)
            self._udp_last = addr
            return data  # type: ignore[no-any-return]

        conn.recv = recv

    def _lock_udp_peer(self) -> None:
        conn = self._conn
        if self._udp_last is None or conn is None or not hasattr(conn, "clients"):
            return
        self.udp_peer = self._udp_last
        conn.clients = {self.udp_peer}
        conn.clients_last_alive = {self.udp_peer: time.time()}

    def close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except OSError:
                pass

    # -- inbound --------------------------------------------------------------------------------
    def _raw_recv(self, timeout_s: float) -> Any:
        """Next parsed message (or, on the fast path, the PositionSample itself) or None. Waits
        with select on the link's fd so that the arrival time (``rx_t``, perf_counter) is
        taken when the bytes arrive, before parsing."""
        conn = self._conn
        if conn is None:
            return None
        try:
            # whatever is buffered already (none to look for when pymavlink holds no bytes and
            # the datagram fast path reads the socket after the select)
            msg = None if self._fast_ok(conn) else self._next(conn)
            if msg is None:
                fd = getattr(conn, "fd", None)
                if fd is None:
                    return conn.recv_match(blocking=True, timeout=timeout_s)
                if not select.select([fd], [], [], timeout_s)[0]:
                    return None
                self.rx_t = time.perf_counter()
                msg = self._next(conn)
            else:
                self.rx_t = time.perf_counter()
            if type(msg) is tuple:  # the fast path's LOCAL_POSITION_NED (_next)
                t, x, y, z, vx, vy, vz = msg
                return PositionSample(t, x, y, z, self.rx_t, vx, vy, vz)
            return msg
        except (OSError, ValueError, mavlink.MAVError) as exc:
            self.counters["recv_error"] += 1
            log.debug("recv error on %s: %s", self.url, exc)
            time.sleep(min(timeout_s, 0.05))
            return None

    def _fast_ok(self, conn: Any) -> bool:
        mav = conn.mav
        return bool(
            self.fast_frames
            and self.info is not None
            and self.udp_peer is not None  # a udpin link locked to its autopilot (_guard_udp)
            and mav.signing.secret_key is None
            and mav.buf_len() == 0
        )

    def _next(self, conn: Any) -> Any:
        """``conn.recv_msg()``, except that a UDP datagram which is exactly one unsigned
        LOCAL_POSITION_NED of our autopilot (no signing configured, nothing half-parsed in
        pymavlink's buffer) becomes its PositionSample without pymavlink (mavframe.py); every
        other datagram is pymavlink's, as in its own ``recv_msg``."""
        if not self._fast_ok(conn):
            return conn.recv_msg()
        info, mav = self.info, conn.mav
        assert info is not None  # (_fast_ok)
        conn.pre_message()
        data = conn.recv()
        if data:
            if conn.first_byte:
                conn.auto_mavlink_version(data)
            fast = parse_position(data) if conn.mav is mav else None
            if fast is not None and fast[0] == info.sysid and fast[1] == info.compid:
                return fast[2]  # (time_boot_ms, x, y, z, vx, vy, vz): _raw_recv makes the sample
        m = conn.mav.parse_char(data)
        if m is not None:
            conn.post_message(m)
        return m

    def recv(self, timeout_s: float) -> Event | None:
        if self._pending:
            return self._pending.pop(0)
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return None
            msg = self._raw_recv(left)
            if msg is None:
                continue
            if type(msg) is PositionSample:  # the fast path (_next): our autopilot's already
                return msg
            ev = self.dispatch(msg)
            if ev is not None:
                return ev

    def dispatch(self, msg: Any) -> Event | None:
        """Filter by the autopilot's sysid/compid, then one handler per type, one try each."""
        info = self.info
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")):
                self._count_signing()
            else:
                self.counters["bad_data"] += 1
            return None
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if info is None or src != (info.sysid, info.compid):
            self.counters["foreign"] += 1
            if info is not None and mtype == "HEARTBEAT" and _is_autopilot(msg):
                self._second_autopilot(src, msg)
            return None
        handler = self._dispatch.get(mtype)
        if handler is None:
            self.counters[f"unhandled:{mtype}"] += 1
            return None
        try:
            return handler(msg)
        except (AttributeError, TypeError, ValueError, OverflowError) as exc:
            self.counters[f"handler_error:{mtype}"] += 1
            log.warning("dropped malformed %s from %s: %s", mtype, self.url, exc)
            return None

    def _noop(self, msg: Any) -> Event | None:
        return None

    def _count_signing(self) -> None:
        """An incoming frame refused by MAVLink 2 signing: counted from the parser's own
        counts (wrong signature or replayed timestamp; unsigned)."""
        conn = self._conn
        sg = conn.mav.signing if conn is not None else None
        self.counters["signing_rejected"] += 1
        if sg is not None:
            self.counters["signing_bad_signature"] = sg.badsig_count
            self.counters["signing_unsigned"] = max(sg.reject_count - sg.badsig_count, 0)

    def _second_autopilot(self, src: tuple[int, int], msg: Any) -> None:
        """Another autopilot identity on our link: an alarm (counted, flagged), never a switch;
        its heartbeats (modes) are not ours."""
        self.counters["second_autopilot"] += 1
        self.flags.add("second_autopilot")
        if src not in self._other_autopilots and len(self._other_autopilots) < 16:
            self._other_autopilots.add(src)
            assert self.info is not None
            log.warning(
                "%s: a second autopilot identity sysid %d compid %d (type %d) is heard; "
                "ignored: we fly sysid %d compid %d",
                self.url, src[0], src[1], int(msg.type), self.info.sysid, self.info.compid,
            )  # fmt: skip

    def _changed(self, what: str, value: tuple[int, ...]) -> Event | None:
        """A Progress event when a progress signal changed since its last message."""
        old = self._progress.get(what)
        self._progress[what] = value
        return None if old == value else Progress(what)

    def _on_attitude(self, msg: Any) -> Event | None:
        return Attitude(float(msg.yaw))

    def _on_sys_status(self, msg: Any) -> Event | None:
        return self._changed("SYS_STATUS sensors", (int(msg.onboard_control_sensors_present),
                             int(msg.onboard_control_sensors_enabled),
                             int(msg.onboard_control_sensors_health)))  # fmt: skip

    def _on_gps_raw(self, msg: Any) -> Event | None:
        return self._changed("GPS fix", (int(msg.fix_type), int(msg.satellites_visible)))

    def _on_ekf_status(self, msg: Any) -> Event | None:
        return self._changed("EKF_STATUS_REPORT flags", (int(msg.flags),))

    def _on_estimator_status(self, msg: Any) -> Event | None:
        return self._changed("ESTIMATOR_STATUS flags", (int(msg.flags),))

    def _on_heartbeat(self, msg: Any) -> Event | None:
        return Heartbeat(
            autopilot_kind(msg.autopilot),
            int(msg.custom_mode),
            bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
            int(msg.system_status),
        )

    def _on_local_position(self, msg: Any) -> Event | None:
        return PositionSample(
            int(msg.time_boot_ms), float(msg.x), float(msg.y), float(msg.z), self.rx_t,
            float(msg.vx), float(msg.vy), float(msg.vz),
        )  # fmt: skip

    def _on_origin(self, msg: Any) -> Event | None:
        return Origin(
            GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3),
            "GPS_GLOBAL_ORIGIN",
        )

    def _on_home(self, msg: Any) -> Event | None:
        # HOME_POSITION's x, y, z: home in the local frame; origin = home shifted back by it.
        from ..geo import geodetic_to_ned, ned_to_geodetic

        home = GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        if msg.x == 0.0 and msg.y == 0.0 and msg.z == 0.0:
            return Origin(home, "HOME_POSITION")
        n, e, d = geodetic_to_ned(home, home)
        return Origin(ned_to_geodetic(n - msg.x, e - msg.y, d - msg.z, home), "HOME_POSITION")

    def _on_version(self, msg: Any) -> Event | None:
        return Version(int(msg.flight_sw_version))

    def _on_ack(self, msg: Any) -> Event | None:
        return CommandAck(int(msg.command), int(msg.result))

    def _on_param_value(self, msg: Any) -> Event | None:
        value = float(msg.param_value)
        info = self.info
        if msg.param_type == mavlink.MAV_PARAM_TYPE_INT32 and info and info.autopilot == "px4":
            value = float(struct.unpack("<i", struct.pack("<f", value))[0])  # bytewise
        return ParamValue(str(msg.param_id).rstrip("\x00"), value)

    def _on_statustext(self, msg: Any) -> Event | None:
        log.info("autopilot says: %s", msg.text)
        return Progress(f"STATUSTEXT {str(msg.text)[:60]!r}")

    # -- outbound -----------------------------------------------------------------------------
    def _send(self, fn: Callable[[Any], None]) -> None:
        conn = self._conn
        if conn is None:
            raise LinkError(f"{self.url}: link is closed")
        with self._send_lock:
            try:
                fn(conn.mav)
            except OSError as exc:
                self.counters["send_error"] += 1
                raise LinkError(f"{self.url}: send failed ({exc})") from None

    def _heartbeat_raw(self) -> None:
        try:
            self._send(
                lambda mav: mav.heartbeat_send(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                    mavlink.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    mavlink.MAV_STATE_ACTIVE,
                )
            )
        except LinkError:
            pass  # udpin before the first packet has nowhere to send

    def send_heartbeat(self) -> None:
        self._send(
            lambda mav: mav.heartbeat_send(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )
        )

    def _target(self) -> tuple[int, int]:
        if self.info is None:
            raise LinkError(f"{self.url}: not connected")
        return self.info.sysid, self.info.compid

    def send_setpoint(self, sp: LocalSetpoint) -> None:
        if not sp.finite():
            raise ValueError(f"non-finite setpoint {sp} (NaN never leaves)")
        ts, tc = self._target()
        t_ms = int((time.monotonic() - self._boot) * 1000.0) & 0xFFFFFFFF
        vn, ve, vd = sp.vel_ned_mps
        an, ae, ad = sp.acc_ned_mps2
        yaw = 0.0 if sp.type_mask & YAW_IGNORE else sp.yaw_rad

        def send(mav: Any) -> None:
            if self.fast_frames and mav.send_callback is None:
                # framed by hand (mavframe.py: pymavlink's bytes, signing included)
                if mav is not self._codec:
                    self._codec, self._codec_version = mav, codec_version(mav)
                frame = pack_setpoint(mav, self._codec_version, t_ms, ts, tc,
                                      mavlink.MAV_FRAME_LOCAL_NED, sp.type_mask, sp.vel_ned_mps,
                                      sp.acc_ned_mps2, yaw, 0.0)  # fmt: skip
                self.tx_t = time.perf_counter()  # (taken before the write: see below)
                mav.file.write(frame)
                finish_send(mav, frame)
                return
            msg = mav.set_position_target_local_ned_encode(
                t_ms, ts, tc, mavlink.MAV_FRAME_LOCAL_NED, sp.type_mask,
                0.0, 0.0, 0.0, vn, ve, vd, an, ae, ad, yaw, 0.0,
            )  # fmt: skip
            # the setpoint leaves our code here (pack + sendto follow, ~40 us): taken before the
            # write because sendto releases the GIL and re-taking it can wait for other threads
            # long after the bytes are out (the peer's round trip in fts-bench includes all that)
            self.tx_t = time.perf_counter()
            mav.send(msg)

        self._send(send)

    def _command(self, command: int, *params: float) -> None:
        ts, tc = self._target()
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self._send(lambda mav: mav.command_long_send(ts, tc, command, 0, *p))

    def set_mode(self, custom_mode: int) -> None:
        assert self.info is not None  # _target() checked it
        self._command(
            mavlink.MAV_CMD_DO_SET_MODE, *do_set_mode_params(self.info.autopilot, custom_mode)
        )

    def arm(self) -> None:
        self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def takeoff(self, altitude_m: float) -> None:
        self._command(
            mavlink.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, altitude_m
        )

    def request_message(self, msg_id: int) -> None:
        self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(msg_id))

    def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / rate_hz)

    def request_param(self, name: str) -> None:
        ts, tc = self._target()
        self._send(lambda mav: mav.param_request_read_send(ts, tc, name.encode(), -1))

    def set_param(self, name: str, value: float, integer: bool) -> None:
        """PARAM_SET; an integer goes as INT32 (bytewise in the float for PX4)."""
        ts, tc = self._target()
        assert self.info is not None
        ptype = mavlink.MAV_PARAM_TYPE_INT32 if integer else mavlink.MAV_PARAM_TYPE_REAL32
        wire = value
        if integer and self.info.autopilot == "px4":
            wire = float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
        self._send(lambda mav: mav.param_set_send(ts, tc, name.encode(), wire, ptype))
