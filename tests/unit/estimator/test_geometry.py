"""Unit tests of eqs. (7)–(8) and the hull / enclosing-circle helpers (estimator.core.geometry)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from estimator.core.geometry import (
    _monotone_chain,
    centre_and_radius,
    convex_hull_2d,
    hull_area_centroid,
    minimum_enclosing_circle,
    point_in_circle,
)
from estimator.core.types import NonFiniteInputError

# Synchronized case, eq. (18) at t = 0 (s(0) = 0), converted to NED (z = 0 stays 0).
SYNC_T0_NED_M = np.array([[0.0, 0.0, 0.0], [10.0, 10.0, 0.0], [-10.0, 10.0, 0.0]])


def test_sync_case_t0_mean_centre_and_radius_by_hand() -> None:
    # Eq. (7): q̄ = ([0 + 10 − 10]/3, [0 + 10 + 10]/3, 0) = (0, 20/3, 0).
    # Eq. (8): horizontal distances to q̄: target 1: 20/3 ≈ 6.667;
    # targets 2, 3: sqrt(10² + (10 − 20/3)²) = sqrt(100 + 100/9) = 10·sqrt(10)/3 ≈ 10.541.
    # r = 10·sqrt(10)/3 + α = 20.541 m with α = 10 m.
    centre, radius = centre_and_radius(SYNC_T0_NED_M, alpha_m=10.0)
    np.testing.assert_allclose(centre, [0.0, 20.0 / 3.0, 0.0], atol=1e-12)
    assert radius.shape == ()
    assert float(radius) == pytest.approx(10.0 * math.sqrt(10.0) / 3.0 + 10.0, abs=1e-12)
    assert float(radius) == pytest.approx(20.5409, abs=1e-4)


def test_sync_case_t0_options_by_hand() -> None:
    # The triangle's hull centroid is its vertex mean; its angle at (0, 0) is 90°, so the
    # minimum enclosing circle is the one on the hypotenuse: centre (0, 10), radius 10.
    centre, radius = centre_and_radius(SYNC_T0_NED_M, 10.0, method="hull_centroid")
    np.testing.assert_allclose(centre, [0.0, 20.0 / 3.0, 0.0], atol=1e-12)
    assert float(radius) == pytest.approx(10.0 * math.sqrt(10.0) / 3.0 + 10.0, abs=1e-12)
    centre, radius = centre_and_radius(SYNC_T0_NED_M, 10.0, method="min_circle")
    np.testing.assert_allclose(centre, [0.0, 10.0, 0.0], atol=1e-12)
    assert float(radius) == pytest.approx(20.0, abs=1e-12)


def test_radius_is_horizontal_and_centre_z_is_mean() -> None:
    # A target 300 m below another one at the same north/east adds nothing to the radius.
    q = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 300.0], [4.0, 0.0, 0.0], [-4.0, 0.0, 0.0]])
    for method in ("mean", "hull_centroid", "min_circle"):
        centre, radius = centre_and_radius(q, 1.0, method=method)
        assert centre[2] == pytest.approx(75.0)
        np.testing.assert_allclose(centre[:2], [0.0, 0.0], atol=1e-12)
        assert float(radius) == pytest.approx(5.0)


def test_single_target_radius_is_alpha() -> None:
    centre, radius = centre_and_radius(np.array([[3.0, -4.0, 1.0]]), 10.0)
    np.testing.assert_allclose(centre, [3.0, -4.0, 1.0])
    assert float(radius) == pytest.approx(10.0)


def test_batched_equals_loop() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(scale=50.0, size=(4, 3, 5, 3))
    for method in ("mean", "hull_centroid", "min_circle"):
        centre, radius = centre_and_radius(q, 7.0, method=method)
        assert centre.shape == (4, 3, 3)
        assert radius.shape == (4, 3)
        for s in range(4):
            for n in range(3):
                c1, r1 = centre_and_radius(q[s, n], 7.0, method=method)
                np.testing.assert_allclose(centre[s, n], c1, atol=1e-12)
                assert float(radius[s, n]) == pytest.approx(float(r1), abs=1e-12)


def test_hull_centroid_differs_from_mean_by_hand() -> None:
    # Trapezoid (0,0), (2,0), (2,1), (0,3) plus two interior points: rectangle [0,2]×[0,1]
    # (area 2, centroid (1, 1/2)) + triangle (0,1),(2,1),(0,3) (area 2, centroid (2/3, 5/3))
    # → centroid ((2 + 4/3)/4, (1 + 10/3)/4) = (5/6, 13/12). The interior points move the mean only.
    pts = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 3.0], [0.5, 0.5], [0.4, 0.6]])
    np.testing.assert_allclose(hull_area_centroid(pts), [5.0 / 6.0, 13.0 / 12.0], atol=1e-12)
    q = np.column_stack([pts, np.full(6, -2.0)])
    centre, _ = centre_and_radius(q, 0.0, method="hull_centroid")
    np.testing.assert_allclose(centre, [5.0 / 6.0, 13.0 / 12.0, -2.0], atol=1e-12)


def test_hull_centroid_degenerate() -> None:
    np.testing.assert_allclose(hull_area_centroid(np.array([[2.0, 3.0]])), [2.0, 3.0])
    np.testing.assert_allclose(hull_area_centroid(np.array([[0.0, 0.0], [4.0, 2.0]])), [2.0, 1.0])
    # Collinear: midpoint of the extremes (5, 0), not the mean (11/3, 0).
    collinear = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(hull_area_centroid(collinear), [5.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(hull_area_centroid(np.full((4, 2), 7.0)), [7.0, 7.0])


def test_hull_square_grid_ccw() -> None:
    # 3×3 integer grid: only the four corners, counter-clockwise in (north, east) as (x, y).
    grid = np.array([[i, j] for i in range(3) for j in range(3)], dtype=np.float64)
    hull = convex_hull_2d(grid)
    assert hull.dtype == np.int64
    corners = {(0.0, 0.0), (0.0, 2.0), (2.0, 0.0), (2.0, 2.0)}
    assert {tuple(grid[i]) for i in hull} == corners
    v = grid[hull]
    signed_area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    assert signed_area == pytest.approx(4.0)  # positive: CCW


def test_hull_degenerate_inputs() -> None:
    assert convex_hull_2d(np.array([[1.0, 2.0]])).tolist() == [0]
    assert sorted(convex_hull_2d(np.array([[1.0, 2.0], [3.0, 4.0]])).tolist()) == [0, 1]
    assert convex_hull_2d(np.full((5, 2), 3.5)).tolist() == [0]
    # Coincident up to rounding of large coordinates.
    near = np.array([[1e6, 1e6], [1e6 + 1e-7, 1e6], [1e6, 1e6 - 1e-7]])
    assert convex_hull_2d(near).tolist() == [0]
    # Collinear with interior and repeated points: the two extremes (indices 2 and 4).
    collinear = np.array([[1.0, 1.0], [2.0, 2.0], [-3.0, -3.0], [2.0, 2.0], [5.0, 5.0]])
    assert sorted(convex_hull_2d(collinear).tolist()) == [2, 4]
    # Vertical line (constant north).
    vertical = np.array([[0.0, 1.0], [0.0, -1.0], [0.0, 0.5]])
    assert sorted(convex_hull_2d(vertical).tolist()) == [0, 1]


def test_hull_near_duplicates() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    pts = np.vstack([square, square + 1e-13, [[0.5, 0.5]]])
    hull = convex_hull_2d(pts)
    v = pts[hull]
    assert len(set(hull.tolist())) == hull.size
    # Every corner is represented (up to the duplicate), the interior point is not a vertex.
    for corner in square:
        assert np.min(np.hypot(*(v - corner).T)) < 1e-9
    assert 8 not in hull.tolist()


def test_monotone_chain_fallback_matches_qhull() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        pts = rng.normal(size=(15, 2))
        assert set(_monotone_chain(pts).tolist()) == set(ConvexHull(pts).vertices.tolist())


def test_minimum_enclosing_circle_by_hand() -> None:
    # Obtuse triangle: the circle on the longest side, centre (5, 0), radius 5.
    centre, radius = minimum_enclosing_circle(np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 1.0]]))
    np.testing.assert_allclose(centre, [5.0, 0.0], atol=1e-12)
    assert radius == pytest.approx(5.0)
    # Equilateral triangle of side 2√3 centred at (1, 2): circumradius 2.
    angles = np.deg2rad([90.0, 210.0, 330.0])
    tri = np.column_stack([1.0 + 2.0 * np.cos(angles), 2.0 + 2.0 * np.sin(angles)])
    centre, radius = minimum_enclosing_circle(np.vstack([tri, [[1.0, 2.0], [1.5, 2.0]]]))
    np.testing.assert_allclose(centre, [1.0, 2.0], atol=1e-12)
    assert radius == pytest.approx(2.0)
    # Degenerate sets.
    centre, radius = minimum_enclosing_circle(np.array([[4.0, -1.0]]))
    np.testing.assert_allclose(centre, [4.0, -1.0])
    assert radius == 0.0
    centre, radius = minimum_enclosing_circle(np.array([[0.0, 0.0], [1.0, 1.0], [3.0, 3.0]]))
    np.testing.assert_allclose(centre, [1.5, 1.5], atol=1e-12)
    assert radius == pytest.approx(1.5 * math.sqrt(2.0))


def test_minimum_enclosing_circle_deterministic_and_order_free() -> None:
    pts = np.random.default_rng(5).uniform(-100.0, 100.0, size=(30, 2))
    c1, r1 = minimum_enclosing_circle(pts)
    c2, r2 = minimum_enclosing_circle(pts)
    assert r1 == r2
    np.testing.assert_array_equal(c1, c2)
    c3, r3 = minimum_enclosing_circle(pts, rng=np.random.default_rng(0))
    np.testing.assert_allclose(c3, c1, atol=1e-9)
    assert r3 == pytest.approx(r1, abs=1e-9)


def test_point_in_circle() -> None:
    centre = np.array([1.0, 1.0, -5.0])
    points = np.array([[1.0, 3.0, 100.0], [1.0, 3.1, 0.0], [0.0, 0.0, 0.0], [4.0, 1.0, 0.0]])
    # Distances 2 (on the circle, z ignored), 2.1, √2, 3.
    inside = point_in_circle(points, centre, np.float64(2.0))
    assert inside.tolist() == [True, False, True, False]
    assert point_in_circle(points[:, :2], centre, np.float64(2.0)).tolist() == inside.tolist()
    assert point_in_circle(points, centre, np.float64(2.0), atol_m=0.2).tolist() == [
        True,
        True,
        True,
        False,
    ]


def test_point_in_circle_batched() -> None:
    # (S=2, N=3) circles, K = 2 targets per (S, N).
    points = np.zeros((2, 3, 2, 3))
    points[..., 1, 0] = 5.0
    centre = np.zeros((2, 3, 3))
    radius = np.array([[1.0, 5.0, 6.0], [4.9, 5.0, 0.0]])
    inside = point_in_circle(points, centre, radius)
    assert inside.shape == (2, 3, 2)
    np.testing.assert_array_equal(inside[..., 0], True)
    assert inside[..., 1].tolist() == [[False, True, True], [False, True, False]]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_inputs_rejected(bad: float) -> None:
    q = SYNC_T0_NED_M.copy()
    q[1, 2] = bad
    for method in ("mean", "hull_centroid", "min_circle"):
        with pytest.raises(NonFiniteInputError):
            centre_and_radius(q, 10.0, method=method)
    with pytest.raises(NonFiniteInputError):
        centre_and_radius(SYNC_T0_NED_M, bad)
    pts = SYNC_T0_NED_M[:, :2].copy()
    pts[0, 0] = bad
    for fn in (convex_hull_2d, hull_area_centroid, minimum_enclosing_circle):
        with pytest.raises(NonFiniteInputError):
            fn(pts)
    with pytest.raises(NonFiniteInputError):
        point_in_circle(q, np.zeros(3), np.float64(1.0))
    with pytest.raises(NonFiniteInputError):
        point_in_circle(SYNC_T0_NED_M, np.zeros(3), np.float64(bad))


def test_bad_arguments_rejected() -> None:
    with pytest.raises(ValueError, match="alpha_m"):
        centre_and_radius(SYNC_T0_NED_M, -1.0)
    with pytest.raises(ValueError, match="method"):
        centre_and_radius(SYNC_T0_NED_M, 1.0, method="median")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="target_position_ned_m"):
        centre_and_radius(SYNC_T0_NED_M[:, :2], 1.0)
    with pytest.raises(ValueError, match="target_position_ned_m"):
        centre_and_radius(np.zeros((0, 3)), 1.0)
    with pytest.raises(ValueError, match="points_ne"):
        convex_hull_2d(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="points_ne"):
        minimum_enclosing_circle(np.zeros((0, 2)))
    with pytest.raises(ValueError, match="points_ned_m"):
        point_in_circle(np.zeros((3, 4)), np.zeros(3), np.float64(1.0))
