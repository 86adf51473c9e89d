"""Tests of vehicle_sim.core.kinematics: the paper's eq. (1) in NED."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from estimator.core.rotation import euler_rates, euler_to_rotation, rotation_to_euler
from estimator.core.types import FloatArray, NonFiniteInputError
from vehicle_sim.core.kinematics import UnicycleLimits, saturate, unicycle_step

LIMITS = UnicycleLimits()


def paper_eq1(state: FloatArray, u: FloatArray) -> FloatArray:
    """Eq. (1) literally, state [x, y, h, φ, θ, ψ] in the paper's coordinates (h = height)."""
    _, _, _, phi, theta, psi = state
    s, c, t = math.sin, math.cos, math.tan
    B = np.array(
        [
            [c(psi) * c(theta), 0, 0, 0],
            [s(psi) * c(theta), 0, 0, 0],
            [s(theta), 0, 0, 0],
            [0, 1, s(phi) * t(theta), c(phi) * t(theta)],
            [0, 0, c(phi), -s(phi)],
            [0, 0, s(phi) / c(theta), c(phi) / c(theta)],
        ]
    )
    return np.zeros((6, 6)) @ state + B @ u


def ned_from_paper(xyh: FloatArray) -> FloatArray:
    return np.array([xyh[0], xyh[1], -xyh[2]])


def run_unicycle(
    position: FloatArray, euler: FloatArray, u: FloatArray, dt: float, steps: int
) -> tuple[FloatArray, FloatArray]:
    p, R = np.asarray(position, dtype=float), euler_to_rotation(euler)
    for _ in range(steps):
        p, R = unicycle_step(p, R, u, dt, LIMITS)
    return p, R


ATTITUDES_AND_INPUTS = [
    ([0.2, 0.3, -0.5], [5.0, 0.1, -0.2, 0.3]),
    ([-0.6, -0.8, 2.5], [2.0, 0.4, 0.3, -0.5]),
    ([1.0, 0.1, -3.0], [8.0, -0.3, 0.2, 0.1]),
]


@pytest.mark.parametrize(("euler0", "u"), ATTITUDES_AND_INPUTS)
def test_attitude_matches_forward_euler_of_rows_4_to_6(euler0: list[float], u: list[float]) -> None:
    dt, steps = 1e-4, 5000  # 0.5 s
    _, R = run_unicycle(np.zeros(3), np.array(euler0), np.array(u), dt, steps)
    euler = np.array(euler0)
    for _ in range(steps):
        euler = euler + dt * euler_rates(euler, u[1:])
    np.testing.assert_allclose(rotation_to_euler(R), euler, atol=2e-4)  # forward Euler's O(dt)


@pytest.mark.parametrize(("euler0", "u"), ATTITUDES_AND_INPUTS)
def test_attitude_matches_accurate_integration_of_eq1(euler0: list[float], u: list[float]) -> None:
    solution = solve_ivp(
        lambda _t, y: paper_eq1(y, np.array(u)),
        (0.0, 2.0),
        np.concatenate([[0.0, 0.0, 0.0], euler0]),
        rtol=1e-12,
        atol=1e-12,
    )
    final = solution.y[:, -1]
    position, R = run_unicycle(np.zeros(3), np.array(euler0), np.array(u), 0.01, 200)
    # The exponential map is exact for constant rates; the position is second order.
    np.testing.assert_allclose(rotation_to_euler(R), final[3:], atol=1e-9)
    np.testing.assert_allclose(position, ned_from_paper(final[:3]), atol=1e-3)


@pytest.mark.parametrize(("euler0", "u"), ATTITUDES_AND_INPUTS)
def test_one_step_derivative_is_eq1(euler0: list[float], u: list[float]) -> None:
    h = 1e-6
    p0 = np.array([1.0, 2.0, -3.0])
    p1, R1 = unicycle_step(p0, euler_to_rotation(euler0), u, h, LIMITS)
    derivative = np.concatenate([(p1 - p0) / h, (rotation_to_euler(R1) - euler0) / h])
    paper = paper_eq1(np.concatenate([[1.0, 2.0, 3.0], euler0]), np.array(u))
    expected = np.concatenate([ned_from_paper(paper[:3]), paper[3:]])
    np.testing.assert_allclose(derivative, expected, atol=1e-5)


def test_position_rows_are_the_paper_ones_in_ned_for_straight_flight() -> None:
    # With ω = 0 both are exact straight lines; compare after 50 steps.
    euler0 = np.array([0.4, 0.35, 1.2])
    u = np.array([6.0, 0.0, 0.0, 0.0])
    xyh = np.array([10.0, -20.0, 30.0])
    for _ in range(50):
        xyh = xyh + 0.1 * paper_eq1(np.concatenate([xyh, euler0]), u)[:3]
    position, _ = run_unicycle(ned_from_paper(np.array([10.0, -20.0, 30.0])), euler0, u, 0.1, 50)
    np.testing.assert_allclose(position, ned_from_paper(xyh), atol=1e-10)


