"""The service's configuration: frozen dataclasses built by ``guidance.config`` (strict YAML).

One file describes a fleet (``config/fleet-example.yaml``); every ``fts-guidance`` process
reads the same file and picks its vehicle with ``--vehicle ID``. Sections:

- ``fleet``: name (a Zenoh key chunk), origin (lat/lon/alt of the fleet frame), geofence,
  goal-spacing strictness (Assumption 3).
- ``vehicles``: id, altitude band, optional local-NED origin offset, initial goal.
- ``zenoh``: endpoints (connect / listen), multicast scouting (off by default).
- ``rates``, ``timeouts``, ``altitude``, ``neighbours`` (staleness rule), ``sensing``
  (injected bounded error), ``records``, ``state`` (the goal kept across a restart), ``law``
  (``guidance.params.LawParams``).

Ranges are checked here (``validate_service``) and name the dotted key and its file:line.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..config import Marks, apply_overrides, build, check_schema_version, load_yaml, validated_law
from ..errors import ConfigError
from ..geo import GeoPoint
from ..params import LawParams
from ..safety import flee_speed_mps, law_conditions
from ..sensing import SENSING_MODELS
from ..wire import WireError, check_chunk
from ..zenoh_session import RESERVED_IDENTITIES, ZenohConfig
from .airframe import AirframeOptions
from .controller import PositionGate
from .envelope import Limits
from .neighbours import Gates


@dataclass(frozen=True)
class Origin:
    """Fleet-frame origin [deg, deg, m AMSL]."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def point(self) -> GeoPoint:
        return GeoPoint(self.lat_deg, self.lon_deg, self.alt_m)


@dataclass(frozen=True)
class Geofence:
    """Axis-aligned box in the fleet frame [m]; goals outside it are refused."""

    north_min_m: float = -1000.0
    north_max_m: float = 1000.0
    east_min_m: float = -1000.0
    east_max_m: float = 1000.0
    # on the actual position: more than margin_m outside, the vehicle is flown back inside
    # (``return``: the law's goal becomes the nearest point margin_m inside, collision avoidance
    # on) or handed to the autopilot's hold (``hold``); flag ``outside_geofence``
    margin_m: float = 5.0
    breach_action: Literal["return", "hold"] = "return"

    def contains(self, north_m: float, east_m: float) -> bool:
        return (
            self.north_min_m <= north_m <= self.north_max_m
            and self.east_min_m <= east_m <= self.east_max_m
        )

    def outside_m(self, north_m: float, east_m: float) -> float:
        """Distance [m] from the point to the fence; 0 inside."""
        dn = max(self.north_min_m - north_m, 0.0, north_m - self.north_max_m)
        de = max(self.east_min_m - east_m, 0.0, east_m - self.east_max_m)
        return math.hypot(dn, de)

    def return_point(self, north_m: float, east_m: float) -> tuple[float, float]:
        """The nearest point of the fence shrunk by margin_m (its centre line if too small)."""
        m_n = min(self.margin_m, 0.5 * (self.north_max_m - self.north_min_m))
        m_e = min(self.margin_m, 0.5 * (self.east_max_m - self.east_min_m))
        n = min(max(north_m, self.north_min_m + m_n), self.north_max_m - m_n)
        e = min(max(east_m, self.east_min_m + m_e), self.east_max_m - m_e)
        return n, e


@dataclass(frozen=True)
class FleetConfig:
    name: str
    origin: Origin
    geofence: Geofence = field(default_factory=Geofence)
    # Assumption 3: goals pairwise >= 2 R_c apart. False: warn; True: refuse.
    strict_goal_spacing: bool = False


@dataclass(frozen=True)
class Heading:
    """The heading sent in every setpoint (docs/service.md, "Heading"). ``hold`` (default): the
    heading the vehicle has when the service engages it; ``fixed``: ``fixed_deg`` (from north,
    clockwise); ``velocity``: face the commanded horizontal velocity when it is faster than
    ``min_speed_mps`` (else keep the last heading). Every change of the heading sent is limited to
    ``rate_dps``, from the heading at engage. ``none``: no yaw (the autopilot's own choice)."""

    mode: Literal["hold", "fixed", "velocity", "none"] = "hold"
    fixed_deg: float = 0.0
    rate_dps: float = 30.0
    min_speed_mps: float = 1.0


