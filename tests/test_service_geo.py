"""Flat-earth geodesy (guidance.geo): round trips and known distances."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from guidance.geo import GeoPoint, geodetic_to_ned, ned_to_geodetic, origin_offset_ned

ZURICH = GeoPoint(47.397742, 8.545594, 488.0)


def test_one_arcminute_of_latitude_is_about_a_nautical_mile() -> None:
    n, e, d = geodetic_to_ned(GeoPoint(ZURICH.lat_deg + 1.0 / 60.0, ZURICH.lon_deg, 488.0), ZURICH)
    assert abs(n - 1853.0) < 3.0  # the nautical mile is 1852 m, ~1853 m at 47 deg
    assert abs(e) < 1e-9 and d == 0.0


def test_east_shrinks_with_cos_latitude() -> None:
    _, e_eq, _ = geodetic_to_ned(GeoPoint(0.0, 0.001, 0.0), GeoPoint(0.0, 0.0, 0.0))
    _, e_60, _ = geodetic_to_ned(GeoPoint(60.0, 0.001, 0.0), GeoPoint(60.0, 0.0, 0.0))
    assert math.isclose(e_eq, 111.319, rel_tol=1e-3)
    assert 0.49 < e_60 / e_eq < 0.51


@given(st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-200, 200), st.floats(-80, 80))
def test_round_trip(north_m: float, east_m: float, down_m: float, lat_deg: float) -> None:
    o = GeoPoint(lat_deg, 179.99, 100.0)  # near the antimeridian on purpose
    p = ned_to_geodetic(north_m, east_m, down_m, o)
    n, e, d = geodetic_to_ned(p, o)
    assert abs(n - north_m) < 1e-6 and abs(e - east_m) < 1e-6 and abs(d - down_m) < 1e-9


def test_offset_composes_local_to_fleet() -> None:
    fleet = ZURICH
    local_origin = ned_to_geodetic(120.0, -40.0, 0.0, fleet)
    off = origin_offset_ned(local_origin, fleet)
    assert abs(off[0] - 120.0) < 1e-6 and abs(off[1] + 40.0) < 1e-6
