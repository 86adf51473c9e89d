"""Unit tests of the no-prior track initialiser (estimator.core.initialiser)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from estimator.core.initialiser import (
    InitialiserParams,
    RangeWindow,
    append_epoch,
    empty_window,
    fit_window,
    hand_over,
    initialise_step,
    placeholder_prior,
    uninitialised,
)
from estimator.core.models import PAPER_MODEL, SURFACE_MODEL
from estimator.core.types import FloatArray

PARAMS = InitialiserParams(search_centre_ne_m=(0.0, 0.0), search_radius_m=300.0, range_sigma_m=10.0)
#: Without the velocity prior's pull to 0: noise-free ranges must give the truth exactly.
FLAT = replace(PARAMS, velocity_sigma_mps=1e4)
HEIGHT_M = 20.0


def arc_path(epochs: int, arc_rad: float, radius_m: float = 310.0) -> FloatArray:
    """Tracker positions (E, 3) on an arc of the search circle, 20 m up."""
    ang = np.linspace(0.0, arc_rad, epochs)
    return np.stack(
        [radius_m * np.cos(ang), radius_m * np.sin(ang), np.full(epochs, -HEIGHT_M)], -1
    )


def line_path(epochs: int) -> FloatArray:
    """Tracker positions (E, 3) on a straight east-going leg along north = 0."""
    east = np.linspace(-200.0, 200.0, epochs)
    return np.stack([np.zeros(epochs), east, np.full(epochs, -HEIGHT_M)], -1)


def window_from(
    path: FloatArray,
    target_ne_m: FloatArray,
    velocity_ne_mps: FloatArray,
    noise: FloatArray | None = None,
    interval_s: float = 2.0,
) -> tuple[RangeWindow, float]:
    """The window of noise-free (or ``noise``) ranges to one target; returns (window, t_last)."""
    window = empty_window((), PARAMS.window_epochs, 1)
    t_last = interval_s * (len(path) - 1)
    for k, x in enumerate(path):
        t = interval_s * k
        q = target_ne_m + velocity_ne_mps * (t - t_last)
        r = float(np.sqrt(((q - x[:2]) ** 2).sum() + HEIGHT_M**2))
        if noise is not None:
            r += float(noise[k])
        window = append_epoch(window, t, x, np.array([r]))
    return window, t_last


def test_recovers_position_and_velocity_from_noise_free_ranges() -> None:
    target, velocity = np.array([120.0, -80.0]), np.array([0.2, -0.3])
    window, _ = window_from(arc_path(25, 1.5), target, velocity)
    fit = fit_window(FLAT, window)
    np.testing.assert_allclose(fit.position_ne_m[0], target, atol=1e-3)
    np.testing.assert_allclose(fit.velocity_ne_mps[0], velocity, atol=1e-4)
    # With the velocity prior: ready to hand over, the bias well inside the fit's σ.
    fit = fit_window(PARAMS, window)
    assert fit.ready[0] and not fit.ambiguous[0] and 0 < fit.sigma_m[0] <= PARAMS.handover_sigma_m
    assert np.linalg.norm(fit.position_ne_m[0] - target) < fit.sigma_m[0]


def test_straight_leg_is_ambiguous_and_the_curve_breaks_the_mirror() -> None:
    target = np.array([100.0, 40.0])  # mirror image across the leg: (−100, 40)
    still = np.zeros(2)
    straight, _ = window_from(line_path(20), target, still)
    fit = fit_window(PARAMS, straight)
    assert fit.ambiguous[0] and not fit.ready[0]
    # The same number of epochs along an arc of the search circle picks the true side.
    curved, _ = window_from(arc_path(20, 1.2), target, still)
    fit = fit_window(PARAMS, curved)
    assert not fit.ambiguous[0] and fit.ready[0]
    np.testing.assert_allclose(fit.position_ne_m[0], target, atol=1.0)


def test_too_few_ranges_is_not_yet() -> None:
    window, _ = window_from(
        arc_path(PARAMS.min_epochs - 1, 1.0), np.array([50.0, 50.0]), np.zeros(2)
    )
    fit = fit_window(PARAMS, window)
    assert fit.epochs[0] == PARAMS.min_epochs - 1
    assert not fit.ready[0]
    empty = fit_window(PARAMS, empty_window((), PARAMS.window_epochs, 1))
    assert not empty.ready[0] and empty.epochs[0] == 0


def test_nan_and_negative_ranges_are_dropped() -> None:
    target, velocity = np.array([-60.0, 150.0]), np.array([0.1, 0.1])
    path = arc_path(24, 1.5)
    clean, _ = window_from(path, target, velocity)
    bad = np.zeros(24)
    bad[[3, 7, 11]] = np.nan
    bad[15] = -1e9  # a negative range
    dirty, _ = window_from(path, target, velocity, noise=bad)
    fit_clean, fit_dirty = fit_window(FLAT, clean), fit_window(FLAT, dirty)
    assert fit_dirty.epochs[0] == 20 and fit_clean.epochs[0] == 24
    np.testing.assert_allclose(fit_dirty.position_ne_m[0], target, atol=1e-3)
    assert fit_dirty.sigma_m[0] > fit_clean.sigma_m[0]  # fewer ranges, less information


def test_noisy_fit_covariance_covers_the_error() -> None:
    rng = np.random.default_rng(3)
    target, velocity = np.array([80.0, 90.0]), np.array([0.2, 0.0])
    errors = []
    for _ in range(20):
        window, _ = window_from(arc_path(30, 1.9), target, velocity, noise=rng.normal(0, 10, 30))
        fit = fit_window(PARAMS, window)
        e = fit.position_ne_m[0] - target
        errors.append(float(e @ np.linalg.solve(fit.covariance[0, :2, :2], e)))
    # Inflated covariance: the mean position NEES sits below its 2 degrees of freedom.
    assert np.mean(errors) < 2.0


def test_batched_fit_equals_the_single_fits() -> None:
    rng = np.random.default_rng(5)
    windows = [
        window_from(arc_path(20, 1.0 + 0.2 * i), rng.uniform(-200, 200, 2), np.zeros(2))[0]
        for i in range(3)
    ]
    stacked = RangeWindow(
        t_s=np.stack([w.t_s for w in windows]),
        position_ned_m=np.stack([w.position_ned_m for w in windows]),
        ranges_m=np.stack([w.ranges_m for w in windows]),
    )
    batch = fit_window(PARAMS, stacked)
    for i, w in enumerate(windows):
        one = fit_window(PARAMS, w)
        np.testing.assert_allclose(batch.position_ne_m[i], one.position_ne_m, atol=1e-9)
        np.testing.assert_allclose(batch.covariance[i], one.covariance, rtol=1e-9)


@pytest.mark.parametrize("model", [PAPER_MODEL, SURFACE_MODEL], ids=lambda m: m.name)
def test_initialise_step_hands_over_and_masks_ranges(model: object) -> None:
    assert model is PAPER_MODEL or model is SURFACE_MODEL
    variance = np.array([100.0, 100.0, 100.0, 1.0, 1.0, 0.1])
    mean, cov = placeholder_prior(model, PARAMS, variance, 2)
    assert uninitialised(model, PARAMS, cov).all()
    target = np.array([[30.0, -40.0], [-100.0, 120.0]])
    path = arc_path(PARAMS.window_epochs, 1.8)
    window = empty_window((), PARAMS.window_epochs, 2)
    handed_at = None
    for k, x in enumerate(path):
        ranges = np.sqrt(((target - x[:2]) ** 2).sum(-1) + HEIGHT_M**2)
        step = initialise_step(model, PARAMS, window, mean, cov, ranges, x, 2.0 * k)
        window, mean, cov = step.window, step.mean, step.covariance
        pending = uninitialised(model, PARAMS, cov)
        # ranges of tracks uninitialised before the step (or just fitted) are never corrected
        assert np.isnan(step.ranges_m[step.handed_over]).all()
        if step.handed_over.any() and handed_at is None:
            handed_at = k
        if not pending.any():
            break
    assert handed_at is not None and handed_at >= PARAMS.min_epochs - 1
    assert not uninitialised(model, PARAMS, cov).any()
    np.testing.assert_allclose(model.positions(mean)[:, :2], target, atol=1.0)
    # Once initialised, the ranges pass through untouched for the EKF.
    later = initialise_step(model, PARAMS, window, mean, cov, np.array([1.0, 2.0]), path[0], 99.0)
    np.testing.assert_array_equal(later.ranges_m, [1.0, 2.0])


def test_hand_over_writes_only_the_taken_tracks() -> None:
    variance = np.array([100.0, 100.0, 100.0, 1.0, 1.0, 0.1])
    mean, cov = placeholder_prior(PAPER_MODEL, PARAMS, variance, 2)
    window, _ = window_from(arc_path(20, 1.5), np.array([10.0, 20.0]), np.zeros(2))
    one = fit_window(PARAMS, window)
    fit = type(one)(
        **{
            name: np.concatenate([getattr(one, name)] * 2)
            for name in one.__slots__  # type: ignore[attr-defined]
        }
    )
    new_mean, new_cov = hand_over(PAPER_MODEL, mean, cov, fit, np.array([True, False]))
    np.testing.assert_allclose(new_mean[0, :2], [10.0, 20.0], atol=0.5)
    np.testing.assert_array_equal(new_mean[1], mean[1])
    np.testing.assert_array_equal(new_cov[1], cov[1])
    assert new_cov[0, 2, 2] == cov[0, 2, 2]  # depth keeps its prior variance
    assert np.all(np.linalg.eigvalsh(new_cov[0]) > 0)


def test_params_are_checked() -> None:
    with pytest.raises(ValueError, match="search_radius_m"):
        InitialiserParams(search_centre_ne_m=(0.0, 0.0), search_radius_m=0.0, range_sigma_m=10.0)
    with pytest.raises(ValueError, match="min_epochs"):
        InitialiserParams(
            search_centre_ne_m=(0.0, 0.0),
            search_radius_m=100.0,
            range_sigma_m=10.0,
            window_epochs=4,
        )
