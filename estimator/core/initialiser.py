"""Track initialisation with no prior: a range-only fit of each vessel from a tracker's own ranges.

With ``[filter] prior = "none"`` a vessel is only known to lie in a search disc. Each tracker
keeps the last W epochs of its *own* ranges (they carry the vessel id, so association is given)
and its own positions, and fits per vessel a constant-velocity track (eq. 2) by Gauss–Newton:

    minimise  Σₖ ((‖p + v (tₖ − t) − xₖ‖ − yₖ) / σ)²  +  ‖v‖² / σ_v²

over the horizontal position p and velocity v at the newest epoch t (the vessel at the prior's
depth; σ_v the prior's velocity σ, a weak prior that keeps v defined over a short window). A
single tracker's ranges fix the position once its path has curved: on a straight leg the fit
has a mirror image across the leg, two minima of nearly equal cost. The fit starts from a grid
over the disc and reports "not yet" while a second minimum away from the best one is within
``ambiguity_chi2`` of its cost, while there are fewer than ``min_epochs`` ranges, or while its
horizontal σ from (Jᵀ R⁻¹ J)⁻¹ (inflated) exceeds ``handover_sigma_m``. Then the fit becomes the
EKF's estimate x̂_{k|k} at that step (Algorithm 1 line 4 with a measured prior).

No message is added to the wire: until a vessel is initialised its track is a placeholder
(mean at the disc's centre, σ = :data:`PLACEHOLDER_SIGMA_FACTOR` × radius) that carries next to
no information, so a neighbour fusing it keeps its own estimate; a tracker that fuses a
neighbour's initialised track is initialised by that (its σ falls below the radius).

Pure functions over frozen dataclasses; leading axes (...) are agents in the batch runner and
none in a companion.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from estimator.core.models import TargetModel
from estimator.core.tracker import TrackerState
from estimator.core.types import BoolArray, FloatArray, as_finite

#: Gauss–Newton iterations from every start point before the candidates are chosen.
COARSE_ITERATIONS = 3
#: Distinct minima followed to the end (the best and the nearest rivals, e.g. the mirror).
CANDIDATES = 3

#: The placeholder track's σ as a multiple of the search radius (a vague, uninformative prior).
PLACEHOLDER_SIGMA_FACTOR = 4.0


@dataclass(frozen=True, slots=True, kw_only=True)
class InitialiserParams:
    """The search disc and the fit's settings."""

    search_centre_ne_m: tuple[float, float]
    search_radius_m: float
    range_sigma_m: float
    #: Epochs of own ranges kept (W): the fit window.
    window_epochs: int = 30
    #: Fewest ranges of a vessel before a fit may be handed over.
    min_epochs: int = 8
    #: Horizontal σ (m) of the (inflated) fit below which it is handed over.
    handover_sigma_m: float = 40.0
    #: Factor on the fit covariance (unmodelled manoeuvres, linearisation).
    inflation: float = 2.0
    #: Δχ² between the best minimum and any other minimum farther than ``separation_m``.
    ambiguity_chi2: float = 16.0
    #: Two minima closer than this (m) are the same solution.
    separation_m: float = 20.0
    #: Prior velocity σ (m/s) per horizontal axis.
    velocity_sigma_mps: float = 0.5
    #: Depth of the vessels (m, NED down): the surface.
    target_down_m: float = 0.0
    gauss_newton_iterations: int = 12

    def __post_init__(self) -> None:
        if not (np.isfinite(self.search_radius_m) and self.search_radius_m > 0):
            raise ValueError("search_radius_m must be finite and > 0")
        if self.gauss_newton_iterations <= COARSE_ITERATIONS:
            raise ValueError(f"gauss_newton_iterations must be > {COARSE_ITERATIONS}")
        if not (2 <= self.min_epochs <= self.window_epochs):
            raise ValueError("need 2 <= min_epochs <= window_epochs")
        for name in ("range_sigma_m", "handover_sigma_m", "inflation", "velocity_sigma_mps"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0")


@dataclass(frozen=True, slots=True, eq=False)
class RangeWindow:
    """The last W epochs of one tracker's own ranges, oldest first (NaN = none).

    t_s (..., W), position_ned_m (..., W, 3), ranges_m (..., W, M).
    """

    t_s: FloatArray
    position_ned_m: FloatArray
    ranges_m: FloatArray


@dataclass(frozen=True, slots=True, eq=False)
class InitialFit:
    """Per vessel (..., M): horizontal position/velocity at the newest epoch and its covariance.

    ``covariance`` (..., M, 4, 4) over [n, e, vn, ve], inflated; ``ready`` = hand over now;
    ``ambiguous`` = a second minimum (e.g. the mirror image) is nearly as good.
    """

    position_ne_m: FloatArray
    velocity_ne_mps: FloatArray
    covariance: FloatArray
    sigma_m: FloatArray
    cost: FloatArray
    epochs: FloatArray
    ambiguous: BoolArray
    ready: BoolArray


def empty_window(batch_shape: tuple[int, ...], epochs: int, targets: int) -> RangeWindow:
    """A window with no ranges yet."""
    return RangeWindow(
        t_s=np.full((*batch_shape, epochs), np.nan),
        position_ned_m=np.zeros((*batch_shape, epochs, 3)),
        ranges_m=np.full((*batch_shape, epochs, targets), np.nan),
    )


def append_epoch(
    window: RangeWindow, t_s: float, position_ned_m: FloatArray, ranges_m: FloatArray
) -> RangeWindow:
    """The window with this epoch's ranges (..., M) from ``position_ned_m`` (..., 3) appended."""
    position = as_finite("position_ned_m", position_ned_m)
    ranges = np.asarray(ranges_m, dtype=np.float64)
    ranges = np.where(np.isfinite(ranges) & (ranges >= 0), ranges, np.nan)  # NaN/inf dropped
    t = np.concatenate([window.t_s[..., 1:], np.full((*window.t_s.shape[:-1], 1), t_s)], -1)
    p = np.concatenate([window.position_ned_m[..., 1:, :], position[..., None, :]], -2)
    r = np.concatenate([window.ranges_m[..., 1:, :], ranges[..., None, :]], -2)
    return RangeWindow(t_s=t, position_ned_m=p, ranges_m=r)


def start_grid(params: InitialiserParams) -> FloatArray:
    """Starting points (G, 2) of the fit: the centre and rings over the search disc."""
    points = [np.zeros(2)]
    for ring, count in ((1, 6), (2, 12)):
        ang = 2 * np.pi * (np.arange(count) + 0.5 * (ring % 2)) / count
        rad = params.search_radius_m * ring / 2
        points.extend(rad * np.stack([np.cos(ang), np.sin(ang)], -1))
    return np.asarray(np.asarray(params.search_centre_ne_m) + np.stack(points), dtype=np.float64)


def fit_window(params: InitialiserParams, window: RangeWindow) -> InitialFit:
    """Gauss–Newton from every start point; the best minimum, its covariance and readiness.

    Shapes: the window's (..., W), (..., W, M) give a fit per (..., M).
    """
    t_ref = np.nanmax(np.where(np.isfinite(window.t_s), window.t_s, -np.inf), axis=-1)
    tau = window.t_s - t_ref[..., None]  # (..., W), ≤ 0
    y = np.moveaxis(window.ranges_m, -1, -2)  # (..., M, W)
    valid = np.isfinite(y) & np.isfinite(tau[..., None, :])
    y0 = np.where(valid, y, 0.0)
    w = valid / params.range_sigma_m**2
    grid = start_grid(params)  # (G, 2)
    lead = y.shape[:-1]  # (..., M)
    theta = np.zeros((*lead, grid.shape[0], 4))
    theta[..., :2] = grid
    # Broadcast helpers: (..., 1, 1, W) for the epochs, (..., M, 1, W) for the ranges.
    tau_b = np.where(np.isfinite(tau), tau, 0.0)[..., None, None, :]
    xn = window.position_ned_m[..., None, None, :, 0]
    xe = window.position_ned_m[..., None, None, :, 1]
    dz = params.target_down_m - window.position_ned_m[..., None, None, :, 2]
    yb, wb = y0[..., None, :], w[..., None, :]
    prior_v = 1.0 / params.velocity_sigma_mps**2
    eye = np.eye(4)
    prior = np.diag([0.0, 0.0, prior_v, prior_v])

    def iterate(theta: FloatArray, times: int) -> FloatArray:
        for _ in range(times):
            jac, res = _residuals(theta, tau_b, xn, xe, dz, yb)
            jw_t = np.swapaxes(jac * wb[..., None], -1, -2)  # (..., 4, W): batched matmuls
            normal = jw_t @ jac + prior
            grad = (jw_t @ res[..., None])[..., 0] + (prior @ theta[..., None])[..., 0]
            # Levenberg damping and a clipped step keep a far start point's steps bounded.
            step = np.linalg.solve(normal + 1e-6 * eye, -grad[..., None])[..., 0]
            theta = theta + _clip_step(step, params.search_radius_m)
        return theta

    def cost_of(theta: FloatArray) -> FloatArray:
        _, res = _residuals(theta, tau_b, xn, xe, dz, yb)
        return np.asarray((wb * res * res).sum(-1) + prior_v * (theta[..., 2:] ** 2).sum(-1))

    # Coarse: a few iterations from every start; fine: the best start and the best two
    # farther than ``separation_m`` from those before (candidates for a mirror image).
    theta = iterate(theta, COARSE_ITERATIONS)
    theta = _distinct_candidates(theta, cost_of(theta), params.separation_m, CANDIDATES)
    theta = iterate(theta, params.gauss_newton_iterations - COARSE_ITERATIONS)
    jac, res = _residuals(theta, tau_b, xn, xe, dz, yb)
    cost = (wb * res * res).sum(-1) + prior_v * (theta[..., 2:] ** 2).sum(-1)  # (..., M, G)
    best = np.argmin(cost, axis=-1)
    take = best[..., None]
    best_theta = np.take_along_axis(theta, take[..., None], axis=-2)[..., 0, :]
    best_cost = np.take_along_axis(cost, take, axis=-1)[..., 0]
    dist = np.linalg.norm(theta[..., :2] - best_theta[..., None, :2], axis=-1)
    other = np.where(dist > params.separation_m, cost, np.inf).min(axis=-1)
    ambiguous = other - best_cost < params.ambiguity_chi2
    normal = np.swapaxes(jac * wb[..., None], -1, -2) @ jac + prior
    best_normal = np.take_along_axis(normal, take[..., None, None], axis=-3)[..., 0, :, :]
    cov = params.inflation * np.linalg.inv(best_normal + 1e-9 * eye)
    sigma = _horizontal_sigma(cov)
    epochs = valid.sum(-1).astype(np.float64)
    inside = (
        np.linalg.norm(best_theta[..., :2] - np.asarray(params.search_centre_ne_m), axis=-1)
        <= 1.5 * params.search_radius_m
    )
    ready = (
        (epochs >= params.min_epochs)
        & ~ambiguous
        & (sigma <= params.handover_sigma_m)
        & inside
        & np.isfinite(best_cost)
    )
    return InitialFit(
        position_ne_m=best_theta[..., :2],
        velocity_ne_mps=best_theta[..., 2:],
        covariance=cov,
        sigma_m=sigma,
        cost=best_cost,
        epochs=epochs,
        ambiguous=np.asarray(ambiguous),
        ready=np.asarray(ready),
    )


def _distinct_candidates(
    theta: FloatArray, cost: FloatArray, separation_m: float, count: int
) -> FloatArray:
    """``count`` start points (..., count, 4): the cheapest, then the cheapest farther than
    ``separation_m`` from every one taken (the cheapest again when none is left)."""
    taken: list[FloatArray] = []
    free = cost.copy()
    for _ in range(count):
        pick = np.argmin(free, axis=-1)[..., None]
        chosen = np.take_along_axis(theta, pick[..., None], axis=-2)  # (..., 1, 4)
        taken.append(chosen)
        near = np.linalg.norm(theta[..., :2] - chosen[..., :2], axis=-1) <= separation_m
        free = np.where(near, np.inf, free)
        free = np.where(np.isinf(free).all(axis=-1, keepdims=True), cost, free)
    return np.concatenate(taken, axis=-2)


def _residuals(
    theta: FloatArray,
    tau: FloatArray,
    xn: FloatArray,
    xe: FloatArray,
    dz: FloatArray,
    y: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Range residuals d − y (..., G, W) and their Jacobian (..., G, W, 4) in θ."""
    dn = theta[..., 0:1] + theta[..., 2:3] * tau - xn
    de = theta[..., 1:2] + theta[..., 3:4] * tau - xe
    d = np.sqrt(dn * dn + de * de + dz * dz)
    d_safe = np.maximum(d, 1e-6)
    un, ue = dn / d_safe, de / d_safe
    jac = np.stack(np.broadcast_arrays(un, ue, un * tau, ue * tau), axis=-1)
    return jac, d - y


def _clip_step(step: FloatArray, radius_m: float) -> FloatArray:
    """Limit a Gauss–Newton step's position part to half the search radius."""
    norm = np.linalg.norm(step[..., :2], axis=-1, keepdims=True)
    scale = np.minimum(1.0, 0.5 * radius_m / np.maximum(norm, 1e-12))
    return np.asarray(step * scale, dtype=np.float64)


def _horizontal_sigma(cov: FloatArray) -> FloatArray:
    """sqrt of the largest eigenvalue of the 2×2 position block (m)."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    lam = 0.5 * (a + c) + np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
    return np.asarray(np.sqrt(np.maximum(lam, 0.0)), dtype=np.float64)


def placeholder_prior(
    model: TargetModel, params: InitialiserParams, prior_variance_ned: FloatArray, targets: int
) -> tuple[FloatArray, FloatArray]:
    """The uninitialised tracks (M, n), (M, n, n): the disc's centre with a vague covariance."""
    mean6 = np.zeros((targets, 6))
    mean6[:, :2] = params.search_centre_ne_m
    mean6[:, 2] = params.target_down_m
    var6 = np.asarray(prior_variance_ned, dtype=np.float64).copy()
    var6[:2] = (PLACEHOLDER_SIGMA_FACTOR * params.search_radius_m) ** 2
    return model.from_paper_prior(mean6, var6)


def uninitialised(
    model: TargetModel, params: InitialiserParams, covariance: FloatArray
) -> BoolArray:
    """Tracks (..., M) still without a fix: horizontal σ above the search radius."""
    block = covariance[..., : model.axes, : model.axes]
    return np.asarray(_horizontal_sigma(block) > params.search_radius_m)


def hand_over(
    model: TargetModel,
    mean: FloatArray,
    covariance: FloatArray,
    fit: InitialFit,
    take: BoolArray,
) -> tuple[FloatArray, FloatArray]:
    """Tracks (..., M, n), (..., M, n, n) with the fit written where ``take`` (..., M).

    The horizontal position/velocity rows and columns become the fit's; the paper model's
    depth and vertical velocity keep their (prior) variance, uncorrelated with the fit.
    """
    a = model.axes
    idx = np.array([0, 1, a, a + 1])  # n, e, vn, ve in the model's state
    new_mean = mean.copy()
    new_mean[..., 0:2] = fit.position_ne_m
    new_mean[..., a : a + 2] = fit.velocity_ne_mps
    if a == 3:
        new_mean[..., 5] = 0.0
    new_cov = covariance.copy()
    new_cov[..., idx, :] = 0.0
    new_cov[..., :, idx] = 0.0
    new_cov[..., idx[:, None], idx[None, :]] = fit.covariance
    keep = take[..., None]
    return (
        np.where(keep, new_mean, mean),
        np.where(keep[..., None], new_cov, covariance),
    )


@dataclass(frozen=True, slots=True, eq=False)
class InitialiserStep:
    """What :func:`initialise_step` returns: the window, the tracks and the ranges to correct."""

    window: RangeWindow
    mean: FloatArray
    covariance: FloatArray
    ranges_m: FloatArray
    handed_over: BoolArray


def initialise_step(
    model: TargetModel,
    params: InitialiserParams,
    window: RangeWindow,
    mean: FloatArray,
    covariance: FloatArray,
    ranges_m: FloatArray,
    position_ned_m: FloatArray,
    t_s: float,
) -> InitialiserStep:
    """One filter step's initialisation, before the correction (Algorithm 1 line 5).

    Call it every step with the step's ranges (NaN where none) and the predicted tracks
    x̂_{k|k-1}. On a measurement epoch with an uninitialised vessel the own ranges join the
    window and the fit runs; a ready fit replaces that vessel's track. The ranges returned are
    NaN for vessels still uninitialised (no EKF update from a placeholder) and for those just
    handed over (their ranges are in the fit already).
    """
    ranges = np.asarray(ranges_m, dtype=np.float64)
    pending = uninitialised(model, params, covariance)  # (..., M)
    if not (pending.any() and np.isfinite(ranges).any()):
        masked = np.where(pending, np.nan, ranges)
        none = np.zeros(pending.shape, dtype=bool)
        return InitialiserStep(window, mean, covariance, masked, none)
    window = append_epoch(window, t_s, position_ned_m, ranges)
    masked = np.where(pending, np.nan, ranges)
    handed = np.zeros(pending.shape, dtype=bool)
    # Fit only where a pending track has enough ranges (the batch: a few of many agents).
    todo = pending & (np.isfinite(window.ranges_m).sum(axis=-2) >= params.min_epochs)
    rows = np.asarray(todo.any(axis=-1))
    if not rows.any():
        return InitialiserStep(window, mean, covariance, masked, handed)
    sub = RangeWindow(
        t_s=window.t_s[rows],
        position_ned_m=window.position_ned_m[rows],
        ranges_m=window.ranges_m[rows],
    )
    fit = fit_window(params, sub)
    take = todo[rows] & fit.ready
    sub_mean, sub_cov = hand_over(model, mean[rows], covariance[rows], fit, take)
    new_mean, new_cov = mean.copy(), covariance.copy()
    new_mean[rows], new_cov[rows], handed[rows] = sub_mean, sub_cov, take
    return InitialiserStep(window, new_mean, new_cov, masked, handed)


def initialise_tracker(
    model: TargetModel,
    params: InitialiserParams,
    window: RangeWindow,
    state: TrackerState,
    ranges_m: FloatArray,
    position_ned_m: FloatArray,
    t_s: float,
) -> tuple[RangeWindow, TrackerState, FloatArray, BoolArray]:
    """:func:`initialise_step` on a tracker state: (window, state, ranges to correct, handed)."""
    out = initialise_step(
        model, params, window, state.mean, state.covariance, ranges_m, position_ned_m, t_s
    )
    new_state = state
    if out.handed_over.any():
        new_state = replace(state, mean=out.mean, covariance=out.covariance)
    return out.window, new_state, out.ranges_m, out.handed_over


def search_circle_state(
    state: TrackerState, search_centre_ne_m: tuple[float, float], radius_m: float
) -> TrackerState:
    """``state`` holding the search circle (centre on the surface, ``radius_m``) to fly first.

    The held circle is flown until every track's σ is below the convergence threshold
    (:func:`estimator.core.tracker.fuse_predict_control`), i.e. until the vessels are found.
    """
    centre = np.zeros_like(state.held_centre_ned_m)
    centre[..., :2] = search_centre_ne_m
    return replace(
        state, held_centre_ned_m=centre, held_radius_m=np.full_like(state.held_radius_m, radius_m)
    )
