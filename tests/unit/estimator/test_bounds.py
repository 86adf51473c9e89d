"""The centralised EKF and the PCRB replay (estimator.core.bounds)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimator.core import bounds, dekf
from estimator.core.models import PAPER_MODEL, SURFACE_MODEL, TargetModel
from estimator.core.tracker import TrackerParams, make_tracker_params
from estimator.core.types import FloatArray


def _spd(rng: np.random.Generator, n: int, scale: float = 1.0) -> FloatArray:
    a = rng.normal(size=(n, n))
    return np.asarray(scale * (a @ a.T + n * np.eye(n)))


def _kalman_covariances(
    P0: FloatArray, F: FloatArray, Q: FloatArray, Hs: list[FloatArray], R: FloatArray
) -> list[FloatArray]:
    """Textbook KF covariances P_{k|k} (Joseph form), measurements H_k at every step."""
    out = []
    P = P0
    for k, H in enumerate(Hs):
        if k > 0:
            P = F @ P @ F.T + Q
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        A = np.eye(P.shape[0]) - K @ H
        P = A @ P @ A.T + K @ R @ K.T
        out.append(P)
    return out


def test_pcrb_of_a_linear_gaussian_system_is_the_kalman_covariance() -> None:
    """Linear F, H and Gaussian noise: the PCRB is attained by the KF, J_k⁻¹ = P_k exactly."""
    rng = np.random.default_rng(3)
    model, dt = SURFACE_MODEL, 1.0
    F, Q = model.transition_matrix(dt), model.process_noise(dt, 0.3)
    P0 = _spd(rng, 4, 5.0)
    R = np.diag([4.0, 9.0])
    Hs = [rng.normal(size=(2, 4)) for _ in range(30)]
    expected = _kalman_covariances(P0, F, Q, Hs, R)

    bound = P0  # the stable form, the one the replay uses
    info_literal = np.linalg.inv(P0) + Hs[0].T @ np.linalg.inv(R) @ Hs[0]
    for k, H in enumerate(Hs):
        info = H.T @ np.linalg.inv(R) @ H
        if k > 0:
            bound = F @ bound @ F.T + Q
            info_literal = bounds.pcrb_information_literal(info_literal, F, Q, info)
        bound = bounds.pcrb_covariance_step(bound, info)
        np.testing.assert_allclose(bound, expected[k], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.linalg.inv(info_literal), expected[k], rtol=1e-7)


@given(st.integers(0, 10_000), st.floats(0.2, 5.0))
def test_literal_recursion_equals_the_stable_form(seed: int, dt_s: float) -> None:
    """Tichavský's J_{k+1} = D22 − D21 (J_k + D11)⁻¹ D12 = (F J_k⁻¹ Fᵀ + Q)⁻¹ + Hᵀ R⁻¹ H."""
    rng = np.random.default_rng(seed)
    F, Q = PAPER_MODEL.transition_matrix(dt_s), PAPER_MODEL.process_noise(dt_s, 0.5)
    J = _spd(rng, 6)
    C = rng.normal(size=(2, 6))
    info = C.T @ C / 4.0
    literal = bounds.pcrb_information_literal(J, F, Q, info)
    stable = np.linalg.inv(F @ np.linalg.inv(J) @ F.T + Q) + info
    np.testing.assert_allclose(literal, stable, rtol=1e-6, atol=1e-9 * np.abs(stable).max())


def _params(model: TargetModel, sigma: float = 10.0, robust: str = "none") -> TrackerParams:
    return make_tracker_params(model=model, range_sigma_m=sigma, robust=robust)  # type: ignore[arg-type]