@dataclass(frozen=True)
class VehicleConfig:
    """One vehicle. ``origin_offset_m``: where its LOCAL_NED origin lies in the fleet frame
    (north, east, down); null: from its GPS_GLOBAL_ORIGIN / HOME_POSITION."""

    id: str
    altitude_m: float  # altitude band: height above the fleet origin held by the service
    goal_m: tuple[float, float]  # initial goal (north, east), fleet frame
    origin_offset_m: tuple[float, float, float] | None = None
    target_system: int = 0  # autopilot MAVLink sysid; 0: lock the first autopilot heard
    target_component: int = 0  # autopilot MAVLink compid; 0: the locked heartbeat's
    heading: Heading = field(default_factory=Heading)


@dataclass(frozen=True)
class Rates:
    setpoint_hz: float = 25.0  # setpoint streamer (re-send of the latest command)
    heartbeat_hz: float = 1.0  # our HEARTBEAT
    position_hz: float = 0.0  # LOCAL_POSITION_NED rate requested; 0: law.control_rate_hz


@dataclass(frozen=True)
class Timeouts:
    """Every wait and staleness limit of the service [s], in one place (docs/service.md).

    The boot waits (origin, first sample, arm) fit a real autopilot's boot and GPS lock: real
    ArduCopter SITL sets its EKF origin 20-28 s after boot and streams LOCAL_POSITION_NED from
    41-45 s. Past its timeout a boot wait goes on while the autopilot makes progress (heartbeats,
    and a change of SYS_STATUS / GPS / EKF state or a STATUSTEXT within ``progress_s``), never
    longer than ``boot_max_s`` in all."""

    heartbeat_s: float = 30.0  # wait for the autopilot's heartbeat
    origin_s: float = 60.0  # wait for GPS_GLOBAL_ORIGIN / HOME_POSITION (requested)
    version_s: float = 1.5  # ArduPilot: wait for AUTOPILOT_VERSION (else velocity-only setpoints)
    first_sample_s: float = 90.0  # wait for the first LOCAL_POSITION_NED
    progress_s: float = 15.0  # a boot wait past its timeout goes on while progress is this recent
    boot_max_s: float = 300.0  # a boot wait never lasts longer than this
    sample_s: float = 0.5  # no sample for this long: brake and report
    command_stale_s: float = 0.25  # streamer: command older than this -> brake setpoint
    engage_stream_s: float = 1.2  # stream this long before the mode switch (PX4 wants > 1 s)
    mode_ack_s: float = 3.0  # wait for the heartbeat to show the requested mode
    arm_s: float = 60.0  # --arm-takeoff: keep sending ARM this long (pre-arm checks, EKF)
    takeoff_s: float = 60.0  # --arm-takeoff: wait this long for the altitude band
    link_lost_s: float = 3.0  # no heartbeat for this long: report link lost


@dataclass(frozen=True)
class Altitude:
    """Vertical channel: v_down = gain x (down_target - down), clipped (held separately, docs/spec.md section 1)."""

    gain_per_s: float = 1.0
    max_speed_mps: float = 2.0


@dataclass(frozen=True)
class Envelope:
    """The setpoint envelope (``envelope.clamp``), the last stage before the MAVLink write.
    The vertical speed bound is ``altitude.max_speed_mps``."""

    speed_mps: float = 0.0  # horizontal speed bound [m/s]; 0: law.velocity_max + |law.w_av|
    accel_mps2: float = 0.0  # horizontal acceleration feed-forward bound [m/s^2]; 0: law.accel_max
    band_m: float = 5.0  # altitude band half-width [m]: outside it, only back toward it


