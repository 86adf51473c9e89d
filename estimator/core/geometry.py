"""Target-set geometry: the trackers' focal point and circle radius (eqs. 7–8).

The paper centres the trackers' circle on the "centroid of the targets' convex hull" but writes
eq. (7) as the plain mean of the M target positions; the mean is the default here (design §3)
and needs no hull at all. The hull's area centroid and the minimum enclosing circle are offered
as options. Eq. (8) uses the *horizontal* distance (design §2): the circle is flown at a fixed
height above the vessels, so only north/east separation decides whether a vessel is inside it.

Frames: fleet NED, metres. Hull functions take north/east pairs and treat north as x and east as
y, so "counter-clockwise" is counter-clockwise in the (north, east) plane (which is clockwise
seen from above in NED, since east is to the right of north).
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np
import numpy.typing as npt

from estimator.core.types import BoolArray, FloatArray, IntArray, as_finite

__all__ = [
    "CentreMethod",
    "centre_and_radius",
    "convex_hull_2d",
    "horizontal_distance_m",
    "hull_area_centroid",
    "minimum_enclosing_circle",
    "point_in_circle",
]

CentreMethod = Literal["mean", "hull_centroid", "min_circle"]
_CENTRE_METHODS: tuple[str, ...] = get_args(CentreMethod)

# Relative tolerances (scaled by the point set's extent) for declaring a set coincident or
# collinear: Qhull fails on both, and near-degenerate sets are better treated as degenerate.
_COINCIDENT_RTOL = 1e-12
_COLLINEAR_RTOL = 1e-9


def horizontal_distance_m(a_ned_m: npt.ArrayLike, b_ned_m: npt.ArrayLike) -> FloatArray:
    """Horizontal (north/east) distance between broadcastable point arrays.

    Parameters
    ----------
    a_ned_m, b_ned_m : array_like, shape (..., 2) or (..., 3)
        Positions in NED [m]; only the first two coordinates are used.

    Returns
    -------
    FloatArray, shape (...)
        ``hypot(a_n - b_n, a_e - b_e)`` [m].
    """
    a = np.asarray(a_ned_m, dtype=np.float64)
    b = np.asarray(b_ned_m, dtype=np.float64)
    return np.asarray(np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]), dtype=np.float64)


def _check_points_ne(name: str, points_ne: npt.ArrayLike) -> FloatArray:
    points = as_finite(name, points_ne)
    if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] < 1:
        raise ValueError(f"{name} must have shape (M, 2) with M >= 1, got {points.shape}")
    return points


def _length_tolerance(points: FloatArray, rtol: float) -> float:
    """``rtol`` of the set's extent plus the rounding noise of its coordinates' magnitude [m]."""
    extent = float(np.max(np.ptp(points, axis=0)))
    magnitude = float(np.max(np.abs(points)))
    return rtol * extent + 8.0 * float(np.finfo(np.float64).eps) * magnitude


def _monotone_chain(points: FloatArray) -> IntArray:
    """Andrew's monotone chain: CCW hull indices, collinear points dropped (Qhull fallback)."""
    order = np.lexsort((points[:, 1], points[:, 0]))

    def cross(o: int, a: int, b: int) -> float:
        return float(
            (points[a, 0] - points[o, 0]) * (points[b, 1] - points[o, 1])
            - (points[a, 1] - points[o, 1]) * (points[b, 0] - points[o, 0])
        )

    lower: list[int] = []
    for idx in order.tolist():
        while len(lower) >= 2 and cross(lower[-2], lower[-1], idx) <= 0.0:
            lower.pop()
        lower.append(idx)
    upper: list[int] = []
    for idx in reversed(order.tolist()):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], idx) <= 0.0:
            upper.pop()
        upper.append(idx)
    return np.asarray(lower[:-1] + upper[:-1], dtype=np.int64)


