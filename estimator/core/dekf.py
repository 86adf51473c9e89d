"""Distributed EKF, Algorithm 1 of the paper, batched over leading axes.

Conventions
-----------
Per target the filter carries the *predicted* state ``x̂_{k|k-1}`` and covariance
``P_{k|k-1}``. Information quantities ``z = Ω x̂``, ``Ω = P⁻¹`` are formed where Algorithm 1 needs
them (correction, fusion) — the messages exchanged between trackers are exactly the paper's
``M_e(k) = {z̃, Ω̃}``.

The prediction (lines 19–21) is done in the algebraically equal covariance form
``Ω_{k+1|k} = (F Ω_{k|k}⁻¹ Fᵀ + Q)⁻¹``: line 20 as written, ``W − W F (Ω + Fᵀ W F)⁻¹ Fᵀ W`` with
``W = Q⁻¹ ≈ 5·10⁶`` at Δt = 0.1 s, subtracts two nearly equal huge matrices and loses most of
its digits (docs/design.md §3). :func:`predict_information_literal` keeps the literal form
for tests.
"""

from __future__ import annotations

import math

import numpy as np

from estimator.core import compiled
from estimator.core.models import TargetModel
from estimator.core.types import BoolArray, FloatArray, as_finite


def symmetrize(matrix: FloatArray) -> FloatArray:
    """(A + Aᵀ)/2 over the last two axes."""
    return np.asarray(0.5 * (matrix + np.swapaxes(matrix, -1, -2)))


_UNROLLED_MIN_BATCH = 64
#: Batches from this size use the compiled kernels when numba is there (estimator.core.compiled):
#: importing numba costs about a second, which a smaller batch (a companion, a short test run)
#: would not win back.
_COMPILED_MIN_BATCH = 512
#: Public name of the threshold, for callers that load the kernels ahead (the batch runner).
COMPILED_MIN_BATCH = _COMPILED_MIN_BATCH


def inverse_spd(matrix: FloatArray) -> FloatArray:
    """Inverse of symmetric positive definite matrices (..., n, n), via Cholesky.

    Written out entry by entry over the batch axis: for the filter's 4×4 and 6×6 matrices this
    is about 3× faster than ``np.linalg.inv`` on a batch of a thousand, and it is exactly
    symmetric. A matrix that is not positive definite (Cholesky meets a pivot ≤ 0 or NaN) gives
    an all-NaN inverse (the callers reject non-finite results), never a silently wrong inverse;
    the other matrices of the batch are unaffected.
    """
    n = matrix.shape[-1]
    flat = np.asarray(matrix, dtype=np.float64).reshape(-1, n, n)
    if flat.shape[0] < _UNROLLED_MIN_BATCH:  # LAPACK per matrix wins for a few matrices
        return _inverse_spd_lapack(flat).reshape(matrix.shape)
    fast = compiled.kernels() if flat.shape[0] >= _COMPILED_MIN_BATCH else None
    if fast is not None:  # the same operations, compiled (estimator.core.compiled)
        out = np.empty((n, n, flat.shape[0]))
        fast.inverse_spd(flat, out)
        return np.asarray(out.transpose(2, 0, 1)).reshape(matrix.shape)
    return _inverse_spd_unrolled(flat).reshape(matrix.shape)


def _inverse_spd_lapack(flat: FloatArray) -> FloatArray:
    """:func:`inverse_spd` of (B, n, n) by ``np.linalg.inv``, a Cholesky checking definiteness."""
    with np.errstate(invalid="ignore"):
        try:
            np.linalg.cholesky(flat)  # raises if any matrix of the batch is not PD
            return symmetrize(np.asarray(np.linalg.inv(flat), dtype=np.float64))
        except np.linalg.LinAlgError:
            pass
        out = np.full(flat.shape, np.nan)  # some matrix is not PD: find which, one by one
        for b in range(flat.shape[0]):
            try:
                np.linalg.cholesky(flat[b])
                out[b] = np.linalg.inv(flat[b])
            except np.linalg.LinAlgError:
                continue
        return symmetrize(out)


