"""Unit tests of the distributed EKF, Algorithm 1 (estimator.core.dekf).

The oracle is a covariance-form EKF written here from the textbook equations (Stone Soup's
pattern): the information-form DEKF with N = 1 must give the same estimates.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from estimator.core import dekf
from estimator.core.models import PAPER_MODEL, SURFACE_MODEL, TargetModel
from estimator.core.tracker import correct as tracker_correct
from estimator.core.tracker import (
    fuse_predict_control,
    initial_tracker_state,
    make_tracker_params,
)
from estimator.core.types import FloatArray, NonFiniteInputError

SIGMA_M = 10.0
Q_TILDE = 0.05**2
# The paper's prior for target 1 in NED (v_down = +0.1) and P₀ = diag{100, 100, 100, 1, 1, 0.1}.
PRIOR_MEAN_NED = np.array([5.0, 0.0, 0.0, 0.2, 0.2, 0.1])
PRIOR_VAR_NED = np.array([100.0, 100.0, 100.0, 1.0, 1.0, 0.1])


# --- an independent covariance-form EKF ------------------------------------------------------


def hand_f_q(axes: int, dt: float) -> tuple[FloatArray, FloatArray]:
    """F and Q of the white-noise-acceleration model, built element by element."""
    n = 2 * axes
    F = np.eye(n)
    Q = np.zeros((n, n))
    for i in range(axes):
        F[i, axes + i] = dt
        Q[i, i] = Q_TILDE * dt**3 / 3.0
        Q[i, axes + i] = Q[axes + i, i] = Q_TILDE * dt**2 / 2.0
        Q[axes + i, axes + i] = Q_TILDE * dt
    return F, Q


def ekf_update(
    x: FloatArray, P: FloatArray, y: float, tracker: FloatArray, axes: int
) -> tuple[FloatArray, FloatArray]:
    """Covariance-form EKF update with K = P Cᵀ (C P Cᵀ + σ²)⁻¹ and the Joseph form."""
    q = np.zeros(3)
    q[:axes] = x[:axes]
    diff = q - tracker
    d = float(np.linalg.norm(diff))
    C = np.zeros((1, x.size))
    C[0, :axes] = diff[:axes] / d
    S = float((C @ P @ C.T)[0, 0]) + SIGMA_M**2
    K = P @ C.T / S
    x_new = x + K[:, 0] * (y - d)
    I_KC = np.eye(x.size) - K @ C
    P_new = I_KC @ P @ I_KC.T + SIGMA_M**2 * (K @ K.T)
    return x_new, P_new


def prior_for(model: TargetModel) -> tuple[FloatArray, FloatArray]:
    keep = [0, 1, 2, 3, 4, 5] if model.axes == 3 else [0, 1, 3, 4]
    return PRIOR_MEAN_NED[keep].copy(), np.diag(PRIOR_VAR_NED[keep])


def scenario_data(steps: int, dt: float, seed: int) -> tuple[FloatArray, FloatArray]:
    """Tracker positions (T, 3) circling a moving target, and ranges (T,) every 2 s (else NaN)."""
    t = np.arange(steps + 1) * dt
    target = np.stack([30 * np.sin(0.01 * t), -0.1 * t, np.zeros_like(t)], axis=-1)  # eq. (19)
    tracker = target + np.stack(
        [50 * np.cos(0.1 * t), 50 * np.sin(0.1 * t), np.full_like(t, -20.0)], axis=-1
    )
    rng = np.random.default_rng(seed)
    true_range = np.linalg.norm(tracker - target, axis=-1)
    ranges = true_range + SIGMA_M * rng.standard_normal(t.size)
    every = round(2.0 / dt)
    ranges[np.arange(t.size) % every != 0] = np.nan
    return tracker, ranges


# --- (a) one correction: information form = covariance form ---------------------------------


@pytest.mark.parametrize("model", [PAPER_MODEL, SURFACE_MODEL], ids=lambda m: m.name)
def test_correction_information_form_equals_covariance_update(model: TargetModel) -> None:
    x, P = prior_for(model)
    P = P.copy()
    P[0, 1] = P[1, 0] = 20.0  # some correlation
    tracker = np.array([40.0, -30.0, -20.0])
    y = 57.0
    z, omega = dekf.correct(model, x[None], P[None], np.array([y]), tracker, SIGMA_M)
    mean, cov = dekf.state_form(z[0], omega[0])
    x_ref, P_ref = ekf_update(x, P, y, tracker, model.axes)
    np.testing.assert_allclose(mean, x_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(cov, P_ref, rtol=1e-10, atol=1e-10)
    # lines 9–10 by hand: Ω̃ = Ω + CᵀC/σ², z̃ = z + Cᵀ(y − d + C x)/σ²
    diff = np.zeros(3)
    diff[: model.axes] = x[: model.axes]
    diff -= tracker
    d = float(np.linalg.norm(diff))
    C = np.zeros(model.dim)
    C[: model.axes] = diff[: model.axes] / d
    omega0 = np.linalg.inv(P)
    np.testing.assert_allclose(omega[0], omega0 + np.outer(C, C) / SIGMA_M**2, rtol=1e-12)
    np.testing.assert_allclose(
        z[0], omega0 @ x + C * (y - d + C @ x) / SIGMA_M**2, rtol=1e-12, atol=1e-14
    )


# --- (b) the key test: DEKF with N = 1 over 200 s equals the covariance-form EKF ------------


@pytest.mark.parametrize("model", [PAPER_MODEL, SURFACE_MODEL], ids=lambda m: m.name)
def test_dekf_n1_matches_covariance_ekf_over_200_s(model: TargetModel) -> None:
    dt, steps = 0.1, 2000
    trackers, ranges = scenario_data(steps, dt, seed=11)
    F, Q = hand_f_q(model.axes, dt)
    F_model, Q_model = model.transition_matrix(dt), model.process_noise(dt, Q_TILDE)
    x_ref, P_ref = prior_for(model)
    mean, cov = x_ref[None].copy(), P_ref[None].copy()  # M = 1 target
    worst = 0.0
    for k in range(steps + 1):
        # DEKF: correct → fuse with weight [1] on its own message → state form → predict
        z, omega = dekf.correct(model, mean, cov, ranges[k : k + 1], trackers[k], SIGMA_M)
        z_f, omega_f = dekf.fuse(np.array([1.0]), z[None], omega[None])
        mean_kk, cov_kk = dekf.state_form(z_f, omega_f)
        mean, cov = dekf.predict(mean_kk, cov_kk, F_model, Q_model)
        # EKF
        if not math.isnan(ranges[k]):
            x_ref, P_ref = ekf_update(x_ref, P_ref, float(ranges[k]), trackers[k], model.axes)
        worst = max(worst, float(np.max(np.abs(mean_kk[0, : model.axes] - x_ref[: model.axes]))))
        x_ref, P_ref = F @ x_ref, F @ P_ref @ F.T + Q
        err = float(np.max(np.abs(mean[0, : model.axes] - x_ref[: model.axes])))
        assert err <= 1e-6, f"step {k}: DEKF and EKF differ by {err} m"
        worst = max(worst, err)
    np.testing.assert_allclose(cov[0], P_ref, rtol=1e-6, atol=1e-9)
    assert worst <= 1e-6
    # the ranges did something: far tighter than the prior predicted 200 s without them
    _, P_open = prior_for(model)
    for _ in range(steps + 1):
        P_open = F @ P_open @ F.T + Q
    pos = slice(0, model.axes)
    assert np.trace(P_ref[pos, pos]) < 0.05 * np.trace(P_open[pos, pos])


def test_tracker_pipeline_n1_matches_covariance_ekf() -> None:
    """The same check through tracker.correct and tracker.fuse_predict_control (N = 1)."""
    model = PAPER_MODEL
    dt, steps = 0.1, 600
    params = make_tracker_params(model=model, dt_s=dt, range_sigma_m=SIGMA_M, q_tilde=Q_TILDE)
    trackers, ranges = scenario_data(steps, dt, seed=5)
    x_ref, P_ref = prior_for(model)
    F, Q = hand_f_q(3, dt)
    state = initial_tracker_state(params, x_ref[None], P_ref[None], np.asarray(5.49))
    for k in range(steps + 1):
        state, msg = tracker_correct(params, state, ranges[k : k + 1], trackers[k])
        messages = type(msg)(
            information_vector=msg.information_vector[None],
            information_matrix=msg.information_matrix[None],
        )
        state, _, _, diag = fuse_predict_control(
            params, state, np.array([1.0]), messages, np.zeros(0), np.zeros(0), np.zeros(0),
            np.asarray(0.0), trackers[k], np.eye(3), k * dt,
        )  # fmt: skip
        if not math.isnan(ranges[k]):
            x_ref, P_ref = ekf_update(x_ref, P_ref, float(ranges[k]), trackers[k], 3)
        np.testing.assert_allclose(diag.estimate_mean[0], x_ref, rtol=0, atol=1e-6)
        x_ref, P_ref = F @ x_ref, F @ P_ref @ F.T + Q
        np.testing.assert_allclose(state.mean[0, :3], x_ref[:3], rtol=0, atol=1e-6)


# --- (c) the literal information-form prediction, line 20 ------------------------------------


def _fractions(a: FloatArray) -> list[list[Fraction]]:
    return [[Fraction(float(v)) for v in row] for row in np.atleast_2d(a)]


def _fmul(a: list[list[Fraction]], b: list[list[Fraction]]) -> list[list[Fraction]]:
    columns = list(zip(*b, strict=True))
    return [
        [sum((x * y for x, y in zip(r, c, strict=True)), Fraction(0)) for c in columns] for r in a
    ]


def _finv(a: list[list[Fraction]]) -> list[list[Fraction]]:
    """Exact Gauss–Jordan inverse over the rationals."""
    n = len(a)
    m = [row[:] + [Fraction(int(i == j)) for j in range(n)] for i, row in enumerate(a)]
    for c in range(n):
        p = next(r for r in range(c, n) if m[r][c] != 0)
        m[c], m[p] = m[p], m[c]
        pivot = m[c][c]
        m[c] = [v / pivot for v in m[c]]
        for r in range(n):
            if r != c and m[r][c] != 0:
                f = m[r][c]
                m[r] = [u - f * v for u, v in zip(m[r], m[c], strict=True)]
    return [row[n:] for row in m]


def exact_predicted_information(
    P: FloatArray, F: FloatArray, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """(F P Fᵀ + Q)⁻¹ computed exactly in rational arithmetic, then rounded once to float64."""
    Fq = _fractions(F)
    FT = [list(col) for col in zip(*Fq, strict=True)]
    FPFt = _fmul(_fmul(Fq, _fractions(P)), FT)
    Pn = [
        [u + v for u, v in zip(r1, r2, strict=True)]
        for r1, r2 in zip(FPFt, _fractions(Q), strict=True)
    ]
    omega = _finv(Pn)
    return np.array([[float(v) for v in row] for row in Pn]), np.array(
        [[float(v) for v in row] for row in omega]
    )


def _test_covariance() -> tuple[FloatArray, FloatArray]:
    x = PRIOR_MEAN_NED.copy()
    P = np.diag(PRIOR_VAR_NED)
    P[0, 3] = P[3, 0] = 5.0
    P[1, 4] = P[4, 1] = -3.0
    return x, P


def test_literal_prediction_agrees_with_stable_at_dt_1() -> None:
    x, P = _test_covariance()
    F, Q = PAPER_MODEL.transition_matrix(1.0), PAPER_MODEL.process_noise(1.0, Q_TILDE)
    z, omega = dekf.information_form(x, P)
    z_lit, omega_lit = dekf.predict_information_literal(z, omega, F, Q)
    mean, cov = dekf.predict(x, P, F, Q)
    z_st, omega_st = dekf.information_form(mean, cov)
    np.testing.assert_allclose(omega_lit, omega_st, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(z_lit, z_st, rtol=1e-9, atol=1e-12)
    # and x̂_{k+1|k} = F x̂ (line 19)
    np.testing.assert_allclose(mean, F @ x, rtol=1e-15)


def test_stable_prediction_is_more_accurate_than_literal_at_dt_0_1() -> None:
    """Against an exact rational reference of (F P Fᵀ + Q)⁻¹.

    Measured (x86-64, numpy/OpenBLAS): relative error of Ω_{k+1|k} ≈ 2e-10 for the literal
    line 20 at Δt = 0.1 s (W = Q⁻¹ has entries ≈ 10⁷ and cancels down to Ω ≈ 10⁻²…10), against
    ≈ 2e-16 for the covariance form; at Δt = 1 s the literal error is ≈ 2e-13.
    """
    x, P = _test_covariance()
    errors: dict[float, tuple[float, float]] = {}
    for dt in (1.0, 0.1):
        F, Q = PAPER_MODEL.transition_matrix(dt), PAPER_MODEL.process_noise(dt, Q_TILDE)
        P_exact, omega_exact = exact_predicted_information(P, F, Q)
        z, omega = dekf.information_form(x, P)
        _, omega_lit = dekf.predict_information_literal(z, omega, F, Q)
        _, cov = dekf.predict(x, P, F, Q)
        omega_st = np.linalg.inv(cov)
        scale = np.linalg.norm(omega_exact)
        err_lit = float(np.linalg.norm(omega_lit - omega_exact) / scale)
        err_st = float(np.linalg.norm(omega_st - omega_exact) / scale)
        errors[dt] = (err_lit, err_st)
        np.testing.assert_allclose(cov, P_exact, rtol=1e-15, atol=0)
        assert err_st <= err_lit
        assert err_st < 1e-14
    lit_small, st_small = errors[0.1]
    lit_big, _ = errors[1.0]
    # the literal form degrades as Δt shrinks: by orders of magnitude, not rounding noise
    assert lit_small > 10 * lit_big
    assert lit_small > 1e3 * max(st_small, 1e-17)


# --- (d) fusion of identical estimates ------------------------------------------------------


def test_fusing_identical_estimates_changes_nothing() -> None:
    rng = np.random.default_rng(2)
    x, P = _test_covariance()
    z, omega = dekf.information_form(np.stack([x, 2 * x]), np.stack([P, 3 * P]))  # M = 2
    for K in (1, 2, 3, 5):
        for _ in range(5):
            w = rng.dirichlet(np.ones(K))
            zs = np.broadcast_to(z, (K, *z.shape))
            omegas = np.broadcast_to(omega, (K, *omega.shape))
            z_f, omega_f = dekf.fuse(w, zs, omegas)
            np.testing.assert_allclose(z_f, z, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(omega_f, omega, rtol=1e-13, atol=1e-15)
            mean, cov = dekf.state_form(z_f, omega_f)
            np.testing.assert_allclose(mean[0], x, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(cov[1], 3 * P, rtol=1e-10, atol=1e-12)


def test_fusion_is_the_weighted_sum_hand_example() -> None:
    z = np.array([[[1.0, 2.0]], [[3.0, 6.0]]])  # K = 2, M = 1, n = 2
    omega = np.array([[[[2.0, 0.0], [0.0, 2.0]]], [[[4.0, 1.0], [1.0, 4.0]]]])
    z_f, omega_f = dekf.fuse(np.array([0.25, 0.75]), z, omega)
    np.testing.assert_allclose(z_f, [[2.5, 5.0]])
    np.testing.assert_allclose(omega_f, [[[3.5, 0.75], [0.75, 3.5]]])


def test_fusion_batched_like_the_batch_runner() -> None:
    # weights (N, N) against messages (S, 1, N, M, n): receiver i gets Σₙ π[i, n] message n
    rng = np.random.default_rng(4)
    S, N, M, n = 2, 3, 2, 4
    z = rng.normal(size=(S, 1, N, M, n))
    A = rng.normal(size=(S, 1, N, M, n, n))
    omega = A @ np.swapaxes(A, -1, -2) + np.eye(n)
    W = dekf.metropolis_weights(~np.eye(N, dtype=bool))
    z_f, omega_f = dekf.fuse(W, z, omega)
    assert z_f.shape == (S, N, M, n)
    for s in range(S):
        for i in range(N):
            np.testing.assert_allclose(z_f[s, i], np.einsum("k,kma->ma", W[i], z[s, 0]))
            np.testing.assert_allclose(omega_f[s, i], np.einsum("k,kmab->mab", W[i], omega[s, 0]))


# --- (e) Metropolis weights ------------------------------------------------------------------


def _graphs() -> dict[str, np.ndarray]:
    n = 6
    complete = ~np.eye(n, dtype=bool)
    ring = np.zeros((n, n), dtype=bool)
    path = np.zeros((n, n), dtype=bool)
    for i in range(n - 1):
        ring[i, i + 1] = ring[i + 1, i] = path[i, i + 1] = path[i + 1, i] = True
    ring[0, n - 1] = ring[n - 1, 0] = True
    out = {"complete": complete, "ring": ring, "path": path}
    rng = np.random.default_rng(8)
    for r in range(5):
        upper = np.triu(rng.random((7, 7)) < 0.4, 1)
        out[f"random{r}"] = upper | upper.T
    out["isolated"] = np.zeros((3, 3), dtype=bool)
    return out


@pytest.mark.parametrize("name", list(_graphs()))
def test_metropolis_weights_doubly_stochastic(name: str) -> None:
    adj = _graphs()[name]
    W = dekf.metropolis_weights(adj)
    np.testing.assert_allclose(W, W.T, rtol=0, atol=0)
    np.testing.assert_allclose(W.sum(axis=0), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, rtol=0, atol=1e-15)
    assert np.all(W >= 0)
    assert np.all(W[~adj & ~np.eye(len(adj), dtype=bool)] == 0)  # no weight off the graph
    deg = adj.sum(axis=1)
    for i in range(len(adj)):
        for j in range(len(adj)):
            if adj[i, j]:
                assert W[i, j] == pytest.approx(1.0 / (1.0 + max(deg[i], deg[j])))


def test_metropolis_hand_values() -> None:
    # path 1–2–3: degrees 1, 2, 1 → edge weights 1/3, self 2/3, 1/3, 2/3
    adj = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=bool)
    third = 1.0 / 3.0
    np.testing.assert_allclose(
        dekf.metropolis_weights(adj),
        [[2 * third, third, 0.0], [third, third, third], [0.0, third, 2 * third]],
    )
    # complete graph of 3: every weight 1/3; self loops in the input are ignored
    np.testing.assert_allclose(dekf.metropolis_weights(np.ones((3, 3), dtype=bool)), third)
    # batched over a leading axis
    both = dekf.metropolis_weights(np.stack([adj, ~np.eye(3, dtype=bool)]))
    assert both.shape == (2, 3, 3)
    np.testing.assert_allclose(both[1], third)


@pytest.mark.parametrize("name", list(_graphs()))
def test_metropolis_row_equals_the_matrix_row(name: str) -> None:
    adj = _graphs()[name]
    W = dekf.metropolis_weights(adj)
    deg = adj.sum(axis=1)
    for i in range(len(adj)):
        peers = np.flatnonzero(adj[i])
        row = dekf.metropolis_row(int(deg[i]), deg[peers].astype(np.float64))
        assert row.sum() == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(row, np.concatenate([[W[i, i]], W[i, peers]]), atol=1e-15)


def test_metropolis_row_renormalises_over_missing() -> None:
    # own degree 2, one peer present (degree 2), one missing: [1/3, 1/3] / (2/3) = [1/2, 1/2]
    np.testing.assert_allclose(dekf.metropolis_row(2, np.array([2.0]), missing_peers=1), [0.5, 0.5])
    # own degree 3, peers of degree 1 and 4 present, one missing (weight 1/4 assumed):
    # peers 1/4, 1/5; self 1 − 1/4 − 1/5 − 1/4 = 0.3; sum present = 0.75
    row = dekf.metropolis_row(3, np.array([1.0, 4.0]), missing_peers=1)
    np.testing.assert_allclose(row, np.array([0.3, 0.25, 0.2]) / 0.75)
    assert row.sum() == pytest.approx(1.0)
    # everything missing: all weight on self
    np.testing.assert_allclose(dekf.metropolis_row(2, np.zeros(0), missing_peers=2), [1.0])


# --- (f) missing and bad input ---------------------------------------------------------------


def test_nan_ranges_mean_no_measurement() -> None:
    model = PAPER_MODEL
    x, P = _test_covariance()
    mean = np.stack([x, x + 10.0])
    cov = np.stack([P, 2 * P])
    tracker = np.array([50.0, 0.0, -20.0])
    z0, omega0 = dekf.information_form(mean, cov)
    z, omega = dekf.correct(model, mean, cov, np.array([np.nan, np.nan]), tracker, SIGMA_M)
    np.testing.assert_allclose(z, z0, rtol=1e-15)
    np.testing.assert_allclose(omega, omega0, rtol=1e-15)
    # one target measured, the other missing: the missing one keeps its prior information
    z1, omega1 = dekf.correct(model, mean, cov, np.array([np.nan, 40.0]), tracker, SIGMA_M)
    np.testing.assert_allclose(z1[0], z0[0], rtol=1e-15)
    np.testing.assert_allclose(omega1[0], omega0[0], rtol=1e-15)
    assert not np.allclose(omega1[1], omega0[1])
    assert np.all(np.isfinite(z1)) and np.all(np.isfinite(omega1))


def test_bad_inputs_are_rejected() -> None:
    model = PAPER_MODEL
    x, P = _test_covariance()
    tracker = np.array([50.0, 0.0, -20.0])
    with pytest.raises(ValueError, match="Inf"):
        dekf.correct(model, x[None], P[None], np.array([np.inf]), tracker, SIGMA_M)
    with pytest.raises(ValueError, match="Inf"):
        dekf.correct(model, x[None], P[None], np.array([-np.inf]), tracker, SIGMA_M)
    with pytest.raises(NonFiniteInputError, match="tracker_position"):
        dekf.correct(model, x[None], P[None], np.array([40.0]), np.array([np.nan, 0, 0]), SIGMA_M)
    with pytest.raises(NonFiniteInputError, match="mean"):
        dekf.correct(model, np.full((1, 6), np.nan), P[None], np.array([40.0]), tracker, SIGMA_M)
    with pytest.raises(NonFiniteInputError, match="covariance"):
        dekf.correct(model, x[None], np.full((1, 6, 6), np.inf), np.array([40.0]), tracker, 10.0)
    for sigma in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="range_sigma_m"):
            dekf.correct(model, x[None], P[None], np.array([40.0]), tracker, sigma)
    with pytest.raises(NonFiniteInputError):
        dekf.fuse(np.array([np.nan]), np.zeros((1, 1, 6)), np.eye(6)[None, None])


def test_information_form_round_trip_hand_value() -> None:
    P = np.diag([4.0, 0.25])
    z, omega = dekf.information_form(np.array([2.0, 1.0]), P)
    np.testing.assert_allclose(omega, np.diag([0.25, 4.0]))
    np.testing.assert_allclose(z, [0.5, 4.0])
    mean, cov = dekf.state_form(z, omega)
    np.testing.assert_allclose(mean, [2.0, 1.0])
    np.testing.assert_allclose(cov, P)


@pytest.mark.parametrize("model", [PAPER_MODEL, SURFACE_MODEL], ids=lambda m: m.name)
def test_block_prediction_equals_the_general_form_and_is_exactly_symmetric(
    model: TargetModel,
) -> None:
    rng = np.random.default_rng(7)
    n = model.dim
    A = rng.standard_normal((5, 2, n, n))
    P = A @ np.swapaxes(A, -1, -2) + n * np.eye(n)
    x = rng.standard_normal((5, 2, n))
    F, Q = model.transition_matrix(0.1), model.process_noise(0.1, 0.0025)
    m1, P1 = dekf.predict(x, P, F, Q)
    m2, P2 = dekf.predict_constant_velocity(x, P, 0.1, model.axes, Q)
    np.testing.assert_allclose(m2, m1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(P2, P1, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(P2, np.swapaxes(P2, -1, -2))


# --- (g) inverse_spd: both paths around the batch threshold, non-SPD input ------------------

EPS = float(np.finfo(np.float64).eps)


def random_spd(rng: np.random.Generator, batch: int, n: int, cond: float) -> FloatArray:
    """(batch, n, n) exactly symmetric U diag(λ) Uᵀ, λ spanning [1, cond], times 10^[-3, 3]."""
    U, _ = np.linalg.qr(rng.normal(size=(batch, n, n)))
    lam = 10.0 ** rng.uniform(0.0, math.log10(cond), (batch, n))
    lam[:, 0], lam[:, -1] = 1.0, cond  # condition number cond exactly (in exact arithmetic)
    lam *= 10.0 ** rng.uniform(-3.0, 3.0, (batch, 1))
    return dekf.symmetrize(U @ (lam[..., None] * np.swapaxes(U, -1, -2)))


def assert_inverse(result: FloatArray, matrices: FloatArray, cond: float) -> None:
    """Exactly symmetric, and each matrix within 10·κ·ε (max norm) of ``np.linalg.inv``."""
    np.testing.assert_array_equal(result, np.swapaxes(result, -1, -2))
    reference = np.linalg.inv(matrices)
    err = np.abs(result - reference).max(axis=(-1, -2))
    scale = np.abs(reference).max(axis=(-1, -2))
    assert np.all(err <= 10.0 * cond * EPS * scale), float((err / (cond * EPS * scale)).max())


@pytest.mark.parametrize("cond", [1e2, 1e8])
@pytest.mark.parametrize("n", [4, 6])
@pytest.mark.parametrize("batch", [63, 64, 65, 200])
def test_inverse_spd_matches_numpy_around_the_batch_threshold(
    batch: int, n: int, cond: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(batch * 100 + n)
    A = random_spd(rng, batch, n, cond)
    lapack = dekf.symmetrize(np.linalg.inv(A))
    if batch >= 64:  # the unrolled Cholesky: LAPACK is not called at all

        def no_lapack(*_: object, **__: object) -> None:
            raise AssertionError("np.linalg called for a batch >= 64")

        monkeypatch.setattr(np.linalg, "inv", no_lapack)
        monkeypatch.setattr(np.linalg, "cholesky", no_lapack)
    X = dekf.inverse_spd(A)
    monkeypatch.undo()
    assert X.shape == A.shape
    assert_inverse(X, A, cond)
    if batch < 64:  # LAPACK's inverse, symmetrised
        np.testing.assert_array_equal(X, lapack)
    # leading axes are flattened: the same numbers, bit for bit
    if batch % 4 == 0:
        np.testing.assert_array_equal(
            dekf.inverse_spd(A.reshape(4, -1, n, n)), X.reshape(4, -1, n, n)
        )
    # a mixed batch: every condition number from 1 to cond
    mixed = np.stack([random_spd(rng, 1, n, c)[0] for c in np.geomspace(1.0, cond, batch)])
    assert_inverse(dekf.inverse_spd(mixed), mixed, cond)


def _bad_matrices(n: int, rng: np.random.Generator) -> dict[str, FloatArray]:
    """Non-SPD matrices: the indefinite diag(1, −2, 3, …), the same rotated, two singular ones
    (a zero pivot met mid-factorisation, and a zero last row/column)."""
    indefinite = np.diag(np.arange(1.0, n + 1.0) * np.where(np.arange(n) == 1, -1.0, 1.0))
    U, _ = np.linalg.qr(rng.normal(size=(n, n)))
    singular = np.eye(n) * 3.0
    singular[:2, :2] = [[4.0, 2.0], [2.0, 1.0]]  # pivot 1 − 2·2/4 = 0 exactly
    zero_last = np.diag(np.r_[np.ones(n - 1), 0.0])
    return {
        "indefinite": indefinite,
        "indefinite_rotated": dekf.symmetrize(U @ indefinite @ U.T),
        "singular": singular,
        "zero_last": zero_last,
    }


@pytest.mark.parametrize("n", [4, 6])
def test_inverse_spd_of_one_non_spd_matrix_is_nan(n: int) -> None:
    for name, matrix in _bad_matrices(n, np.random.default_rng(n)).items():
        alone = dekf.inverse_spd(matrix)  # (n, n): no batch axis
        assert alone.shape == (n, n) and np.all(np.isnan(alone)), (name, alone)


@pytest.mark.parametrize("n", [4, 6])
@pytest.mark.parametrize("batch", [5, 63, 64, 200])
def test_inverse_spd_non_spd_matrix_gives_nan_for_that_matrix_only(batch: int, n: int) -> None:
    rng = np.random.default_rng(batch + n)
    bad = _bad_matrices(n, rng)
    A = random_spd(rng, batch, n, 1e6)
    clean = dekf.inverse_spd(A)
    where = rng.choice(batch, size=len(bad), replace=False)
    mixed = A.copy()
    for i, matrix in zip(where, bad.values(), strict=True):
        mixed[i] = matrix
    X = dekf.inverse_spd(mixed)
    is_bad = np.zeros(batch, dtype=bool)
    is_bad[where] = True
    assert np.all(np.isnan(X[is_bad]))
    # the other matrices are unaffected: the same bits as without the bad ones
    np.testing.assert_array_equal(X[~is_bad], clean[~is_bad])
    # and through the callers: the bad covariances' information is NaN, the rest unchanged
    z, omega = dekf.information_form(np.ones((batch, n)), mixed)
    assert np.all(np.isnan(omega[is_bad])) and np.all(np.isnan(z[is_bad]))
    np.testing.assert_array_equal(omega[~is_bad], clean[~is_bad])
    _, cov = dekf.state_form(z, omega)
    assert np.all(np.isnan(cov[is_bad])) and np.all(np.isfinite(cov[~is_bad]))


def test_inverse_spd_docstring_example_diag_1_minus2_3_4() -> None:
    """NaN, not LAPACK's indefinite diag(1, −0.5, 1/3, 1/4), on both paths."""
    P = np.diag([1.0, -2.0, 3.0, 4.0])
    assert np.all(np.isnan(dekf.inverse_spd(P)))
    assert np.all(np.isnan(dekf.inverse_spd(np.broadcast_to(P, (64, 4, 4)))))
    np.testing.assert_allclose(np.linalg.inv(P).diagonal(), [1.0, -0.5, 1 / 3, 0.25])


