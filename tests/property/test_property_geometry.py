"""Hypothesis properties of the hull, the enclosing circle, eqs. (7)–(8) and the phase slots."""

from __future__ import annotations

import itertools
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from estimator.core.geometry import (
    centre_and_radius,
    convex_hull_2d,
    hull_area_centroid,
    minimum_enclosing_circle,
)
from estimator.core.reference_path import phase_slots, slot_spacing_rad

Points = NDArray[np.float64]

coordinate = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)


@st.composite
def general_points(draw: st.DrawFn) -> Points:
    n = draw(st.integers(min_value=1, max_value=12))
    return np.array(draw(st.lists(st.tuples(coordinate, coordinate), min_size=n, max_size=n)))


@st.composite
def grid_points(draw: st.DrawFn) -> Points:
    n = draw(st.integers(min_value=1, max_value=12))
    cell = st.tuples(st.integers(-3, 3), st.integers(-3, 3))
    return np.array(draw(st.lists(cell, min_size=n, max_size=n)), dtype=np.float64)


@st.composite
def collinear_points(draw: st.DrawFn) -> Points:
    base = np.array([draw(coordinate), draw(coordinate)])
    angle = draw(st.floats(min_value=0.0, max_value=2 * math.pi))
    ts = draw(st.lists(st.floats(min_value=-100.0, max_value=100.0), min_size=1, max_size=10))
    direction = np.array([math.cos(angle), math.sin(angle)])
    return np.asarray(base + np.array(ts)[:, None] * direction, dtype=np.float64)


@st.composite
def with_duplicates(draw: st.DrawFn) -> Points:
    """A point set plus exact and near copies of some of its points."""
    points = draw(st.one_of(general_points(), grid_points()))
    picks = draw(st.lists(st.integers(0, points.shape[0] - 1), max_size=6))
    jitter = draw(st.sampled_from([0.0, 1e-13, 1e-10]))
    copies = points[picks] + jitter
    return np.vstack([points, copies]) if picks else points


point_sets = st.one_of(general_points(), grid_points(), collinear_points(), with_duplicates())


def _tolerance(points: Points) -> float:
    return 1e-7 * max(1.0, float(np.max(np.abs(points))))


def _distance_to_segment(p: Points, a: Points, b: Points) -> Points:
    ab = b - a
    length2 = float(ab @ ab)
    t = np.clip(((p - a) @ ab) / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(p))
    closest = a + t[:, None] * ab
    return np.asarray(np.hypot(*(p - closest).T))


@settings(max_examples=300, deadline=None)
@given(point_sets)
def test_hull_contains_every_point_and_is_ccw_subset(points: Points) -> None:
    hull = convex_hull_2d(points)
    tol = _tolerance(points)
    assert hull.dtype == np.int64
    assert 1 <= hull.size <= points.shape[0]
    assert len(set(hull.tolist())) == hull.size  # distinct input indices
    assert np.all((hull >= 0) & (hull < points.shape[0]))
    v = points[hull]
    if hull.size == 1:
        assert np.all(np.hypot(*(points - v[0]).T) <= tol)
    elif hull.size == 2:
        assert np.all(_distance_to_segment(points, v[0], v[1]) <= tol)
    else:
        edges = np.roll(v, -1, axis=0) - v
        lengths = np.hypot(edges[:, 0], edges[:, 1])
        # CCW polygon: positive area (relative to a vertex, against cancellation), no right turn.
        w = v - v[0]
        signed_area2 = float(
            np.sum(w[:, 0] * np.roll(w[:, 1], -1) - np.roll(w[:, 0], -1) * w[:, 1])
        )
        assert signed_area2 > 0.0
        turn = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
        assert np.all(turn >= -tol * lengths * np.roll(lengths, -1))
        # Every point is left of (or on) every edge.
        rel = points[:, None, :] - v[None, :, :]
        cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
        assert np.all(cross >= -tol * lengths[None, :])


