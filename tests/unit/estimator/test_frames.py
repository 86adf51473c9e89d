"""Tests of estimator.core.frames (flat-earth geodetic ⇄ fleet NED)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.core.frames import (
    DEFAULT_ORIGIN,
    GeodeticOrigin,
    geodetic_to_ned,
    ned_to_geodetic,
)
from estimator.core.types import NonFiniteInputError


def test_default_origin_is_ardupilot_sitl_home() -> None:
    assert (DEFAULT_ORIGIN.lat_deg, DEFAULT_ORIGIN.lon_deg, DEFAULT_ORIGIN.alt_m) == (
        -35.363262,
        149.165237,
        584.0,
    )


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"lat_deg": 90.0, "lon_deg": 0.0, "alt_m": 0.0}, "lat_deg"),
        ({"lat_deg": -90.0, "lon_deg": 0.0, "alt_m": 0.0}, "lat_deg"),
        ({"lat_deg": math.nan, "lon_deg": 0.0, "alt_m": 0.0}, "lat_deg"),
        ({"lat_deg": 0.0, "lon_deg": math.inf, "alt_m": 0.0}, "lon_deg"),
        ({"lat_deg": 0.0, "lon_deg": 181.0, "alt_m": 0.0}, "lon_deg"),
        ({"lat_deg": 0.0, "lon_deg": 0.0, "alt_m": math.nan}, "alt_m"),
    ],
)
def test_origin_validation_names_the_field(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        GeodeticOrigin(**kwargs)


def test_equator_scales_match_published_wgs84_degree_lengths() -> None:
    # At the equator one degree of latitude is 110 574.3 m and one of longitude 111 319.5 m.
    origin = GeodeticOrigin(lat_deg=0.0, lon_deg=10.0, alt_m=0.0)
    ned = geodetic_to_ned([1e-3, 0.0], [10.0, 10.001], [0.0, 0.0], origin)
    np.testing.assert_allclose(ned[0], [110.5743, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(ned[1], [0.0, 111.3195, 0.0], atol=1e-3)


def test_mid_latitude_degree_lengths() -> None:
    # Published WGS-84 values at 45°: 1° of latitude = 111 132.95 m, 1° of longitude = 78 846.8 m.
    origin = GeodeticOrigin(lat_deg=45.0, lon_deg=0.0, alt_m=0.0)
    ned = geodetic_to_ned(45.001, 0.001, 0.0, origin)
    np.testing.assert_allclose(ned, [111.13295, 78.8468, 0.0], atol=2e-3)


def test_down_is_origin_altitude_minus_altitude() -> None:
    ned = geodetic_to_ned(DEFAULT_ORIGIN.lat_deg, DEFAULT_ORIGIN.lon_deg, 604.0, DEFAULT_ORIGIN)
    np.testing.assert_allclose(ned, [0.0, 0.0, -20.0], atol=1e-12)


def test_south_is_negative_north() -> None:
    ned = geodetic_to_ned(
        DEFAULT_ORIGIN.lat_deg - 0.001, DEFAULT_ORIGIN.lon_deg, 584.0, DEFAULT_ORIGIN
    )
    assert ned[0] < 0 and ned[0] == pytest.approx(-110.9, abs=0.2)


def test_round_trip_below_a_millimetre_within_10_km() -> None:
    rng = np.random.default_rng(0)
    points = np.column_stack(
        [rng.uniform(-10e3, 10e3, 1000), rng.uniform(-10e3, 10e3, 1000), rng.uniform(-500, 0, 1000)]
    )
    lat, lon, alt = ned_to_geodetic(points, DEFAULT_ORIGIN)
    back = geodetic_to_ned(lat, lon, alt, DEFAULT_ORIGIN)
    assert np.max(np.linalg.norm(back - points, axis=-1)) < 1e-3
    lat2, lon2, alt2 = ned_to_geodetic(back, DEFAULT_ORIGIN)
    np.testing.assert_allclose(lat2, lat, atol=1e-11)
    np.testing.assert_allclose(lon2, lon, atol=1e-11)
    np.testing.assert_allclose(alt2, alt, atol=1e-9)


def test_round_trip_across_the_antimeridian() -> None:
    origin = GeodeticOrigin(lat_deg=10.0, lon_deg=179.99, alt_m=0.0)
    points = np.array([[0.0, 5000.0, 0.0], [0.0, -5000.0, 0.0]])
    lat, lon, alt = ned_to_geodetic(points, origin)
    assert -180.0 <= lon[0] < -179.9  # wrapped past the antimeridian
    np.testing.assert_allclose(geodetic_to_ned(lat, lon, alt, origin), points, atol=1e-3)


def test_shapes_broadcast() -> None:
    ned = geodetic_to_ned(np.zeros((2, 3)), 0.0, 0.0, GeodeticOrigin(lat_deg=0, lon_deg=0, alt_m=0))
    assert ned.shape == (2, 3, 3)
    lat, lon, alt = ned_to_geodetic(np.zeros((4, 5, 3)), DEFAULT_ORIGIN)
    assert lat.shape == lon.shape == alt.shape == (4, 5)


def test_non_finite_and_bad_inputs_are_rejected() -> None:
    with pytest.raises(NonFiniteInputError):
        geodetic_to_ned(math.nan, 0.0, 0.0, DEFAULT_ORIGIN)
    with pytest.raises(NonFiniteInputError):
        ned_to_geodetic([0.0, math.inf, 0.0], DEFAULT_ORIGIN)
    with pytest.raises(ValueError, match="lat_deg"):
        geodetic_to_ned(91.0, 0.0, 0.0, DEFAULT_ORIGIN)
    with pytest.raises(ValueError, match="trailing shape"):
        ned_to_geodetic([0.0, 1.0], DEFAULT_ORIGIN)