@dataclass(frozen=True)
class Failsafe:
    """The autopilot's own action when our setpoints stop (docs/service.md, "Failsafe check").
    PX4: COM_OBL_RC_ACT read at setup; Return (3), Terminate (6) or Disarm (7) fly blind across
    the fleet: ``set_hold`` writes 5 (Hold), ``refuse`` ends the setup (exit 7), ``accept``
    only warns. ArduPilot: GUID_TIMEOUT stops the vehicle in GUIDED (read, for the margin);
    FS_GCS_ENABLE's RTL / SmartRTL actions (1, 3, 4, 6) fly blind: ``set_hold`` writes 7
    (Brake or Land). COM_OF_LOSS_T / GUID_TIMEOUT must leave ``min_margin_periods`` setpoint
    periods of margin over the service's own brake path, else the setup warns."""

    offboard_loss: Literal["set_hold", "refuse", "accept"] = "set_hold"
    param_s: float = 3.0  # wait this long for a PARAM_VALUE
    min_margin_periods: float = 3.0  # loss timeout - stale brake >= this many setpoint periods


@dataclass(frozen=True)
class PositionGateOptions:
    """Innovation gate on the own LOCAL_POSITION_NED (controller.PositionGate): a sample beyond
    the disc the vehicle can have reached since the last accepted one (ground speed bound
    law.velocity_max + |law.w_av| + law.delta_w + speed_margin_mps, times dt, plus slack_m) is
    rejected; rejections for unreliable_s: the own position is unreliable -> hold."""

    enabled: bool = True
    speed_margin_mps: float = 2.0
    slack_m: float = 5.0
    unreliable_s: float = 0.3  # < timeouts.sample_s (a longer gap restarts the observer)


@dataclass(frozen=True)
class NeighbourRule:
    """Staleness rule (docs/service.md): fresh <= stale_s; inflated <= hold_s; beyond: brake if
    it could be within R_c; forgotten after forget_s."""

    stale_s: float = 0.3
    hold_s: float = 2.0
    forget_s: float = 60.0
    max_speed_mps: float = 20.0  # bound on any body's speed, for the uncertainty growth
    latency_s: float = 0.05  # assumed transport latency, for the eps_s check
    # gates on receipt (docs/service.md, "Neighbour gates")
    clock_skew_s: float = 1.0  # a state stamped further from now (future or past) is rejected
    speed_margin_mps: float = 2.0  # over the class bound (vehicles: velocity_max + wind)
    jump_slack_m: float = 5.0  # beyond the disc of reach since the held state of the same id
    max_rate_hz: float = 200.0  # states per id per second (by their stamps)
    max_bodies: int = 256  # ids held; the longest silent is evicted (flag neighbour_table_full)


@dataclass(frozen=True)
class Sensing:
    """Injected bounded error on receipt (guidance.sensing), |error| <= bound <= eps_s."""

    model: Literal["none", "uniform", "bias", "walk"] = "none"
    pos_bound_m: float = 0.0
    vel_bound_mps: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class Records:
    dir: str = "runs/service"  # per-run CSV: <dir>/<vehicle>-<UTC stamp>.csv; "" disables
    flush_hz: float = 1.0  # journal rows handed to the OS this often (guidance.service.records)


@dataclass(frozen=True)
class StateOptions:
    """What a service keeps across a restart (``goalstore``): with ``dir``, the latest accepted
    goal is written there atomically and resumed at start; "" (default): nothing is kept."""

    dir: str = ""


@dataclass(frozen=True)
class LinkOptions:
    """``ardupilot_hold_mode: loiter`` only with ``rc_present: true``: ArduCopter's LOITER
    takes its climb rate from the throttle stick, and with no RC (throttle at its minimum)
    it descends to the ground. Without RC the hold is BRAKE (docs/service.md, "Hold modes")."""

    type_mask: Literal["auto", "vel_accel", "vel_only"] = "auto"
    ardupilot_hold_mode: Literal["brake", "loiter"] = "brake"
    rc_present: bool = False  # an RC transmitter is bound and centred (LOITER allowed)


