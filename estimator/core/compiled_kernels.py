"""The numba kernels behind :mod:`estimator.core.compiled` (imported only where numba is).

Module-level functions, so numba caches their machine code on disk (``cache=True``) and a new
process loads it instead of compiling again. ``inverse_spd``, ``inverse_matvec`` and
``predict_constant_velocity`` do, per matrix, what their numpy references in
:mod:`estimator.core.dekf` do, operation for operation, entry by entry over blocks of the batch
(their outputs are laid out (n, n, B), which such blocks write contiguously). The fused
correction (``information_correction``) works one matrix at a time over scalars (the inverse
written out in :mod:`estimator.core.compiled_unrolled`) and writes Ω̃ in C order, one pass over
the batch's memory instead of three; it agrees with numpy to rounding (the tests hold it to
1e-12), not bit for bit.
"""

# mypy: disable-error-code="untyped-decorator"

from __future__ import annotations

from typing import Any

import numba
import numpy as np

from estimator.core.compiled_unrolled import inverse_4, inverse_6

#: Matrices per block: the kernels' work arrays (a few (n, n, block) arrays) stay in cache.
BLOCK = 256


# error_model="numpy": 1/0 → inf and √(negative) → NaN as numpy gives, never an exception.
# The innermost loops run over the matrices of a block (entry by entry, as the numpy
# reference does over the batch), so they vectorise and read the filter's usual layout —
# a transposed view of (n, n, B) memory — contiguously.
jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@jit
def _inverse_block(a: Any, s: int, m: int, L: Any, Li: Any, out: Any) -> None:
    """out[:, :, s:s+m] ← a[s:s+m]⁻¹ (a (B, n, n)) in the op order of
    ``dekf._inverse_spd_unrolled``: Cholesky, L⁻¹, L⁻ᵀ L⁻¹; NaN where not PD."""
    n = a.shape[1]
    for j in range(n):
        for b in range(m):
            L[j, j, b] = a[s + b, j, j]
        for k in range(j):
            for b in range(m):
                L[j, j, b] -= L[j, k, b] * L[j, k, b]
        for b in range(m):
            L[j, j, b] = np.sqrt(L[j, j, b])
            Li[j, j, b] = 1.0 / L[j, j, b]  # 1/d, the reference's inv_d
        for i in range(j + 1, n):
            for b in range(m):
                L[i, j, b] = a[s + b, i, j]
            for k in range(j):
                for b in range(m):
                    L[i, j, b] -= L[i, k, b] * L[j, k, b]
            for b in range(m):
                L[i, j, b] *= Li[j, j, b]
    # Li's diagonal: 1/L[i][i] (already there). Below it, column by column.
    for j in range(n):
        for i in range(j + 1, n):
            for b in range(m):
                Li[i, j, b] = L[i, j, b] * Li[j, j, b]
            for k in range(j + 1, i):
                for b in range(m):
                    Li[i, j, b] += L[i, k, b] * Li[k, j, b]
            for b in range(m):
                Li[i, j, b] = -(Li[i, j, b] * Li[i, i, b])
    for i in range(n):
        for j in range(i, n):
            for b in range(m):
                out[i, j, s + b] = Li[j, i, b] * Li[j, j, b]
            for k in range(j + 1, n):
                for b in range(m):
                    out[i, j, s + b] += Li[k, i, b] * Li[k, j, b]
            if i != j:
                for b in range(m):
                    out[j, i, s + b] = out[i, j, s + b]
    for b in range(m):
        if not L[n - 1, n - 1, b] > 0:  # a pivot ≤ 0 or NaN: not positive definite
            for i in range(n):
                for j in range(n):
                    out[i, j, s + b] = np.nan


@jit
def _matvec_block(mat: Any, v: Any, s: int, m: int, out: Any) -> None:
    """out[s:s+m] ← mat[:, :, s:s+m] @ v[s:s+m], summed from 0 in index order (what
    numpy's non-BLAS matmul does on the inverse's strided layout)."""
    n = v.shape[1]
    for i in range(n):
        for b in range(m):
            out[s + b, i] = 0.0
        for k in range(n):
            for b in range(m):
                out[s + b, i] += mat[i, k, s + b] * v[s + b, k]


@jit
def inverse_spd(flat: Any, out: Any) -> None:
    """out (n, n, B) ← the inverses of flat (B, n, n)."""
    n = flat.shape[1]
    L = np.empty((n, n, BLOCK))
    Li = np.empty((n, n, BLOCK))
    for s in range(0, flat.shape[0], BLOCK):
        _inverse_block(flat, s, min(BLOCK, flat.shape[0] - s), L, Li, out)


