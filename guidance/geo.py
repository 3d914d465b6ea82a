"""Geodesy in one place: the fleet frame (a local tangent plane, north, east, down, around the
fleet origin) and each autopilot's own LOCAL_NED projection (``LocalFrame``).

Pure (math only). Used to put every vehicle's LOCAL_POSITION_NED into one fleet frame (the
fleet origin of the config) and by the MAVLink simulator to report positions the way each
firmware does.

The fleet frame: the WGS-84 ellipsoid's local radii at the origin latitude (meridian radius M,
prime vertical radius N), linearised: north = M dlat, east = N cos(lat0) dlon, down = -(alt -
alt0). It is a definition (every process of a fleet uses it); as a map of the earth it is off
by second order in the distance (a few decimetres of distortion at 2 km, 2e-4 relative, far
under d_m between two vehicles). Velocities and accelerations are the same vectors in it and in
every vehicle's LOCAL_NED (the frames are parallel to first order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
_E2 = WGS84_F * (2.0 - WGS84_F)


@dataclass(frozen=True)
class GeoPoint:
    """A geodetic point: latitude and longitude [deg, WGS-84], altitude [m, AMSL]."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


def radii_m(lat_deg: float) -> tuple[float, float]:
    """(M, N): meridian and prime-vertical radii of curvature [m] at the given latitude."""
    s = math.sin(math.radians(lat_deg))
    w = math.sqrt(1.0 - _E2 * s * s)
    return WGS84_A_M * (1.0 - _E2) / (w * w * w), WGS84_A_M / w


