"""The companion's geofence: a vertical cylinder about the fleet origin (issue 4 §3 "Safety").

Inside the fence a setpoint passes unchanged. Outside it (beyond the radius, below the minimum
or above the maximum height) no setpoint may carry the vehicle further out:

- :func:`cap_velocity` (``velocity`` profile) removes the outward components of a NED velocity;
- :func:`cap_body_rates` (``rates`` profile, eq. 1's body rates with the surge along body x)
  keeps the law's rates while the heading they give after one step does not point further out,
  and otherwise turns body x toward the capped direction, within the rate limits.

Pure functions over numpy; heights are above the fleet origin (−down).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator.core.rotation import so3_exp
from estimator.core.types import FloatArray

__all__ = ["Geofence", "cap_body_rates", "cap_velocity", "outside"]


@dataclass(frozen=True, slots=True)
class Geofence:
    """Cylinder of ``radius_m`` about the origin, between the two heights [m]."""

    radius_m: float
    min_height_m: float
    max_height_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError("fence radius_m must be finite and > 0")
        if not (math.isfinite(self.min_height_m) and math.isfinite(self.max_height_m)):
            raise ValueError("fence heights must be finite")
        if not self.min_height_m < self.max_height_m:
            raise ValueError("fence min_height_m must be < max_height_m")


def outside(fence: Geofence, position_ned_m: FloatArray) -> bool:
    """True if the position is beyond the radius or outside the height band."""
    height = -float(position_ned_m[2])
    distance = math.hypot(float(position_ned_m[0]), float(position_ned_m[1]))
    return distance > fence.radius_m or height < fence.min_height_m or height > fence.max_height_m


def cap_velocity(
    fence: Geofence, position_ned_m: FloatArray, velocity_ned_mps: FloatArray
) -> FloatArray:
    """``velocity_ned_mps`` without the components that lead further outside (a copy)."""
    out = np.array(velocity_ned_mps, dtype=np.float64)
    height = -float(position_ned_m[2])
    if height < fence.min_height_m and out[2] > 0.0:  # below and descending (NED z down)
        out[2] = 0.0
    if height > fence.max_height_m and out[2] < 0.0:
        out[2] = 0.0
    north, east = float(position_ned_m[0]), float(position_ned_m[1])
    distance = math.hypot(north, east)
    if distance > fence.radius_m:
        radial = np.array([north, east]) / distance
        outward = float(out[:2] @ radial)
        if outward > 0.0:
            out[:2] -= outward * radial
    return out


def cap_body_rates(
    fence: Geofence,
    position_ned_m: FloatArray,
    rotation: FloatArray,
    surge_mps: float,
    body_rates_rad_s: FloatArray,
    dt_s: float,
    rate_min: FloatArray,
    rate_max: FloatArray,
) -> FloatArray:
    """Body rates (p, q, r) that do not steer the vehicle further outside the fence.

    Parameters
    ----------
    rotation : (3, 3)
        Body → NED attitude; the velocity is ``surge_mps · rotation[:, 0]`` (eq. 1).
    body_rates_rad_s : (3,)
        The law's (p, q, r).
    rate_min, rate_max : (3,)
        Rate limits (the law's input bounds).

    Returns
    -------
    (3,) the law's rates if the heading they give after ``dt_s`` leads no further out;
    otherwise the rates that turn body x toward the capped heading in one step, clipped to the
    limits (the turn axis is normal to body x, so the roll rate is zero).
    """
    rates = np.asarray(body_rates_rad_s, dtype=np.float64)
    if surge_mps <= 0.0 or not outside(fence, position_ned_m):
        return rates.copy()
    heading = rotation @ so3_exp(rates * dt_s)[:, 0]
    capped = cap_velocity(fence, position_ned_m, surge_mps * heading)
    if np.array_equal(capped, surge_mps * heading):
        return rates.copy()
    target = _capped_heading(fence, position_ned_m, rotation[:, 0], capped, surge_mps)
    x = rotation[:, 0]
    axis = np.cross(x, target)
    sine = float(np.linalg.norm(axis))
    cosine = float(x @ target)
    if sine < 1e-12:
        if cosine > 0.0:
            return rates.copy()
        axis, sine = rotation[:, 2], 1.0  # straight back: turn about body z
    angle = math.atan2(sine, cosine)
    omega_body = rotation.T @ (axis / sine * (angle / dt_s))
    return np.clip(omega_body, rate_min, rate_max)


def _capped_heading(
    fence: Geofence,
    position_ned_m: FloatArray,
    x_body: FloatArray,
    capped: FloatArray,
    surge_mps: float,
) -> FloatArray:
    norm = float(np.linalg.norm(capped))
    if norm > 1e-6 * surge_mps:
        return capped / norm
    # Heading straight out: turn along the fence instead (horizontal, on the side nearer body x).
    north, east = float(position_ned_m[0]), float(position_ned_m[1])
    distance = math.hypot(north, east)
    if distance > 0.0:
        tangent = np.array([-east, north, 0.0]) / distance
        return tangent if float(tangent @ x_body) >= 0.0 else -tangent
    level = np.array([x_body[0], x_body[1], 0.0])
    level_norm = float(np.linalg.norm(level))
    return level / level_norm if level_norm > 0.0 else np.array([1.0, 0.0, 0.0])
