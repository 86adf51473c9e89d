"""Hypothesis properties of the rotation math and the eq. (1) unicycle."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.core.rotation import (
    euler_to_rotation,
    integrate_body_rates,
    rotation_to_euler,
    so3_exp,
)
from vehicle_sim.core.kinematics import UnicycleLimits, saturate, unicycle_step

LIMITS = UnicycleLimits()
finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
angle = st.floats(min_value=-math.pi, max_value=math.pi, allow_nan=False)


def assert_rotation(R: np.ndarray) -> None:
    assert np.all(np.isfinite(R))
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(
    yaw0=angle,
    speed=st.floats(min_value=0.0, max_value=10.0),
    dt=st.sampled_from([0.01, 0.05, 0.1, 0.2]),
    seconds=st.floats(min_value=2.0, max_value=6.0),
)
def test_attitude_stays_finite_and_orthonormal_through_vertical(
    yaw0: float, speed: float, dt: float, seconds: float
) -> None:
    # Pitching up at q = 1 rad/s from level passes θ = 90° after π/2 s.
    position = np.zeros(3)
    R = euler_to_rotation([0.0, 0.0, yaw0])
    steps = round(seconds / dt)
    for k in range(1, steps + 1):
        position, R = unicycle_step(position, R, [speed, 0.0, 1.0, 0.0], dt, LIMITS)
        assert_rotation(R)
        euler = rotation_to_euler(R)
        assert np.all(np.isfinite(euler)) and np.all(np.isfinite(position))
        # A pure pitch rotation from level is exactly Rz(ψ0)·Ry(k·dt), whatever the angle.
        np.testing.assert_allclose(R, euler_to_rotation([0.0, k * dt, yaw0]), atol=1e-10)
        np.testing.assert_allclose(euler_to_rotation(euler), R, atol=1e-7)
    # Pitching about body y keeps the vehicle in its vertical plane: the track is a circle of
    # radius v/q, so it never leaves that circle's bounding box.
    assert np.linalg.norm(position[:2]) <= 2.0 * speed + 1e-9


@settings(max_examples=200, deadline=None)
@given(u=st.lists(finite, min_size=4, max_size=4))
def test_saturation_always_holds(u: list[float]) -> None:
    out = saturate(u, LIMITS)
    assert np.all(out >= np.array(LIMITS.u_min)) and np.all(out <= np.array(LIMITS.u_max))
    inside = (np.array(u) >= LIMITS.u_min) & (np.array(u) <= LIMITS.u_max)
    np.testing.assert_array_equal(out[inside], np.array(u)[inside])


@settings(max_examples=100, deadline=None)
@given(
    u=st.lists(finite, min_size=4, max_size=4),
    euler=st.lists(angle, min_size=3, max_size=3),
    dt=st.floats(min_value=1e-3, max_value=1.0),
)
def test_step_moves_at_the_saturated_speed_and_rates(
    u: list[float], euler: list[float], dt: float
) -> None:
    R0 = euler_to_rotation(euler)
    position, R1 = unicycle_step(np.zeros(3), R0, u, dt, LIMITS)
    u_sat = np.clip(u, LIMITS.u_min, LIMITS.u_max)
    assert math.isclose(
        float(np.linalg.norm(position)), u_sat[0] * dt, rel_tol=1e-12, abs_tol=1e-14
    )
    np.testing.assert_allclose(R1, R0 @ so3_exp(u_sat[1:] * dt), atol=1e-13)
    assert_rotation(R1)


@settings(max_examples=100, deadline=None)
@given(
    rates=st.lists(st.floats(min_value=-5, max_value=5), min_size=3, max_size=3),
    steps=st.integers(min_value=1, max_value=400),
)
def test_integration_never_leaves_so3(rates: list[float], steps: int) -> None:
    R = np.eye(3)
    for _ in range(steps):
        R = integrate_body_rates(R, rates, 0.1)
    assert_rotation(R)


@settings(max_examples=200, deadline=None)
@given(euler=st.lists(st.floats(min_value=-10, max_value=10), min_size=3, max_size=3))
def test_euler_round_trip_reproduces_the_rotation(euler: list[float]) -> None:
    R = euler_to_rotation(euler)
    back = rotation_to_euler(R)
    assert np.all(np.isfinite(back))
    assert -math.pi / 2 <= back[1] <= math.pi / 2
    np.testing.assert_allclose(euler_to_rotation(back), R, atol=1e-7)