@dataclass(frozen=True)
class MavlinkOptions:
    """MAVLink 2 message signing: ``signing_key_file`` holds the 32-byte secret as 64 hex
    digits (the key set in PX4 / ArduPilot); "" (default): unsigned. With a key, every frame we
    send is signed and every incoming frame unsigned or wrongly signed is dropped, counted."""

    signing_key_file: str = ""


@dataclass(frozen=True)
class ServiceConfig:
    fleet: FleetConfig
    vehicles: tuple[VehicleConfig, ...]
    schema_version: int = 1
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    rates: Rates = field(default_factory=Rates)
    timeouts: Timeouts = field(default_factory=Timeouts)
    altitude: Altitude = field(default_factory=Altitude)
    neighbours: NeighbourRule = field(default_factory=NeighbourRule)
    sensing: Sensing = field(default_factory=Sensing)
    records: Records = field(default_factory=Records)
    state: StateOptions = field(default_factory=StateOptions)
    link: LinkOptions = field(default_factory=LinkOptions)
    envelope: Envelope = field(default_factory=Envelope)
    mavlink: MavlinkOptions = field(default_factory=MavlinkOptions)
    position_gate: PositionGateOptions = field(default_factory=PositionGateOptions)
    failsafe: Failsafe = field(default_factory=Failsafe)
    airframe: AirframeOptions = field(default_factory=AirframeOptions)
    law: LawParams = field(default_factory=LawParams)

    def vehicle(self, vehicle_id: str) -> VehicleConfig:
        for v in self.vehicles:
            if v.id == vehicle_id:
                return v
        known = ", ".join(v.id for v in self.vehicles)
        raise ConfigError("--vehicle", vehicle_id, f"is not in vehicles (known: {known})")

    @property
    def position_hz(self) -> float:
        return self.rates.position_hz or self.law.control_rate_hz

    def neighbour_gates(self) -> Gates:
        """The gates on received neighbour states (``neighbours.Gates``), from the config."""
        n, law, g = self.neighbours, self.law, self.fleet.geofence
        R = law.R_c
        return Gates(
            clock_skew_s=n.clock_skew_s,
            vehicle_speed_mps=law.velocity_max + math.hypot(*law.w_av_vec) + law.delta_w
            + n.speed_margin_mps,
            obstacle_speed_mps=n.max_speed_mps + n.speed_margin_mps,
            fence_m=(g.north_min_m - R, g.north_max_m + R, g.east_min_m - R, g.east_max_m + R),
            jump_slack_m=n.jump_slack_m,
            max_rate_hz=n.max_rate_hz,
            max_bodies=n.max_bodies,
        )  # fmt: skip

    def position_gate_bounds(self) -> PositionGate:
        p, law = self.position_gate, self.law
        if not p.enabled:
            return PositionGate()
        return PositionGate(
            speed_mps=law.velocity_max + math.hypot(*law.w_av_vec) + law.delta_w
            + p.speed_margin_mps,
            slack_m=p.slack_m,
            unreliable_s=p.unreliable_s,
        )  # fmt: skip

    def envelope_limits(self, vehicle_id: str) -> Limits:
        """The setpoint envelope of one vehicle (its altitude band), defaults filled in."""
        e, w = self.envelope, self.law.w_av_vec
        return Limits(
            speed_mps=e.speed_mps or self.law.velocity_max + math.hypot(*w),
            accel_mps2=e.accel_mps2 or self.law.accel_max,
            vz_mps=self.altitude.max_speed_mps,
            down_target_m=-self.vehicle(vehicle_id).altitude_m,
            band_m=e.band_m,
        )


