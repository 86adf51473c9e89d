"""The paper's tracker kinematics, eq. (1): a 3-D unicycle driven by surge speed and body rates.

Input ``u = [v, p, q, r]``: surge speed v (m/s, along body x) and body rates p, q, r (rad/s).
In NED (docs/design.md §2) rows 1–3 of eq. (1) are ``ṗ = R · [v, 0, 0]ᵀ`` (the paper's third row is
the height rate ḣ = sin θ · v = −ḋ); rows 4–6 are the ZYX Euler rates, integrated here as a
rotation (``Ṙ = R S(ω)``, exponential map) so that θ = ±90° is harmless.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from estimator.core.rotation import reorthonormalize, so3_exp
from estimator.core.types import FloatArray, as_finite

__all__ = ["UnicycleLimits", "saturate", "unicycle_step"]

Vector4 = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True, kw_only=True)
class UnicycleLimits:
    """Input saturation of eq. (1), ``u_min ≤ u ≤ u_max`` element-wise (Section IV defaults).

    Parameters
    ----------
    u_min : tuple of 4 floats
        Lower limits of ``[v m/s, p, q, r rad/s]``.
    u_max : tuple of 4 floats
        Upper limits, same layout.
    """

    u_min: Vector4 = (0.0, -1.0, -1.0, -1.0)
    u_max: Vector4 = (10.0, 1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("u_min", "u_max"):
            value = getattr(self, name)
            if len(value) != 4:
                raise ValueError(f"{name} must have 4 entries [v, p, q, r], got {value!r}")
            if not all(isinstance(x, int | float) and math.isfinite(x) for x in value):
                raise ValueError(f"{name} must be finite numbers, got {value!r}")
        if any(lo > hi for lo, hi in zip(self.u_min, self.u_max, strict=True)):
            raise ValueError(
                f"u_min must be <= u_max element-wise, got {self.u_min} > {self.u_max}"
            )


def saturate(u: ArrayLike, limits: UnicycleLimits) -> FloatArray:
    """Clip the input to ``[u_min, u_max]`` element-wise.

    Parameters
    ----------
    u : array_like, shape (..., 4)
        ``[v, p, q, r]``.
    limits : UnicycleLimits

    Returns
    -------
    FloatArray, shape (..., 4)
    """
    values = as_finite("u", u)
    if values.ndim < 1 or values.shape[-1] != 4:
        raise ValueError(f"u must have trailing shape (4,), got {values.shape}")
    result: FloatArray = np.clip(
        values,
        np.asarray(limits.u_min, dtype=np.float64),
        np.asarray(limits.u_max, dtype=np.float64),
    )
    return result


def unicycle_step(
    position_ned_m: ArrayLike,
    rotation: ArrayLike,
    u: ArrayLike,
    dt_s: float,
    limits: UnicycleLimits,
) -> tuple[FloatArray, FloatArray]:
    """One step of eq. (1) with ``u`` saturated and held constant over ``dt_s``.

    Attitude: ``R⁺ = R · exp(S(ω) Δt)`` (exact for constant ω; the same as
    :func:`~estimator.core.rotation.integrate_body_rates`). Position: the body-x velocity
    rotated with the midpoint attitude, ``p⁺ = p + R · exp(S(ω) Δt / 2) · [v, 0, 0]ᵀ · Δt``
    (second-order accurate; equals ``R · [v, 0, 0]ᵀ Δt`` for ω = 0).

    Parameters
    ----------
    position_ned_m : array_like, shape (..., 3)
        Position in the fleet NED frame, m.
    rotation : array_like, shape (..., 3, 3)
        Attitude, body FRD → NED.
    u : array_like, shape (..., 4)
        Commanded ``[v, p, q, r]`` (m/s, rad/s); saturated to ``limits`` first.
    dt_s : float
        Step length, s (> 0).
    limits : UnicycleLimits

    Returns
    -------
    position_ned_m : FloatArray, shape (..., 3)
    rotation : FloatArray, shape (..., 3, 3)
    """
    position = as_finite("position_ned_m", position_ned_m)
    if position.ndim < 1 or position.shape[-1] != 3:
        raise ValueError(f"position_ned_m must have trailing shape (3,), got {position.shape}")
    R = as_finite("rotation", rotation)
    dt = float(as_finite("dt_s", dt_s))
    if dt <= 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    u_sat = saturate(u, limits)
    speed = u_sat[..., 0]
    omega = u_sat[..., 1:]
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must have trailing shape (3, 3), got {R.shape}")
    # exp(S(ω)Δt) = exp(S(ω)Δt/2)²: one Rodrigues gives both the midpoint and the end attitude.
    half = so3_exp(omega * (0.5 * dt))
    R_mid = R @ half
    R_next = reorthonormalize(R_mid @ half)
    # R_mid · [v, 0, 0]ᵀ is v times the first column of R_mid.
    position_next = position + R_mid[..., :, 0] * (speed * dt)[..., None]
    return position_next, R_next
