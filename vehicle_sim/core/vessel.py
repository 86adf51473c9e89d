"""Target vessels (ground truth) in the fleet NED frame.

Three data-driven kinds, so a scenario file can describe vessels:

- :class:`SinusoidVessel`: ``q(t) = offset + amplitude · sin(ω t) + velocity · t``. The paper's
  Section IV cases, eqs. (18) and (19), are instances (:func:`paper_case_vessels`); the paper's
  (x, y, h) convert to NED as (x, y, −h), and h = 0 for all its vessels.
- :class:`WaypointVessel`: straight legs between waypoints at constant speed.
- :class:`ConstantVelocityVessel`: the paper's target model, eq. (2), a white-noise-acceleration
  particle sampled exactly on a uniform time grid from a seeded generator.

:func:`vessel_states` evaluates any mix on a time grid; :func:`vessel_state_at` evaluates the
deterministic kinds at one time (a real-time simulator calls it each tick; it precomputes
constant-velocity vessels once on its grid with :func:`vessel_states` and indexes them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from estimator.core.types import FloatArray, as_finite

__all__ = [
    "ConstantVelocityVessel",
    "SinusoidVessel",
    "VesselSpec",
    "WaypointVessel",
    "paper_case_vessels",
    "vessel_state_at",
    "vessel_states",
]

Vector3 = tuple[float, float, float]

# Relative tolerance on the spacing of a "uniform" time grid.
_GRID_RTOL = 1e-9


def _check_vector3(name: str, value: object) -> None:
    if not isinstance(value, tuple) or len(value) != 3:
        raise ValueError(f"{name} must be a tuple of 3 numbers, got {value!r}")
    if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value):
        raise ValueError(f"{name} must be a tuple of 3 numbers, got {value!r}")
    if not all(math.isfinite(x) for x in value):
        raise ValueError(f"{name} must be finite, got {value!r}")


def _check_number(name: str, value: object) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True, slots=True, kw_only=True)
class SinusoidVessel:
    """``q(t) = offset + amplitude · sin(ω t) + velocity · t`` (NED, m).

    Parameters
    ----------
    offset_ned_m : tuple of 3 floats
        Position at t = 0, m.
    amplitude_ned_m : tuple of 3 floats
        Amplitude of the sinusoid per axis, m.
    angular_rate_rad_s : float
        ω, rad/s.
    velocity_ned_mps : tuple of 3 floats
        Constant drift velocity, m/s.
    """

    offset_ned_m: Vector3
    amplitude_ned_m: Vector3
    angular_rate_rad_s: float
    velocity_ned_mps: Vector3

    def __post_init__(self) -> None:
        _check_vector3("offset_ned_m", self.offset_ned_m)
        _check_vector3("amplitude_ned_m", self.amplitude_ned_m)
        _check_number("angular_rate_rad_s", self.angular_rate_rad_s)
        _check_vector3("velocity_ned_mps", self.velocity_ned_mps)


@dataclass(frozen=True, slots=True, kw_only=True)
class WaypointVessel:
    """Straight legs between waypoints at constant speed, starting at the first one at t = 0.

    Without ``loop`` the vessel stops at the last waypoint (velocity 0 from then on); with
    ``loop`` it returns to the first waypoint along a closing leg and repeats. Before t = 0 it
    waits at the first waypoint (without loop).

    Parameters
    ----------
    waypoints_ned_m : tuple of (north, east, down) tuples
        At least one waypoint, m.
    speed_mps : float
        Speed along the legs (> 0), m/s.
    loop : bool
        Repeat the route.
    """

    waypoints_ned_m: tuple[Vector3, ...]
    speed_mps: float
    loop: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.waypoints_ned_m, tuple) or len(self.waypoints_ned_m) < 1:
            raise ValueError("waypoints_ned_m must be a non-empty tuple of (n, e, d) tuples")
        for index, waypoint in enumerate(self.waypoints_ned_m):
            _check_vector3(f"waypoints_ned_m[{index}]", waypoint)
        if _check_number("speed_mps", self.speed_mps) <= 0.0:
            raise ValueError(f"speed_mps must be > 0, got {self.speed_mps!r}")
        if not isinstance(self.loop, bool):
            raise ValueError(f"loop must be a bool, got {self.loop!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class ConstantVelocityVessel:
    """Eq. (2): constant velocity driven by white-noise acceleration of intensity q̃.

    Sampled exactly on a uniform grid of step Δt: per horizontal axis,
    ``[x, v]⁺ = [[1, Δt], [0, 1]] [x, v] + w`` with ``w ~ N(0, q̃ [[Δt³/3, Δt²/2], [Δt²/2, Δt]])``
    (the design's Q, docs/design.md §3). The down axis carries no noise (a surface vessel stays on
    its plane; use ``initial_position_ned_m[2] = 0`` and ``initial_velocity_ned_mps[2] = 0`` for
    z = 0). The initial state is the state at the grid's first time.

    Parameters
    ----------
    initial_position_ned_m : tuple of 3 floats
    initial_velocity_ned_mps : tuple of 3 floats
    process_noise_q_tilde : float
        q̃ ≥ 0, m²/s³ (0 gives an exactly constant velocity).
    """

    initial_position_ned_m: Vector3
    initial_velocity_ned_mps: Vector3
    process_noise_q_tilde: float

    def __post_init__(self) -> None:
        _check_vector3("initial_position_ned_m", self.initial_position_ned_m)
        _check_vector3("initial_velocity_ned_mps", self.initial_velocity_ned_mps)
        if _check_number("process_noise_q_tilde", self.process_noise_q_tilde) < 0.0:
            raise ValueError(
                f"process_noise_q_tilde must be >= 0, got {self.process_noise_q_tilde!r}"
            )


VesselSpec = SinusoidVessel | WaypointVessel | ConstantVelocityVessel


def paper_case_vessels(case: Literal["sync", "spread"]) -> tuple[SinusoidVessel, ...]:
    """The three vessels of Section IV in NED: eq. (18) ("sync") or eq. (19) ("spread").

    Eq. (18): q₁ = [30 s(0.01t), 0.1t, 0], q₂ = [30 s(0.01t) + 10, 0.1t + 10, 0],
    q₃ = [30 s(0.01t) − 10, 0.1t + 10, 0]. Eq. (19): q₁ = [30 s(0.01t), −0.1t, 0],
    q₂ = [20 s(0.01t) + 10, 0.15t + 10, 0], q₃ = [−30 s(0.01t) − 10, 0.1t + 10, 0]
    (s = sin; height 0 ↔ down 0).
    """
    w = 0.01
    if case == "sync":
        return (
            SinusoidVessel(
                offset_ned_m=(0.0, 0.0, 0.0),
                amplitude_ned_m=(30.0, 0.0, 0.0),
                angular_rate_rad_s=w,
                velocity_ned_mps=(0.0, 0.1, 0.0),
            ),
            SinusoidVessel(
                offset_ned_m=(10.0, 10.0, 0.0),
                amplitude_ned_m=(30.0, 0.0, 0.0),
                angular_rate_rad_s=w,
                velocity_ned_mps=(0.0, 0.1, 0.0),
            ),
            SinusoidVessel(
                offset_ned_m=(-10.0, 10.0, 0.0),
                amplitude_ned_m=(30.0, 0.0, 0.0),
                angular_rate_rad_s=w,
                velocity_ned_mps=(0.0, 0.1, 0.0),
            ),
        )
    if case == "spread":
        return (
            SinusoidVessel(
                offset_ned_m=(0.0, 0.0, 0.0),
                amplitude_ned_m=(30.0, 0.0, 0.0),
                angular_rate_rad_s=w,
                velocity_ned_mps=(0.0, -0.1, 0.0),
            ),
            SinusoidVessel(
                offset_ned_m=(10.0, 10.0, 0.0),
                amplitude_ned_m=(20.0, 0.0, 0.0),
                angular_rate_rad_s=w,
                velocity_ned_mps=(0.0, 0.15, 0.0),
            ),
            SinusoidVessel(
                offset_ned_m=(-10.0, 10.0, 0.0),
                amplitude_ned_m=(-30.0, 0.0, 0.0),
                angular_rate_rad_s=w,
                velocity_ned_mps=(0.0, 0.1, 0.0),
            ),
        )
    raise ValueError(f"case must be 'sync' or 'spread', got {case!r}")


def _sinusoid(vessel: SinusoidVessel, t: FloatArray) -> tuple[FloatArray, FloatArray]:
    offset = np.asarray(vessel.offset_ned_m, dtype=np.float64)
    amplitude = np.asarray(vessel.amplitude_ned_m, dtype=np.float64)
    drift = np.asarray(vessel.velocity_ned_mps, dtype=np.float64)
    w = vessel.angular_rate_rad_s
    phase = w * t[:, None]
    position: FloatArray = offset + amplitude * np.sin(phase) + drift * t[:, None]
    velocity: FloatArray = amplitude * w * np.cos(phase) + drift
    return position, velocity


def _waypoints(vessel: WaypointVessel, t: FloatArray) -> tuple[FloatArray, FloatArray]:
    points = np.asarray(vessel.waypoints_ned_m, dtype=np.float64)
    if vessel.loop:
        points = np.concatenate([points, points[:1]], axis=0)
    legs = np.diff(points, axis=0)
    lengths = np.linalg.norm(legs, axis=-1)
    keep = lengths > 0.0  # zero-length legs (repeated waypoints) have no direction
    starts, legs, lengths = points[:-1][keep], legs[keep], lengths[keep]
    if lengths.size == 0:
        stationary = np.broadcast_to(points[0], (t.size, 3)).copy()
        return stationary, np.zeros((t.size, 3), dtype=np.float64)
    directions = legs / lengths[:, None]
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    total = float(cumulative[-1])
    distance = vessel.speed_mps * t
    if vessel.loop:
        distance = np.mod(distance, total)
        moving = np.ones(t.shape, dtype=np.bool_)
    else:
        moving = (distance >= 0.0) & (distance < total)
        distance = np.clip(distance, 0.0, total)
    leg = np.clip(np.searchsorted(cumulative, distance, side="right") - 1, 0, lengths.size - 1)
    along = distance - cumulative[leg]
    position: FloatArray = starts[leg] + directions[leg] * along[:, None]
    velocity: FloatArray = np.where(moving[:, None], directions[leg] * vessel.speed_mps, 0.0)
    return position, velocity


def _constant_velocity(
    vessel: ConstantVelocityVessel, t: FloatArray, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    n = t.size
    x0 = np.asarray(vessel.initial_position_ned_m, dtype=np.float64)
    v0 = np.asarray(vessel.initial_velocity_ned_mps, dtype=np.float64)
    dt = float(t[1] - t[0]) if n > 1 else 0.0
    # Cholesky factor of q̃·[[Δt³/3, Δt²/2], [Δt²/2, Δt]].
    sq = math.sqrt(vessel.process_noise_q_tilde)
    l11 = sq * math.sqrt(dt**3 / 3.0)
    l21 = sq * math.sqrt(3.0 * dt) / 2.0
    l22 = sq * math.sqrt(dt) / 2.0
    z = rng.standard_normal((max(n - 1, 0), 2, 2))  # (step, north/east, [position, velocity])
    w_position = l11 * z[..., 0]
    w_velocity = l21 * z[..., 0] + l22 * z[..., 1]
    velocity = np.empty((n, 3), dtype=np.float64)
    velocity[:] = v0
    velocity[1:, :2] += np.cumsum(w_velocity, axis=0)
    position = np.empty((n, 3), dtype=np.float64)
    position[0] = x0
    increments = velocity[:-1] * dt
    increments[:, :2] += w_position
    position[1:] = x0 + np.cumsum(increments, axis=0)
    return position, velocity


def vessel_states(
    vessels: Sequence[VesselSpec], t_s: ArrayLike, rng: np.random.Generator | None
) -> tuple[FloatArray, FloatArray]:
    """Positions and velocities of every vessel on a time grid (vectorised over t).

    Constant-velocity vessels need ``rng`` and a uniform, increasing grid; each of them, in
    vessel order, draws ``rng.standard_normal((T − 1, 2, 2))``. The other kinds ignore ``rng``.

    Parameters
    ----------
    vessels : sequence of VesselSpec, length M
    t_s : array_like, shape (T,)
        Fleet times, s.
    rng : numpy.random.Generator or None

    Returns
    -------
    position_ned_m : FloatArray, shape (T, M, 3)
    velocity_ned_mps : FloatArray, shape (T, M, 3)

    Raises
    ------
    ValueError
        A constant-velocity vessel without ``rng`` or on a non-uniform grid.
    """
    t = as_finite("t_s", t_s)
    if t.ndim != 1:
        raise ValueError(f"t_s must be one-dimensional, got shape {t.shape}")
    has_cv = any(isinstance(v, ConstantVelocityVessel) for v in vessels)
    if has_cv:
        if rng is None:
            raise ValueError("a ConstantVelocityVessel needs rng (a seeded np.random.Generator)")
        if t.size > 1:
            steps = np.diff(t)
            dt = steps[0]
            if dt <= 0.0 or not np.allclose(steps, dt, rtol=_GRID_RTOL, atol=0.0):
                raise ValueError(
                    "a ConstantVelocityVessel needs a uniform, increasing t_s grid"
                    " (sampled exactly at that step)"
                )
    positions = np.empty((t.size, len(vessels), 3), dtype=np.float64)
    velocities = np.empty((t.size, len(vessels), 3), dtype=np.float64)
    for j, vessel in enumerate(vessels):
        if isinstance(vessel, SinusoidVessel):
            p, v = _sinusoid(vessel, t)
        elif isinstance(vessel, WaypointVessel):
            p, v = _waypoints(vessel, t)
        elif isinstance(vessel, ConstantVelocityVessel):
            assert rng is not None  # checked above
            p, v = _constant_velocity(vessel, t, rng)
        else:
            raise ValueError(f"unknown vessel type {type(vessel).__name__}")
        positions[:, j] = p
        velocities[:, j] = v
    return positions, velocities


def vessel_state_at(vessels: Sequence[VesselSpec], t_s: float) -> tuple[FloatArray, FloatArray]:
    """Positions and velocities of deterministic vessels at one time.

    Constant-velocity vessels are random processes: a real-time simulator precomputes them on
    its tick grid with :func:`vessel_states` and indexes that; passing one here raises.

    Parameters
    ----------
    vessels : sequence of SinusoidVessel or WaypointVessel, length M
    t_s : float
        Fleet time, s.

    Returns
    -------
    position_ned_m : FloatArray, shape (M, 3)
    velocity_ned_mps : FloatArray, shape (M, 3)
    """
    if any(isinstance(v, ConstantVelocityVessel) for v in vessels):
        raise ValueError(
            "vessel_state_at cannot sample a ConstantVelocityVessel; precompute it on the time"
            " grid with vessel_states(vessels, t_grid, rng)"
        )
    t = as_finite("t_s", t_s)
    if t.ndim != 0:
        raise ValueError(f"t_s must be a scalar, got shape {t.shape}")
    positions, velocities = vessel_states(vessels, t.reshape(1), None)
    return positions[0], velocities[0]