def convex_hull_2d(points_ne: npt.ArrayLike) -> IntArray:
    """Indices of the convex-hull vertices of a planar point set, counter-clockwise.

    Uses :class:`scipy.spatial.ConvexHull` (Qhull) in the general case and handles the inputs
    on which Qhull fails explicitly: one point, all points coincident (within a relative
    tolerance of 1e-12 of the coordinates' magnitude) and all points collinear (perpendicular
    spread below 1e-9 of the set's extent). If Qhull still fails (e.g. nearly degenerate input
    just above the tolerance), a monotone-chain hull is returned instead.

    Parameters
    ----------
    points_ne : array_like, shape (M, 2)
        North/east positions [m], M >= 1; north is x, east is y.

    Returns
    -------
    IntArray, shape (H,)
        Indices into ``points_ne`` of the hull vertices in counter-clockwise order in the
        (north, east) plane. ``H == 1`` for a single or coincident set (the first point),
        ``H == 2`` for a collinear set (its two extreme points), ``H >= 3`` otherwise.

    Raises
    ------
    NonFiniteInputError
        If ``points_ne`` contains NaN or Inf.
    ValueError
        If ``points_ne`` does not have shape (M, 2) with M >= 1.
    """
    points = _check_points_ne("points_ne", points_ne)
    m = points.shape[0]
    extent = float(np.max(np.ptp(points, axis=0)))
    if m == 1 or extent <= _COINCIDENT_RTOL * float(np.max(np.abs(points))):
        return np.zeros(1, dtype=np.int64)

    # Principal axis: extremes along it bound a (near-)collinear set; the perpendicular spread
    # tells whether the set is (near-)collinear.
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    along = centred @ vt[0]
    i_lo, i_hi = int(np.argmin(along)), int(np.argmax(along))
    direction = points[i_hi] - points[i_lo]
    direction = direction / np.hypot(direction[0], direction[1])
    rel = points - points[i_lo]
    perpendicular = np.abs(rel[:, 0] * direction[1] - rel[:, 1] * direction[0])
    if m == 2 or float(np.max(perpendicular)) <= _length_tolerance(points, _COLLINEAR_RTOL):
        return np.asarray([i_lo, i_hi], dtype=np.int64)

    # scipy.spatial costs ~0.3 s to import: imported here, where the general case needs it, so
    # that programs reaching this module through the scenario start fast.
    from scipy.spatial import ConvexHull, QhullError

    try:
        # Qhull returns 2-D hull vertices in counter-clockwise order.
        hull = ConvexHull(centred)
    except QhullError:
        return _monotone_chain(points)
    vertices = np.asarray(hull.vertices, dtype=np.int64)
    if vertices.size < 3:
        return _monotone_chain(points)
    return vertices


def hull_area_centroid(points_ne: npt.ArrayLike) -> FloatArray:
    """Area centroid of the convex hull of a planar point set (option for eq. 7).

    Parameters
    ----------
    points_ne : array_like, shape (M, 2)
        North/east positions [m], M >= 1.

    Returns
    -------
    FloatArray, shape (2,)
        The centroid of the hull polygon (shoelace formula) [m]. Degenerate hulls: the point
        itself (one point or coincident points), the midpoint of the two extreme points
        (collinear points).

    Raises
    ------
    NonFiniteInputError
        If ``points_ne`` contains NaN or Inf.
    ValueError
        If ``points_ne`` does not have shape (M, 2) with M >= 1.
    """
    points = _check_points_ne("points_ne", points_ne)
    vertices = points[convex_hull_2d(points)]
    if vertices.shape[0] <= 2:
        return np.asarray(vertices.mean(axis=0), dtype=np.float64)
    # Shift to the first vertex so the cross products do not cancel at large coordinates.
    origin = vertices[0]
    v = vertices - origin
    v_next = np.roll(v, -1, axis=0)
    cross = v[:, 0] * v_next[:, 1] - v_next[:, 0] * v[:, 1]
    twice_area = float(np.sum(cross))
    if twice_area <= 0.0:
        # Only reachable for sets at the edge of the collinear tolerance.
        return np.asarray(vertices.mean(axis=0), dtype=np.float64)
    centroid = np.sum((v + v_next) * cross[:, None], axis=0) / (3.0 * twice_area)
    return np.asarray(origin + centroid, dtype=np.float64)


def _circle_two(a: FloatArray, b: FloatArray) -> tuple[FloatArray, float]:
    centre = 0.5 * (a + b)
    return centre, float(np.hypot(*(a - centre)))