def test_level_flight_and_climb_by_hand() -> None:
    p, _ = unicycle_step(np.zeros(3), np.eye(3), [5.0, 0.0, 0.0, 0.0], 0.1, LIMITS)
    np.testing.assert_allclose(p, [0.5, 0.0, 0.0], atol=1e-15)
    # Nose up 30°, heading east: 0.5 m along the nose = 0.433 east, 0.25 up (down −0.25).
    R = euler_to_rotation([0.0, math.pi / 6, math.pi / 2])
    p, _ = unicycle_step(np.zeros(3), R, [5.0, 0.0, 0.0, 0.0], 0.1, LIMITS)
    np.testing.assert_allclose(p, [0.0, 0.5 * math.sqrt(3) / 2, -0.25], atol=1e-15)


def test_turning_flight_follows_the_circle_closely() -> None:
    # v = 5 m/s, r = 0.5 rad/s: a horizontal circle of radius 10 m; after a half turn (2π s)
    # the vehicle is 20 m east of the start, heading south.
    steps = 628
    dt = math.pi / 0.5 / steps
    p, R = run_unicycle(np.zeros(3), np.zeros(3), np.array([5.0, 0.0, 0.0, 0.5]), dt, steps)
    np.testing.assert_allclose(p, [0.0, 20.0, 0.0], atol=1e-3)
    assert abs(rotation_to_euler(R)[2]) == pytest.approx(math.pi, abs=1e-9)  # ±π: south


def test_input_is_saturated_before_use() -> None:
    p, R = unicycle_step(np.zeros(3), np.eye(3), [50.0, 0.0, 0.0, 9.0], 0.1, LIMITS)
    # v clipped to 10 m/s and r to 1 rad/s.
    assert np.linalg.norm(p) == pytest.approx(1.0, abs=1e-12)
    assert rotation_to_euler(R)[2] == pytest.approx(0.1, abs=1e-12)


def test_saturate_by_hand() -> None:
    np.testing.assert_array_equal(
        saturate([[-1.0, 2.0, -3.0, 0.5], [11.0, -0.2, 0.9, -1.5]], LIMITS),
        [[0.0, 1.0, -1.0, 0.5], [10.0, -0.2, 0.9, -1.0]],
    )


def test_batched_over_leading_axes_equals_one_by_one() -> None:
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(4, 3, 3))
    R = euler_to_rotation(rng.uniform(-1, 1, size=(4, 3, 3)))
    u = rng.uniform(-2, 12, size=(4, 3, 4))
    p_batch, R_batch = unicycle_step(positions, R, u, 0.1, LIMITS)
    for s in range(4):
        for i in range(3):
            p_one, R_one = unicycle_step(positions[s, i], R[s, i], u[s, i], 0.1, LIMITS)
            np.testing.assert_allclose(p_batch[s, i], p_one, atol=1e-15)
            np.testing.assert_allclose(R_batch[s, i], R_one, atol=1e-15)


@pytest.mark.parametrize(
    "args",
    [
        ([np.nan, 0, 0], np.eye(3), [1.0, 0, 0, 0], 0.1),
        ([0, 0, 0], np.eye(3), [1.0, np.nan, 0, 0], 0.1),
        ([0, 0, 0], np.eye(3), [np.inf, 0, 0, 0], 0.1),
        ([0, 0, 0], np.full((3, 3), np.nan), [1.0, 0, 0, 0], 0.1),
        ([0, 0, 0], np.eye(3), [1.0, 0, 0, 0], np.nan),
    ],
)
def test_non_finite_inputs_raise(args: tuple[Any, Any, Any, float]) -> None:
    position, rotation, u, dt = args
    with pytest.raises(NonFiniteInputError):
        unicycle_step(position, rotation, u, dt, LIMITS)


def test_non_positive_dt_is_rejected() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        unicycle_step(np.zeros(3), np.eye(3), [1.0, 0, 0, 0], 0.0, LIMITS)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"u_min": (0.0, 2.0, -1.0, -1.0)}, "u_min"),
        ({"u_max": (10.0, 1.0, math.nan, 1.0)}, "u_max"),
        ({"u_min": (0.0, -1.0, -1.0)}, "u_min"),
    ],
)
def test_limits_validation(kwargs: dict[str, tuple[float, ...]], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        UnicycleLimits(**kwargs)  # type: ignore[arg-type]
