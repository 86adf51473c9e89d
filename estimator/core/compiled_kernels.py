"""The numba kernels behind :mod:`estimator.core.compiled` (imported only where numba is).

Module-level functions, so numba caches their machine code on disk (``cache=True``) and a new
process loads it instead of compiling again. Each does, per matrix, what its numpy reference in
:mod:`estimator.core.dekf` does, operation for operation and in the same order.
"""

# mypy: disable-error-code="untyped-decorator"

from __future__ import annotations

from typing import Any

import numba
import numpy as np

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


@jit
def correction_update(
    z: Any, omega: Any, C: Any, w: Any, wy: Any, z_out: Any, omega_out: Any
) -> None:
    """Algorithm 1 lines 9–10 per range, in ``dekf.correct``'s op order: z̃ = z + C·(w ỹ),
    Ω̃ = Ω + w·(C Cᵀ), for z (B, n), Ω (B, n, n), C (B, n), w and w ỹ (B,); Ω̃ in C order."""
    B, n = z.shape
    for s in range(0, B, BLOCK):
        e = min(B, s + BLOCK)
        for i in range(n):
            for b in range(s, e):
                z_out[b, i] = z[b, i] + C[b, i] * wy[b]
            for j in range(n):
                for b in range(s, e):
                    omega_out[b, i, j] = omega[b, i, j] + w[b] * (C[b, i] * C[b, j])