def _inverse_spd_unrolled(flat: FloatArray) -> FloatArray:
    """:func:`inverse_spd` of (B, n, n), entry by entry over the batch axis."""
    n = flat.shape[-1]
    # Entries as contiguous rows of the batch (n, n, B): far fewer cache misses than views.
    a = np.ascontiguousarray(flat.transpose(1, 2, 0))
    L: list[list[FloatArray]] = [[a[0, 0]] * n for _ in range(n)]
    with np.errstate(invalid="ignore", divide="ignore"):
        for j in range(n):  # Cholesky P = L Lᵀ
            d = a[j, j].copy()
            for k in range(j):
                d -= L[j][k] * L[j][k]
            np.sqrt(d, out=d)
            L[j][j] = d
            inv_d = 1.0 / d
            for i in range(j + 1, n):
                t = a[i, j].copy()
                for k in range(j):
                    t -= L[i][k] * L[j][k]
                t *= inv_d
                L[i][j] = t
        # A pivot ≤ 0 or NaN makes every later one NaN (√ of a negative, 0·∞, −∞), so the last
        # one tells whether the matrix is positive definite.
        positive = L[n - 1][n - 1] > 0
        Li: list[list[FloatArray]] = [[a[0, 0]] * n for _ in range(n)]
        for i in range(n):  # L⁻¹, lower triangular
            Li[i][i] = 1.0 / L[i][i]
        for j in range(n):
            for i in range(j + 1, n):
                t = L[i][j] * Li[j][j]
                for k in range(j + 1, i):
                    t += L[i][k] * Li[k][j]
                t *= Li[i][i]
                np.negative(t, out=t)
                Li[i][j] = t
        out = np.empty_like(a)
        for i in range(n):  # P⁻¹ = L⁻ᵀ L⁻¹
            for j in range(i, n):
                t = out[i, j]
                np.multiply(Li[j][i], Li[j][j], out=t)
                for k in range(j + 1, n):
                    t += Li[k][i] * Li[k][j]
                if i != j:
                    out[j, i] = t
    if not positive.all():
        out[:, :, ~positive] = np.nan
    return np.asarray(out.transpose(2, 0, 1))


def _matvec(matrix: FloatArray, vector: FloatArray) -> FloatArray:
    return np.asarray((matrix @ vector[..., None])[..., 0])