@jit
def _inverse_one(mat: Any, b: int, L: Any, W: Any, inverse: Any, ob: int) -> bool:
    """inverse[:, :, ob] ← mat[b]⁻¹ by Cholesky (L), L⁻¹ (W) and L⁻ᵀ L⁻¹, in scratch (n, n)
    arrays; False (and nothing written) when mat[b] is not positive definite."""
    n = mat.shape[1]
    for j in range(n):
        d = mat[b, j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0:  # a pivot ≤ 0 or NaN
            return False
        d = np.sqrt(d)
        L[j, j] = d
        inv_d = 1.0 / d
        for i in range(j + 1, n):
            t = mat[b, i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t * inv_d
    for i in range(n):
        W[i, i] = 1.0 / L[i, i]
    for j in range(n):
        for i in range(j + 1, n):
            t = 0.0
            for k in range(j, i):
                t += L[i, k] * W[k, j]
            W[i, j] = -t * W[i, i]
    for i in range(n):
        for j in range(i, n):
            t = 0.0
            for k in range(j, n):
                t += W[k, i] * W[k, j]
            inverse[i, j, ob] = t
            inverse[j, i, ob] = t
    return True


@jit
def _inverse_into(mat: Any, b: int, L: Any, W: Any, inverse: Any, ob: int) -> bool:
    """:func:`_inverse_one`, written out over scalars for the models' n = 4 and 6."""
    n = mat.shape[1]
    ok: bool
    if n == 6:
        ok = inverse_6(mat, b, inverse, ob)
    elif n == 4:
        ok = inverse_4(mat, b, inverse, ob)
    else:
        ok = _inverse_one(mat, b, L, W, inverse, ob)
    return ok


@jit
def inverse_matvec(v: Any, mat: Any, inverse: Any, product: Any) -> None:
    """inverse (n, n, B) ← mat⁻¹ and product (B, n) ← mat⁻¹ v, for mat (B, n, n)."""
    n = mat.shape[1]
    L = np.empty((n, n, BLOCK))
    Li = np.empty((n, n, BLOCK))
    for s in range(0, mat.shape[0], BLOCK):
        m = min(BLOCK, mat.shape[0] - s)
        _inverse_block(mat, s, m, L, Li, inverse)
        _matvec_block(inverse, v, s, m, product)


@jit
def information_correction(
    mean: Any, cov: Any, C: Any, w: Any, wy: Any, z_out: Any, omega_out: Any
) -> None:
    """Algorithm 1 lines 3 and 9–10 fused, one matrix at a time: Ω = P⁻¹, z = Ω x̂, then
    z̃ = z + C·(w ỹ), Ω̃ = Ω + w·(C Cᵀ); mean (B, n), cov (B, n, n), C (B, n), w and w ỹ (B,);
    Ω̃ (B, n, n) in C order. NaN where P is not positive definite."""
    B, n = mean.shape
    L = np.empty((n, n))
    W = np.empty((n, n))
    omega = np.empty((n, n, 1))
    for b in range(B):
        if not _inverse_into(cov, b, L, W, omega, 0):
            for i in range(n):
                z_out[b, i] = np.nan
                for j in range(n):
                    omega_out[b, i, j] = np.nan
            continue
        for i in range(n):
            t = 0.0
            for k in range(n):
                t += omega[i, k, 0] * mean[b, k]
            z_out[b, i] = t + C[b, i] * wy[b]
            for j in range(n):
                omega_out[b, i, j] = omega[i, j, 0] + w[b] * (C[b, i] * C[b, j])


@jit
def predict_constant_velocity(
    mean: Any, cov: Any, dt: float, a: int, Q: Any, mean_next: Any, cov_next: Any
) -> None:
    """``dekf.predict_constant_velocity`` in its op order: mean (B, n), cov (B, n, n) →
    mean_next (B, n), cov_next (n, n, B)."""
    B, n = mean.shape
    for i in range(n):
        for b in range(B):
            mean_next[b, i] = mean[b, i]
    for i in range(a):
        for b in range(B):
            mean_next[b, i] += dt * mean[b, a + i]
    for i in range(n):
        for j in range(n):
            q = Q[i, j]
            for b in range(B):
                cov_next[i, j, b] = cov[b, i, j] + q
    for i in range(a):
        for j in range(a):
            for b in range(B):
                d_dt = dt * cov[b, a + i, a + j]
                cov_next[i, a + j, b] += d_dt
                cov_next[a + i, j, b] += d_dt
                cross = cov[b, i, a + j] + cov[b, j, a + i]
                cov_next[i, j, b] += dt * cross + dt * d_dt
