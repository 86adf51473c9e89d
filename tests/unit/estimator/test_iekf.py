"""The iterated range correction (estimator.core.iekf) against Algorithm 1's correction and a
brute-force Gauss–Newton / direct minimisation of the MAP cost."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from estimator.core import dekf, iekf
from estimator.core.models import PAPER_MODEL, SURFACE_MODEL, TargetModel
from estimator.core.types import FloatArray


def _problem(
    seed: int, model: TargetModel, targets: int = 2
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Predicted means/covariances (M, n), a tracker 20 m up and ranges with 10 m noise."""
    rng = np.random.default_rng(seed)
    n = model.dim
    mean = np.zeros((targets, n))
    mean[:, : model.axes] = rng.uniform(-30.0, 30.0, (targets, model.axes))
    A = rng.normal(size=(targets, n, n))
    cov = A @ np.swapaxes(A, -1, -2) * 20.0 + np.eye(n) * 5.0
    position = np.array([rng.uniform(-40, 40), rng.uniform(-40, 40), -20.0])
    true = mean[:, : model.axes] + rng.normal(0.0, 8.0, (targets, model.axes))
    true_ned = np.zeros((targets, 3))
    true_ned[:, : model.axes] = true
    ranges = np.linalg.norm(true_ned - position, axis=-1) + rng.normal(0.0, 10.0, targets)
    return mean, cov, np.abs(ranges), position


def _gauss_newton(
    model: TargetModel,
    mean: FloatArray,
    cov: FloatArray,
    y: float,
    position: FloatArray,
    weight: float,
    steps: int,
) -> FloatArray:
    """Textbook Gauss–Newton on r(x) = [L (x − x̂); √w (y − d(x))], LᵀL = P⁻¹, numeric J."""
    L = np.linalg.cholesky(np.linalg.inv(cov)).T
    x = mean.copy()

    def residual(v: FloatArray) -> FloatArray:
        d, _ = model.range_and_jacobian(v, position)
        return np.concatenate([L @ (v - mean), [np.sqrt(weight) * (y - float(d))]])

    for _ in range(steps):
        r = residual(x)
        J = np.empty((r.size, x.size))
        for j in range(x.size):
            h = np.zeros_like(x)
            h[j] = 1e-6
            J[:, j] = (residual(x + h) - residual(x - h)) / 2e-6
        x = x - np.linalg.solve(J.T @ J, J.T @ r)
    return x


@pytest.mark.parametrize("model", [PAPER_MODEL, SURFACE_MODEL], ids=lambda m: m.name)
def test_one_iteration_is_algorithm_1s_correction(model: TargetModel) -> None:
    mean, cov, ranges, position = _problem(3, model)
    ranges[1] = np.nan  # a missing range contributes nothing in either
    w = np.array([0.7, 1.0])
    z1, o1 = iekf.iterated_correct(model, mean, cov, ranges, position, 10.0, w, iterations=1)
    z0, o0 = dekf.correct(model, mean, cov, ranges, position, 10.0, w)
    np.testing.assert_allclose(z1, z0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(o1, o0, rtol=1e-12, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    model=st.sampled_from([PAPER_MODEL, SURFACE_MODEL]),
    iterations=st.integers(2, 4),
    scale=st.sampled_from([1.0, 2.0, 3.0]),
)
def test_iterates_are_gauss_newton_steps(
    seed: int, model: TargetModel, iterations: int, scale: float
) -> None:
    """The message's mean after k linearisations is the k-th Gauss–Newton iterate."""
    mean, cov, ranges, position = _problem(seed, model, targets=1)
    z, omega = iekf.iterated_correct(
        model, mean, cov, ranges, position, 10.0, np.array([scale]), iterations
    )
    x_iekf = np.linalg.solve(omega[0], z[0])
    x_gn = _gauss_newton(model, mean[0], cov[0], ranges[0], position, scale / 100.0, iterations)
    np.testing.assert_allclose(x_iekf, x_gn, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("model", [PAPER_MODEL, SURFACE_MODEL], ids=lambda m: m.name)
def test_many_iterations_reach_the_map_estimate(model: TargetModel) -> None:
    mean, cov, ranges, position = _problem(11, model, targets=1)
    z, omega = iekf.iterated_correct(model, mean, cov, ranges, position, 10.0, None, 20)
    x_iekf = np.linalg.solve(omega[0], z[0])
    info = np.linalg.inv(cov[0])

    def cost(x: FloatArray) -> float:
        d, _ = model.range_and_jacobian(x, position)
        e = x - mean[0]
        return float(0.5 * e @ info @ e + 0.5 * (ranges[0] - float(d)) ** 2 / 100.0)

    best = minimize(cost, mean[0], method="BFGS", options={"gtol": 1e-10}).x
    np.testing.assert_allclose(x_iekf, best, atol=1e-4)
    assert cost(x_iekf) <= cost(best) + 1e-9
    # and the EKF's one step is not already there (the test would be vacuous)
    z1, o1 = iekf.iterated_correct(model, mean, cov, ranges, position, 10.0, None, 1)
    assert cost(np.linalg.solve(o1[0], z1[0])) > cost(x_iekf)


def test_no_range_returns_the_prior_information() -> None:
    mean, cov, _, position = _problem(5, SURFACE_MODEL)
    z, omega = iekf.iterated_correct(
        SURFACE_MODEL, mean, cov, np.full(2, np.nan), position, 10.0, None, 3
    )
    z0, o0 = dekf.information_form(mean, cov)
    np.testing.assert_array_equal(z, z0)
    np.testing.assert_array_equal(omega, o0)


@pytest.mark.parametrize(
    ("kwargs", "text"),
    [
        ({"iterations": 0}, "iterations"),
        ({"range_sigma_m": 0.0}, "range_sigma_m"),
        ({"ranges_m": np.array([np.inf, 1.0])}, "Inf"),
    ],
)
def test_bad_arguments_raise(kwargs: dict[str, object], text: str) -> None:
    mean, cov, ranges, position = _problem(1, SURFACE_MODEL)
    args: dict[str, object] = {
        "model": SURFACE_MODEL,
        "mean": mean,
        "covariance": cov,
        "ranges_m": ranges,
        "tracker_position_ned_m": position,
        "range_sigma_m": 10.0,
        "iterations": 3,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=text):
        iekf.iterated_correct(**args)  # type: ignore[arg-type]
