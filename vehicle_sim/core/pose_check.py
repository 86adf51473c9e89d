"""Plausibility of a received pose (``--targets-only``): finite, near the fleet, sane speed, time.

A companion whose autopilot home is wrong (e.g. truncated to 0°, 0°) publishes poses thousands of
km from the fleet origin; ranges measured from such a pose would be nonsense (and can exceed what
a RANGES message may carry). :func:`check_pose` tells why a pose is implausible, or None.

Pure: plain floats in, a verdict out; never raises on any float input (NaN, ±inf, huge).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

__all__ = [
    "DEFAULT_MAX_POSE_DISTANCE_M",
    "LIMIT_MAX_DOWN_M",
    "LIMIT_MAX_POSE_DISTANCE_M",
    "PoseBounds",
    "PoseReason",
    "PoseRejection",
    "check_pose",
]

#: Default horizontal bound on a pose's distance from the fleet origin, m (100 km).
DEFAULT_MAX_POSE_DISTANCE_M = 100_000.0
#: Largest horizontal bound that may be configured, m (1000 km: ranges stay far below the wire's
#: 10,000 km whatever the vessels near the fleet do).
LIMIT_MAX_POSE_DISTANCE_M = 1_000_000.0
#: Largest vertical bound that may be configured, m.
LIMIT_MAX_DOWN_M = 100_000.0

#: Why a pose was dropped (counter ``dropped_pose_<reason>``).
PoseReason = Literal["invalid", "far", "speed", "time"]


@dataclass(frozen=True, slots=True, kw_only=True)
class PoseBounds:
    """What a plausible pose satisfies.

    Attributes
    ----------
    max_horizontal_m : float
        ``hypot(north, east)`` from the fleet origin, m (in (0, 1e6]).
    max_down_m : float
        ``|down|`` from the fleet origin, m (in (0, 1e5]).
    max_speed_mps : float
        Norm of the pose's velocity, m/s.
    max_ahead_s : float
        How far a pose's time may be ahead of the fleet's newest accepted pose, s.
    max_behind_s : float
        How far a pose's time may be behind the step being processed, s.
    """

    max_horizontal_m: float = DEFAULT_MAX_POSE_DISTANCE_M
    max_down_m: float = 10_000.0
    max_speed_mps: float = 200.0
    max_ahead_s: float = 60.0
    max_behind_s: float = 10.0

    def __post_init__(self) -> None:
        limits = {"max_horizontal_m": LIMIT_MAX_POSE_DISTANCE_M, "max_down_m": LIMIT_MAX_DOWN_M}
        for name in ("max_horizontal_m", "max_down_m", "max_speed_mps", "max_ahead_s",
                     "max_behind_s"):  # fmt: skip
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and 0.0 < value <= limits.get(name, math.inf)):
                bound = f" and <= {limits[name]:g}" if name in limits else ""
                raise ValueError(f"{name} must be finite, > 0{bound}, got {value!r}")


@dataclass(frozen=True, slots=True)
class PoseRejection:
    """A dropped pose: the counter reason and a short human detail."""

    reason: PoseReason
    detail: str


def _floats(values: Iterable[float], size: int) -> tuple[float, ...] | None:
    if isinstance(values, str | bytes):
        return None
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError, OverflowError):
        return None
    return out if len(out) == size else None


def check_pose(
    t_s: float,
    position_ned_m: Iterable[float],
    velocity_ned_mps: Iterable[float],
    bounds: PoseBounds,
    *,
    fleet_newest_t_s: float | None = None,
    step_t_s: float | None = None,
) -> PoseRejection | None:
    """Why the pose is implausible, or None if it may be used.

    Parameters
    ----------
    t_s : float
        The pose's fleet time, s.
    position_ned_m, velocity_ned_mps : iterable of 3 floats
        Fleet NED frame (about the fleet origin).
    bounds : PoseBounds
    fleet_newest_t_s : float or None
        Time of the newest pose accepted from any vehicle (None: none yet).
    step_t_s : float or None
        Time of the step being processed (None: not started).
    """
    try:
        t = float(t_s)
    except (TypeError, ValueError, OverflowError):
        return PoseRejection("invalid", "time is not a number")
    p = _floats(position_ned_m, 3)
    v = _floats(velocity_ned_mps, 3)
    if p is None or v is None:
        return PoseRejection("invalid", "position or velocity is not 3 numbers")
    if not all(math.isfinite(x) for x in (t, *p, *v)):
        return PoseRejection("invalid", "NaN or Inf in time, position or velocity")
    horizontal = math.hypot(p[0], p[1])
    if horizontal > bounds.max_horizontal_m:
        return PoseRejection(
            "far",
            f"{horizontal / 1000.0:.6g} km from the fleet origin "
            f"(bound {bounds.max_horizontal_m / 1000.0:g} km)",
        )
    if abs(p[2]) > bounds.max_down_m:
        return PoseRejection(
            "far", f"down {p[2]:.6g} m from the fleet origin (bound ±{bounds.max_down_m:g} m)"
        )
    speed = math.hypot(*v)
    if speed > bounds.max_speed_mps:
        return PoseRejection("speed", f"speed {speed:.6g} m/s (bound {bounds.max_speed_mps:g} m/s)")
    if fleet_newest_t_s is not None and math.isfinite(fleet_newest_t_s):
        ahead = t - fleet_newest_t_s
        if ahead > bounds.max_ahead_s:
            return PoseRejection(
                "time",
                f"t = {t:.6g} s is {ahead:.6g} s ahead of the fleet's newest pose "
                f"(bound {bounds.max_ahead_s:g} s)",
            )
    if step_t_s is not None and math.isfinite(step_t_s):
        behind = step_t_s - t
        if behind > bounds.max_behind_s:
            return PoseRejection(
                "time",
                f"t = {t:.6g} s is {behind:.6g} s behind the step at {step_t_s:.6g} s "
                f"(bound {bounds.max_behind_s:g} s)",
            )
    return None