@settings(max_examples=200, deadline=None)
@given(point_sets)
def test_hull_centroid_lies_in_hull(points: Points) -> None:
    centroid = hull_area_centroid(points)
    lo, hi = points.min(axis=0), points.max(axis=0)
    tol = _tolerance(points)
    assert np.all(centroid >= lo - tol) and np.all(centroid <= hi + tol)
    hull = convex_hull_2d(points)
    if hull.size >= 3:
        v = points[hull]
        edges = np.roll(v, -1, axis=0) - v
        rel = centroid - v
        cross = edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0]
        assert np.all(cross >= -tol * np.hypot(edges[:, 0], edges[:, 1]))


def _brute_force_mec_radius(points: Points) -> float:
    """Smallest circle through 2 or 3 of the points that contains them all (exhaustive)."""
    unique = np.unique(points, axis=0)
    if unique.shape[0] == 1:
        return 0.0
    scale = max(1.0, float(np.max(np.abs(unique))))
    best = math.inf
    candidates: list[tuple[Points, float]] = []
    for a, b in itertools.combinations(unique, 2):
        c = 0.5 * (a + b)
        candidates.append((c, float(np.hypot(*(a - c)))))
    for a, b, c in itertools.combinations(unique, 3):
        ab, ac = b - a, c - a
        d = 2.0 * (ab[0] * ac[1] - ab[1] * ac[0])
        if abs(d) < 1e-9 * scale**2:
            continue
        ux = (ac[1] * (ab @ ab) - ab[1] * (ac @ ac)) / d
        uy = (ab[0] * (ac @ ac) - ac[0] * (ab @ ab)) / d
        candidates.append((a + np.array([ux, uy]), math.hypot(ux, uy)))
    for centre, radius in candidates:
        if np.all(np.hypot(*(unique - centre).T) <= radius + 1e-9 * scale):
            best = min(best, radius)
    return best


@settings(max_examples=300, deadline=None)
@given(point_sets)
def test_minimum_enclosing_circle_contains_and_is_minimal(points: Points) -> None:
    centre, radius = minimum_enclosing_circle(points)
    tol = _tolerance(points)
    assert np.all(np.hypot(*(points - centre).T) <= radius + 1e-12)
    mean = points.mean(axis=0)
    assert radius <= float(np.max(np.hypot(*(points - mean).T))) + tol
    # No smaller than half the diameter of the set.
    pair = points[:, None, :] - points[None, :, :]
    assert radius >= 0.5 * float(np.max(np.hypot(pair[..., 0], pair[..., 1]))) - tol
    if len(np.unique(points, axis=0)) <= 8:
        assert abs(radius - _brute_force_mec_radius(points)) <= tol


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(coordinate, coordinate, coordinate), min_size=1, max_size=10),
    st.floats(min_value=0.0, max_value=100.0),
    st.sampled_from(["mean", "hull_centroid", "min_circle"]),
)
def test_every_target_inside_radius_minus_alpha(
    targets: list[tuple[float, float, float]], alpha: float, method: str
) -> None:
    q = np.array(targets)
    centre, radius = centre_and_radius(q, alpha, method=method)  # type: ignore[arg-type]
    assert float(radius) >= alpha
    distance = np.hypot(q[:, 0] - centre[0], q[:, 1] - centre[1])
    assert np.all(distance <= float(radius) - alpha + 1e-9)
    # Eq. (8): the farthest target is exactly α inside the circle.
    assert math.isclose(float(np.max(distance)), float(radius) - alpha, abs_tol=1e-9)
    assert math.isclose(float(centre[2]), float(np.mean(q[:, 2])), abs_tol=1e-9)
    if method == "mean":
        np.testing.assert_allclose(centre, q.mean(axis=0), atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.integers(min_value=1, max_value=40))
def test_slots_distinct_and_spaced(n: int) -> None:
    slots = phase_slots(np.arange(n), n)
    spacing = slot_spacing_rad(n)
    np.testing.assert_allclose(slots[:-1] - slots[1:], spacing, atol=1e-12)
    if n >= 2:
        # Distinct as directions on the circle, not just as numbers.
        points = np.column_stack([np.cos(slots), np.sin(slots)])
        gaps = np.hypot(*(points[:, None, :] - points[None, :, :]).transpose(2, 0, 1))
        assert np.min(gaps[~np.eye(n, dtype=bool)]) > 1e-6
    if n >= 3:
        # Evenly spread over the full circle: the slot after the last one wraps to the first.
        assert math.isclose(n * spacing, 2 * math.pi)
