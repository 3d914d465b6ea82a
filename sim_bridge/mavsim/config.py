"""Configuration of ``fts-sim``: endpoints, firmware parameters, fault injection (frozen dataclasses).

Built from ``--set sim.<key>=<value>`` (and the ``sim`` section of a mapping) with the strict loader
``guidance.config.build``: an unknown key, a wrong type or an out-of-range value is a
``ConfigError`` naming the key. Firmware parameter names are given where the value mirrors one
(``COM_OF_LOSS_T``, ``GUID_TIMEOUT`` ...). Times are simulation seconds from start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from guidance.errors import ConfigError

Dialect = Literal["px4", "ardupilot"]
OffboardLossAction = Literal["rtl", "hold", "land"]
Boot = Literal["fast", "real"]
Dynamics = Literal["ideal", "firmware"]
OriginStream = Literal["firmware", "stream"]
Frame = Literal["firmware", "wgs84"]

# Boot timing of the real firmware (measured on the SITL builds in ../shared/sitl, docs/mavsim.md):
# (first HEARTBEAT, EKF origin set: GPS_GLOBAL_ORIGIN / HOME_POSITION, position valid:
# LOCAL_POSITION_NED streamed, position modes and arming allowed), seconds after process start.
BOOT_REAL_S: dict[str, tuple[float, float, float]] = {
    "px4": (1.4, 1.4, 4.4),  # PX4 SIH main: heartbeat + origin 1.4 s, prearm healthy 4.4 s
    "ardupilot": (1.1, 20.2, 41.9),  # ArduCopter 4.7-dev (issue: origin 20-28 s, position 41-45)
}


@dataclass(frozen=True)
class VehicleOptions:
    """Per-vehicle firmware options (``sim.vehicles.<index>.<key>``, ``sim.vehicles.all.<key>``).

    ``dialect``: this vehicle's firmware ("" = ``sim.dialect``): a mixed fleet in one process,
    each vehicle on its own dialect's port convention (PX4 UDP 14540+i, ArduPilot TCP 5760+10i,
    i = the vehicle's index in the scenario).
    ``boot``: ``fast`` (everything after ``sim.ekf_delay_s``, the default: tests stay fast) or
    ``real`` (the firmware's measured boot timing, ``BOOT_REAL_S``).
    ``dynamics``: ``ideal`` (the plant follows the setpoint exactly, eq. 1) or ``firmware`` (the
    autopilot's velocity loop: PI with integrator, tilt / lean limit, response lag, drag;
    ``sim_bridge.mavsim.dynamics``).
    ``rc``: an RC transmitter with centred sticks is connected (ArduCopter LOITER / POSHOLD /
    ALT_HOLD hold only then; without RC the throttle reads 1000 and the vehicle descends).
    ``origin``: PX4 GPS_GLOBAL_ORIGIN ``firmware`` (sent once when the EKF origin is set, then
    only on request, as PX4 does) or ``stream`` (the old 1 Hz / 0.1 Hz stream of fts-sim).
    ``frame``: LOCAL_NED as the firmware computes it (``firmware``: PX4's azimuthal equidistant
    map projection on R = 6371000 m, ArduPilot's spherical ``Location`` on R = 6378100 m) or
    ``wgs84`` (the WGS-84 tangent plane at home, ``guidance.geo``: fts-sim before issue 13).
    """

    dialect: str = ""
    boot: Boot = "fast"
    dynamics: Dynamics = "ideal"
    rc: bool = False
    origin: OriginStream = "firmware"
    frame: Frame = "firmware"

    def __post_init__(self) -> None:
        if self.dialect not in ("", "px4", "ardupilot"):
            raise ConfigError("dialect", self.dialect, "must be px4 or ardupilot")
        if self.boot not in ("fast", "real"):
            raise ConfigError("boot", self.boot, "must be fast or real")
        if self.dynamics not in ("ideal", "firmware"):
            raise ConfigError("dynamics", self.dynamics, "must be ideal or firmware")
        if self.origin not in ("firmware", "stream"):
            raise ConfigError("origin", self.origin, "must be firmware or stream")
        if self.frame not in ("firmware", "wgs84"):
            raise ConfigError("frame", self.frame, "must be firmware or wgs84")


@dataclass(frozen=True)
class LinkFaults:
    """Faults on one MAVLink link. Probabilities per packet; windows are (t0_s, t1_s) sim time."""

    loss_out: float = 0.0  # probability an outbound packet is dropped
    loss_in: float = 0.0  # probability an inbound packet (datagram / TCP read) is dropped
    delay_s: float = 0.0  # fixed outbound latency
    blackouts: tuple[tuple[float, float], ...] = ()  # nothing in, nothing out

    def __post_init__(self) -> None:
        for name in ("loss_out", "loss_in"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(name, v, "must be a probability in [0, 1]")
        if not (math.isfinite(self.delay_s) and 0.0 <= self.delay_s <= 10.0):
            raise ConfigError("delay_s", self.delay_s, "must be in [0, 10] s")
        _check_windows("blackouts", self.blackouts)

    def blacked_out(self, t_s: float) -> bool:
        return any(t0 <= t_s < t1 for t0, t1 in self.blackouts)


@dataclass(frozen=True)
class VehicleFaults:
    """Faults of one vehicle's estimator output and links.

    ``glitches``: (t0_s, t1_s, dn_m, de_m): the reported position jumps by (dn, de) in the window
    (LOCAL_POSITION_NED and GLOBAL_POSITION_INT; the true state is unchanged).
    ``nan_windows``: (t0_s, t1_s): LOCAL_POSITION_NED x, y, z, vx, vy, vz are NaN in the window.
    """

    glitches: tuple[tuple[float, float, float, float], ...] = ()
    nan_windows: tuple[tuple[float, float], ...] = ()
    link: LinkFaults = field(default_factory=LinkFaults)
    gcs: LinkFaults = field(default_factory=LinkFaults)

    def __post_init__(self) -> None:
        _check_windows("glitches", tuple((g[0], g[1]) for g in self.glitches))
        _check_windows("nan_windows", self.nan_windows)

    def glitch_m(self, t_s: float) -> tuple[float, float]:
        dn = de = 0.0
        for t0, t1, gn, ge in self.glitches:
            if t0 <= t_s < t1:
                dn += gn
                de += ge
        return dn, de

    def nan_at(self, t_s: float) -> bool:
        return any(t0 <= t_s < t1 for t0, t1 in self.nan_windows)


def _check_windows(name: str, windows: tuple[tuple[float, float], ...]) -> None:
    for w in windows:
        if len(w) != 2 or not (math.isfinite(w[0]) and math.isfinite(w[1])) or w[1] < w[0]:
            raise ConfigError(name, w, "each window must be (t0_s, t1_s) with t0_s <= t1_s")


@dataclass(frozen=True)
class SimConfig:
    """Everything of ``fts-sim`` that is not the scenario (``--set sim.<key>=<value>``)."""

    dialect: Dialect = "px4"
    plant: Literal["paper", "autopilot"] | None = None  # None: the scenario's plant
    physics_rate_hz: float = 100.0  # fixed physics / scheduler rate (>= every stream rate served)
    bind_host: str = "127.0.0.1"
    remote_host: str = "127.0.0.1"
    # PX4 SITL (ROMFS px4-rc.mavlink): offboard link local 14580+i -> remote 14540+i,
    # GCS link local 18570+i -> remote 14550 (every instance sends to the one GCS port).
    px4_offboard_remote_base: int = 14540
    px4_offboard_local_base: int = 14580
    px4_gcs_local_base: int = 18570
    px4_gcs_remote_port: int = 14550
    # ArduPilot SITL: SERIAL0 TCP 5760+10i, SERIAL1 5762+10i (ground station link here).
    ap_tcp_base: int = 5760
    ap_gcs_offset: int = 2
    ap_instance_stride: int = 10
    # Fleet origin (fleet frame (north, east, down) is the tangent plane here; guidance.geo).
    # Default: PX4 SITL's default home (Zurich).
    origin_lat_deg: float = 47.397742
    origin_lon_deg: float = 8.545594
    origin_alt_m: float = 488.0
    # Firmware identity, AUTOPILOT_VERSION.flight_sw_version = major<<24 | minor<<16 | patch<<8 | type.
    px4_version: str = "1.15.0"
    ardupilot_version: str = "4.5.7"  # "4.0.7" selects the pre-4.1 GUIDED setpoint rules
    # Firmware parameters mirrored.
    ekf_delay_s: float = 1.0  # time until the EKF has a position (ArduPilot armable, origin set)
    px4_offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    px4_offboard_loss_action: OffboardLossAction = "rtl"  # no RC: COM_OBL_RC_ACT -> RTL
    px4_offboard_min_rate_hz: float = 2.0  # setpoints must stream faster than this over 1 s
    px4_rtl_return_alt_m: float = 30.0  # RTL_RETURN_ALT (measured on PX4 SITL: climbs to 30 m)
    px4_takeoff_alt_m: float = 2.5  # MIS_TAKEOFF_ALT
    guid_timeout_s: float = 3.0  # GUID_TIMEOUT
    ap_brake_decel_mps2: float = 2.5  # deceleration after GUID_TIMEOUT (WPNAV_ACCEL 250 cm/s^2)
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT / DISARM_DELAY: armed, never took off
    disarm_land_s: float = 2.0  # COM_DISARM_LAND: landed after flight
    # Vehicle dynamics outside the paper plane.
    climb_rate_mps: float = 3.0
    descent_rate_mps: float = 1.5
    vz_tau_s: float = 0.5
    z_gain_per_s: float = 1.0
    hold_gain_per_s: float = 1.0  # position hold: v = k (p_hold - p)
    track_tau_s: float = 0.5  # paper plant without an acceleration setpoint: a = (v_sp - v)/tau
    accel_max_mps2: float = 12.0
    speed_max_mps: float = 20.0
    yaw_rate_max_rad_s: float = 1.57
    position_noise_m: float = 0.0  # bounded uniform noise on the reported position
    seed: int = 0
    # Streams: "MSGNAME=HZ" items overriding the firmware defaults on every link.
    streams: tuple[str, ...] = ()
    # Zenoh (class-B obstacles as guidance.wire.NeighbourState); off unless enabled.
    zenoh: bool = False
    zenoh_listen: tuple[str, ...] = ()
    zenoh_connect: tuple[str, ...] = ()
    # Security (guidance.zenoh_session, docs/security.md): the profile, a Zenoh JSON5 file
    # merged under our settings, the fts-keys directory (fleet-tls: the simulator is "sim").
    zenoh_profile: Literal["insecure-loopback", "fleet-tls"] = "insecure-loopback"
    zenoh_config_file: str = ""
    zenoh_keys_dir: str = ""
    fleet: str = "fleet"
    # MAVLink 2 signing (PX4 MAV_SIGN_CFG / ArduPilot SIGNING key): the 32-byte secret as 64 hex
    # digits; "" = unsigned. Set: every link signs and drops unsigned or wrongly signed frames.
    signing_key: str = ""
    # Faults: vehicle index -> VehicleFaults (YAML mapping {0: {...}}); "all" faults every vehicle.
    faults: dict[str, VehicleFaults] = field(default_factory=dict)
    # Per-vehicle firmware options: vehicle index -> VehicleOptions; "all" for every vehicle.
    vehicles: dict[str, VehicleOptions] = field(default_factory=dict)
    # Heading drift while the heading is rate-controlled (yaw unset, yaw rate set, e.g. 1031 with
    # yaw rate 0): the firmware does not hold a heading then; a bounded random walk of the rate
    # (Ornstein-Uhlenbeck, this standard deviation and time constant), scaled by the horizontal
    # acceleration (airframe torque disturbances grow with the tilt). 0 disables.
    yaw_drift_rate_deg_s: float = 2.0
    yaw_drift_tau_s: float = 10.0
    # ArduCopter without RC in LOITER / POSHOLD / ALT_HOLD: throttle 1000 -> descends at
    # PILOT_SPEED_DN (0: PILOT_SPEED_UP 250 cm/s; measured 2.5 m/s, 20 m in 8 s), lands, disarms.
    ap_no_rc_descent_mps: float = 2.5

    def __post_init__(self) -> None:
        if self.dialect not in ("px4", "ardupilot"):
            raise ConfigError("sim.dialect", self.dialect, "must be px4 or ardupilot")
        if self.plant not in (None, "paper", "autopilot"):
            raise ConfigError("sim.plant", self.plant, "must be paper or autopilot")
        if not 10.0 <= self.physics_rate_hz <= 1000.0:
            raise ConfigError("sim.physics_rate_hz", self.physics_rate_hz, "must be in [10, 1000]")
        for name in ("px4_version", "ardupilot_version"):
            parse_version(getattr(self, name), f"sim.{name}")
        for name in (
            "ekf_delay_s",
            "px4_offboard_loss_s",
            "guid_timeout_s",
            "disarm_preflight_s",
            "disarm_land_s",
            "position_noise_m",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"sim.{name}", v, "must be finite and >= 0")
        for name in (
            "climb_rate_mps",
            "descent_rate_mps",
            "vz_tau_s",
            "z_gain_per_s",
            "hold_gain_per_s",
            "track_tau_s",
            "accel_max_mps2",
            "speed_max_mps",
            "ap_brake_decel_mps2",
            "px4_offboard_min_rate_hz",
            "yaw_rate_max_rad_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"sim.{name}", v, "must be finite and > 0")
        for key in self.faults:
            if key != "all" and not key.isdigit():
                raise ConfigError(f"sim.faults.{key}", key, "must be a vehicle index or 'all'")
        for key in self.vehicles:
            if key != "all" and not key.isdigit():
                raise ConfigError(f"sim.vehicles.{key}", key, "must be a vehicle index or 'all'")
        for name in ("yaw_drift_rate_deg_s", "ap_no_rc_descent_mps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"sim.{name}", v, "must be finite and >= 0")
        if not (math.isfinite(self.yaw_drift_tau_s) and self.yaw_drift_tau_s > 0.0):
            raise ConfigError("sim.yaw_drift_tau_s", self.yaw_drift_tau_s, "must be > 0")
        stream_rates(self.streams)
        self.signing_secret()

    def signing_secret(self) -> bytes | None:
        if not self.signing_key:
            return None
        try:
            secret = bytes.fromhex(self.signing_key)
        except ValueError:
            secret = b""
        if len(secret) != 32:
            raise ConfigError("sim.signing_key", "<secret>", "must be 64 hex digits (32 bytes)")
        return secret

    def faults_for(self, index: int) -> VehicleFaults:
        return self.faults.get(str(index), self.faults.get("all", VehicleFaults()))

    def options_for(self, index: int) -> VehicleOptions:
        return self.vehicles.get(str(index), self.vehicles.get("all", VehicleOptions()))

    def dialect_for(self, index: int) -> Dialect:
        d = self.options_for(index).dialect
        return self.dialect if not d else d  # type: ignore[return-value]

    def boot_times_s(self, index: int) -> tuple[float, float, float]:
        """(heartbeat, origin, position) times of vehicle ``index`` (boot ``fast`` or ``real``)."""
        if self.options_for(index).boot == "real":
            return BOOT_REAL_S[self.dialect_for(index)]
        return (0.0, self.ekf_delay_s, self.ekf_delay_s)


def parse_version(text: str, key: str = "version") -> tuple[int, int, int]:
    parts = text.split(".")
    try:
        nums = tuple(int(p) for p in parts)
    except ValueError:
        nums = ()
    if len(nums) != 3 or any(not 0 <= n <= 255 for n in nums):
        raise ConfigError(key, text, "must be MAJOR.MINOR.PATCH with each part in 0..255")
    return nums[0], nums[1], nums[2]


def stream_rates(items: tuple[str, ...]) -> dict[str, float]:
    """Parse ``("LOCAL_POSITION_NED=50", ...)`` into {name: hz}; 0 disables."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, raw = item.partition("=")
        try:
            hz = float(raw)
        except ValueError:
            hz = float("nan")
        if not sep or not name or not math.isfinite(hz) or hz < 0.0:
            raise ConfigError("sim.streams", item, "each item must be MESSAGE_NAME=HZ with HZ >= 0")
        out[name.strip().upper()] = hz
    return out
