"""Iterated EKF correction of the ranges in information form (Gauss–Newton on the MAP).

Algorithm 1 lines 6–10 linearise the range d(q) (eq. 3) once, at the prediction x̂_{k|k-1}.
The iterated correction relinearises at the corrected mean: with Ω = P⁻¹, z = Ω x̂ and the
information weight w = ω·wᵣ/σ² of each range (ω the hybrid-consensus gain, wᵣ the robust
weight), iterate from x₀ = x̂

    Cᵢ = ∂d/∂q (xᵢ),  ỹᵢ = y − d(xᵢ) + Cᵢ xᵢ,
    Ω̃ᵢ = Ω + w Cᵢᵀ Cᵢ,  z̃ᵢ = z + w Cᵢᵀ ỹᵢ,  xᵢ₊₁ = Ω̃ᵢ⁻¹ z̃ᵢ,

which is Gauss–Newton on J(x) = ½ (x − x̂)ᵀ Ω (x − x̂) + ½ w (y − d(x))² (Bell & Cathey, 1993,
"The iterated Kalman filter update as a Gauss–Newton method"). One iteration is Algorithm 1's
correction exactly; the message M_e(k) = (z̃, Ω̃) of the last linearisation is sent, so
fusion, the wire and the prediction are unchanged.
"""

from __future__ import annotations

import numpy as np

from estimator.core.dekf import checked_correction_inputs, information_form
from estimator.core.models import TargetModel
from estimator.core.types import FloatArray


def iterated_correct(
    model: TargetModel,
    mean: FloatArray,
    covariance: FloatArray,
    ranges_m: FloatArray,
    tracker_position_ned_m: FloatArray,
    range_sigma_m: float,
    range_weight: FloatArray | None = None,
    iterations: int = 3,
) -> tuple[FloatArray, FloatArray]:
    """Iterated correction: the message z̃ (..., M, n), Ω̃ (..., M, n, n) after ``iterations``.

    Arguments as :func:`estimator.core.dekf.correct` (``range_weight`` multiplies each range's
    information 1/σ² and may exceed 1: the hybrid-consensus gain); ``iterations`` ≥ 1
    linearisations, 1 = the EKF correction of Algorithm 1.
    """
    if iterations < 1:
        raise ValueError("iterations must be >= 1")
    mean, covariance, position, ranges = checked_correction_inputs(
        mean, covariance, tracker_position_ned_m, ranges_m, range_sigma_m
    )
    position = position[..., None, :]
    z, omega = information_form(mean, covariance)
    present = np.isfinite(ranges)
    if not present.any():
        return z, omega
    weight = np.where(present, 1.0 / range_sigma_m**2, 0.0)
    if range_weight is not None:
        weight = weight * np.where(present, np.asarray(range_weight, dtype=np.float64), 0.0)
    y = np.where(present, ranges, 0.0)
    x = mean
    z_tilde, omega_tilde = z, omega
    for i in range(iterations):
        predicted, C = model.range_and_jacobian(x, position)
        y_tilde = y - predicted + (C * x).sum(axis=-1)
        z_tilde = z + C * (weight * y_tilde)[..., None]
        omega_tilde = omega + weight[..., None, None] * (C[..., :, None] * C[..., None, :])
        if i + 1 < iterations:
            x = np.linalg.solve(omega_tilde, z_tilde[..., None])[..., 0]
    return np.asarray(z_tilde, dtype=np.float64), np.asarray(omega_tilde, dtype=np.float64)
