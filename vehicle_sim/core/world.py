"""The simulated world: N vehicles, M vessels and the vehicles' range sensors, stepped with Δt.

Pure (docs/design.md §1): the world state is an immutable value; :func:`step_world` advances it by
one physics step given each vehicle's :class:`~vehicle_sim.core.autopilot.Demand` (held over the
step), batched over vehicles — no Python loop over vehicles on the hot path. Positions are in
the fleet NED frame about the scenario origin; each vehicle's home (its local origin) is a fleet
NED point, and the ground under it is at the home's down coordinate.

Vehicle models:

- ``unicycle``: the paper's eq. (1) (``vehicle_sim.core.kinematics``) for RATES demands. For the
  autopilot's own navigation (takeoff, LAND, RTL, holds: VELOCITY demands) it moves at the
  demanded NED velocity (norm capped at the surge limit) and turns at the demanded yaw rate about
  the NED down axis, keeping roll and pitch — eq. (1) has no hover or climb-in-place, so this is
  the autopilot's simplification, never used while a companion flies it with rates.
- ``multirotor``: ``vehicle_sim.core.multirotor`` (NED velocity + yaw rate with a lag).

Ranges (eq. 4) are measured by :func:`measure` from the true positions at a measurement step,
with the epoch's draws passed in (``range_sensor.draw_sensor_epoch``), so a seed gives the batch
runner's noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from estimator.core.frames import GeodeticOrigin, geodetic_to_ned
from estimator.core.rotation import euler_to_rotation, rotation_to_euler
from estimator.core.scenario import Scenario, VesselConfig, initial_tracker_states
from estimator.core.types import FloatArray, IntArray, as_finite
from vehicle_sim.core.autopilot import Demand, DemandKind
from vehicle_sim.core.kinematics import UnicycleLimits, unicycle_step
from vehicle_sim.core.multirotor import MultirotorParams, multirotor_step
from vehicle_sim.core.range_sensor import RangeSensorParams, measure_ranges
from vehicle_sim.core.vessel import (
    ConstantVelocityVessel,
    SinusoidVessel,
    VesselSpec,
    WaypointVessel,
    vessel_state_at,
    vessel_states,
)

__all__ = [
    "HOME_SPACING_M",
    "VehicleModel",
    "VesselTrack",
    "WorldConfig",
    "WorldState",
    "body_rates_between",
    "build_world",
    "demands_to_arrays",
    "home_line_ned_m",
    "interpolate_position",
    "measure",
    "step_world",
    "truth_record",
    "vessel_from_config",
    "vessel_track",
]

VehicleModel = Literal["unicycle", "multirotor"]

#: Distance between neighbouring homes on the home line (east), m.
HOME_SPACING_M = 5.0


def vessel_from_config(config: VesselConfig) -> VesselSpec:
    """The motion model of a scenario's vessel entry."""
    if config.kind == "sinusoid":
        return SinusoidVessel(
            offset_ned_m=config.offset_ned_m,
            amplitude_ned_m=config.amplitude_ned_m,
            angular_rate_rad_s=config.angular_rate_rad_s,
            velocity_ned_mps=config.velocity_ned_mps,
        )
    if config.kind == "waypoints":
        return WaypointVessel(
            waypoints_ned_m=config.waypoints_ned_m, speed_mps=config.speed_mps, loop=config.loop
        )
    return ConstantVelocityVessel(
        initial_position_ned_m=config.offset_ned_m,
        initial_velocity_ned_mps=config.velocity_ned_mps,
        process_noise_q_tilde=config.process_noise_q_tilde,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class VesselTrack:
    """The vessels' truth: deterministic kinds evaluated on demand; random (eq. 2) kinds
    precomputed on the step grid ``k·Δt``, k = 0…K (constant velocity beyond it).

    Attributes
    ----------
    vessels : tuple of VesselSpec, length M
    dt_s : float
    precomputed_position_ned_m, precomputed_velocity_ned_mps : FloatArray, shape (K+1, M, 3)
        Rows for every vessel (deterministic ones too, unused); empty (0, M, 3) if none random.
    """

    vessels: tuple[VesselSpec, ...]
    dt_s: float
    precomputed_position_ned_m: FloatArray
    precomputed_velocity_ned_mps: FloatArray

    def state_at(self, k: int, t_s: float) -> tuple[FloatArray, FloatArray]:
        """Positions and velocities (M, 3) of all vessels at step ``k`` (time ``t_s``)."""
        m = len(self.vessels)
        random = np.array([isinstance(v, ConstantVelocityVessel) for v in self.vessels])
        position = np.zeros((m, 3))
        velocity = np.zeros((m, 3))
        if not random.all():
            deterministic = [v for v in self.vessels if not isinstance(v, ConstantVelocityVessel)]
            p, v = vessel_state_at(deterministic, t_s)
            position[~random], velocity[~random] = p, v
        if random.any():
            rows = self.precomputed_position_ned_m.shape[0]
            index = min(max(k, 0), rows - 1)
            extra = (t_s - index * self.dt_s) if k >= rows else 0.0
            velocity[random] = self.precomputed_velocity_ned_mps[index, random]
            position[random] = (
                self.precomputed_position_ned_m[index, random] + velocity[random] * extra
            )
        return position, velocity


def vessel_track(
    vessels: Sequence[VesselSpec], *, dt_s: float, steps: int, rng: np.random.Generator
) -> VesselTrack:
    """Build a :class:`VesselTrack`, sampling random vessels on ``k·Δt`` for k = 0…steps."""
    m = len(vessels)
    if any(isinstance(v, ConstantVelocityVessel) for v in vessels):
        grid = np.arange(steps + 1, dtype=np.float64) * dt_s
        pos, vel = vessel_states(list(vessels), grid, rng)
    else:
        pos, vel = np.zeros((0, m, 3)), np.zeros((0, m, 3))
    return VesselTrack(
        vessels=tuple(vessels),
        dt_s=dt_s,
        precomputed_position_ned_m=pos,
        precomputed_velocity_ned_mps=vel,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldConfig:
    """Static description of a world.

    Attributes
    ----------
    dt_s : float
        Filter/world step Δt, s.
    substeps : int
        Physics substeps per step (the demand is held over all of them).
    vehicle_model : "unicycle" or "multirotor"
    origin : GeodeticOrigin
        Fleet frame origin.
    sysids : tuple of int, length N
    home_ned_m : FloatArray, shape (N, 3)
        Each vehicle's home (its local origin) in the fleet frame.
    vessel_ids : tuple of int, length M
    track : VesselTrack
    """

    dt_s: float
    substeps: int = 1
    vehicle_model: VehicleModel
    origin: GeodeticOrigin
    sysids: tuple[int, ...]
    home_ned_m: FloatArray
    vessel_ids: tuple[int, ...]
    track: VesselTrack = field(repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"dt_s must be > 0, got {self.dt_s!r}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps!r}")
        if self.vehicle_model not in ("unicycle", "multirotor"):
            raise ValueError(
                f"vehicle_model must be unicycle or multirotor, got {self.vehicle_model!r}"
            )
        home = as_finite("home_ned_m", self.home_ned_m)
        if home.shape != (len(self.sysids), 3):
            raise ValueError(
                f"home_ned_m must have shape ({len(self.sysids)}, 3), got {home.shape}"
            )
        if len(self.vessel_ids) != len(self.track.vessels):
            raise ValueError("vessel_ids must have one id per vessel")

    @property
    def vehicles(self) -> int:
        """N."""
        return len(self.sysids)


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldState:
    """The world at step ``k`` (t = k·Δt).

    Attributes
    ----------
    k : int
    t_s : float
    position_ned_m : FloatArray, shape (N, 3)
    velocity_ned_mps : FloatArray, shape (N, 3)
    rotation : FloatArray, shape (N, 3, 3)
        Attitude body FRD → NED.
    vessel_position_ned_m, vessel_velocity_ned_mps : FloatArray, shape (M, 3)
    """

    k: int
    t_s: float
    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    rotation: FloatArray
    vessel_position_ned_m: FloatArray
    vessel_velocity_ned_mps: FloatArray

    @property
    def attitude_rad(self) -> FloatArray:
        """ZYX Euler angles [φ, θ, ψ] (N, 3)."""
        return rotation_to_euler(self.rotation)


def home_line_ned_m(
    home_lat_lon_alt: tuple[float, float, float] | None, origin: GeodeticOrigin, vehicles: int
) -> FloatArray:
    """Homes on a line east of ``home_lat_lon_alt`` (default: the origin), HOME_SPACING_M apart."""
    if home_lat_lon_alt is None:
        first = np.zeros(3)
    else:
        lat, lon, alt = home_lat_lon_alt
        first = geodetic_to_ned(lat, lon, alt, origin)
    offsets = np.zeros((vehicles, 3))
    offsets[:, 1] = HOME_SPACING_M * np.arange(vehicles)
    result: FloatArray = first + offsets
    return result


def build_world(
    scenario: Scenario,
    *,
    vehicles: int,
    vehicle_model: VehicleModel,
    airborne: bool,
    home_ned_m: FloatArray,
    vessel_rng: np.random.Generator,
    steps: int | None = None,
    substeps: int = 1,
) -> tuple[WorldConfig, WorldState]:
    """The world of ``scenario`` with ``vehicles`` UAVs (sysids 1…N).

    ``airborne``: the scenario's ``paper_safe`` initial states (docs/design.md §3); otherwise every
    vehicle sits at its home. Random vessels are sampled on ``steps`` steps (default: the
    scenario's).
    """
    if vehicles < 1:
        raise ValueError(f"vehicles must be >= 1, got {vehicles!r}")
    home = as_finite("home_ned_m", home_ned_m)
    specs = tuple(vessel_from_config(v) for v in scenario.vessels)
    track = vessel_track(
        specs, dt_s=scenario.dt_s, steps=scenario.steps if steps is None else steps, rng=vessel_rng
    )
    config = WorldConfig(
        dt_s=scenario.dt_s,
        substeps=substeps,
        vehicle_model=vehicle_model,
        origin=scenario.origin,
        sysids=tuple(range(1, vehicles + 1)),
        home_ned_m=home,
        vessel_ids=tuple(v.id for v in scenario.vessels),
        track=track,
    )
    if airborne:
        fleet = replace(scenario, trackers=vehicles, tracker_states=scenario.tracker_states)
        position, euler, _gamma = initial_tracker_states(fleet, "paper_safe")
    else:
        position = home.copy()
        euler = np.zeros((vehicles, 3))
    vessel_p, vessel_v = track.state_at(0, 0.0)
    state = WorldState(
        k=0,
        t_s=0.0,
        position_ned_m=np.asarray(position, dtype=np.float64),
        velocity_ned_mps=np.zeros((vehicles, 3)),
        rotation=euler_to_rotation(euler),
        vessel_position_ned_m=vessel_p,
        vessel_velocity_ned_mps=vessel_v,
    )
    return config, state


@dataclass(frozen=True, slots=True)
class DemandArrays:
    """The demands of all vehicles as arrays: kind (N,), u (N,4), velocity (N,3), yaw rate (N,)."""

    kind: IntArray
    u: FloatArray
    velocity_ned_mps: FloatArray
    yaw_rate_rad_s: FloatArray


def demands_to_arrays(demands: Sequence[Demand]) -> DemandArrays:
    """Stack per-vehicle demands for :func:`step_world`."""
    return DemandArrays(
        kind=np.array([int(d.kind) for d in demands], dtype=np.int64),
        u=np.array([d.u for d in demands], dtype=np.float64).reshape(-1, 4),
        velocity_ned_mps=np.array([d.velocity_ned_mps for d in demands], dtype=np.float64).reshape(
            -1, 3
        ),
        yaw_rate_rad_s=np.array([d.yaw_rate_rad_s for d in demands], dtype=np.float64),
    )


def _yaw_rotation(angle_rad: FloatArray) -> FloatArray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out = np.zeros((*angle_rad.shape, 3, 3))
    out[..., 0, 0], out[..., 0, 1] = c, -s
    out[..., 1, 0], out[..., 1, 1] = s, c
    out[..., 2, 2] = 1.0
    return out


def _clip_norm(vectors: FloatArray, limit: FloatArray) -> FloatArray:
    norm = np.linalg.norm(vectors, axis=-1)
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-12), 1.0)
    result: FloatArray = vectors * scale[..., None]
    return result