# Every numeric key of the service config and its range: (low, high, low is excluded). The
# ``[i]`` keys apply to each vehicle and to each component of a vector. docs/service.md lists them.
INF = math.inf
RANGES: dict[str, tuple[float, float, bool]] = {
    "schema_version": (1, 1, False),
    "fleet.origin.lat_deg": (-90.0, 90.0, False),
    "fleet.origin.lon_deg": (-180.0, 180.0, False),
    "fleet.origin.alt_m": (-500.0, 9000.0, False),
    "fleet.geofence.north_min_m": (-1e5, 1e5, False),
    "fleet.geofence.north_max_m": (-1e5, 1e5, False),
    "fleet.geofence.east_min_m": (-1e5, 1e5, False),
    "fleet.geofence.east_max_m": (-1e5, 1e5, False),
    "fleet.geofence.margin_m": (0.0, 1e4, False),
    "vehicles[].altitude_m": (0.0, 10000.0, True),
    "vehicles[].goal_m[]": (-1e5, 1e5, False),
    "vehicles[].origin_offset_m[]": (-1e5, 1e5, False),
    "vehicles[].target_system": (0, 255, False),
    "vehicles[].target_component": (0, 255, False),
    "vehicles[].heading.fixed_deg": (-360.0, 360.0, False),
    "vehicles[].heading.rate_dps": (0.0, 360.0, True),
    "vehicles[].heading.min_speed_mps": (0.0, 100.0, True),
    "rates.setpoint_hz": (0.0, 1000.0, True),
    "rates.heartbeat_hz": (0.0, 100.0, True),
    "rates.position_hz": (0.0, 1000.0, False),  # 0: law.control_rate_hz
    "timeouts.heartbeat_s": (0.0, 3600.0, True),
    "timeouts.origin_s": (0.0, 3600.0, True),
    "timeouts.version_s": (0.0, 3600.0, True),
    "timeouts.first_sample_s": (0.0, 3600.0, True),
    "timeouts.progress_s": (0.0, 3600.0, True),
    "timeouts.boot_max_s": (0.0, 86400.0, True),
    "timeouts.sample_s": (0.0, 60.0, True),
    "timeouts.command_stale_s": (0.0, 60.0, True),
    "timeouts.engage_stream_s": (0.0, 60.0, True),
    "timeouts.mode_ack_s": (0.0, 600.0, True),
    "timeouts.arm_s": (0.0, 3600.0, True),
    "timeouts.takeoff_s": (0.0, 3600.0, True),
    "timeouts.link_lost_s": (0.0, 3600.0, True),
    "records.flush_hz": (0.0, 100.0, True),
    "altitude.gain_per_s": (0.0, 100.0, True),
    "altitude.max_speed_mps": (0.0, 50.0, True),
    "envelope.speed_mps": (0.0, 1000.0, False),  # 0: the default
    "envelope.accel_mps2": (0.0, 1000.0, False),
    "envelope.band_m": (0.0, 10000.0, False),
    "neighbours.stale_s": (0.0, 3600.0, True),
    "neighbours.hold_s": (0.0, 3600.0, True),
    "neighbours.forget_s": (0.0, 86400.0, True),
    "neighbours.max_speed_mps": (0.0, 1000.0, True),
    "neighbours.latency_s": (0.0, 10.0, True),
    "failsafe.param_s": (0.0, 60.0, True),
    "failsafe.min_margin_periods": (0.0, 1000.0, False),
    "airframe.param_s": (0.0, 60.0, False),
    "airframe.accel_fraction": (0.0, 1.0, True),
    "airframe.approach_fraction": (0.0, 1.0, False),
    "airframe.settle_s": (0.0, 100.0, False),
    "airframe.velocity_gain_per_s": (0.0, 1000.0, False),
    "airframe.velocity_deadband_mps": (-1.0, 100.0, False),
    "airframe.velocity_bound_mps": (0.0, 100.0, False),
    "airframe.position_bound_fraction": (0.0, 1.0, False),
    "airframe.jerk_mps3": (0.0, 1000.0, False),
    "airframe.terminal_m": (-1.0, 100.0, False),
    "airframe.terminal_gain_per_s": (0.0, 100.0, True),
    "airframe.terminal_int_per_s2": (0.0, 100.0, False),
    "position_gate.speed_margin_mps": (0.0, 100.0, False),
    "position_gate.slack_m": (0.0, 1e4, False),
    "position_gate.unreliable_s": (0.0, 60.0, True),
    "neighbours.clock_skew_s": (0.0, 3600.0, True),
    "neighbours.speed_margin_mps": (0.0, 100.0, False),
    "neighbours.jump_slack_m": (0.0, 1e5, False),
    "neighbours.max_rate_hz": (0.0, 10000.0, True),
    "neighbours.max_bodies": (1, 100000, False),
    "sensing.pos_bound_m": (0.0, INF, False),
    "sensing.vel_bound_mps": (0.0, INF, False),
    "sensing.seed": (0, 2**32 - 1, False),
    # upper bounds on the law's keys (guidance.params.validate has the paper's rules)
    "law.control_rate_hz": (0.0, 1000.0, True),
    "law.velocity_max": (0.0, 1000.0, True),
    "law.accel_max": (0.0, 1000.0, True),
    "law.speed_max": (0.0, 1000.0, True),
    "law.R_c": (0.0, 1e5, True),
}


