"""Filter consistency and robust range weights: NEES, NIS, χ² bands, gating and Huber weights.

Pure functions, batched over leading axes (no state, no clocks). A consistent filter's
normalised estimation error squared ``ε = eᵀ P⁻¹ e`` (e = x̂ − x) is χ²-distributed with
``dim e`` degrees of freedom, and each range's normalised innovation squared ``ν² / S``
(``S = C P Cᵀ + σ²``) is χ² with one degree of freedom (Bar-Shalom, Li, Kirubarajan,
*Estimation with Applications to Tracking and Navigation*, §5.4).

Robust corrections weight each range by ``w ∈ [0, 1]``, which scales its information ``1/σ²``
in Algorithm 1 lines 9–10 (``w = 0`` drops the range): ``gate`` keeps a range whose NIS is at
most the gate and drops it otherwise; ``huber`` uses ``w = min(1, k / |ν/√S|)`` (the weight of
a Huber M-estimate, quadratic loss within k standard deviations, linear beyond).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from estimator.core.models import TargetModel
from estimator.core.types import FloatArray

RobustMethod = Literal["none", "gate", "huber"]
ROBUST_METHODS: tuple[str, ...] = ("none", "gate", "huber")


def true_state(
    model: TargetModel, position_ned_m: FloatArray, velocity_ned_mps: FloatArray
) -> FloatArray:
    """The model's state vector (..., n) of a true target: [position, velocity] on its axes."""
    a = model.axes
    return np.concatenate([position_ned_m[..., :a], velocity_ned_mps[..., :a]], axis=-1)


def normalised_error_squared(error: FloatArray, covariance: FloatArray) -> FloatArray:
    """ε = eᵀ P⁻¹ e for errors (..., d) and covariances (..., d, d); NaN where P is singular."""
    e = np.asarray(error, dtype=np.float64)
    P = np.asarray(covariance, dtype=np.float64)
    try:
        x = np.linalg.solve(P, e[..., None])[..., 0]
    except np.linalg.LinAlgError:
        flat_p = P.reshape(-1, *P.shape[-2:])
        flat_e = e.reshape(-1, e.shape[-1])
        out = np.full(flat_e.shape[0], np.nan)
        for i in range(flat_e.shape[0]):
            try:
                out[i] = flat_e[i] @ np.linalg.solve(flat_p[i], flat_e[i])
            except np.linalg.LinAlgError:
                continue
        return out.reshape(e.shape[:-1])
    return np.asarray((e * x).sum(axis=-1), dtype=np.float64)


def _symmetric_quadratic_inverse(e: FloatArray, matrix: FloatArray) -> FloatArray:
    """eᵀ A⁻¹ e for symmetric 2×2 or 3×3 A (..., d, d) by the adjugate, no inverse formed:
    (eᵀ adj(A) e) / det A; NaN where A is singular. Only A's upper triangle is read."""
    d = matrix.shape[-1]
    if d == 2:
        a, b, c = matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 1, 1]
        x, y = e[..., 0], e[..., 1]
        num = c * x * x - 2.0 * b * x * y + a * y * y
        det = a * c - b * b
    elif d == 3:
        a, b, c = matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 0, 2]
        dd, ee, f = matrix[..., 1, 1], matrix[..., 1, 2], matrix[..., 2, 2]
        x, y, z = e[..., 0], e[..., 1], e[..., 2]
        c00, c01, c02 = dd * f - ee * ee, c * ee - b * f, b * ee - c * dd
        c11, c12, c22 = a * f - c * c, b * c - a * ee, a * dd - b * b
        det = a * c00 + b * c01 + c * c02
        num = c00 * x * x + c11 * y * y + c22 * z * z
        num += 2.0 * (c01 * x * y + c02 * x * z + c12 * y * z)
    else:
        raise ValueError("position NEES handles 2 or 3 axes")
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(num / np.where(det == 0.0, np.nan, det), dtype=np.float64)