def _replay_inputs(
    model: TargetModel, seeds: int, steps: int, trackers: int, every: int, seed: int = 0
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """A straight-moving truth, trackers on circles 20 m above, ranges every ``every`` steps."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * 0.1
    m = 2
    truth_p = np.zeros((seeds, steps, m, 3))
    truth_v = np.zeros((seeds, steps, m, 3))
    truth_v[..., 0] = 0.5
    truth_p[..., 0] = 0.5 * t[None, :, None] + np.array([0.0, 20.0])
    truth_p[..., 1] = np.array([0.0, 10.0])
    phase = 2 * np.pi * np.arange(trackers) / trackers
    ang = 0.1 * t[None, :, None] + phase + rng.uniform(0, 1, (seeds, 1, 1))
    pos = np.stack([40 * np.cos(ang), 40 * np.sin(ang), np.full(ang.shape, -20.0)], -1)
    epochs = np.arange(0, steps, every)
    d = np.linalg.norm(truth_p[:, epochs, None] - pos[:, epochs, :, None], axis=-1)
    ranges = d + 10.0 * rng.standard_normal(d.shape)
    ranges[rng.uniform(size=d.shape) < 0.1] = np.nan  # dropouts
    a = model.axes
    truth = np.concatenate([truth_p[..., :a], truth_v[..., :a]], -1)
    return truth, truth_p, pos, epochs, ranges, d


def test_pcrb_replay_equals_an_information_filter_linearised_at_the_truth_step_by_step() -> None:
    """The epoch jumps and the closed-form samples in between are the per-step recursion."""
    model = PAPER_MODEL
    params = _params(model)
    truth, _, pos, epochs, ranges, _ = _replay_inputs(model, 2, 95, 3, 20)
    P0 = np.broadcast_to(np.diag([100.0, 100, 100, 1, 1, 0.1]), (2, 2, 6, 6))
    measured = np.isfinite(ranges).astype(float)
    got = bounds.pcrb_position_variance(
        params, P0, epochs, truth[:, epochs], measured, pos[:, epochs], 95
    )
    P = P0.copy()
    for k in range(95):
        if k in epochs:
            e = int(np.flatnonzero(epochs == k)[0])
            for i in range(3):  # one tracker at a time, the Jacobian at the true state
                y = np.where(measured[:, e, i] > 0, 1.0, np.nan)  # only presence matters for Ω
                _, omega = dekf.correct(model, truth[:, k], P, y, pos[:, k, i], 10.0)
                P = dekf.inverse_spd(omega)
        np.testing.assert_allclose(got[:, k], np.trace(P[..., :3, :3], axis1=-2, axis2=-1))
        P = dekf.predict(truth[:, k], P, params.transition, params.process_noise)[1]


def test_centralised_ekf_with_one_tracker_is_the_single_tracker_ekf() -> None:
    """One tracker: the same correction, prediction and samples as running Algorithm 1 alone."""
    model = SURFACE_MODEL
    params = _params(model)
    _, _, pos, epochs, ranges, _ = _replay_inputs(model, 3, 130, 1, 20, seed=1)
    prior_mean = np.array([[5.0, 15.0, 0.2, 0.2], [-5.0, 5.0, 0.2, 0.2]])
    prior_cov = np.broadcast_to(np.diag([100.0, 100, 1, 1]), (2, 4, 4))
    got_pos, got_var = bounds.centralised_ekf(
        params, prior_mean, prior_cov, epochs, ranges, pos[:, epochs], 130
    )
    mean = np.broadcast_to(prior_mean, (3, 2, 4)).copy()
    cov = np.broadcast_to(prior_cov, (3, 2, 4, 4)).copy()
    for k in range(130):
        y = np.full((3, 2), np.nan)
        if k in epochs:
            y = ranges[:, int(np.flatnonzero(epochs == k)[0]), 0]
        z, omega = dekf.correct(model, mean, cov, y, pos[:, k, 0], 10.0)
        mean, cov = dekf.state_form(z, omega)
        np.testing.assert_allclose(got_pos[:, k], model.positions(mean), rtol=0, atol=1e-9)
        np.testing.assert_allclose(got_var[:, k], model.position_sigma(cov) ** 2, rtol=1e-9)
        mean, cov = dekf.predict(mean, cov, params.transition, params.process_noise)


def test_centralised_correction_adds_every_trackers_information_once() -> None:
    """Ω_{k|k} = Ω_{k|k-1} + Σᵢ CᵢᵀCᵢ/σ² (the prior counted once), whatever N."""
    rng = np.random.default_rng(5)
    model = PAPER_MODEL
    params = _params(model, robust="none")
    mean = rng.normal(size=(4, 3, 6)) * 10
    cov = np.stack([np.stack([_spd(rng, 6) for _ in range(3)]) for _ in range(4)])
    pos = rng.normal(size=(4, 5, 3)) * 50
    ranges = rng.uniform(20, 80, size=(4, 5, 3))
    ranges[0, 2, 1] = np.nan
    _, P = bounds.centralised_correct(params, mean, cov, ranges, pos)
    _, C = model.range_and_jacobian(mean[:, None], pos[:, :, None, :])  # (4, 5, 3, 6)
    C = np.where(np.isfinite(ranges)[..., None], C, 0.0)
    expected = np.linalg.inv(cov) + np.einsum("simp,simq->smpq", C, C) / 100.0
    np.testing.assert_allclose(np.linalg.inv(P), expected, rtol=1e-8)


def test_more_trackers_never_loosen_the_bound() -> None:
    """Information only adds: the bound with three trackers is at most the bound with one."""
    model = SURFACE_MODEL
    params = _params(model)
    truth, _, pos, epochs, ranges, _ = _replay_inputs(model, 2, 201, 3, 20, seed=2)
    P0 = np.broadcast_to(np.diag([100.0, 100, 1, 1]), (2, 2, 4, 4))
    measured = np.isfinite(ranges).astype(float)
    three = bounds.pcrb_position_variance(
        params, P0, epochs, truth[:, epochs], measured, pos[:, epochs], 201
    )
    one = bounds.pcrb_position_variance(
        params, P0, epochs, truth[:, epochs], measured[:, :, :1], pos[:, epochs, :1], 201
    )
    assert np.all(three <= one * (1 + 1e-12))
    assert np.all(three[:, 100:] < 0.9 * one[:, 100:])


def test_epochs_must_match_the_ranges_and_increase() -> None:
    params = _params(SURFACE_MODEL)
    mean = np.zeros((1, 4))
    cov = np.eye(4)[None]
    ranges = np.full((2, 1, 1), 30.0)
    pos = np.zeros((2, 1, 3))
    with pytest.raises(ValueError, match="one step per epoch"):
        bounds.centralised_ekf(params, mean, cov, np.array([0]), ranges, pos, 10)
    with pytest.raises(ValueError, match="increase strictly"):
        bounds.centralised_ekf(params, mean, cov, np.array([5, 5]), ranges, pos, 10)
    with pytest.raises(ValueError, match="Inf"):
        bounds.centralised_ekf(params, mean, cov, np.array([0, 5]), ranges * np.inf, pos, 10)


def test_a_gated_run_gates_the_centralised_ranges_too() -> None:
    """robust = gate: an outlier (+150 m) is dropped, the other trackers' ranges are kept."""
    model = SURFACE_MODEL
    mean = np.array([[[0.0, 0.0, 0.0, 0.0]]])
    cov = np.diag([4.0, 4.0, 1.0, 1.0])[None, None]
    pos = np.array([[[30.0, 0.0, -20.0], [0.0, 30.0, -20.0], [-30.0, 0.0, -20.0]]])
    true_range = float(np.hypot(30.0, 20.0))
    ranges = np.array([[[true_range + 3.0], [true_range - 2.0], [true_range + 150.0]]])
    gated = bounds.centralised_correct(_params(model, robust="gate"), mean, cov, ranges, pos)
    kept = bounds.centralised_correct(
        _params(model), mean, cov, np.where([[[True], [True], [False]]], ranges, np.nan), pos
    )
    plain = bounds.centralised_correct(_params(model), mean, cov, ranges, pos)
    for a, b in zip(gated, kept, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    assert abs(plain[0][0, 0, 0] - gated[0][0, 0, 0]) > 1.0  # the outlier pulls the plain one
