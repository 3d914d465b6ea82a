"""The service's configuration: frozen dataclasses built by ``guidance.config`` (strict YAML).

One file describes a fleet (``config/fleet-example.yaml``); every ``fts-guidance`` process
reads the same file and picks its vehicle with ``--vehicle ID``. Sections:

- ``fleet``: name (a Zenoh key chunk), origin (lat/lon/alt of the fleet frame), geofence,
  goal-spacing strictness (Assumption 3).
- ``vehicles``: id, altitude band, optional local-NED origin offset, initial goal.
- ``zenoh``: endpoints (connect / listen), multicast scouting (off by default).
- ``rates``, ``timeouts``, ``altitude``, ``neighbours`` (staleness rule), ``sensing``
  (injected bounded error), ``records``, ``law`` (``guidance.params.LawParams``).

Ranges are checked here (``validate_service``) and name the dotted key and its file:line.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..config import Marks, apply_overrides, build, check_schema_version, load_yaml, validated_law
from ..errors import ConfigError
from ..geo import GeoPoint
from ..params import LawParams
from ..sensing import SENSING_MODELS
from ..wire import WireError, check_chunk
from ..zenoh_session import RESERVED_IDENTITIES, ZenohConfig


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

    def contains(self, north_m: float, east_m: float) -> bool:
        return (
            self.north_min_m <= north_m <= self.north_max_m
            and self.east_min_m <= east_m <= self.east_max_m
        )


@dataclass(frozen=True)
class FleetConfig:
    name: str
    origin: Origin
    geofence: Geofence = field(default_factory=Geofence)
    # Assumption 3: goals pairwise >= 2 R_c apart. False: warn; True: refuse.
    strict_goal_spacing: bool = False


@dataclass(frozen=True)
class VehicleConfig:
    """One vehicle. ``origin_offset_m``: where its LOCAL_NED origin lies in the fleet frame
    (north, east, down); null: from its GPS_GLOBAL_ORIGIN / HOME_POSITION."""

    id: str
    altitude_m: float  # altitude band: height above the fleet origin held by the service
    goal_m: tuple[float, float]  # initial goal (north, east), fleet frame
    origin_offset_m: tuple[float, float, float] | None = None
    target_system: int = 0  # autopilot MAVLink sysid; 0: take the first autopilot heard


@dataclass(frozen=True)
class Rates:
    setpoint_hz: float = 25.0  # setpoint streamer (re-send of the latest command)
    heartbeat_hz: float = 1.0  # our HEARTBEAT
    position_hz: float = 0.0  # LOCAL_POSITION_NED rate requested; 0: law.control_rate_hz


@dataclass(frozen=True)
class Timeouts:
    """Every wait and staleness limit of the service [s], in one place (docs/service.md)."""

    heartbeat_s: float = 10.0  # wait for the autopilot's heartbeat
    origin_s: float = 10.0  # wait for GPS_GLOBAL_ORIGIN / HOME_POSITION
    version_s: float = 1.5  # ArduPilot: wait for AUTOPILOT_VERSION (else velocity-only setpoints)
    first_sample_s: float = 10.0  # wait for the first LOCAL_POSITION_NED
    sample_s: float = 0.5  # no sample for this long: brake and report
    command_stale_s: float = 0.25  # streamer: command older than this -> brake setpoint
    engage_stream_s: float = 1.2  # stream this long before the mode switch (PX4 wants > 1 s)
    mode_ack_s: float = 3.0  # wait for the heartbeat to show the requested mode
    arm_s: float = 15.0  # --arm-takeoff: keep sending ARM this long (an EKF may need a moment)
    takeoff_s: float = 60.0  # --arm-takeoff: wait this long for the altitude band
    link_lost_s: float = 3.0  # no heartbeat for this long: report link lost


@dataclass(frozen=True)
class Altitude:
    """Vertical channel: v_down = gain x (down_target - down), clipped (held separately, SPEC 1)."""

    gain_per_s: float = 1.0
    max_speed_mps: float = 2.0


@dataclass(frozen=True)
class NeighbourRule:
    """Staleness rule (docs/service.md): fresh <= stale_s; inflated <= hold_s; beyond: brake if
    it could be within R_c; forgotten after forget_s."""

    stale_s: float = 0.3
    hold_s: float = 2.0
    forget_s: float = 60.0
    max_speed_mps: float = 20.0  # bound on any body's speed, for the uncertainty growth
    latency_s: float = 0.05  # assumed transport latency, for the eps_s check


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
class LinkOptions:
    type_mask: Literal["auto", "vel_accel", "vel_only"] = "auto"
    ardupilot_hold_mode: Literal["brake", "loiter"] = "brake"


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
    link: LinkOptions = field(default_factory=LinkOptions)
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


def _positive(key: str, v: float, marks: Marks) -> None:
    if not (math.isfinite(v) and v > 0.0):
        raise ConfigError(key, v, "must be > 0", marks.get(key))


def validate_service(cfg: ServiceConfig, marks: Marks) -> list[str]:
    """Hard rules raise ConfigError (with file:line); soft rules come back as warnings."""
    _, warnings = validated_law(cfg.law, marks)
    try:
        check_chunk("fleet.name", cfg.fleet.name)
    except WireError as exc:
        raise ConfigError("fleet.name", cfg.fleet.name, str(exc), marks.get("fleet.name")) from None
    if not -90.0 <= cfg.fleet.origin.lat_deg <= 90.0:
        raise ConfigError("fleet.origin.lat_deg", cfg.fleet.origin.lat_deg, "must be in [-90, 90]")
    g = cfg.fleet.geofence
    if not (g.north_min_m < g.north_max_m and g.east_min_m < g.east_max_m):
        raise ConfigError("fleet.geofence", g, "min must be < max", marks.get("fleet.geofence"))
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
        if not 0 <= v.target_system <= 255:
            raise ConfigError(f"{key}.target_system", v.target_system, "must be 0..255")
    for section, obj in (
        ("rates", cfg.rates),
        ("timeouts", cfg.timeouts),
        ("altitude", cfg.altitude),
        ("neighbours", cfg.neighbours),
    ):
        for name, value in vars(obj).items():
            if section == "rates" and name == "position_hz" and value == 0.0:
                continue
            _positive(f"{section}.{name}", value, marks)
    _positive("records.flush_hz", cfg.records.flush_hz, marks)
    _validate_zenoh(cfg, marks)
    n = cfg.neighbours
    if not n.stale_s <= n.hold_s <= n.forget_s:
        raise ConfigError("neighbours.hold_s", n.hold_s, "needs stale_s <= hold_s <= forget_s")
    s = cfg.sensing
    if s.model not in SENSING_MODELS:
        raise ConfigError("sensing.model", s.model, f"must be one of {SENSING_MODELS}")
    if not (s.pos_bound_m >= 0.0 and s.vel_bound_mps >= 0.0):
        raise ConfigError("sensing.pos_bound_m", s.pos_bound_m, "bounds must be >= 0")
    if s.pos_bound_m > cfg.law.eps_s or s.vel_bound_mps > cfg.law.eps_s:
        raise ConfigError(
            "sensing.pos_bound_m",
            (s.pos_bound_m, s.vel_bound_mps),
            f"injected error must be <= law.eps_s = {cfg.law.eps_s}",
            marks.get("sensing.pos_bound_m"),
        )
    warnings.extend(eps_s_warnings(cfg))
    return warnings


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
