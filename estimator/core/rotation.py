"""Rotation math shared by the simulator and the companions.

Conventions (docs/design.md §2): body frame FRD, fleet frame NED, attitude as ZYX Euler angles
``[φ, θ, ψ]`` (roll, pitch, yaw) with ``R = Rz(ψ) Ry(θ) Rx(φ)`` mapping body → NED. Attitude is
integrated as a rotation matrix, ``Ṙ = R S(ω)`` with the exponential map per step, because rows
4–6 of the paper's eq. (1) (the Euler-rate form) are singular at θ = ±90°.

All functions are batched over leading axes ``...`` and reject NaN/Inf inputs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from estimator.core.types import FloatArray, as_finite

__all__ = [
    "euler_rates",
    "euler_to_rotation",
    "integrate_body_rates",
    "reorthonormalize",
    "rotation_to_euler",
    "skew",
    "so3_exp",
]

# Below this angle the Rodrigues coefficients use their Taylor series (no 0/0).
_SMALL_ANGLE_RAD = 1e-4
# cos θ below this is gimbal lock in rotation_to_euler: ≈ √eps balances the round-off of
# atan2 on entries of size cos θ against the error cos θ of the φ = 0 convention.
_GIMBAL_LOCK_COS = 1.5e-8
_EYE = np.eye(3, dtype=np.float64)
_EYE.setflags(write=False)


def _check_last_axes(name: str, array: FloatArray, shape: tuple[int, ...]) -> None:
    if array.ndim < len(shape) or array.shape[-len(shape) :] != shape:
        raise ValueError(f"{name} must have trailing shape {shape}, got {array.shape}")


def skew(w: ArrayLike) -> FloatArray:
    """Skew-symmetric matrix ``S(ω)`` with ``S(ω) x = ω × x``.

    Parameters
    ----------
    w : array_like, shape (..., 3)
        Vector ω (e.g. body rates [p, q, r] in rad/s).

    Returns
    -------
    FloatArray, shape (..., 3, 3)
        ``[[0, -w3, w2], [w3, 0, -w1], [-w2, w1, 0]]``.
    """
    omega = as_finite("w", w)
    _check_last_axes("w", omega, (3,))
    x, y, z = omega[..., 0], omega[..., 1], omega[..., 2]
    out = np.zeros((*omega.shape[:-1], 3, 3), dtype=np.float64)
    out[..., 0, 1] = -z
    out[..., 0, 2] = y
    out[..., 1, 0] = z
    out[..., 1, 2] = -x
    out[..., 2, 0] = -y
    out[..., 2, 1] = x
    return out


def so3_exp(rotvec: ArrayLike) -> FloatArray:
    """Exponential map so(3) → SO(3) (Rodrigues' formula).

    ``exp(S(v)) = I + (sin θ / θ) S(v) + ((1 − cos θ) / θ²) S(v)²`` with θ = ‖v‖; for
    θ < 1e-4 the two coefficients use their Taylor series, so tiny and zero angles are exact to
    machine precision and never divide by zero.

    Parameters
    ----------
    rotvec : array_like, shape (..., 3)
        Rotation vector (axis × angle), rad.

    Returns
    -------
    FloatArray, shape (..., 3, 3)
        The rotation matrix.
    """
    v = as_finite("rotvec", rotvec)
    _check_last_axes("rotvec", v, (3,))
    return _so3_exp_unchecked(v)


def _so3_exp_unchecked(v: FloatArray) -> FloatArray:
    """Rodrigues on validated input, written as ``cos θ I + a S(v) + b v vᵀ`` (S² = vvᵀ − θ²I)."""
    theta2 = (v * v).sum(axis=-1)
    small = theta2 < _SMALL_ANGLE_RAD * _SMALL_ANGLE_RAD
    if small.any():
        theta = np.sqrt(np.where(small, 1.0, theta2))
        a = np.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, np.sin(theta) / theta)
        b = np.where(
            small,
            0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0,
            (1.0 - np.cos(theta)) / (theta * theta),
        )
    else:  # the common case, without the Taylor branch's cost
        theta = np.sqrt(theta2)
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta2
    c = 1.0 - b * theta2  # cos θ
    out: FloatArray = (b[..., None] * v)[..., :, None] * v[..., None, :]
    ax, ay, az = a * v[..., 0], a * v[..., 1], a * v[..., 2]
    out[..., 0, 0] += c
    out[..., 1, 1] += c
    out[..., 2, 2] += c
    out[..., 0, 1] -= az
    out[..., 1, 0] += az
    out[..., 0, 2] += ay
    out[..., 2, 0] -= ay
    out[..., 1, 2] -= ax
    out[..., 2, 1] += ax
    return out


def euler_to_rotation(euler_rad: ArrayLike) -> FloatArray:
    """Rotation matrix body FRD → NED from ZYX Euler angles, ``R = Rz(ψ) Ry(θ) Rx(φ)``.

    Parameters
    ----------
    euler_rad : array_like, shape (..., 3)
        ``[φ, θ, ψ]`` (roll, pitch, yaw), rad.

    Returns
    -------
    FloatArray, shape (..., 3, 3)
    """
    e = as_finite("euler_rad", euler_rad)
    _check_last_axes("euler_rad", e, (3,))
    cf, sf = np.cos(e[..., 0]), np.sin(e[..., 0])
    ct, st = np.cos(e[..., 1]), np.sin(e[..., 1])
    cp, sp = np.cos(e[..., 2]), np.sin(e[..., 2])
    out = np.empty((*e.shape[:-1], 3, 3), dtype=np.float64)
    out[..., 0, 0] = cp * ct
    out[..., 0, 1] = cp * st * sf - sp * cf
    out[..., 0, 2] = cp * st * cf + sp * sf
    out[..., 1, 0] = sp * ct
    out[..., 1, 1] = sp * st * sf + cp * cf
    out[..., 1, 2] = sp * st * cf - cp * sf
    out[..., 2, 0] = -st
    out[..., 2, 1] = ct * sf
    out[..., 2, 2] = ct * cf
    return out


def rotation_to_euler(R: ArrayLike) -> FloatArray:
    """ZYX Euler angles ``[φ, θ, ψ]`` of a rotation matrix body FRD → NED.

    θ = asin(−R₃₁) with the argument clipped to [−1, 1] (round-off can push it past 1);
    φ = atan2(R₃₂, R₃₃), ψ = atan2(R₂₁, R₁₁). At gimbal lock (cos θ < 1.5e-8) only φ ∓ ψ is
    defined: the convention φ = 0 is used and ψ = atan2(−R₁₂, R₂₂). The result is finite for
    every rotation matrix; φ, ψ ∈ (−π, π], θ ∈ [−π/2, π/2].

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)

    Returns
    -------
    FloatArray, shape (..., 3)
    """
    m = as_finite("R", R)
    _check_last_axes("R", m, (3, 3))
    pitch = np.arcsin(np.clip(-m[..., 2, 0], -1.0, 1.0))
    cos_pitch = np.hypot(m[..., 0, 0], m[..., 1, 0])
    locked = cos_pitch < _GIMBAL_LOCK_COS
    roll = np.where(locked, 0.0, np.arctan2(m[..., 2, 1], m[..., 2, 2]))
    yaw = np.where(
        locked,
        np.arctan2(-m[..., 0, 1], m[..., 1, 1]),
        np.arctan2(m[..., 1, 0], m[..., 0, 0]),
    )
    result: FloatArray = np.stack([roll, pitch, yaw], axis=-1)
    return result


def integrate_body_rates(R: ArrayLike, body_rates_rad_s: ArrayLike, dt_s: float) -> FloatArray:
    """Advance an attitude by constant body rates: ``R · exp(S(ω) Δt)`` (Ṙ = R S(ω)).

    The product is re-orthonormalised with one Newton–Schulz polar step
    ``R ← R (3I − RᵀR) / 2``, which removes round-off drift quadratically (an error ε in RᵀR − I
    becomes O(ε²)), so the attitude stays a rotation over any number of steps.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)
        Current attitude, body FRD → NED (a rotation matrix).
    body_rates_rad_s : array_like, shape (..., 3)
        Body rates ω = [p, q, r], rad/s, held constant over the step.
    dt_s : float
        Step length, s.

    Returns
    -------
    FloatArray, shape (..., 3, 3)
        The attitude after Δt.
    """
    m = as_finite("R", R)
    _check_last_axes("R", m, (3, 3))
    omega = as_finite("body_rates_rad_s", body_rates_rad_s)
    _check_last_axes("body_rates_rad_s", omega, (3,))
    dt = float(as_finite("dt_s", dt_s))
    return reorthonormalize(m @ _so3_exp_unchecked(omega * dt))


def reorthonormalize(R: FloatArray) -> FloatArray:
    """One Newton–Schulz polar step ``R (3I − RᵀR) / 2`` toward the nearest rotation.

    Quadratic: an error ε in RᵀR − I becomes O(ε²). For nearly orthonormal input only (no
    validation; callers pass products of rotations).
    """
    # A contiguous transpose makes the stacked matmul ~2x faster than a swapped view.
    gram = np.ascontiguousarray(np.swapaxes(R, -1, -2)) @ R
    gram *= -0.5
    gram += 1.5 * _EYE
    result: FloatArray = R @ gram
    return result


def euler_rates(euler_rad: ArrayLike, body_rates: ArrayLike) -> FloatArray:
    """Euler-angle rates from body rates: rows 4–6 of the paper's eq. (1), literally.

    ``φ̇ = p + sφ tθ q + cφ tθ r``, ``θ̇ = cφ q − sφ r``, ``ψ̇ = (sφ q + cφ r) / cθ``.
    Singular at θ = ±90° (which is why the simulator integrates rotations instead); kept for
    tests and documentation.

    Parameters
    ----------
    euler_rad : array_like, shape (..., 3)
        ``[φ, θ, ψ]``, rad.
    body_rates : array_like, shape (..., 3)
        ``[p, q, r]``, rad/s.

    Returns
    -------
    FloatArray, shape (..., 3)
        ``[φ̇, θ̇, ψ̇]``, rad/s.
    """
    e = as_finite("euler_rad", euler_rad)
    w = as_finite("body_rates", body_rates)
    _check_last_axes("euler_rad", e, (3,))
    _check_last_axes("body_rates", w, (3,))
    sf, cf = np.sin(e[..., 0]), np.cos(e[..., 0])
    tt, ct = np.tan(e[..., 1]), np.cos(e[..., 1])
    p, q, r = w[..., 0], w[..., 1], w[..., 2]
    result: FloatArray = np.stack(
        [p + sf * tt * q + cf * tt * r, cf * q - sf * r, (sf * q + cf * r) / ct], axis=-1
    )
    return result
