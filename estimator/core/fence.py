"""The companion's geofence: a vertical cylinder about the fleet origin.

Inside the fence a setpoint passes unchanged (the velocity profile brakes near the floor and
the ceiling). Outside it (beyond the radius, below the minimum or above the maximum height) no
setpoint may carry the vehicle further out:

- :func:`cap_velocity` (``velocity`` profile) removes the outward horizontal component of a NED
  velocity, and limits the vertical one so that the floor and the ceiling hold;
- :func:`cap_body_rates` (``rates`` profile, eq. 1's body rates with the surge along body x)
  keeps the law's rates while the heading they give after one step does not point further out,
  and otherwise turns body x toward the capped direction, within the rate limits.

Pure functions over numpy; heights are above the fleet origin (−down). :func:`home_refusal`
says when a vehicle's home is too far from the fleet origin to be flown at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator.core.rotation import so3_exp
from estimator.core.types import FloatArray

__all__ = [
    "BAND_GAIN_PER_S",
    "MAX_HOME_HEIGHT_DIFFERENCE_M",
    "Geofence",
    "cap_body_rates",
    "cap_velocity",
    "home_refusal",
    "outside",
]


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


#: Vertical braking gain [1/s]: the velocity profile approaches the floor or the ceiling no
#: faster than this times the distance to it, and is pulled back at that rate when beyond it
#: (an autopilot's velocity loop lags: zeroing descent only below the floor lets it overshoot;
#: with a first-order lag of time constant τ there is no overshoot while gain ≤ 1/(4τ), τ ≤ 1 s).
BAND_GAIN_PER_S = 0.25
#: The largest height difference between a vehicle's home and the fleet origin that is flown.
MAX_HOME_HEIGHT_DIFFERENCE_M = 100.0


def cap_velocity(
    fence: Geofence,
    position_ned_m: FloatArray,
    velocity_ned_mps: FloatArray,
    *,
    gain_per_s: float = BAND_GAIN_PER_S,
) -> FloatArray:
    """``velocity_ned_mps`` capped at the fence (a copy).

    Horizontally, beyond the radius, the outward component is removed. Vertically the descent
    is at most ``gain_per_s``·(height − floor) and the climb at most ``gain_per_s``·(ceiling −
    height): far inside nothing changes, near the floor the vehicle brakes, and below the floor
    (or above the ceiling) it is sent back at that rate.
    """
    out = np.array(velocity_ned_mps, dtype=np.float64)
    height = -float(position_ned_m[2])
    max_down = gain_per_s * (height - fence.min_height_m)  # NED z down; < 0: climb back
    max_up = gain_per_s * (fence.max_height_m - height)
    if out[2] > max_down:
        out[2] = max_down
    if -out[2] > max_up:
        out[2] = -max_up
    north, east = float(position_ned_m[0]), float(position_ned_m[1])
    distance = math.hypot(north, east)
    if distance > fence.radius_m:
        radial = np.array([north, east]) / distance
        outward = float(out[:2] @ radial)
        if outward > 0.0:
            out[:2] -= outward * radial
    return out


def home_refusal(
    fence: Geofence,
    home_ned_m: FloatArray,
    *,
    max_height_difference_m: float = MAX_HOME_HEIGHT_DIFFERENCE_M,
) -> str:
    """Why a vehicle whose home is ``home_ned_m`` (fleet frame) must not be engaged ("" if it may).

    A home outside the fence horizontally, or more than ``max_height_difference_m`` above or
    below the fleet origin, means the fleet origin is not where the vehicles are (a wrong
    ``[origin]``, a home given in the wrong unit): the law would fly the vehicle there.
    """
    home = np.asarray(home_ned_m, dtype=np.float64)
    fix = (
        "set the fleet origin where the vehicles fly "
        "([origin] in the scenario or --origin LAT,LON,ALT)"
    )
    if not np.all(np.isfinite(home)):
        return f"vehicle home is not finite: {fix}"
    distance = math.hypot(float(home[0]), float(home[1]))
    if distance > fence.radius_m:
        where = f"{distance / 1000.0:.1f} km" if distance >= 10_000.0 else f"{distance:.0f} m"
        return (
            f"vehicle home is {where} from the fleet origin, outside the fence "
            f"(radius {fence.radius_m:g} m): {fix}"
        )
    above = -float(home[2])
    if abs(above) > max_height_difference_m:
        side = "above" if above > 0 else "below"
        return (
            f"vehicle home is {abs(above):.0f} m {side} the fleet origin (more than "
            f"{max_height_difference_m:g} m): {fix}"
        )
    return ""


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
        tangent: FloatArray = np.array([-east, north, 0.0]) / distance
        return tangent if float(tangent @ x_body) >= 0.0 else -tangent
    level = np.array([x_body[0], x_body[1], 0.0])
    level_norm = float(np.linalg.norm(level))
    return level / level_norm if level_norm > 0.0 else np.array([1.0, 0.0, 0.0])
