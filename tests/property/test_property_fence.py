"""Geofence saturation bounds (Hypothesis): capped rates stay within the limits, and a
capped velocity never has more outward (or further-out vertical) motion than the law's."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from estimator.core.fence import BAND_GAIN_PER_S, Geofence, cap_body_rates, cap_velocity
from estimator.core.rotation import euler_to_rotation

FENCE = Geofence(radius_m=100.0, min_height_m=10.0, max_height_m=120.0)
coord = st.floats(-300.0, 300.0, allow_nan=False)
height = st.floats(-20.0, 150.0, allow_nan=False)
angle = st.floats(-3.0, 3.0, allow_nan=False)
rate = st.floats(-1.0, 1.0, allow_nan=False)


@given(coord, coord, height, st.tuples(coord, coord, coord))
def test_cap_velocity_removes_only_outward_motion(
    north: float, east: float, h: float, v: tuple[float, float, float]
) -> None:
    position = np.array([north, east, -h])
    velocity = np.array(v)
    out = cap_velocity(FENCE, position, velocity)
    distance = float(np.hypot(north, east))
    if distance > FENCE.radius_m:
        assert float(out[:2] @ position[:2]) <= 1e-9 * max(1.0, distance * np.abs(v).max())
    if h < FENCE.min_height_m:
        assert out[2] < 0.0  # climbing back
    if h > FENCE.max_height_m:
        assert out[2] > 0.0
    # Descent toward the floor and climb toward the ceiling are braked; nothing else grows.
    assert out[2] <= max(BAND_GAIN_PER_S * (h - FENCE.min_height_m), min(v[2], 0.0)) + 1e-9
    assert -out[2] <= max(BAND_GAIN_PER_S * (FENCE.max_height_m - h), min(-v[2], 0.0)) + 1e-9
    assert np.linalg.norm(out[:2]) <= np.linalg.norm(velocity[:2]) + 1e-9


@given(coord, coord, height, st.tuples(angle, angle, angle), st.tuples(rate, rate, rate),
       st.floats(0.0, 10.0, allow_nan=False))  # fmt: skip
def test_capped_rates_stay_within_the_limits(
    north: float,
    east: float,
    h: float,
    euler: tuple[float, float, float],
    rates: tuple[float, float, float],
    surge: float,
) -> None:
    lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    out = cap_body_rates(
        FENCE, np.array([north, east, -h]), euler_to_rotation(np.array(euler)), surge,
        np.array(rates), 0.1, lo, hi,
    )  # fmt: skip
    assert out.shape == (3,) and np.all(np.isfinite(out))
    assert np.all(out >= lo) and np.all(out <= hi)