def information_form(mean: FloatArray, covariance: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Algorithm 1 line 3: Ω = P⁻¹, z = Ω x̂ (shapes (..., n) and (..., n, n))."""
    fused = _compiled_inverse_matvec("information_form", mean, covariance)
    if fused is not None:
        return fused
    omega = inverse_spd(covariance)
    return _matvec(omega, mean), omega


def state_form(
    information_vector: FloatArray, information_matrix: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Algorithm 1 line 17: P = Ω⁻¹, x̂ = Ω⁻¹ z."""
    fused = _compiled_inverse_matvec("state_form", information_vector, information_matrix)
    if fused is not None:
        return fused
    cov = inverse_spd(information_matrix)
    return _matvec(cov, information_vector), cov


def _compiled_inverse_matvec(
    kernel: str, vector: FloatArray, matrix: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """(M⁻¹ v, M⁻¹) by a compiled kernel, or None where numpy is to do it: no kernels, a small
    batch (LAPACK's path), or shapes that broadcast. Same layout and bits as numpy's path."""
    v = np.asarray(vector, dtype=np.float64)
    m = np.asarray(matrix, dtype=np.float64)
    n = m.shape[-1]
    batch = m.shape[:-2]
    size = math.prod(batch)
    if size < _COMPILED_MIN_BATCH or v.shape != (*batch, n):
        return None
    fast = compiled.kernels()
    if fast is None:
        return None
    inverse = np.empty((n, n, size))
    product = np.empty((size, n))
    getattr(fast, kernel)(v.reshape(size, n), m.reshape(size, n, n), inverse, product)
    return product.reshape(v.shape), np.asarray(inverse.transpose(2, 0, 1)).reshape(m.shape)


def checked_correction_inputs(
    mean: FloatArray,
    covariance: FloatArray,
    tracker_position_ned_m: FloatArray,
    ranges_m: FloatArray,
    range_sigma_m: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The correction's inputs as float arrays, or ValueError (non-finite state or position,
    an Inf range, a non-positive σ); NaN ranges stay: they mark missing ranges."""
    mean = as_finite("mean", mean)
    covariance = as_finite("covariance", covariance)
    position = as_finite("tracker_position_ned_m", tracker_position_ned_m)
    ranges = np.asarray(ranges_m, dtype=np.float64)
    if np.isinf(ranges).any():
        raise ValueError("ranges_m contains Inf (use NaN for a missing range)")
    if not (np.isfinite(range_sigma_m) and range_sigma_m > 0):
        raise ValueError("range_sigma_m must be finite and > 0")
    return mean, covariance, position, ranges


def correct(
    model: TargetModel,
    mean: FloatArray,
    covariance: FloatArray,
    ranges_m: FloatArray,
    tracker_position_ned_m: FloatArray,
    range_sigma_m: float,
    range_weight: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Correction, Algorithm 1 lines 6–11 (V read as R⁻¹ = 1/σ², docs/design.md §3).

    Parameters
    ----------
    model:
        Target model.
    mean, covariance:
        Predicted ``x̂_{k|k-1}`` (..., M, n) and ``P_{k|k-1}`` (..., M, n, n).
    ranges_m:
        Measured ranges y_k (eq. 4), shape (..., M); ``NaN`` means *no new range* for that
        target (line 11). Inf is rejected.
    tracker_position_ned_m:
        The measuring tracker's position at the sensing time (..., 3).
    range_sigma_m:
        Range noise standard deviation σ.
    range_weight:
        Optional w ∈ [0, 1] per range (..., M) scaling its information w/σ² (robust
        corrections, :mod:`estimator.core.consistency`); None = 1 for every range.

    Returns
    -------
    z̃ (..., M, n), Ω̃ (..., M, n, n) — the tracker's message ``M_e(k)`` (line 13).
    """
    mean, covariance, tracker_position_ned_m, ranges_m = checked_correction_inputs(
        mean, covariance, tracker_position_ned_m, ranges_m, range_sigma_m
    )
    present = np.isfinite(ranges_m)
    n = mean.shape[-1]
    fast = compiled.kernels() if present.size >= _COMPILED_MIN_BATCH else None
    fused = mean.shape[:-1] == ranges_m.shape and covariance.shape == (*mean.shape, n)
    if fast is not None and fused:  # lines 3 and 9–10 in one compiled pass (equal to rounding)
        return _compiled_information_correction(
            fast, model, mean, covariance, ranges_m, present, tracker_position_ned_m,
            range_sigma_m, range_weight,
        )  # fmt: skip
    z, omega = information_form(mean, covariance)
    if not present.any():
        # C order, as below: Ω from the inverse is a transposed view, and gathering or
        # reshaping the messages for fusion would copy it element by element.
        return z, np.ascontiguousarray(omega)
    predicted, C = model.range_and_jacobian(mean, tracker_position_ned_m[..., None, :])
    # line 8: ỹ = y − d(x̂) + C x̂ ; missing ranges contribute nothing (line 11)
    y_tilde = np.where(present, ranges_m, 0.0) - predicted + (C * mean).sum(axis=-1)
    weight = np.where(present, 1.0 / range_sigma_m**2, 0.0)
    if range_weight is not None:
        weight = weight * np.where(present, np.asarray(range_weight, dtype=np.float64), 0.0)
    z_tilde = z + C * (weight * y_tilde)[..., None]  # line 9
    # line 10, in C order (see above). Same numbers either way.
    omega_tilde = np.add(
        omega, weight[..., None, None] * (C[..., :, None] * C[..., None, :]), order="C"
    )
    return z_tilde, omega_tilde


def _compiled_information_correction(
    fast: compiled.Kernels,
    model: TargetModel,
    mean: FloatArray,
    covariance: FloatArray,
    ranges_m: FloatArray,
    present: BoolArray,
    tracker_position_ned_m: FloatArray,
    range_sigma_m: float,
    range_weight: FloatArray | None,
) -> tuple[FloatArray, FloatArray]:
    """:func:`correct`'s lines 3 and 6–11 with the inverse, z = Ω x̂ and the update fused in one
    compiled kernel (one matrix at a time); ỹ and the weights as numpy's path forms them."""
    if present.any():
        predicted, C = model.range_and_jacobian(mean, tracker_position_ned_m[..., None, :])
        y_tilde = np.where(present, ranges_m, 0.0) - predicted + (C * mean).sum(axis=-1)
        weight = np.where(present, 1.0 / range_sigma_m**2, 0.0)
        if range_weight is not None:
            weight = weight * np.where(present, np.asarray(range_weight, dtype=np.float64), 0.0)
        weighted_y = weight * y_tilde
    else:  # no range (most steps): the information form alone, in the messages' C order
        C = np.zeros(mean.shape)
        weight = weighted_y = np.zeros(present.shape)
    n = mean.shape[-1]
    z_tilde = np.empty(mean.shape)
    omega_tilde = np.empty(covariance.shape)
    fast.information_correction(
        mean.reshape(-1, n),
        covariance.reshape(-1, n, n),
        C.reshape(-1, n),
        weight.reshape(-1),
        weighted_y.reshape(-1),
        z_tilde.reshape(-1, n),
        omega_tilde.reshape(-1, n, n),
    )
    return z_tilde, omega_tilde


def metropolis_weights(adjacency: BoolArray) -> FloatArray:
    """Metropolis weights π[i, n] = 1/(1 + max(dᵢ, dₙ)) on edges, π[i, i] = 1 − Σₙ π[i, n].

    ``adjacency`` (..., N, N) is symmetric with a False diagonal (self loops are ignored).
    The result is symmetric and doubly stochastic (docs/design.md §3).
    """
    adj = np.asarray(adjacency, dtype=bool).copy()
    n = adj.shape[-1]
    idx = np.arange(n)
    adj[..., idx, idx] = False
    degree = adj.sum(axis=-1)
    pair_max = np.maximum(degree[..., :, None], degree[..., None, :])
    weights = np.where(adj, 1.0 / (1.0 + pair_max), 0.0)
    weights[..., idx, idx] = 1.0 - weights.sum(axis=-1)
    return np.asarray(weights, dtype=np.float64)


def metropolis_row(own_degree: int, peer_degrees: FloatArray, missing_peers: int = 0) -> FloatArray:
    """One tracker's fusion weights [self, peers present…], renormalised over what is present.

    The full Metropolis row over the live neighbours is ``1/(1 + max(dᵢ, dₙ))`` per neighbour
    and the rest on self. A neighbour whose message for step k is missing has an unknown degree;
    it is assumed equal to ``own_degree``, its weight dropped, and the row renormalised over
    the messages present (docs/design.md §3).
    """
    peers = np.asarray(peer_degrees, dtype=np.float64)
    w_peers = 1.0 / (1.0 + np.maximum(float(own_degree), peers))
    w_missing = missing_peers / (1.0 + own_degree)
    w_self = 1.0 - w_peers.sum() - w_missing
    row = np.concatenate([[w_self], w_peers])
    return np.asarray(row / row.sum(), dtype=np.float64)


def fuse(
    weights: FloatArray, information_vectors: FloatArray, information_matrices: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Fusion, Algorithm 1 lines 15–16: z = Σₙ π[i,n] z̃ₙ, Ω = Σₙ π[i,n] Ω̃ₙ.

    The messages' Ω̃ are symmetric (the wire carries an upper triangle; a correction adds
    C Cᵀ/σ²), so the weighted sum is too, bit for bit; it is not symmetrised again.

    Parameters
    ----------
    weights:
        (..., K) weights of the K messages (self included) for each receiver; rows sum to 1.
    information_vectors, information_matrices:
        The K messages (..., K, M, n) and (..., K, M, n, n); leading axes broadcast with
        ``weights[..., :]`` (the batch runner passes weights (N, N) and messages
        (S, 1, N, M, n), a companion weights (K,) and messages (K, M, n)).
    """
    w_full = as_finite("weights", weights)
    zs, oms = information_vectors, information_matrices
    if w_full.ndim == 2 and zs.ndim == 3:
        # Weights (R, K) over one shared set of K messages (K, M, n): a single GEMM.
        zf = w_full @ zs.reshape(zs.shape[0], -1)
        of = w_full @ oms.reshape(oms.shape[0], -1)
        return zf.reshape(-1, *zs.shape[1:]), of.reshape(-1, *oms.shape[1:])
    if w_full.ndim == 2 and zs.ndim >= 4 and zs.shape[-4] == 1:
        # Batch layout: weights (R, K) shared, messages (..., 1, K, M, n): one GEMM per batch.
        zf = w_full @ zs[..., 0, :, :, :].reshape(*zs.shape[:-4], zs.shape[-3], -1)
        of = w_full @ oms[..., 0, :, :, :, :].reshape(*oms.shape[:-5], oms.shape[-4], -1)
        return zf.reshape(*zf.shape[:-1], *zs.shape[-2:]), of.reshape(
            *of.shape[:-1], *oms.shape[-3:]
        )
    w = w_full[..., None, :]  # (..., 1, K)
    # One matrix product over the flattened messages: no (…, K, M, n, n) temporaries.
    z = (w @ zs.reshape(*zs.shape[:-2], -1))[..., 0, :].reshape(
        *np.broadcast_shapes(w.shape[:-2], zs.shape[:-3]), *zs.shape[-2:]
    )
    omega = (w @ oms.reshape(*oms.shape[:-3], -1))[..., 0, :].reshape(
        *np.broadcast_shapes(w.shape[:-2], oms.shape[:-4]), *oms.shape[-3:]
    )
    return z, omega


def predict(
    mean: FloatArray, covariance: FloatArray, F: FloatArray, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Prediction, Algorithm 1 lines 19–21, in the numerically stable covariance form.

    x̂_{k+1|k} = F x̂_{k|k};  P_{k+1|k} = F P_{k|k} Fᵀ + Q, which equals line 20's
    Ω_{k+1|k} = W − W F (Ω_{k|k} + Fᵀ W F)⁻¹ Fᵀ W (matrix inversion lemma, W = Q⁻¹).
    """
    mean_next = _matvec(F, mean)
    cov_next = symmetrize(F @ covariance @ F.T + Q)
    return mean_next, cov_next


def predict_constant_velocity(
    mean: FloatArray, covariance: FloatArray, dt_s: float, axes: int, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`predict` for the constant-velocity F = [[I, Δt·I], [0, I]], written out by blocks.

    With P = [[A, B], [Bᵀ, D]]: F P Fᵀ = [[A + Δt(B + Bᵀ) + Δt²D, B + Δt D], [Bᵀ + Δt D, D]].
    Same numbers as the general form (to rounding) at about half the cost, and exactly symmetric.
    """
    a = axes
    big = mean.ndim >= 2 and mean.size >= _COMPILED_MIN_BATCH * mean.shape[-1]
    fast = compiled.kernels() if big and mean.shape[:-1] == covariance.shape[:-2] else None
    if fast is not None:
        n = mean.shape[-1]
        size = mean.size // n
        mean_next = np.empty(mean.shape)
        # The layout numpy's path gives (that of P): C order, or (n, n, B) memory seen as
        # (..., n, n) when P comes from the inverse.
        if covariance.flags.c_contiguous:
            cov_next = np.empty(covariance.shape)
            target = cov_next.reshape(size, n, n).transpose(1, 2, 0)
        else:
            target = np.empty((n, n, size))
            cov_next = np.asarray(target.transpose(2, 0, 1)).reshape(covariance.shape)
        fast.predict_constant_velocity(
            mean.reshape(size, n),
            covariance.reshape(size, n, n),
            float(dt_s),
            int(a),
            np.asarray(Q, dtype=np.float64),
            mean_next.reshape(size, n),
            target,
        )
        return mean_next, cov_next
    mean_next = mean.copy()
    mean_next[..., :a] += dt_s * mean[..., a:]
    cov_next = covariance + Q
    d_dt = dt_s * covariance[..., a:, a:]
    b = covariance[..., :a, a:]
    cov_next[..., :a, a:] += d_dt
    cov_next[..., a:, :a] += d_dt
    cov_next[..., :a, :a] += dt_s * (b + np.swapaxes(b, -1, -2)) + dt_s * d_dt
    return mean_next, cov_next


def predict_information_literal(
    information_vector: FloatArray, information_matrix: FloatArray, F: FloatArray, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Algorithm 1 lines 19–21 literally (for tests: loses digits at small Δt).

    Ω_{k+1|k} = W − W F (Ω_{k|k} + Fᵀ W F)⁻¹ Fᵀ W ;  z_{k+1|k} = Ω_{k+1|k} F Ω_{k|k}⁻¹ z_{k|k}
    """
    W = np.asarray(np.linalg.inv(Q), dtype=np.float64)
    FT = F.T
    inner = np.asarray(np.linalg.inv(information_matrix + FT @ W @ F), dtype=np.float64)
    omega_next = np.asarray(W - W @ F @ inner @ FT @ W, dtype=np.float64)
    mean = np.asarray(
        np.linalg.solve(information_matrix, information_vector[..., None])[..., 0], dtype=np.float64
    )
    mean_next = _matvec(F, mean)
    z_next = _matvec(omega_next, mean_next)
    return z_next, symmetrize(omega_next)