def _numbers(prefix: str, pattern: str, value: object) -> list[tuple[str, str, float]]:
    """(dotted key, RANGES pattern, number) of every number under ``value``."""
    out: list[tuple[str, str, float]] = []
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return out
    if isinstance(value, (int, float)):
        return [(prefix, pattern, value)]
    if isinstance(value, (tuple, list)):
        for i, item in enumerate(value):
            out += _numbers(f"{prefix}[{i}]", f"{pattern}[]", item)
        return out
    if hasattr(value, "__dataclass_fields__"):
        for name in value.__dataclass_fields__:
            yaml_name = name.rstrip("_")
            sub = f"{prefix}.{yaml_name}" if prefix else yaml_name
            pat = f"{pattern}.{yaml_name}" if pattern else yaml_name
            out += _numbers(sub, pat, getattr(value, name))
    return out


def numeric_values(cfg: ServiceConfig) -> list[tuple[str, float]]:
    """Every numeric key of the service config (law excluded) and its value, RANGES-checked;
    a numeric key without a range is a programming error (a test checks there is none)."""
    out = []
    for key, pattern, value in _numbers("", "", cfg):
        if pattern.startswith("law.") and pattern not in RANGES:
            continue  # the paper's rules: guidance.params.validate
        out.append((key, value))
    return out


def range_pattern(key: str) -> str:
    """``vehicles[2].goal_m[0]`` -> ``vehicles[].goal_m[]``."""
    return re.sub(r"\[\d+\]", "[]", key)


def check_range(key: str, value: float, marks: Marks) -> None:
    pattern = range_pattern(key)
    if pattern not in RANGES:
        raise ConfigError(key, value, "has no range (a bug: add it to RANGES)", marks.get(key))
    lo, hi, lo_open = RANGES[pattern]
    ok = math.isfinite(value) and (lo < value if lo_open else lo <= value) and value <= hi
    if not ok:
        left = "(" if lo_open else "["
        raise ConfigError(key, value, f"must be in {left}{lo:g}, {hi:g}]", marks.get(key))


def load_signing_key(path: str, key: str = "mavlink.signing_key_file") -> bytes:
    """The 32-byte MAVLink 2 signing secret from a file of 64 hex digits (whitespace ignored).
    ConfigError naming the key and the file otherwise (the secret itself is never printed)."""
    try:
        text = Path(path).read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(key, path, f"cannot be read ({exc})") from None
    try:
        secret = bytes.fromhex("".join(text.split()))
    except ValueError:
        secret = b""
    if len(secret) != 32:
        raise ConfigError(key, path, "must hold the 32-byte secret as 64 hex digits")
    return secret


ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial")
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(\d{1,5})$")