def _circle_three(a: FloatArray, b: FloatArray, c: FloatArray) -> tuple[FloatArray, float]:
    """Circumcircle of a, b, c; for a (near-)degenerate triangle, the circle on its longest side."""
    ab, ac = b - a, c - a
    d = 2.0 * float(ab[0] * ac[1] - ab[1] * ac[0])
    longest = max(float(np.dot(ab, ab)), float(np.dot(ac, ac)), float(np.dot(c - b, c - b)))
    if abs(d) <= 1e-12 * longest:
        pairs = ((a, b), (a, c), (b, c))
        return max((_circle_two(p, q) for p, q in pairs), key=lambda cr: cr[1])
    ab2, ac2 = float(np.dot(ab, ab)), float(np.dot(ac, ac))
    ux = (ac[1] * ab2 - ab[1] * ac2) / d
    uy = (ab[0] * ac2 - ac[0] * ab2) / d
    offset = np.asarray([ux, uy], dtype=np.float64)
    return a + offset, float(np.hypot(ux, uy))


def minimum_enclosing_circle(
    points_ne: npt.ArrayLike, *, rng: np.random.Generator | None = None
) -> tuple[FloatArray, float]:
    """Smallest circle containing every point (option for eqs. 7–8).

    Welzl's incremental algorithm in its iterative form (Welzl 1991): exact, expected O(M)
    with a random order and O(M³) worst case in the given order — ample for a few targets.
    Deterministic: the points are taken in the given order unless a generator is passed.

    Parameters
    ----------
    points_ne : array_like, shape (M, 2)
        North/east positions [m], M >= 1.
    rng : numpy.random.Generator, optional
        If given, used to shuffle the processing order (only changes the running time).

    Returns
    -------
    centre : FloatArray, shape (2,)
        Centre of the circle [m].
    radius : float
        Its radius [m]: the largest distance from ``centre`` to a point, so every point is
        inside in floating point too.

    Raises
    ------
    NonFiniteInputError
        If ``points_ne`` contains NaN or Inf.
    ValueError
        If ``points_ne`` does not have shape (M, 2) with M >= 1.
    """
    points = _check_points_ne("points_ne", points_ne)
    shift = points.mean(axis=0)
    p = points - shift
    if rng is not None:
        p = p[rng.permutation(p.shape[0])]
    tol = _length_tolerance(points, 1e-12)

    def outside(q: FloatArray, centre: FloatArray, radius: float) -> bool:
        return float(np.hypot(*(q - centre))) > radius + tol

    centre, radius = p[0].copy(), 0.0
    for i in range(1, p.shape[0]):
        if not outside(p[i], centre, radius):
            continue
        # p[i] is on the boundary of the circle of p[0..i].
        centre, radius = p[i].copy(), 0.0
        for j in range(i):
            if not outside(p[j], centre, radius):
                continue
            # p[i] and p[j] are on the boundary of the circle of p[0..j] ∪ {p[i]}.
            centre, radius = _circle_two(p[i], p[j])
            for k in range(j):
                if outside(p[k], centre, radius):
                    centre, radius = _circle_three(p[i], p[j], p[k])
    # Radius measured in the caller's coordinates, so the containment holds there bit for bit.
    centre = np.asarray(centre + shift, dtype=np.float64)
    radius = float(np.max(np.hypot(points[:, 0] - centre[0], points[:, 1] - centre[1])))
    return centre, radius


