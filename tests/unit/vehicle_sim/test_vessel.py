"""Tests of vehicle_sim.core.vessel: the paper's vessels (eqs. 18, 19), waypoints, eq. (2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_sim.core.vessel import (
    ConstantVelocityVessel,
    SinusoidVessel,
    VesselSpec,
    WaypointVessel,
    paper_case_vessels,
    vessel_state_at,
    vessel_states,
)

SIN_HALF = 0.479425538604203  # sin(0.5)
SIN_NEAR_HALF_PI = 0.9999999999932537  # sin(1.5708)
COS_NEAR_HALF_PI = -3.673205103346574e-06  # cos(1.5708)


def test_sync_case_hand_values() -> None:
    # Eq. (18) at t = 0, 50 and 157.08 s (0.01 t ≈ π/2).
    t = np.array([0.0, 50.0, 157.08])
    position, velocity = vessel_states(paper_case_vessels("sync"), t, None)
    s50, s157 = 30 * SIN_HALF, 30 * SIN_NEAR_HALF_PI
    expected: list[list[list[float]]] = [
        [[0, 0, 0], [10, 10, 0], [-10, 10, 0]],
        [[s50, 5, 0], [s50 + 10, 15, 0], [s50 - 10, 15, 0]],
        [[s157, 15.708, 0], [s157 + 10, 25.708, 0], [s157 - 10, 25.708, 0]],
    ]
    np.testing.assert_allclose(position, expected, atol=1e-9)
    # Velocity: x' = 0.3 cos(0.01 t), y' = 0.1.
    np.testing.assert_allclose(velocity[0], [[0.3, 0.1, 0]] * 3, atol=1e-12)
    np.testing.assert_allclose(velocity[2, :, 0], 0.3 * COS_NEAR_HALF_PI, atol=1e-12)
    np.testing.assert_allclose(velocity[2, :, 1], 0.1, atol=1e-12)


def test_spread_case_hand_values() -> None:
    # Eq. (19).
    t = np.array([0.0, 50.0, 157.08])
    position, velocity = vessel_states(paper_case_vessels("spread"), t, None)
    expected: list[list[list[float]]] = [
        [[0, 0, 0], [10, 10, 0], [-10, 10, 0]],
        [[30 * SIN_HALF, -5, 0], [20 * SIN_HALF + 10, 17.5, 0], [-30 * SIN_HALF - 10, 15, 0]],
        [
            [30 * SIN_NEAR_HALF_PI, -15.708, 0],
            [20 * SIN_NEAR_HALF_PI + 10, 33.562, 0],
            [-30 * SIN_NEAR_HALF_PI - 10, 25.708, 0],
        ],
    ]
    np.testing.assert_allclose(position, expected, atol=1e-9)
    np.testing.assert_allclose(velocity[0], [[0.3, -0.1, 0], [0.2, 0.15, 0], [-0.3, 0.1, 0]])


@pytest.mark.parametrize("case", ["sync", "spread"])
def test_velocity_is_the_derivative_of_position(case: str) -> None:
    vessels = paper_case_vessels(case)  # type: ignore[arg-type]
    t = np.linspace(0.0, 200.0, 41)
    h = 1e-3
    p_plus, _ = vessel_states(vessels, t + h, None)
    p_minus, _ = vessel_states(vessels, t - h, None)
    _, velocity = vessel_states(vessels, t, None)
    np.testing.assert_allclose(velocity, (p_plus - p_minus) / (2 * h), atol=1e-8)


def test_unknown_case_is_rejected() -> None:
    with pytest.raises(ValueError, match="case"):
        paper_case_vessels("other")  # type: ignore[arg-type]


ROUTE = ((0.0, 0.0, 0.0), (30.0, 40.0, 0.0), (30.0, 0.0, 0.0))  # legs of 50 m and 40 m


def test_waypoint_vessel_reaches_waypoints_on_time() -> None:
    vessel = WaypointVessel(waypoints_ned_m=ROUTE, speed_mps=5.0, loop=False)
    t = np.array([0.0, 5.0, 10.0, 14.0, 18.0, 30.0, -1.0])
    position, velocity = vessel_states([vessel], t, None)
    np.testing.assert_allclose(
        position[:, 0],
        [[0, 0, 0], [15, 20, 0], [30, 40, 0], [30, 20, 0], [30, 0, 0], [30, 0, 0], [0, 0, 0]],
        atol=1e-12,
    )
    np.testing.assert_allclose(
        velocity[:, 0],
        [[3, 4, 0], [3, 4, 0], [0, -5, 0], [0, -5, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]],
        atol=1e-12,
    )


def test_looping_waypoint_vessel_closes_the_route() -> None:
    # Closing leg (30, 0) → (0, 0) is 30 m: a 120 m loop, 24 s at 5 m/s.
    vessel = WaypointVessel(waypoints_ned_m=ROUTE, speed_mps=5.0, loop=True)
    t = np.array([21.0, 24.0, 29.0, 24.0 * 10 + 10.0])
    position, velocity = vessel_states([vessel], t, None)
    np.testing.assert_allclose(
        position[:, 0], [[15, 0, 0], [0, 0, 0], [15, 20, 0], [30, 40, 0]], atol=1e-9
    )
    np.testing.assert_allclose(velocity[0, 0], [-5, 0, 0], atol=1e-12)


def test_waypoint_velocity_is_the_derivative_inside_legs() -> None:
    vessel = WaypointVessel(waypoints_ned_m=ROUTE, speed_mps=2.0, loop=True)
    t = np.array([3.3, 17.1, 33.0, 52.7])  # away from the corners
    h = 1e-4
    p_plus, _ = vessel_states([vessel], t + h, None)
    p_minus, _ = vessel_states([vessel], t - h, None)
    _, velocity = vessel_states([vessel], t, None)
    np.testing.assert_allclose(velocity, (p_plus - p_minus) / (2 * h), atol=1e-8)


def test_single_or_repeated_waypoints_are_stationary() -> None:
    for route in (((5.0, 6.0, 0.0),), ((5.0, 6.0, 0.0), (5.0, 6.0, 0.0))):
        vessel = WaypointVessel(waypoints_ned_m=route, speed_mps=3.0, loop=True)
        position, velocity = vessel_states([vessel], np.array([0.0, 10.0]), None)
        np.testing.assert_allclose(position[:, 0], [[5, 6, 0]] * 2)
        np.testing.assert_allclose(velocity, 0.0)


def cv_vessel(q_tilde: float = 0.05**2) -> ConstantVelocityVessel:
    return ConstantVelocityVessel(
        initial_position_ned_m=(10.0, -5.0, 0.0),
        initial_velocity_ned_mps=(0.2, 0.3, 0.0),
        process_noise_q_tilde=q_tilde,
    )


def test_cv_vessel_same_seed_is_identical_and_seeds_differ() -> None:
    t = np.arange(201) * 0.1
    a = vessel_states([cv_vessel(), cv_vessel()], t, np.random.default_rng(3))
    b = vessel_states([cv_vessel(), cv_vessel()], t, np.random.default_rng(3))
    c = vessel_states([cv_vessel(), cv_vessel()], t, np.random.default_rng(4))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[0][:, 0], a[0][:, 1])  # each vessel draws its own noise
    np.testing.assert_array_equal(a[0][0, 0], [10.0, -5.0, 0.0])  # starts at the initial state


def test_cv_vessel_increment_statistics_match_eq2_discretisation() -> None:
    q_tilde, dt, steps = 0.05**2, 0.1, 40000
    t = np.arange(steps + 1) * dt
    position, velocity = vessel_states([cv_vessel(q_tilde)], t, np.random.default_rng(11))
    dv = np.diff(velocity[:, 0, :2], axis=0)
    dx = np.diff(position[:, 0, :2], axis=0) - velocity[:-1, 0, :2] * dt
    # Var(Δv) = q̃ Δt, Var(Δx − v Δt) = q̃ Δt³ / 3, Cov = q̃ Δt² / 2 (2·40000 samples: ±1.6%).
    assert np.var(dv) == pytest.approx(q_tilde * dt, rel=0.03)
    assert np.var(dx) == pytest.approx(q_tilde * dt**3 / 3, rel=0.03)
    assert np.mean(dx * dv) == pytest.approx(q_tilde * dt**2 / 2, rel=0.03)
    assert abs(np.mean(dv)) < 4 * math.sqrt(q_tilde * dt / dv.size)
    np.testing.assert_array_equal(position[:, 0, 2], 0.0)  # surface vessel stays at z = 0
    np.testing.assert_array_equal(velocity[:, 0, 2], 0.0)


def test_cv_vessel_without_noise_is_a_straight_line() -> None:
    t = np.arange(11) * 0.5
    position, velocity = vessel_states([cv_vessel(0.0)], t, np.random.default_rng(0))
    np.testing.assert_allclose(position[-1, 0], [10.0 + 0.2 * 5, -5.0 + 0.3 * 5, 0.0], atol=1e-12)
    np.testing.assert_allclose(velocity[:, 0], [[0.2, 0.3, 0.0]] * 11)


def test_cv_vessel_needs_rng_and_uniform_grid() -> None:
    with pytest.raises(ValueError, match="rng"):
        vessel_states([cv_vessel()], np.arange(5) * 0.1, None)
    with pytest.raises(ValueError, match="uniform"):
        vessel_states([cv_vessel()], np.array([0.0, 0.1, 0.3]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="precompute"):
        vessel_state_at([cv_vessel()], 1.0)


def test_mixed_kinds_and_state_at() -> None:
    vessels: tuple[VesselSpec, ...] = (
        *paper_case_vessels("spread"),
        WaypointVessel(waypoints_ned_m=ROUTE, speed_mps=5.0, loop=False),
    )
    t = np.arange(0.0, 30.0, 0.1)
    position, velocity = vessel_states(vessels, t, None)
    assert position.shape == velocity.shape == (t.size, 4, 3)
    p_at, v_at = vessel_state_at(vessels, float(t[123]))
    np.testing.assert_array_equal(p_at, position[123])
    np.testing.assert_array_equal(v_at, velocity[123])


def test_non_finite_time_is_rejected() -> None:
    with pytest.raises(ValueError, match="t_s"):
        vessel_states(paper_case_vessels("sync"), np.array([0.0, np.nan]), None)


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (
            lambda: SinusoidVessel(
                offset_ned_m=(0.0, 0.0),  # type: ignore[arg-type]
                amplitude_ned_m=(0.0, 0.0, 0.0),
                angular_rate_rad_s=0.1,
                velocity_ned_mps=(0.0, 0.0, 0.0),
            ),
            "offset_ned_m",
        ),
        (
            lambda: SinusoidVessel(
                offset_ned_m=(0.0, 0.0, 0.0),
                amplitude_ned_m=(0.0, 0.0, 0.0),
                angular_rate_rad_s=math.nan,
                velocity_ned_mps=(0.0, 0.0, 0.0),
            ),
            "angular_rate_rad_s",
        ),
        (lambda: WaypointVessel(waypoints_ned_m=(), speed_mps=1.0), "waypoints_ned_m"),
        (lambda: WaypointVessel(waypoints_ned_m=ROUTE, speed_mps=0.0), "speed_mps"),
        (
            lambda: WaypointVessel(waypoints_ned_m=((0.0, math.inf, 0.0),), speed_mps=1.0),
            "waypoints_ned_m",
        ),
        (
            lambda: ConstantVelocityVessel(
                initial_position_ned_m=(0.0, 0.0, 0.0),
                initial_velocity_ned_mps=(0.0, 0.0, 0.0),
                process_noise_q_tilde=-1.0,
            ),
            "process_noise_q_tilde",
        ),
    ],
)
def test_vessel_validation_names_the_field(make: object, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        make()  # type: ignore[operator]