def check_endpoint(key: str, endpoint: object, source: str | None = None) -> str:
    """A Zenoh locator ``proto/address[?metadata][#config]``: a known protocol and, for the IP
    ones, ``host:port`` with the port in 1..65535. ConfigError naming the key otherwise."""
    if not isinstance(endpoint, str):
        raise ConfigError(key, endpoint, "must be a string like tcp/127.0.0.1:7447", source)
    proto, sep, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep or proto not in ZENOH_PROTOCOLS or not address:
        raise ConfigError(
            key,
            endpoint,
            f"must be a Zenoh endpoint PROTOCOL/ADDRESS (like tcp/127.0.0.1:7447) with PROTOCOL "
            f"one of {', '.join(ZENOH_PROTOCOLS)}",
            source,
        )
    if proto in ("tcp", "udp", "tls", "quic", "ws"):
        m = _HOST_PORT.match(address)
        if m is None or not 1 <= int(m.group(2)) <= 65535:
            raise ConfigError(
                key, endpoint, f"{proto} needs HOST:PORT with PORT in 1..65535", source
            )
    return endpoint


def validate_service(cfg: ServiceConfig, marks: Marks) -> list[str]:
    """Hard rules raise ConfigError (with file:line); soft rules come back as warnings."""
    _, warnings = validated_law(cfg.law, marks)
    try:
        check_chunk("fleet.name", cfg.fleet.name)
    except WireError as exc:
        raise ConfigError("fleet.name", cfg.fleet.name, str(exc), marks.get("fleet.name")) from None
    g = cfg.fleet.geofence
    if not (g.north_min_m < g.north_max_m and g.east_min_m < g.east_max_m):
        raise ConfigError(
            "fleet.geofence",
            g,
            "needs north_min_m < north_max_m and east_min_m < east_max_m",
            marks.get("fleet.geofence"),
        )
    if not cfg.vehicles:
        raise ConfigError("vehicles", [], "needs at least one vehicle", marks.get("vehicles"))
    seen: set[str] = set()
    for i, v in enumerate(cfg.vehicles):
        key = f"vehicles[{i}]"
        try:
            check_chunk(f"{key}.id", v.id)
        except WireError as exc:
            raise ConfigError(f"{key}.id", v.id, str(exc), marks.get(f"{key}.id")) from None
        if v.id in seen:
            raise ConfigError(f"{key}.id", v.id, "is used twice", marks.get(f"{key}.id"))
        seen.add(v.id)
        if not g.contains(*v.goal_m):
            raise ConfigError(
                f"{key}.goal_m", v.goal_m, "is outside fleet.geofence", marks.get(f"{key}.goal_m")
            )
    for key, value in numeric_values(cfg):
        check_range(key, value, marks)
    for section in ("connect", "listen"):
        for i, ep in enumerate(getattr(cfg.zenoh, section)):
            k = f"zenoh.{section}[{i}]"
            check_endpoint(k, ep, marks.get(k, marks.get(f"zenoh.{section}")))
    if cfg.position_gate.unreliable_s >= cfg.timeouts.sample_s:
        raise ConfigError(
            "position_gate.unreliable_s",
            cfg.position_gate.unreliable_s,
            f"must be < timeouts.sample_s = {cfg.timeouts.sample_s:g} (a longer gap restarts "
            "the observer before the own position is declared unreliable)",
            marks.get("position_gate.unreliable_s", marks.get("timeouts.sample_s")),
        )
    _validate_zenoh(cfg, marks)
    if cfg.link.ardupilot_hold_mode == "loiter" and not cfg.link.rc_present:
        raise ConfigError(
            "link.ardupilot_hold_mode",
            "loiter",
            "needs link.rc_present: true (ArduCopter LOITER without RC descends: its climb rate "
            "is the throttle stick); use brake",
            marks.get("link.ardupilot_hold_mode"),
        )
    n = cfg.neighbours
    if not n.stale_s <= n.hold_s <= n.forget_s:
        raise ConfigError(
            "neighbours.hold_s",
            (n.stale_s, n.hold_s, n.forget_s),
            "needs neighbours.stale_s <= neighbours.hold_s <= neighbours.forget_s",
            marks.get("neighbours.hold_s", marks.get("neighbours")),
        )
    s = cfg.sensing
    if s.model not in SENSING_MODELS:
        raise ConfigError("sensing.model", s.model, f"must be one of {SENSING_MODELS}",
                          marks.get("sensing.model"))  # fmt: skip
    if s.pos_bound_m > cfg.law.eps_s or s.vel_bound_mps > cfg.law.eps_s:
        raise ConfigError(
            "sensing.pos_bound_m",
            (s.pos_bound_m, s.vel_bound_mps),
            f"injected error must be <= law.eps_s = {cfg.law.eps_s}",
            marks.get("sensing.pos_bound_m"),
        )
    warnings.extend(eps_s_warnings(cfg))
    warnings.extend(product_condition_warnings(cfg))
    return warnings