# --- (h) fusion: one weight matrix over one shared set of messages --------------------------


def test_fusion_weight_matrix_over_shared_messages_hand_example() -> None:
    # weights (R = 2, K = 2), messages (K, M = 1, n = 2): receiver r gets Σₖ W[r, k] message k
    z = np.array([[[1.0, 2.0]], [[3.0, 6.0]]])
    omega = np.array([[[[2.0, 0.0], [0.0, 2.0]]], [[[4.0, 1.0], [1.0, 4.0]]]])
    W = np.array([[0.25, 0.75], [1.0, 0.0]])
    z_f, omega_f = dekf.fuse(W, z, omega)
    np.testing.assert_allclose(z_f, [[[2.5, 5.0]], [[1.0, 2.0]]])
    np.testing.assert_allclose(omega_f, [[[[3.5, 0.75], [0.75, 3.5]]], [[[2.0, 0.0], [0.0, 2.0]]]])


@pytest.mark.parametrize(("R", "K"), [(3, 3), (2, 5), (5, 2)])
def test_fusion_weight_matrix_over_shared_messages_equals_row_by_row(R: int, K: int) -> None:
    rng = np.random.default_rng(10 * R + K)
    M, n = 3, 6
    z = rng.normal(size=(K, M, n))
    A = rng.normal(size=(K, M, n, n))
    omega = dekf.symmetrize(A @ np.swapaxes(A, -1, -2) + np.eye(n))
    W = rng.dirichlet(np.ones(K), size=R)  # rows sum to 1, W ≠ Wᵀ
    z_f, omega_f = dekf.fuse(W, z, omega)
    assert z_f.shape == (R, M, n) and omega_f.shape == (R, M, n, n)
    for r in range(R):
        np.testing.assert_allclose(z_f[r], np.einsum("k,kma->ma", W[r], z), rtol=1e-13)
        np.testing.assert_allclose(omega_f[r], np.einsum("k,kmab->mab", W[r], omega), rtol=1e-13)
        z_r, omega_r = dekf.fuse(W[r], z, omega)  # the companion's branch, one receiver
        np.testing.assert_allclose(z_f[r], z_r, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(omega_f[r], omega_r, rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(omega_f, np.swapaxes(omega_f, -1, -2))