def geodetic_to_ned(p: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """(north_m, east_m, down_m) of p in the tangent plane at origin."""
    m, n = radii_m(origin.lat_deg)
    dlat = math.radians(p.lat_deg - origin.lat_deg)
    dlon = math.radians((p.lon_deg - origin.lon_deg + 180.0) % 360.0 - 180.0)
    return (
        m * dlat,
        n * math.cos(math.radians(origin.lat_deg)) * dlon,
        -(p.alt_m - origin.alt_m),
    )


def ned_to_geodetic(north_m: float, east_m: float, down_m: float, origin: GeoPoint) -> GeoPoint:
    """Inverse of ``geodetic_to_ned`` (exact inverse of the linear model)."""
    m, n = radii_m(origin.lat_deg)
    lat = origin.lat_deg + math.degrees(north_m / m)
    lon = origin.lon_deg + math.degrees(east_m / (n * math.cos(math.radians(origin.lat_deg))))
    lon = (lon + 180.0) % 360.0 - 180.0
    return GeoPoint(lat, lon, origin.alt_m - down_m)


def origin_offset_ned(local_origin: GeoPoint, fleet_origin: GeoPoint) -> tuple[float, float, float]:
    """Where a vehicle's LOCAL_NED origin lies in the fleet frame: fleet = local + offset."""
    return geodetic_to_ned(local_origin, fleet_origin)


# ------------------------------------------------------------------------------------------------
# Each autopilot's own LOCAL_NED projection (docs/service.md, "Frames")
# ------------------------------------------------------------------------------------------------
# A vehicle reports LOCAL_POSITION_NED in its autopilot's frame: the projection its EKF applies
# to GPS positions about the EKF origin (GPS_GLOBAL_ORIGIN). Each firmware has its own; the
# fleet frame is the tangent plane above. ``LocalFrame`` maps between the two through the
# geodetic point, with the firmware's formula, so a goal or a position means the same point of
# the earth for every vehicle of a mixed fleet (a translation alone is off by 0.1-0.2 % of the
# distance from the vehicle's origin: 2-4 m at 2 km).

Projection = Literal["tangent", "ardupilot", "px4"]
PROJECTIONS: tuple[Projection, ...] = ("tangent", "ardupilot", "px4")

# ArduPilot libraries/AP_Math/definitions.h LATLON_TO_M: metres per 1e-7 deg on a sphere of
# RADIUS_OF_EARTH = 6378100 m (= 1e-7 * DEG_TO_RAD * 6378100; not WGS-84's 6378137).
AP_LATLON_TO_M = 0.011131884502145034
# PX4 src/lib/geo/geo.h CONSTANTS_RADIUS_OF_EARTH [m]
PX4_RADIUS_M = 6371000.0


def _wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def _ap_longitude_scale(lat_deg: float) -> float:
    # AP_Common/Location.cpp Location::longitude_scale: cos(lat), at least 0.01
    return max(math.cos(math.radians(lat_deg)), 0.01)


def ardupilot_ned(p: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """ArduPilot's local NED of p: AP_Common/Location.cpp ``Location::get_distance_NE`` from
    the EKF origin (the EKF's GPS measurement, AP_NavEKF3): north = dlat LATLON_TO_M, east =
    dlng LATLON_TO_M longitude_scale(mid latitude), both in 1e-7 deg; down = -(alt - alt0)."""
    mid = 0.5 * (p.lat_deg + origin.lat_deg)
    return (
        (p.lat_deg - origin.lat_deg) * 1e7 * AP_LATLON_TO_M,
        _wrap180(p.lon_deg - origin.lon_deg) * 1e7 * AP_LATLON_TO_M * _ap_longitude_scale(mid),
        -(p.alt_m - origin.alt_m),
    )


def ardupilot_geodetic(north_m: float, east_m: float, down_m: float, origin: GeoPoint) -> GeoPoint:
    """The exact inverse of ``ardupilot_ned`` (ArduPilot's ``Location::offset_latlng`` is the
    same formula, quantised to 1e-7 deg)."""
    lat = origin.lat_deg + north_m / AP_LATLON_TO_M * 1e-7
    scale = _ap_longitude_scale(0.5 * (lat + origin.lat_deg))
    lon = _wrap180(origin.lon_deg + east_m / (AP_LATLON_TO_M * scale) * 1e-7)
    return GeoPoint(lat, lon, origin.alt_m - down_m)


def px4_ned(p: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """PX4's local NED of p: src/lib/geo/geo.cpp ``MapProjection::project`` (azimuthal
    equidistant on a sphere of CONSTANTS_RADIUS_OF_EARTH about the EKF origin, EKF2's GPS
    measurement); down = -(alt - alt0)."""
    lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    lat, lon = math.radians(p.lat_deg), math.radians(p.lon_deg)
    s0, c0 = math.sin(lat0), math.cos(lat0)
    s, c = math.sin(lat), math.cos(lat)
    cos_dlon = math.cos(lon - lon0)
    arg = min(max(s0 * s + c0 * c * cos_dlon, -1.0), 1.0)
    ang = math.acos(arg)
    k = ang / math.sin(ang) if abs(ang) > 0.0 else 1.0
    return (
        k * (c0 * s - s0 * c * cos_dlon) * PX4_RADIUS_M,
        k * c * math.sin(lon - lon0) * PX4_RADIUS_M,
        -(p.alt_m - origin.alt_m),
    )


def px4_geodetic(north_m: float, east_m: float, down_m: float, origin: GeoPoint) -> GeoPoint:
    """The inverse of ``px4_ned``: src/lib/geo/geo.cpp ``MapProjection::reproject``."""
    lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    s0, c0 = math.sin(lat0), math.cos(lat0)
    x, y = north_m / PX4_RADIUS_M, east_m / PX4_RADIUS_M
    ang = math.sqrt(x * x + y * y)
    if abs(ang) > 0.0:
        sc, cc = math.sin(ang), math.cos(ang)
        lat = math.asin(min(max(cc * s0 + x * sc * c0 / ang, -1.0), 1.0))
        lon = lon0 + math.atan2(y * sc, ang * c0 * cc - x * s0 * sc)
    else:
        lat, lon = lat0, lon0
    return GeoPoint(math.degrees(lat), _wrap180(math.degrees(lon)), origin.alt_m - down_m)


_FORWARD = {"tangent": geodetic_to_ned, "ardupilot": ardupilot_ned, "px4": px4_ned}
_INVERSE = {"tangent": ned_to_geodetic, "ardupilot": ardupilot_geodetic, "px4": px4_geodetic}


def projection_for(autopilot: str) -> Projection:
    """The projection an autopilot kind uses for its LOCAL_NED (``tangent`` when unknown)."""
    return autopilot if autopilot in ("ardupilot", "px4") else "tangent"  # type: ignore[return-value]


class LocalFrame:
    """One vehicle's LOCAL_NED frame and the fleet frame, both ways.

    ``origin``: the autopilot's EKF origin (GPS_GLOBAL_ORIGIN); ``projection``: the one its
    firmware applies about it. fleet = F(P^-1(local)), local = P(F^-1(fleet)), F the fleet's
    tangent plane, P the autopilot's projection: exact to float rounding (tests/test_frames.py
    against the firmware's formulas: < 1 mm at 2 km). ``LocalFrame.translation(offset)``: a
    configured offset (``vehicles[].origin_offset_m``), fleet = local + offset, nothing else
    known. Positions only: velocities and accelerations are the same vectors in both frames
    (the projections are conformal to first order near the vehicle; the scale differences,
    < 0.2 %, are the firmware's own between its position and its velocity)."""

    def __init__(
        self,
        origin: GeoPoint | None,
        fleet_origin: GeoPoint,
        projection: Projection = "tangent",
        offset_m: tuple[float, float, float] | None = None,
    ) -> None:
        if projection not in PROJECTIONS:
            raise ValueError(f"projection {projection!r} is not one of {PROJECTIONS}")
        self.origin = origin
        self.fleet_origin = fleet_origin
        self.projection: Projection = projection
        self._fwd = _FORWARD[projection]
        self._inv = _INVERSE[projection]
        if origin is None:
            if offset_m is None:
                raise ValueError("a LocalFrame needs an origin or an offset")
            self.offset_m = offset_m
        else:
            self.offset_m = geodetic_to_ned(origin, fleet_origin)

    @staticmethod
    def translation(offset_m: tuple[float, float, float], fleet_origin: GeoPoint) -> LocalFrame:
        return LocalFrame(None, fleet_origin, "tangent", tuple(offset_m))  # type: ignore[arg-type]

    def to_geodetic(self, north_m: float, east_m: float, down_m: float) -> GeoPoint:
        """The point a LOCAL_NED position names (the autopilot's inverse projection)."""
        if self.origin is None:
            on, oe, od = self.offset_m
            return ned_to_geodetic(north_m + on, east_m + oe, down_m + od, self.fleet_origin)
        return self._inv(north_m, east_m, down_m, self.origin)

    def from_geodetic(self, p: GeoPoint) -> tuple[float, float, float]:
        """The LOCAL_NED position the autopilot reports at p (its projection)."""
        if self.origin is None:
            n, e, d = geodetic_to_ned(p, self.fleet_origin)
            on, oe, od = self.offset_m
            return n - on, e - oe, d - od
        return self._fwd(p, self.origin)

    def to_fleet(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        """LOCAL_NED -> fleet frame [m]."""
        if self.origin is None:
            on, oe, od = self.offset_m
            return north_m + on, east_m + oe, down_m + od
        return geodetic_to_ned(self._inv(north_m, east_m, down_m, self.origin), self.fleet_origin)

    def from_fleet(
        self, north_m: float, east_m: float, down_m: float
    ) -> tuple[float, float, float]:
        """Fleet frame -> LOCAL_NED [m]."""
        if self.origin is None:
            on, oe, od = self.offset_m
            return north_m - on, east_m - oe, down_m - od
        return self._fwd(ned_to_geodetic(north_m, east_m, down_m, self.fleet_origin), self.origin)

    def __repr__(self) -> str:
        return (f"LocalFrame({self.projection}, origin={self.origin}, "
                f"offset_m=({self.offset_m[0]:.2f}, {self.offset_m[1]:.2f}, {self.offset_m[2]:.2f}))")  # fmt: skip
