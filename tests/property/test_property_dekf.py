"""Hypothesis properties of the DEKF (estimator.core.dekf): Ω stays SPD, fusion is order-free,
the information form round-trips, inverse_spd is the exactly symmetric inverse on both sides of
its batch threshold and NaN for exactly the matrices that are not positive definite."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.core import dekf
from estimator.core.models import PAPER_MODEL, SURFACE_MODEL, TargetModel
from estimator.core.types import FloatArray

MODELS = st.sampled_from([PAPER_MODEL, SURFACE_MODEL])


def is_spd(matrix: FloatArray) -> bool:
    if not np.array_equal(matrix, np.swapaxes(matrix, -1, -2)):
        return False
    try:
        np.linalg.cholesky(matrix)
    except np.linalg.LinAlgError:
        return False
    return True


@st.composite
def spd_matrix(
    draw: st.DrawFn, n: int, log10_min: float = -2.0, log10_max: float = 3.0
) -> FloatArray:
    """A random SPD matrix Uᵀ diag(λ) U with eigenvalues in [10^min, 10^max]."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    U, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eig = 10.0 ** rng.uniform(log10_min, log10_max, n)
    return np.asarray(dekf.symmetrize(U @ np.diag(eig) @ U.T))


operation = st.one_of(
    st.tuples(st.just("correct"), st.floats(-200, 200), st.floats(-200, 200), st.floats(-80, 0),
              st.floats(-30.0, 30.0)),
    st.tuples(st.just("fuse"), st.floats(0.01, 0.99), st.integers(0, 2**32 - 1)),
    st.tuples(st.just("predict"), st.sampled_from([0.1, 0.5, 2.0])),
)  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(
    model=MODELS,
    seed=st.integers(0, 2**32 - 1),
    ops=st.lists(operation, min_size=1, max_size=25),
)
def test_information_matrix_stays_spd(model: TargetModel, seed: int, ops: list[tuple]) -> None:  # type: ignore[type-arg]
    rng = np.random.default_rng(seed)
    n = model.dim
    mean = rng.normal(0.0, 50.0, (2, n))  # M = 2 targets
    variances = np.array([100.0] * model.axes + [1.0] * model.axes)
    cov = np.broadcast_to(np.diag(variances), (2, n, n)).copy()
    for op in ops:
        if op[0] == "correct":
            tracker = np.array([op[1], op[2], op[3]])
            true_range = np.linalg.norm(model.positions(mean) - tracker, axis=-1)
            ranges = np.maximum(true_range + op[4], 0.0)
            ranges[rng.random(2) < 0.3] = np.nan
            z, omega = dekf.correct(model, mean, cov, ranges, tracker, 10.0)
            assert is_spd(omega)
            mean, cov = dekf.state_form(z, omega)
        elif op[0] == "fuse":
            z, omega = dekf.information_form(mean, cov)
            other_rng = np.random.default_rng(op[2])
            other_cov = cov * other_rng.uniform(0.5, 2.0) + np.eye(n) * other_rng.uniform(0, 1)
            z2, omega2 = dekf.information_form(mean + other_rng.normal(0, 5, mean.shape), other_cov)
            w = np.array([op[1], 1.0 - op[1]])
            z_f, omega_f = dekf.fuse(w, np.stack([z, z2]), np.stack([omega, omega2]))
            assert is_spd(omega_f)
            mean, cov = dekf.state_form(z_f, omega_f)
        else:
            F = model.transition_matrix(op[1])
            Q = model.process_noise(op[1], 0.05**2)
            mean, cov = dekf.predict(mean, cov, F, Q)
            assert is_spd(cov)
        _, omega_now = dekf.information_form(mean, cov)
        assert is_spd(omega_now), op
        assert is_spd(cov), op
        assert np.all(np.isfinite(mean))


