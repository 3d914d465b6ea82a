"""Exact frames (issue 13.5): the fleet frame <-> each autopilot's LOCAL_NED, against the
firmware's own formulas, to < 1 cm at 2 km from the vehicle's EKF origin.

The references below are written from the firmware sources, independently of guidance.geo and
with the firmware's own number types:

- ArduPilot (AP_Common/Location.cpp, master 2025-10, the SITL in ../shared/sitl):
  ``Location::get_distance_NE`` with int32 lat/lng in 1e-7 deg, ``diff_longitude``,
  ``longitude_scale((lat + loc2.lat) / 2)`` (integer mid-latitude), LATLON_TO_M of
  AP_Math/definitions.h, the result a float (Vector2f);
- PX4 (src/lib/geo/geo.cpp): ``MapProjection::project`` in double, cast to float, R =
  CONSTANTS_RADIUS_OF_EARTH = 6371000 m (geo.h).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from guidance.geo import (
    GeoPoint,
    LocalFrame,
    geodetic_to_ned,
    ned_to_geodetic,
    origin_offset_ned,
    projection_for,
)

FLEET = GeoPoint(47.397742, 8.545594, 488.0)
TOL_M = 0.01  # the bar: < 1 cm at 2 km


def _e7(deg: float) -> int:
    return round(deg * 1e7)


# --- ArduPilot, AP_Common/Location.cpp -------------------------------------------------------
LATLON_TO_M = 0.011131884502145034  # AP_Math/definitions.h (RADIUS_OF_EARTH 6378100 m)


def _diff_longitude(lon1: int, lon2: int) -> int:
    # Location::diff_longitude: wrap the int32 difference into +-180 deg
    if (lon1 & 0x80000000) == (lon2 & 0x80000000):
        return lon1 - lon2
    dlon = lon1 - lon2
    if dlon > 1800000000:
        dlon -= 3600000000
    elif dlon < -1800000000:
        dlon += 3600000000
    return dlon


def _longitude_scale(lat_e7: int) -> float:
    return max(math.cos(lat_e7 * (1.0e-7 * math.pi / 180.0)), 0.01)


def ref_ardupilot(p: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """origin.get_distance_NE(p) as ArduPilot computes it (EKF3's GPS position measurement)."""
    lat, lng = _e7(p.lat_deg), _e7(p.lon_deg)
    lat0, lng0 = _e7(origin.lat_deg), _e7(origin.lon_deg)
    mid = int((lat + lat0) / 2)  # C integer division truncates toward zero
    n = np.float32((lat - lat0) * LATLON_TO_M)
    e = np.float32(_diff_longitude(lng, lng0) * LATLON_TO_M * _longitude_scale(mid))
    return float(n), float(e), -(p.alt_m - origin.alt_m)


# --- PX4, src/lib/geo/geo.cpp -----------------------------------------------------------------
R_PX4 = 6371000


def ref_px4(p: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """MapProjection(origin).project(p) as PX4 computes it (EKF2's GPS position measurement)."""
    ref_lat, ref_lon = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    lat_rad, lon_rad = math.radians(p.lat_deg), math.radians(p.lon_deg)
    sin_lat, cos_lat = math.sin(lat_rad), math.cos(lat_rad)
    cos_d_lon = math.cos(lon_rad - ref_lon)
    arg = min(max(math.sin(ref_lat) * sin_lat + math.cos(ref_lat) * cos_lat * cos_d_lon, -1.0), 1.0)
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 0 else 1.0
    x = np.float32(
        k * (math.cos(ref_lat) * sin_lat - math.sin(ref_lat) * cos_lat * cos_d_lon) * R_PX4
    )
    y = np.float32(k * cos_lat * math.sin(lon_rad - ref_lon) * R_PX4)
    return float(x), float(y), -(p.alt_m - origin.alt_m)


REFS = {"ardupilot": ref_ardupilot, "px4": ref_px4}


def _grid_origin(n_m: float, e_m: float) -> GeoPoint:
    """An EKF origin as the autopilot reports it (GPS_GLOBAL_ORIGIN: int 1e-7 deg, mm)."""
    g = ned_to_geodetic(n_m, e_m, 0.0, FLEET)
    return GeoPoint(_e7(g.lat_deg) * 1e-7, _e7(g.lon_deg) * 1e-7, 488.0)


def _points(origin: GeoPoint, radius_m: float) -> list[GeoPoint]:
    """GPS fixes (int 1e-7 deg) on a circle of radius_m around origin, 16 bearings."""
    out = []
    for k in range(16):
        b = 2.0 * math.pi * k / 16
        g = ned_to_geodetic(radius_m * math.cos(b), radius_m * math.sin(b), -30.0, origin)
        out.append(GeoPoint(_e7(g.lat_deg) * 1e-7, _e7(g.lon_deg) * 1e-7, g.alt_m))
    return out


def test_closed_forms_of_the_references() -> None:
    """The references themselves: 0.01 deg of latitude is R x 0.01 deg in radians on
    ArduPilot's sphere (RADIUS_OF_EARTH = 6378100 m, LATLON_TO_M's; not WGS-84's 6378137) and R_PX4 x 0.01 deg in radians on PX4's (azimuthal
    equidistant: distances from the origin are true on its sphere)."""
    o = GeoPoint(47.0, 8.0, 0.0)
    p = GeoPoint(47.01, 8.0, 0.0)
    assert ref_ardupilot(p, o)[0] == pytest.approx(6378100.0 * math.radians(0.01), abs=1e-3)
    assert ref_px4(p, o)[0] == pytest.approx(6371000.0 * math.radians(0.01), abs=1e-3)
    q = GeoPoint(47.0, 8.01, 0.0)  # ArduPilot east: cos of the mid-latitude (47 deg here)
    assert ref_ardupilot(q, o)[1] == pytest.approx(
        6378100.0 * math.radians(0.01) * math.cos(math.radians(47.0)), abs=1e-3
    )


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
@pytest.mark.parametrize("where", [(0.0, 0.0), (800.0, -600.0), (-1500.0, 2500.0)])
def test_local_to_fleet_matches_the_firmware_at_2_km(
    autopilot: str, where: tuple[float, float]
) -> None:
    """A GPS fix 2 km from the EKF origin: the firmware's LOCAL_NED of it, put into the fleet
    frame by the service's frame, is the fix's fleet position (< 1 cm), and back."""
    origin = _grid_origin(*where)
    frame = LocalFrame(origin, FLEET, projection_for(autopilot))
    worst = 0.0
    for p in _points(origin, 2000.0):
        local = REFS[autopilot](p, origin)
        truth = geodetic_to_ned(p, FLEET)
        got = frame.to_fleet(*local)
        worst = max(worst, math.hypot(got[0] - truth[0], got[1] - truth[1]))
        assert abs(got[2] - truth[2]) < 1e-9
        back = frame.from_fleet(*truth)
        assert math.hypot(back[0] - local[0], back[1] - local[1]) < TOL_M
    assert worst < TOL_M, f"{autopilot}: {worst * 100:.2f} cm at 2 km"


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_translation_alone_misses_by_metres(autopilot: str) -> None:
    """What the service did before (fleet = local + the origin's offset): off by metres at
    2 km on both autopilots, so the test above can fail."""
    origin = _grid_origin(800.0, -600.0)
    off = origin_offset_ned(origin, FLEET)
    worst = 0.0
    for p in _points(origin, 2000.0):
        n, e, _ = REFS[autopilot](p, origin)
        tn, te, _ = geodetic_to_ned(p, FLEET)
        worst = max(worst, math.hypot(n + off[0] - tn, e + off[1] - te))
    assert worst > 1.0


def test_two_autopilots_agree_on_one_point() -> None:
    """A mixed fleet: a PX4 and an ArduCopter with different EKF origins report the same
    GPS fix in their own frames; the service puts both at the same fleet position."""
    p = GeoPoint(47.4079, 8.5601, 500.0)
    fleet = []
    for ap, where in (("px4", (300.0, 200.0)), ("ardupilot", (-900.0, -400.0))):
        origin = _grid_origin(*where)
        fleet.append(LocalFrame(origin, FLEET, projection_for(ap)).to_fleet(*REFS[ap](p, origin)))
    assert math.hypot(fleet[0][0] - fleet[1][0], fleet[0][1] - fleet[1][1]) < TOL_M


def test_geodetic_round_trips_and_translation() -> None:
    origin = _grid_origin(100.0, 50.0)
    for proj in ("tangent", "ardupilot", "px4"):
        f = LocalFrame(origin, FLEET, proj)  # type: ignore[arg-type]
        g = f.to_geodetic(1234.5, -987.6, -40.0)
        n, e, d = f.from_geodetic(g)
        assert abs(n - 1234.5) < 1e-6 and abs(e + 987.6) < 1e-6 and abs(d + 40.0) < 1e-9
    t = LocalFrame.translation((10.0, -20.0, 1.0), FLEET)
    assert t.to_fleet(1.0, 2.0, 3.0) == (11.0, -18.0, 4.0)
    assert t.from_fleet(11.0, -18.0, 4.0) == (1.0, 2.0, 3.0)
    with pytest.raises(ValueError, match="projection"):
        LocalFrame(origin, FLEET, "mercator")  # type: ignore[arg-type]