def centre_and_radius(
    target_position_ned_m: npt.ArrayLike,
    alpha_m: float,
    method: CentreMethod = "mean",
) -> tuple[FloatArray, FloatArray]:
    """Focal point q̄ of the trackers' circle (eq. 7) and its radius r (eq. 8).

    ``"mean"`` (default, the paper's eq. 7): q̄ = (1/M) Σ_j q^[j] over all three coordinates;
    fully vectorised, no hull. ``"hull_centroid"``: the area centroid of the horizontal convex
    hull, with the mean down coordinate. ``"min_circle"``: the centre of the horizontal minimum
    enclosing circle, with the mean down coordinate. In every case eq. (8) is
    r = max_j ‖q̄ − q^[j]‖_horizontal + α. The two options loop in Python over the flattened
    leading batch (they are not on the batch runner's hot path).

    Parameters
    ----------
    target_position_ned_m : array_like, shape (..., M, 3)
        Target positions (estimated, or true for metrics) in NED [m], M >= 1.
    alpha_m : float
        Margin α outside the farthest target [m], >= 0.
    method : {"mean", "hull_centroid", "min_circle"}
        How the centre is chosen.

    Returns
    -------
    centre_ned_m : FloatArray, shape (..., 3)
        q̄ in NED [m].
    radius_m : FloatArray, shape (...)
        r [m], >= α.

    Raises
    ------
    NonFiniteInputError
        If an input contains NaN or Inf.
    ValueError
        On a wrong shape, a negative α or an unknown method.
    """
    q = as_finite("target_position_ned_m", target_position_ned_m)
    alpha = float(as_finite("alpha_m", alpha_m))
    if q.ndim < 2 or q.shape[-1] != 3 or q.shape[-2] < 1:
        raise ValueError(
            f"target_position_ned_m must have shape (..., M, 3) with M >= 1, got {q.shape}"
        )
    if alpha < 0.0:
        raise ValueError(f"alpha_m must be >= 0, got {alpha}")
    if method not in _CENTRE_METHODS:
        raise ValueError(f"method must be one of {_CENTRE_METHODS}, got {method!r}")

    if method == "mean":
        centre = q.sum(axis=-2) / q.shape[-2]  # = mean(); its wrapper costs more than the sum
    else:
        batch_shape = q.shape[:-2]
        flat = q.reshape((-1, *q.shape[-2:]))
        centre_flat = np.empty((flat.shape[0], 3), dtype=np.float64)
        for b in range(flat.shape[0]):
            horizontal = flat[b, :, :2]
            if method == "hull_centroid":
                centre_flat[b, :2] = hull_area_centroid(horizontal)
            else:
                centre_flat[b, :2] = minimum_enclosing_circle(horizontal)[0]
            centre_flat[b, 2] = flat[b, :, 2].mean()
        centre = centre_flat.reshape((*batch_shape, 3))
    radius = horizontal_distance_m(q, centre[..., None, :]).max(axis=-1) + alpha
    return np.asarray(centre, dtype=np.float64), np.asarray(radius, dtype=np.float64)


def point_in_circle(
    points_ned_m: npt.ArrayLike,
    centre_ned_m: npt.ArrayLike,
    radius_m: npt.ArrayLike,
    *,
    atol_m: float = 0.0,
) -> BoolArray:
    """Whether points are horizontally inside (or on) a circle (metrics "targets inside").

    Parameters
    ----------
    points_ned_m : array_like, shape (..., K, 2) or (..., K, 3)
        Points in NED [m]; only north/east are used.
    centre_ned_m : array_like, shape (..., 2) or (..., 3)
        Circle centres [m], broadcast against the points' leading axes.
    radius_m : array_like, shape (...)
        Circle radii [m].
    atol_m : float
        Slack added to the radius [m] (0: the exact test ``distance <= radius``).

    Returns
    -------
    BoolArray, shape (..., K)
        ``horizontal distance(point, centre) <= radius + atol_m``.

    Raises
    ------
    NonFiniteInputError
        If an input contains NaN or Inf.
    ValueError
        On a wrong trailing dimension.
    """
    points = as_finite("points_ned_m", points_ned_m)
    centre = as_finite("centre_ned_m", centre_ned_m)
    radius = as_finite("radius_m", radius_m)
    slack = float(as_finite("atol_m", atol_m))
    if points.ndim < 2 or points.shape[-1] not in (2, 3):
        raise ValueError(f"points_ned_m must have shape (..., K, 2|3), got {points.shape}")
    if centre.ndim < 1 or centre.shape[-1] not in (2, 3):
        raise ValueError(f"centre_ned_m must have shape (..., 2|3), got {centre.shape}")
    distance = horizontal_distance_m(points, centre[..., None, :])
    return np.asarray(distance <= radius[..., None] + slack, dtype=np.bool_)