def _physics_step(
    config: WorldConfig,
    position: FloatArray,
    velocity: FloatArray,
    rotation: FloatArray,
    demands: DemandArrays,
    limits: Sequence[UnicycleLimits],
    multirotor: Sequence[MultirotorParams],
    dt: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    kind = demands.kind
    n = config.vehicles
    new_position = position.copy()
    new_velocity = np.zeros_like(velocity)
    new_rotation = rotation.copy()
    ground_down = config.home_ned_m[:, 2]
    if config.vehicle_model == "unicycle":
        u_min = np.array([lim.u_min for lim in limits], dtype=np.float64).reshape(n, 4)
        u_max = np.array([lim.u_max for lim in limits], dtype=np.float64).reshape(n, 4)
        u = np.clip(demands.u, u_min, u_max)
        # u is saturated per vehicle above; these wide limits only satisfy the signature.
        wide = UnicycleLimits(
            u_min=tuple(float(x) for x in u_min.min(axis=0)),  # type: ignore[arg-type]
            u_max=tuple(float(x) for x in u_max.max(axis=0)),  # type: ignore[arg-type]
        )
        p_rates, r_rates = unicycle_step(position, rotation, u, dt, wide)
        rates = kind == DemandKind.RATES
        # Autopilot navigation: NED velocity capped at the surge limit, yaw about NED down.
        v_cmd = _clip_norm(demands.velocity_ned_mps, np.abs(u_max[:, 0]))
        p_vel = position + v_cmd * dt
        r_vel = _yaw_rotation(demands.yaw_rate_rad_s * dt) @ rotation
        vel = kind == DemandKind.VELOCITY
        new_position = np.where(rates[:, None], p_rates, np.where(vel[:, None], p_vel, position))
        new_rotation = np.where(
            rates[:, None, None], r_rates, np.where(vel[:, None, None], r_vel, rotation)
        )
        new_velocity = (new_position - position) / dt
    else:
        yaw = rotation_to_euler(rotation)[:, 2]
        groups: dict[MultirotorParams, list[int]] = {}
        for i, params in enumerate(multirotor):
            groups.setdefault(params, []).append(i)
        p_mr = np.empty_like(position)
        v_mr = np.empty_like(velocity)
        euler_mr = np.empty((n, 3))
        for params, members in groups.items():
            idx = np.asarray(members)
            step = multirotor_step(
                position[idx],
                velocity[idx],
                yaw[idx],
                demands.velocity_ned_mps[idx],
                demands.yaw_rate_rad_s[idx],
                dt,
                params,
            )
            p_mr[idx], v_mr[idx] = step.position_ned_m, step.velocity_ned_mps
            euler_mr[idx] = np.stack([step.roll_rad, step.pitch_rad, step.yaw_rad], axis=-1)
        flying = kind != DemandKind.GROUND
        new_position = np.where(flying[:, None], p_mr, position)
        new_velocity = np.where(flying[:, None], v_mr, 0.0)
        new_rotation = np.where(flying[:, None, None], euler_to_rotation(euler_mr), rotation)
    # On the ground: on the floor, at rest, level with the same heading.
    ground = kind == DemandKind.GROUND
    if ground.any():
        yaw_now = rotation_to_euler(rotation)[:, 2]
        level = _yaw_rotation(yaw_now)
        new_position = np.where(
            ground[:, None],
            np.concatenate([position[:, :2], ground_down[:, None]], axis=1),
            new_position,
        )
        new_velocity = np.where(ground[:, None], 0.0, new_velocity)
        new_rotation = np.where(ground[:, None, None], level, new_rotation)
    # The ground is a floor for everyone (down ≤ ground).
    below = new_position[:, 2] > ground_down
    if below.any():
        new_position[below, 2] = ground_down[below]
        new_velocity[below, 2] = np.minimum(new_velocity[below, 2], 0.0)
    return new_position, new_velocity, new_rotation


def step_world(
    state: WorldState,
    config: WorldConfig,
    demands: DemandArrays,
    *,
    limits: Sequence[UnicycleLimits],
    multirotor: Sequence[MultirotorParams],
) -> WorldState:
    """Advance the world from step k to k+1 with the demands held over Δt.

    Parameters
    ----------
    state : WorldState
    config : WorldConfig
    demands : DemandArrays
        One demand per vehicle (see :func:`demands_to_arrays`).
    limits : sequence of UnicycleLimits, length N
        Per-vehicle saturation of eq. (1) (from each vehicle's parameters).
    multirotor : sequence of MultirotorParams, length N

    Returns
    -------
    WorldState
        At k+1, t = (k+1)·Δt; vessels evaluated there.
    """
    n = config.vehicles
    if demands.kind.shape != (n,) or len(limits) != n or len(multirotor) != n:
        raise ValueError(f"demands, limits and multirotor need one entry per vehicle ({n})")
    as_finite("demands.u", demands.u)
    as_finite("demands.velocity_ned_mps", demands.velocity_ned_mps)
    as_finite("demands.yaw_rate_rad_s", demands.yaw_rate_rad_s)
    position, velocity, rotation = state.position_ned_m, state.velocity_ned_mps, state.rotation
    h = config.dt_s / config.substeps
    for _ in range(config.substeps):
        position, velocity, rotation = _physics_step(
            config, position, velocity, rotation, demands, limits, multirotor, h
        )
    k = state.k + 1
    t_s = k * config.dt_s
    vessel_p, vessel_v = config.track.state_at(k, t_s)
    return WorldState(
        k=k,
        t_s=t_s,
        position_ned_m=position,
        velocity_ned_mps=velocity,
        rotation=rotation,
        vessel_position_ned_m=vessel_p,
        vessel_velocity_ned_mps=vessel_v,
    )


def body_rates_between(
    rotation_before: ArrayLike, rotation_after: ArrayLike, dt_s: float
) -> FloatArray:
    """Body rates ω (..., 3) that turn ``rotation_before`` into ``rotation_after`` in ``dt_s``.

    ``ω = log(R₀ᵀ R₁)^∨ / Δt`` (the inverse of the exponential map used to integrate
    Ṙ = R S(ω)), from the skew part: ``vee((M − Mᵀ)/2) = sin θ · axis``.
    """
    r0 = as_finite("rotation_before", rotation_before)
    r1 = as_finite("rotation_after", rotation_after)
    m = np.swapaxes(r0, -1, -2) @ r1
    s = 0.5 * (m - np.swapaxes(m, -1, -2))
    v = np.stack([s[..., 2, 1], s[..., 0, 2], s[..., 1, 0]], axis=-1)
    sin_theta = np.linalg.norm(v, axis=-1)
    cos_theta = 0.5 * (np.trace(m, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(sin_theta, cos_theta)
    scale = np.where(sin_theta > 1e-12, theta / np.maximum(sin_theta, 1e-300), 1.0)
    result: FloatArray = v * (scale / dt_s)[..., None]
    return result


def interpolate_position(
    t_s: float,
    pose_t_s: ArrayLike,
    pose_position_ned_m: ArrayLike,
    pose_velocity_ned_mps: ArrayLike,
    *,
    max_extrapolation_s: float,
) -> FloatArray | None:
    """A vehicle's position at ``t_s`` from its received poses (``--targets-only``).

    Linear interpolation between the two poses around ``t_s``; past the newest pose, constant-
    velocity extrapolation up to ``max_extrapolation_s``; None when ``t_s`` is before the oldest
    pose or too far past the newest.

    Parameters
    ----------
    t_s : float
    pose_t_s : array_like, shape (K,)
        Pose times (any order), s.
    pose_position_ned_m, pose_velocity_ned_mps : array_like, shape (K, 3)
    max_extrapolation_s : float

    Returns
    -------
    FloatArray, shape (3,), or None
    """
    times = as_finite("pose_t_s", pose_t_s)
    positions = as_finite("pose_position_ned_m", pose_position_ned_m)
    velocities = as_finite("pose_velocity_ned_mps", pose_velocity_ned_mps)
    if times.ndim != 1 or positions.shape != (times.size, 3) or velocities.shape != positions.shape:
        raise ValueError("pose arrays must have shapes (K,), (K, 3), (K, 3)")
    if times.size == 0:
        return None
    order = np.argsort(times, kind="stable")
    times, positions, velocities = times[order], positions[order], velocities[order]
    if t_s < times[0] - 1e-9:
        return None
    if t_s >= times[-1]:
        ahead = t_s - times[-1]
        if ahead > max_extrapolation_s + 1e-9:
            return None
        result: FloatArray = positions[-1] + velocities[-1] * ahead
        return result
    j = int(np.searchsorted(times, t_s, side="right"))
    t0, t1 = times[j - 1], times[j]
    w = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
    interpolated: FloatArray = (1.0 - w) * positions[j - 1] + w * positions[j]
    return interpolated


def measure(
    state: WorldState,
    noise: ArrayLike,
    uniform: ArrayLike,
    params: Sequence[RangeSensorParams],
    outlier: ArrayLike | None = None,
) -> FloatArray:
    """Ranges (N, M) of eq. (4) from the true positions at this step (NaN = no measurement).

    ``noise``/``uniform`` are one epoch's (N, M) draws; ``params`` each vehicle's sensor;
    ``outlier`` the epoch's (N, M, 2) multipath draws (``range_sensor.draw_outlier_epochs``).
    """
    z = as_finite("noise", noise)
    u = as_finite("uniform", uniform)
    n = state.position_ned_m.shape[0]
    if len(params) != n:
        raise ValueError(f"params needs one entry per vehicle ({n})")
    if all(p == params[0] for p in params):
        return measure_ranges(
            state.position_ned_m, state.vessel_position_ned_m, z, u, params[0], outlier
        )
    o = None if outlier is None else as_finite("outlier", outlier)
    rows = [
        measure_ranges(
            state.position_ned_m[i : i + 1],
            state.vessel_position_ned_m,
            z[i : i + 1],
            u[i : i + 1],
            p,
            None if o is None else o[i : i + 1],
        )[0]
        for i, p in enumerate(params)
    ]
    result: FloatArray = np.stack(rows)
    return result


def truth_record(state: WorldState, config: WorldConfig) -> dict[str, Any]:
    """One line of ``truth.jsonl`` (docs/design.md §6) for this step."""
    attitude = state.attitude_rad
    return {
        "t_s": round(state.t_s, 9),
        "k": state.k,
        "targets": [
            {
                "id": vid,
                "position_ned_m": state.vessel_position_ned_m[j].tolist(),
                "velocity_ned_mps": state.vessel_velocity_ned_mps[j].tolist(),
            }
            for j, vid in enumerate(config.vessel_ids)
        ],
        "vehicles": [
            {
                "sysid": sysid,
                "position_ned_m": state.position_ned_m[i].tolist(),
                "velocity_ned_mps": state.velocity_ned_mps[i].tolist(),
                "attitude_rad": attitude[i].tolist(),
            }
            for i, sysid in enumerate(config.sysids)
        ],
    }
