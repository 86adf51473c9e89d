"""NEES/NIS, χ² bands and robust weights (estimator.core.consistency), the circle margin and
the feasible ω̄ of the tracker, weighted ranges in the DEKF, multipath outliers in the sensor."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from estimator.core import dekf
from estimator.core.consistency import (
    chi2_band,
    consistency_summary,
    nees,
    normalised_error_squared,
    range_innovation,
    robust_weights,
)
from estimator.core.models import PAPER_MODEL, SURFACE_MODEL
from estimator.core.tracker import (
    correct_with_check,
    feasible_omega_bar,
    horizontal_sigma_m,
    initial_tracker_state,
    make_tracker_params,
)
from vehicle_sim.core.range_sensor import (
    RangeSensorParams,
    draw_outlier_epochs,
    draw_sensor_epochs,
    measure_ranges,
    outlier_rng,
    sensor_rngs,
)


def _gaussian_sample(seeds: int, samples: int, n: int, rng: np.random.Generator):  # type: ignore[no-untyped-def]
    """Errors e ~ N(0, P) for one random SPD P, shape (seeds, samples, n), and P."""
    A = rng.normal(size=(n, n))
    P = A @ A.T + n * np.eye(n)
    L = np.linalg.cholesky(P)
    e = rng.standard_normal((seeds, samples, n)) @ L.T
    return e, P


@pytest.mark.parametrize("n", [2, 3, 6])
def test_nees_of_a_known_gaussian_lands_in_its_band_and_a_misscaled_one_does_not(n: int) -> None:
    rng = np.random.default_rng(7)
    seeds, samples = 50, 400
    e, P = _gaussian_sample(seeds, samples, n, rng)
    P_b = np.broadcast_to(P, (seeds, samples, n, n))
    right = consistency_summary(normalised_error_squared(e, P_b), n)
    lo, hi = right["band"]
    assert lo < n < hi
    assert lo < right["mean"] < hi
    assert right["mean"] == pytest.approx(n, rel=0.02)
    assert right["outside_fraction"] < 0.10  # 5 % expected
    # control: the same errors with an optimistic (P/2) and a pessimistic (2P) covariance
    optimistic = consistency_summary(normalised_error_squared(e, P_b / 2.0), n)
    pessimistic = consistency_summary(normalised_error_squared(e, P_b * 2.0), n)
    assert optimistic["mean"] > hi and optimistic["outside_fraction"] > 0.9
    assert pessimistic["mean"] < lo and pessimistic["outside_fraction"] > 0.9


def test_chi2_band_matches_scipy_and_narrows_with_seeds() -> None:
    lo, hi = chi2_band(3, 50)
    assert lo == pytest.approx(chi2.ppf(0.025, 150) / 50)
    assert hi == pytest.approx(chi2.ppf(0.975, 150) / 50)
    lo1, hi1 = chi2_band(3, 1)
    assert lo1 < lo < 3 < hi < hi1
    with pytest.raises(ValueError):
        chi2_band(0, 5)


def test_summary_ignores_samples_without_a_range() -> None:
    values = np.ones((4, 10))
    values[2, 3] = np.nan  # seed 2 had no range at sample 3
    summary = consistency_summary(values, 1)
    assert summary["samples"] == 9 and summary["mean"] == pytest.approx(1.0)
    assert consistency_summary(np.full((3, 5), np.nan), 1)["mean"] is None


@pytest.mark.parametrize("model", [PAPER_MODEL, SURFACE_MODEL])
def test_nees_position_and_state_of_a_model(model) -> None:  # type: ignore[no-untyped-def]
    n, a = model.dim, model.axes
    P = np.diag(np.arange(1.0, n + 1))
    truth_p, truth_v = np.array([1.0, 2.0, 0.0]), np.array([0.5, -0.5, 0.0])
    mean = np.concatenate([truth_p[:a], truth_v[:a]])
    mean[0] += 2.0  # 2 m north error, variance 1 → 4
    mean[a] += 3.0  # 3 m/s v_north error, variance a + 1
    pos, full = nees(model, mean, P, truth_p, truth_v)
    assert pos == pytest.approx(4.0)
    assert full == pytest.approx(4.0 + 9.0 / (a + 1))


def test_range_innovation_and_its_variance() -> None:
    mean = np.array([[10.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    P = np.diag([4.0, 9.0, 1.0, 1.0, 1.0, 1.0])[None]
    nu, S = range_innovation(PAPER_MODEL, mean, P, np.array([13.0]), np.zeros(3), 2.0)
    assert nu[0] == pytest.approx(3.0)  # predicted range 10 m
    assert S[0] == pytest.approx(4.0 + 4.0)  # C = [1, 0, 0, …]: P_nn + σ²
    nu, _ = range_innovation(PAPER_MODEL, mean, P, np.array([np.nan]), np.zeros(3), 2.0)
    assert np.isnan(nu[0])


def test_robust_weights_examples() -> None:
    nu = np.array([0.0, 2.0, 4.0, 10.0, np.nan])
    S = np.full(5, 4.0)  # σ_ν = 2: r = 0, 1, 2, 5
    np.testing.assert_array_equal(robust_weights("none", nu, S, 9.0, 1.5), [1, 1, 1, 1, 0])
    np.testing.assert_array_equal(robust_weights("gate", nu, S, 9.0, 1.5), [1, 1, 1, 0, 0])
    np.testing.assert_allclose(
        robust_weights("huber", nu, S, 9.0, 1.5), [1, 1, 0.75, 0.3, 0], atol=1e-12
    )
    with pytest.raises(ValueError):
        robust_weights("median", nu, S, 9.0, 1.5)  # type: ignore[arg-type]


def test_weighted_correction_zero_is_no_range_and_one_is_the_plain_range() -> None:
    mean = np.array([[10.0, 5.0, 0.0, 0.1, 0.1, 0.0]])
    P = np.diag([100.0, 100.0, 100.0, 1.0, 1.0, 0.1])[None]
    pos = np.array([40.0, -20.0, -20.0])
    plain = dekf.correct(PAPER_MODEL, mean, P, np.array([50.0]), pos, 10.0)
    one = dekf.correct(PAPER_MODEL, mean, P, np.array([50.0]), pos, 10.0, np.array([1.0]))
    none = dekf.correct(PAPER_MODEL, mean, P, np.array([np.nan]), pos, 10.0)
    zero = dekf.correct(PAPER_MODEL, mean, P, np.array([50.0]), pos, 10.0, np.array([0.0]))
    for a, b in ((plain, one), (none, zero)):
        np.testing.assert_allclose(a[0], b[0])
        np.testing.assert_allclose(a[1], b[1])
    assert not np.allclose(plain[1], none[1])


def test_gate_drops_an_outlier_and_keeps_a_good_range() -> None:
    params = make_tracker_params(model=PAPER_MODEL, robust="gate")
    mean = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]] * 2)
    cov = np.broadcast_to(np.diag([25.0, 25.0, 25.0, 1.0, 1.0, 0.1]), (2, 6, 6)).copy()
    state = initial_tracker_state(params, mean, cov, np.float64(0.0))
    pos = np.array([60.0, 0.0, 0.0])
    _, msg, check = correct_with_check(params, state, np.array([62.0, 160.0]), pos)
    np.testing.assert_array_equal(check.gated, [False, True])
    assert check.nis[1] > params.gate_nis > check.nis[0]
    # control: without the gate the outlier is used
    plain = make_tracker_params(model=PAPER_MODEL)
    _, msg_plain, check_plain = correct_with_check(plain, state, np.array([62.0, 160.0]), pos)
    assert not check_plain.gated.any()
    assert not np.allclose(msg.information_matrix[1], msg_plain.information_matrix[1])
    np.testing.assert_allclose(msg.information_matrix[0], msg_plain.information_matrix[0])


def test_horizontal_sigma_is_the_largest_horizontal_axis_among_targets() -> None:
    cov = np.zeros((2, 4, 4))
    cov[0, :2, :2] = [[9.0, 0.0], [0.0, 4.0]]
    cov[1, :2, :2] = [[10.0, 6.0], [6.0, 10.0]]  # eigenvalues 16, 4
    assert horizontal_sigma_m(SURFACE_MODEL, cov) == pytest.approx(4.0)


def test_margin_gain_widens_the_circle_by_kappa_sigma_h() -> None:
    from estimator.core.tracker import InformationMessage, fuse_predict_control

    radii = []
    for gain in (0.0, 2.0):
        params = make_tracker_params(model=SURFACE_MODEL, margin_sigma_gain=gain)
        mean = np.array([[0.0, 0.0, 0.0, 0.0], [20.0, 0.0, 0.0, 0.0]])
        cov = np.broadcast_to(np.diag([16.0, 9.0, 0.1, 0.1]), (2, 4, 4)).copy()
        state = initial_tracker_state(params, mean, cov, np.float64(0.0))
        z, omega = dekf.information_form(mean, cov)
        msg = InformationMessage(information_vector=z[None], information_matrix=omega[None])
        _, _, _, diag = fuse_predict_control(
            params, state, np.ones(1), msg, np.zeros(1), np.zeros(1), np.zeros(1),
            np.float64(0.0), np.array([50.0, 0.0, -20.0]), np.eye(3), 0.0,
        )  # fmt: skip
        radii.append(float(diag.radius_m))
        assert float(diag.horizontal_sigma_m) == pytest.approx(4.0)
    assert radii[0] == pytest.approx(20.0)  # 10 m to the farthest target + α = 10 m
    assert radii[1] - radii[0] == pytest.approx(2.0 * 4.0)


def test_feasible_omega_caps_the_path_speed_only_when_needed() -> None:
    omega = feasible_omega_bar(0.1, np.array([40.0, 80.0, 160.0]), 10.0)
    np.testing.assert_allclose(omega, [0.1, 0.1, 0.05])  # 0.8·10/160 = 0.05
    assert np.all(omega * np.array([40.0, 80.0, 160.0]) <= 8.0 + 1e-12)


def test_outliers_replace_a_share_of_ranges_and_leave_the_noise_stream_alone() -> None:
    E, N, M = 2000, 2, 3
    z, u = draw_sensor_epochs(sensor_rngs(4), E, N, M)
    o = draw_outlier_epochs(outlier_rng(4), E, N, M)
    trackers = np.zeros((E, N, 3))
    targets = np.broadcast_to(np.array([[100.0, 0, 0], [0, 50.0, 0], [0, 0, 30.0]]), (E, M, 3))
    clean = measure_ranges(trackers, targets, z, u, RangeSensorParams())
    dirty_params = RangeSensorParams(outlier_probability=0.05)
    dirty = measure_ranges(trackers, targets, z, u, dirty_params, o)
    changed = dirty != clean
    assert 0.04 < changed.mean() < 0.06
    true_range = np.array([100.0, 50.0, 30.0])
    excess = (dirty - true_range)[changed]
    assert excess.min() >= 50.0 and excess.max() <= 200.0
    # control: probability 0 ignores the draws, and the draws are needed when it is not 0
    np.testing.assert_array_equal(
        measure_ranges(trackers, targets, z, u, RangeSensorParams(), o), clean
    )
    with pytest.raises(ValueError, match="outlier draws"):
        measure_ranges(trackers, targets, z, u, dirty_params)


def test_nees_from_the_information_matrix_and_the_small_inverse_agree_with_solve() -> None:
    rng = np.random.default_rng(3)
    for model in (PAPER_MODEL, SURFACE_MODEL):
        n, a = model.dim, model.axes
        A = rng.normal(size=(5, n, n))
        P = A @ np.swapaxes(A, -1, -2) + np.eye(n)
        mean = rng.normal(size=(5, n))
        tp, tv = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
        pos, full = nees(model, mean, P, tp, tv)
        pos_i, full_i = nees(model, mean, P, tp, tv, np.linalg.inv(P))
        e = mean - np.concatenate([tp[:, :a], tv[:, :a]], axis=-1)
        np.testing.assert_allclose(pos, normalised_error_squared(e[:, :a], P[:, :a, :a]))
        np.testing.assert_allclose(full, normalised_error_squared(e, P))
        np.testing.assert_allclose(pos_i, pos)
        np.testing.assert_allclose(full_i, full, rtol=1e-9)