def nees(
    model: TargetModel,
    mean: FloatArray,
    covariance: FloatArray,
    true_position_ned_m: FloatArray,
    true_velocity_ned_mps: FloatArray,
    information_matrix: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Position NEES (dof = axes) and full-state NEES (dof = n) of estimates (..., n).

    Parameters
    ----------
    model:
        Target model of the estimates.
    mean, covariance:
        Estimates x̂ (..., n) and P (..., n, n).
    true_position_ned_m, true_velocity_ned_mps:
        The true targets (..., 3), NED.
    information_matrix:
        Optional Ω = P⁻¹ (..., n, n) when the caller has it (saves a solve per estimate).

    Returns
    -------
    (nees_position (...), nees_state (...)), both dimensionless.
    """
    a = model.axes
    error = np.asarray(mean, dtype=np.float64) - true_state(
        model, true_position_ned_m, true_velocity_ned_mps
    )
    pos = _symmetric_quadratic_inverse(error[..., :a], np.asarray(covariance)[..., :a, :a])
    if information_matrix is None:
        full = normalised_error_squared(error, covariance)
    else:
        full = np.einsum("...i,...ij,...j->...", error, information_matrix, error)
    return np.asarray(pos, dtype=np.float64), np.asarray(full, dtype=np.float64)


def range_innovation(
    model: TargetModel,
    mean: FloatArray,
    covariance: FloatArray,
    ranges_m: FloatArray,
    tracker_position_ned_m: FloatArray,
    range_sigma_m: float,
) -> tuple[FloatArray, FloatArray]:
    """Innovation ν = y − d(x̂) (m) and its variance S = C P Cᵀ + σ² (m²) per range (..., M).

    ``mean`` (..., M, n) / ``covariance`` (..., M, n, n) are the predicted x̂_{k|k-1}, P_{k|k-1};
    ``tracker_position_ned_m`` (..., 3). A missing range (NaN) gives a NaN innovation.
    """
    predicted, C = model.range_and_jacobian(mean, tracker_position_ned_m[..., None, :])
    innovation = np.asarray(ranges_m, dtype=np.float64) - predicted
    variance = np.einsum("...i,...ij,...j->...", C, covariance, C) + range_sigma_m**2
    return innovation, np.asarray(variance, dtype=np.float64)


def robust_weights(
    method: RobustMethod,
    innovation_m: FloatArray,
    variance_m2: FloatArray,
    gate_nis: float,
    huber_k: float,
) -> FloatArray:
    """Weight w ∈ [0, 1] of each range's information (1 for ``none``; 0 for missing ranges).

    ``gate``: w = 1 if ν²/S ≤ ``gate_nis`` else 0. ``huber``: w = min(1, k/|ν/√S|).
    """
    if method not in ROBUST_METHODS:
        raise ValueError("robust method must be 'none', 'gate' or 'huber'")
    nu = np.asarray(innovation_m, dtype=np.float64)
    present = np.isfinite(nu)
    if method == "none":
        return np.where(present, 1.0, 0.0)
    r = np.abs(np.where(present, nu, 0.0)) / np.sqrt(variance_m2)
    if method == "gate":
        w = np.where(r * r <= gate_nis, 1.0, 0.0)
    else:
        with np.errstate(divide="ignore"):
            w = np.where(r <= huber_k, 1.0, huber_k / np.maximum(r, 1e-300))
    return np.asarray(np.where(present, w, 0.0), dtype=np.float64)


def chi2_band(dof: int, samples: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided ``confidence`` band of the average of ``samples`` independent χ²(dof) values.

    ``[χ²_{(1−c)/2}(samples·dof), χ²_{(1+c)/2}(samples·dof)] / samples``.
    """
    if dof < 1 or samples < 1 or not 0.0 < confidence < 1.0:
        raise ValueError("chi2_band needs dof >= 1, samples >= 1 and 0 < confidence < 1")
    # χ²(k).ppf(q) = 2·P⁻¹(k/2, q), exactly what scipy.stats.chi2.ppf computes; scipy.special
    # imports in a third of the time scipy.stats takes, and only where a band is drawn.
    from scipy.special import gammaincinv

    tail = (1.0 - confidence) / 2.0
    total = dof * samples
    return (
        float(2.0 * gammaincinv(total / 2.0, tail)) / samples,
        float(2.0 * gammaincinv(total / 2.0, 1.0 - tail)) / samples,
    )


def consistency_summary(values: FloatArray, dof: int) -> dict[str, Any]:
    """Average NEES/NIS values (S, …) over seeds; how often the seed average leaves its band.

    ``values`` has the seeds on axis 0 (NaN = no sample, e.g. no range at that step). Returns
    ``mean`` (over everything present), ``band`` (95 % χ² band of an average over S seeds),
    ``outside_fraction`` (share of the other-axis samples whose seed average is outside the
    band), ``samples`` (samples with every seed present) and ``dof``.
    """
    v = np.asarray(values, dtype=np.float64)
    seeds = v.shape[0]
    lo, hi = chi2_band(dof, seeds)
    present = np.all(np.isfinite(v), axis=0)
    if not present.any():
        return {"mean": None, "band": [lo, hi], "outside_fraction": None, "samples": 0, "dof": dof}
    seed_mean = np.mean(np.where(np.isfinite(v), v, 0.0), axis=0)[present]
    outside = (seed_mean < lo) | (seed_mean > hi)
    return {
        "mean": float(np.mean(seed_mean)),
        "band": [lo, hi],
        "outside_fraction": float(np.mean(outside)),
        "samples": int(seed_mean.size),
        "dof": dof,
    }