def product_condition_warnings(cfg: ServiceConfig) -> list[str]:
    """The product's conditions (docs/safety.md) one vehicle's config can be checked against,
    beyond S1 and S6 (``params.validate``): S4, the class-B speed bound
    ``neighbours.max_speed_mps`` + eps_s <= velocity_max - |w_av|. S3 (start distances) is
    checked at engage on the sensed distances (the status' ``guarantee``); S5 needs a class-B
    acceleration bound the config does not state. Soft: the guarantee does not apply, flying
    is still the law's best effort."""
    n, law = cfg.neighbours, cfg.law
    out = []
    for name, _ in law_conditions(law, n.max_speed_mps):
        if name.startswith("S4"):
            flee = flee_speed_mps(law)
            out.append(
                f"neighbours.max_speed_mps = {n.max_speed_mps:g}: {name}: the class-B speed bound "
                f"+ the sensing error bound {law.eps_s:g} m/s must be <= the flee speed "
                f"law.velocity_max - |law.w_av| = {flee:.2f} m/s (exceeds it by "
                f"{n.max_speed_mps + law.eps_s - flee:.2f} m/s): the separation guarantee does "
                "not apply to class-B bodies this fast"
            )
    return out


def _validate_zenoh(cfg: ServiceConfig, marks: Marks) -> None:
    """The security profile's rules (docs/security.md), at load time with file:line."""
    z = cfg.zenoh
    if z.profile != "fleet-tls":
        return
    for name, eps in (("zenoh.connect", z.connect), ("zenoh.listen", z.listen)):
        for i, ep in enumerate(eps):
            if not ep.startswith("tls/"):
                key = f"{name}[{i}]"
                raise ConfigError(
                    key, ep, "profile fleet-tls opens tls/ endpoints only", marks.get(key)
                )
    if not z.keys_dir:
        raise ConfigError(
            "zenoh.keys_dir",
            z.keys_dir,
            "profile fleet-tls needs the directory fts-keys wrote",
            marks.get("zenoh.keys_dir", marks.get("zenoh.profile")),
        )
    for i, v in enumerate(cfg.vehicles):
        if v.id in RESERVED_IDENTITIES:
            key = f"vehicles[{i}].id"
            raise ConfigError(
                key,
                v.id,
                f"is reserved for an identity ({', '.join(RESERVED_IDENTITIES)})",
                marks.get(key),
            )


def eps_s_warnings(cfg: ServiceConfig) -> list[str]:
    """eps_s must cover injected error + latency x max speed (Assumption 2), else warn."""
    n, s = cfg.neighbours, cfg.sensing
    need = s.pos_bound_m + n.latency_s * n.max_speed_mps
    if need > cfg.law.eps_s:
        return [
            f"law.eps_s = {cfg.law.eps_s:g} m does not cover injected error {s.pos_bound_m:g} m "
            f"+ latency {n.latency_s:g} s x max speed {n.max_speed_mps:g} m/s = {need:g} m: "
            "the safety guarantee (Thm 5) does not hold for this sensing"
        ]
    return []


def load_service_config(
    path: str | Path, overrides: Sequence[str] = ()
) -> tuple[ServiceConfig, list[str]]:
    """Load, apply ``--set`` overrides, build strictly and validate; returns (config, warnings)."""
    data, marks = load_yaml(path)
    apply_overrides(data, overrides, marks)
    check_schema_version(data, marks)
    cfg = build(ServiceConfig, data, "", marks)
    return cfg, validate_service(cfg, marks)
