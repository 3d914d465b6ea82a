"""Flat-earth geodesy: a local tangent plane (north, east, down) around an origin, in one place.

Pure (math only). Used to put every vehicle's LOCAL_POSITION_NED into one fleet frame (the
fleet origin of the config) and by the MAVLink simulator to report GPS_GLOBAL_ORIGIN.

Model: the WGS-84 ellipsoid's local radii at the origin latitude (meridian radius M, prime
vertical radius N), linearised: north = M dlat, east = N cos(lat0) dlon, down = -(alt - alt0).
Over the few kilometres a fleet spans the error is below a centimetre per kilometre squared
(second order in the distance), far under the GPS error. Velocities and accelerations are the
same vectors in every such frame of one fleet (the planes are parallel to first order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
