"""A multirotor following NED velocity setpoints: the velocity path real copters use.

ArduCopter GUIDED and PX4 OFFBOARD take a NED velocity (plus yaw rate) setpoint; this model
follows it like a tuned velocity loop: the setpoint is clipped to the speed limits (horizontal
norm and vertical separately), the velocity relaxes toward it with a first-order lag of time
constant τ, the resulting acceleration is clipped by norm, and the yaw rate is clipped. It also
reports the roll and pitch a multirotor needs to produce the horizontal acceleration.

Tilt sign convention (body FRD, ZYX Euler angles, docs/design.md §2): positive pitch is nose up and
positive roll is right wing down. Thrust points along −z_body, so accelerating forward needs a
nose-down (negative) pitch and accelerating to the right needs a positive roll:
``pitch = −atan(a_forward / g)``, ``roll = atan(a_right · cos(pitch) / g)``, where
``[a_forward, a_right] = Rz(ψ)ᵀ a_horizontal``. These are exact for level flight (the vertical
acceleration is neglected in the tilt).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from estimator.core.types import FloatArray, as_finite

__all__ = ["MultirotorParams", "MultirotorStep", "multirotor_step", "wrap_angle_rad"]


@dataclass(frozen=True, slots=True, kw_only=True)
class MultirotorParams:
    """Parameters of the velocity-following multirotor (all > 0).

    Parameters
    ----------
    time_constant_s : float
        τ of the first-order velocity lag, s.
    max_horizontal_speed_mps : float
        Limit on the norm of the horizontal (north, east) velocity setpoint, m/s.
    max_vertical_speed_mps : float
        Limit on |down velocity setpoint|, m/s.
    max_acceleration_mps2 : float
        Limit on the norm of the 3-D acceleration, m/s².
    max_yaw_rate_rad_s : float
        Limit on |yaw rate|, rad/s.
    gravity_mps2 : float
        Gravitational acceleration, m/s².
    """

    time_constant_s: float = 0.4
    max_horizontal_speed_mps: float = 10.0
    max_vertical_speed_mps: float = 3.0
    max_acceleration_mps2: float = 5.0
    max_yaw_rate_rad_s: float = 1.0
    gravity_mps2: float = 9.80665

    def __post_init__(self) -> None:
        for name in (
            "time_constant_s",
            "max_horizontal_speed_mps",
            "max_vertical_speed_mps",
            "max_acceleration_mps2",
            "max_yaw_rate_rad_s",
            "gravity_mps2",
        ):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class MultirotorStep:
    """State after one :func:`multirotor_step` (shapes follow the inputs' leading axes).

    Attributes
    ----------
    position_ned_m : FloatArray, shape (..., 3)
    velocity_ned_mps : FloatArray, shape (..., 3)
    yaw_rad : FloatArray, shape (...)
        Wrapped to (−π, π].
    acceleration_ned_mps2 : FloatArray, shape (..., 3)
        Acceleration applied over the step (after the norm limit).
    roll_rad : FloatArray, shape (...)
        Roll needed for the horizontal acceleration (positive: right wing down).
    pitch_rad : FloatArray, shape (...)
        Pitch needed for the horizontal acceleration (negative: nose down, to accelerate forward).
    """

    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    yaw_rad: FloatArray
    acceleration_ned_mps2: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray


def wrap_angle_rad(angle_rad: ArrayLike) -> FloatArray:
    """Wrap angles to (−π, π]."""
    a = as_finite("angle_rad", angle_rad)
    result: FloatArray = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return result


def _clip_norm(vectors: FloatArray, limit: float) -> FloatArray:
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    scale = limit / np.maximum(norm, limit)  # 1 inside the limit, no 0/0 at the origin
    result: FloatArray = vectors * scale
    return result


def multirotor_step(
    position_ned_m: ArrayLike,
    velocity_ned_mps: ArrayLike,
    yaw_rad: ArrayLike,
    velocity_setpoint_ned_mps: ArrayLike,
    yaw_rate_setpoint_rad_s: ArrayLike,
    dt_s: float,
    params: MultirotorParams,
) -> MultirotorStep:
    """Advance the multirotor by ``dt_s`` toward a NED velocity and yaw-rate setpoint.

    1. The setpoint is clipped: horizontal norm ≤ ``max_horizontal_speed_mps``, |down| ≤
       ``max_vertical_speed_mps``.
    2. First-order lag, discretised exactly: ``v* = v_sp + (v − v_sp) e^{−Δt/τ}``.
    3. Acceleration ``a = (v* − v) / Δt`` clipped by norm to ``max_acceleration_mps2``;
       ``v⁺ = v + a Δt`` and ``p⁺ = p + (v + v⁺) Δt / 2`` (exact for constant a).
    4. Yaw rate clipped to ±``max_yaw_rate_rad_s``; ``ψ⁺ = wrap(ψ + r Δt)``.
    5. Tilt for the horizontal acceleration at ψ⁺ (sign convention in the module docstring).

    Because v⁺ lies on the segment from v to the clipped setpoint, a velocity inside the speed
    limits stays inside them.

    Parameters
    ----------
    position_ned_m, velocity_ned_mps : array_like, shape (..., 3)
    yaw_rad : array_like, shape (...)
    velocity_setpoint_ned_mps : array_like, shape (..., 3)
    yaw_rate_setpoint_rad_s : array_like, shape (...)
    dt_s : float
        Step length, s (> 0).
    params : MultirotorParams

    Returns
    -------
    MultirotorStep
    """
    position = as_finite("position_ned_m", position_ned_m)
    velocity = as_finite("velocity_ned_mps", velocity_ned_mps)
    yaw = as_finite("yaw_rad", yaw_rad)
    setpoint = as_finite("velocity_setpoint_ned_mps", velocity_setpoint_ned_mps)
    yaw_rate = as_finite("yaw_rate_setpoint_rad_s", yaw_rate_setpoint_rad_s)
    for name, array in (
        ("position_ned_m", position),
        ("velocity_ned_mps", velocity),
        ("velocity_setpoint_ned_mps", setpoint),
    ):
        if array.ndim < 1 or array.shape[-1] != 3:
            raise ValueError(f"{name} must have trailing shape (3,), got {array.shape}")
    dt = float(as_finite("dt_s", dt_s))
    if dt <= 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")

    horizontal = _clip_norm(setpoint[..., :2], params.max_horizontal_speed_mps)
    vertical = np.clip(
        setpoint[..., 2:], -params.max_vertical_speed_mps, params.max_vertical_speed_mps
    )
    setpoint_clipped = np.concatenate([horizontal, vertical], axis=-1)

    decay = math.exp(-dt / params.time_constant_s)
    velocity_lagged = setpoint_clipped + (velocity - setpoint_clipped) * decay
    acceleration = _clip_norm((velocity_lagged - velocity) / dt, params.max_acceleration_mps2)
    velocity_next = velocity + acceleration * dt
    position_next = position + 0.5 * (velocity + velocity_next) * dt

    rate = np.clip(yaw_rate, -params.max_yaw_rate_rad_s, params.max_yaw_rate_rad_s)
    yaw_next = wrap_angle_rad(yaw + rate * dt)

    cos_yaw, sin_yaw = np.cos(yaw_next), np.sin(yaw_next)
    a_north, a_east = acceleration[..., 0], acceleration[..., 1]
    a_forward = cos_yaw * a_north + sin_yaw * a_east
    a_right = -sin_yaw * a_north + cos_yaw * a_east
    g = params.gravity_mps2
    pitch = -np.arctan(a_forward / g)
    roll = np.arctan(a_right * np.cos(pitch) / g)

    return MultirotorStep(
        position_ned_m=position_next,
        velocity_ned_mps=velocity_next,
        yaw_rad=yaw_next,
        acceleration_ned_mps2=acceleration,
        roll_rad=roll,
        pitch_rad=pitch,
    )
