"""Flat-earth conversion between geodetic coordinates and the fleet NED frame (docs/design.md §2).

The fleet frame is NED (x north, y east, z down, metres) about the scenario's origin. Positions
are linearised at the origin with the WGS-84 local radii of curvature at the origin latitude:

- north = Δlat · M(lat₀), M = a(1 − e²) / (1 − e² sin² lat₀)^{3/2} (meridian radius),
- east  = Δlon · N(lat₀) · cos lat₀, N = a / √(1 − e² sin² lat₀) (prime-vertical radius),
- down  = alt₀ − alt.

The map is affine, so the round trip is exact to round-off (far below 1 mm within 10 km). As an
equirectangular projection it departs from true ground distances by roughly
d² · tan(lat₀) / Earth radius (about 10 m for a point 10 km north-east of the default origin,
about 0.1 m at 1 km), fine for a fleet a few km across. "Down" follows altitude, not a
tangent plane. The origin altitude is not added to the radii (a 10⁻⁴ relative scale at
584 m). Longitude differences are wrapped to [−180°, 180°) so an origin near the antimeridian
works.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from estimator.core.types import FloatArray, as_finite

__all__ = [
    "DEFAULT_ORIGIN",
    "WGS84_ECCENTRICITY_SQUARED",
    "WGS84_SEMI_MAJOR_AXIS_M",
    "GeodeticOrigin",
    "geodetic_to_ned",
    "local_radii_m",
    "ned_to_geodetic",
]

WGS84_SEMI_MAJOR_AXIS_M = 6_378_137.0
_WGS84_FLATTENING = 1.0 / 298.257223563
WGS84_ECCENTRICITY_SQUARED = _WGS84_FLATTENING * (2.0 - _WGS84_FLATTENING)


@dataclass(frozen=True, slots=True, kw_only=True)
class GeodeticOrigin:
    """Origin of the fleet NED frame.

    Parameters
    ----------
    lat_deg : float
        Geodetic latitude, degrees, |lat| < 90 (the flat-earth map is singular at the poles).
    lon_deg : float
        Longitude, degrees, in [−180, 180].
    alt_m : float
        Altitude (AMSL, as in MAVLink GLOBAL_POSITION_INT.alt), metres.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        if not abs(self.lat_deg) < 90.0:
            raise ValueError(f"lat_deg must satisfy |lat_deg| < 90, got {self.lat_deg!r}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"lon_deg must be in [-180, 180], got {self.lon_deg!r}")


DEFAULT_ORIGIN = GeodeticOrigin(lat_deg=-35.363262, lon_deg=149.165237, alt_m=584.0)
"""ArduPilot SITL's default home (CMAC, Canberra), the fleet's default origin."""


def local_radii_m(lat_deg: float) -> tuple[float, float]:
    """WGS-84 meridian and prime-vertical radii of curvature (M, N) at a latitude, metres."""
    s = math.sin(math.radians(lat_deg))
    w2 = 1.0 - WGS84_ECCENTRICITY_SQUARED * s * s
    meridian = WGS84_SEMI_MAJOR_AXIS_M * (1.0 - WGS84_ECCENTRICITY_SQUARED) / w2**1.5
    prime_vertical = WGS84_SEMI_MAJOR_AXIS_M / math.sqrt(w2)
    return meridian, prime_vertical


def _scales(origin: GeodeticOrigin) -> tuple[float, float]:
    """Metres per degree north and east at the origin."""
    meridian, prime_vertical = local_radii_m(origin.lat_deg)
    per_deg = math.pi / 180.0
    return meridian * per_deg, prime_vertical * math.cos(math.radians(origin.lat_deg)) * per_deg


def geodetic_to_ned(
    lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, origin: GeodeticOrigin
) -> FloatArray:
    """Geodetic position → fleet NED position about ``origin`` (flat earth).

    Parameters
    ----------
    lat_deg, lon_deg, alt_m : array_like, broadcastable shapes (...)
        Latitude and longitude (degrees), altitude (metres, same datum as ``origin.alt_m``).
    origin : GeodeticOrigin

    Returns
    -------
    FloatArray, shape (..., 3)
        ``[north, east, down]`` in metres; down = origin.alt_m − alt_m.
    """
    lat = as_finite("lat_deg", lat_deg)
    lon = as_finite("lon_deg", lon_deg)
    alt = as_finite("alt_m", alt_m)
    if np.any(np.abs(lat) > 90.0):
        raise ValueError("lat_deg must be within [-90, 90]")
    north_per_deg, east_per_deg = _scales(origin)
    dlon = np.mod(lon - origin.lon_deg + 180.0, 360.0) - 180.0
    north = (lat - origin.lat_deg) * north_per_deg
    east = dlon * east_per_deg
    down = origin.alt_m - alt
    north, east, down = np.broadcast_arrays(north, east, down)
    result: FloatArray = np.stack([north, east, down], axis=-1)
    return result


def ned_to_geodetic(
    position_ned_m: ArrayLike, origin: GeodeticOrigin
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Fleet NED position → geodetic position (inverse of :func:`geodetic_to_ned`).

    Parameters
    ----------
    position_ned_m : array_like, shape (..., 3)
        ``[north, east, down]``, metres, about ``origin``.
    origin : GeodeticOrigin

    Returns
    -------
    lat_deg, lon_deg, alt_m : FloatArray, shape (...)
        Longitude wrapped to [−180, 180).
    """
    p = as_finite("position_ned_m", position_ned_m)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"position_ned_m must have trailing shape (3,), got {p.shape}")
    north_per_deg, east_per_deg = _scales(origin)
    lat = origin.lat_deg + p[..., 0] / north_per_deg
    lon = np.mod(origin.lon_deg + p[..., 1] / east_per_deg + 180.0, 360.0) - 180.0
    alt = origin.alt_m - p[..., 2]
    return lat, lon, alt