@settings(max_examples=80, deadline=None)
@given(
    K=st.integers(1, 6),
    seed=st.integers(0, 2**32 - 1),
    perm_seed=st.integers(0, 2**32 - 1),
)
def test_fusion_does_not_depend_on_message_order(K: int, seed: int, perm_seed: int) -> None:
    rng = np.random.default_rng(seed)
    M, n = 3, 6
    z = rng.normal(0.0, 10.0, (K, M, n))
    A = rng.normal(size=(K, M, n, n))
    omega = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(n)
    w = rng.dirichlet(np.ones(K))
    perm = np.random.default_rng(perm_seed).permutation(K)
    z1, omega1 = dekf.fuse(w, z, omega)
    z2, omega2 = dekf.fuse(w[perm], z[perm], omega[perm])
    np.testing.assert_allclose(z2, z1, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(omega2, omega1, rtol=1e-12, atol=1e-12)
    assert np.array_equal(omega1, np.swapaxes(omega1, -1, -2))


@settings(max_examples=100, deadline=None)
@given(
    n=st.sampled_from([4, 6]),
    data=st.data(),
)
def test_information_form_round_trip(n: int, data: st.DataObject) -> None:
    cov = data.draw(spd_matrix(n, -2.0, 4.0))
    mean = np.asarray(data.draw(st.lists(st.floats(-1e3, 1e3), min_size=n, max_size=n)))
    z, omega = dekf.information_form(mean, cov)
    mean2, cov2 = dekf.state_form(z, omega)
    # condition number ≤ 10⁶: relative errors of order 10⁶·ε
    scale = float(np.max(np.abs(cov)))
    np.testing.assert_allclose(cov2, cov, rtol=0, atol=1e-8 * scale)
    np.testing.assert_allclose(
        mean2, mean, rtol=0, atol=1e-7 * max(1.0, float(np.max(np.abs(mean))))
    )
    assert np.array_equal(cov2, np.swapaxes(cov2, -1, -2))


EPS = float(np.finfo(np.float64).eps)
# Batch sizes on both sides of the unrolled-Cholesky threshold (64) and well inside each path.
BATCHES = st.one_of(st.sampled_from([63, 64, 65]), st.integers(1, 200))


def spd_batch(seed: int, batch: int, n: int, log10_cond: float) -> FloatArray:
    """(batch, n, n) exactly symmetric SPD matrices of condition 10^log10_cond, random scales."""
    rng = np.random.default_rng(seed)
    U, _ = np.linalg.qr(rng.normal(size=(batch, n, n)))
    lam = 10.0 ** rng.uniform(0.0, log10_cond, (batch, n))
    lam[:, 0], lam[:, -1] = 1.0, 10.0**log10_cond
    lam *= 10.0 ** rng.uniform(-4.0, 4.0, (batch, 1))
    return dekf.symmetrize(U @ (lam[..., None] * np.swapaxes(U, -1, -2)))


@settings(max_examples=80, deadline=None)
@given(
    n=st.sampled_from([4, 6]),
    batch=BATCHES,
    log10_cond=st.floats(0.0, 8.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_inverse_spd_is_the_symmetric_inverse(
    n: int, batch: int, log10_cond: float, seed: int
) -> None:
    A = spd_batch(seed, batch, n, log10_cond)
    X = dekf.inverse_spd(A)
    assert np.array_equal(X, np.swapaxes(X, -1, -2))  # exactly symmetric
    reference = np.linalg.inv(A)
    err = np.abs(X - reference).max(axis=(-1, -2))
    scale = np.abs(reference).max(axis=(-1, -2))
    assert np.all(err <= 10.0 * 10.0**log10_cond * EPS * scale)
    # the other path agrees: pad a small batch past the threshold, or cut a large one below it
    other = A[np.arange(64) % batch] if batch < 64 else A[:63]
    k = min(batch, 63)
    X_other = dekf.inverse_spd(other)[:k]
    np.testing.assert_array_equal(X_other, np.swapaxes(X_other, -1, -2))
    err_paths = np.abs(X_other - X[:k]).max(axis=(-1, -2))
    assert np.all(err_paths <= 20.0 * 10.0**log10_cond * EPS * scale[:k])


_BAD = st.sampled_from(["indefinite", "singular"])


@settings(max_examples=80, deadline=None)
@given(
    n=st.sampled_from([4, 6]),
    batch=BATCHES,
    seed=st.integers(0, 2**32 - 1),
    bad=st.lists(st.tuples(st.integers(0, 10**6), _BAD), min_size=1, max_size=4),
)
def test_inverse_spd_non_spd_matrices_are_nan_and_leave_the_others(
    n: int, batch: int, seed: int, bad: list[tuple[int, str]]
) -> None:
    rng = np.random.default_rng(seed)
    A = spd_batch(seed, batch, n, 6.0)
    clean = dekf.inverse_spd(A)
    mixed = A.copy()
    is_bad = np.zeros(batch, dtype=bool)
    for position, kind in bad:
        i = position % batch
        lam = 10.0 ** rng.uniform(-2.0, 2.0, n)
        if kind == "indefinite":  # one negative eigenvalue, anywhere, rotated
            lam[rng.integers(n)] *= -1.0
            U, _ = np.linalg.qr(rng.normal(size=(n, n)))
        else:  # a zero eigenvalue: exact zero row and column, permuted
            lam[rng.integers(n)] = 0.0
            U = np.eye(n)[rng.permutation(n)]
        mixed[i] = dekf.symmetrize(U @ np.diag(lam) @ U.T)
        is_bad[i] = True
    X = dekf.inverse_spd(mixed)
    assert np.all(np.isnan(X[is_bad]))
    assert np.array_equal(X[~is_bad], clean[~is_bad])  # bit for bit
