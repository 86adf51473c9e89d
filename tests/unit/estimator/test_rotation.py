"""Tests of estimator.core.rotation against hand-checked values and scipy as an oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.core.rotation import (
    euler_rates,
    euler_to_rotation,
    integrate_body_rates,
    rotation_to_euler,
    skew,
    so3_exp,
)
from estimator.core.types import NonFiniteInputError


def test_skew_is_the_cross_product() -> None:
    rng = np.random.default_rng(1)
    w = rng.normal(size=(5, 3))
    x = rng.normal(size=(5, 3))
    S = skew(w)
    np.testing.assert_allclose(np.einsum("...ij,...j->...i", S, x), np.cross(w, x), atol=1e-14)
    np.testing.assert_array_equal(S, -np.swapaxes(S, -1, -2))


def test_skew_hand_value() -> None:
    np.testing.assert_array_equal(skew([1.0, 2.0, 3.0]), [[0, -3, 2], [3, 0, -1], [-2, 1, 0]])


def test_so3_exp_quarter_turn_about_down() -> None:
    # Yawing +90° about down takes north to east.
    R = so3_exp([0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_so3_exp_zero_is_identity() -> None:
    np.testing.assert_array_equal(so3_exp(np.zeros(3)), np.eye(3))


@pytest.mark.parametrize("angle", [1e-12, 1e-8, 0.99e-4, 1.01e-4, 1e-3, 0.5, 3.0, math.pi])
def test_so3_exp_matches_scipy_across_the_taylor_switch(angle: float) -> None:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rotvec = axis * angle
    np.testing.assert_allclose(
        so3_exp(rotvec), Rotation.from_rotvec(rotvec).as_matrix(), atol=2e-16 * 10
    )


def test_so3_exp_batched() -> None:
    rng = np.random.default_rng(2)
    rotvecs = rng.normal(size=(4, 6, 3))
    R = so3_exp(rotvecs)
    assert R.shape == (4, 6, 3, 3)
    np.testing.assert_allclose(
        R.reshape(-1, 3, 3), Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix(), atol=1e-14
    )


def test_euler_to_rotation_axes_by_hand() -> None:
    north, east, down = np.eye(3)
    # Yaw 90°: the nose (body x) points east.
    np.testing.assert_allclose(euler_to_rotation([0, 0, math.pi / 2]) @ north, east, atol=1e-15)
    # Pitch +90° (nose up): the nose points up = −down.
    np.testing.assert_allclose(euler_to_rotation([0, math.pi / 2, 0]) @ north, -down, atol=1e-15)
    # Roll +90° (right wing down): the right wing (body y) points down.
    np.testing.assert_allclose(euler_to_rotation([math.pi / 2, 0, 0]) @ east, down, atol=1e-15)


def test_euler_to_rotation_is_intrinsic_zyx() -> None:
    rng = np.random.default_rng(3)
    euler = rng.uniform(-3, 3, size=(20, 3))
    expected = Rotation.from_euler("ZYX", euler[:, ::-1]).as_matrix()
    np.testing.assert_allclose(euler_to_rotation(euler), expected, atol=1e-14)


def test_rotation_to_euler_round_trip_away_from_lock() -> None:
    rng = np.random.default_rng(4)
    euler = np.stack(
        [rng.uniform(-3.1, 3.1, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(-3.1, 3.1, 200)],
        axis=-1,
    )
    np.testing.assert_allclose(rotation_to_euler(euler_to_rotation(euler)), euler, atol=1e-12)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_rotation_to_euler_at_gimbal_lock(pitch: float) -> None:
    R = euler_to_rotation([0.3, pitch, 0.5])
    euler = rotation_to_euler(R)
    assert np.all(np.isfinite(euler))
    assert euler[0] == 0.0  # the φ = 0 convention
    assert euler[1] == pytest.approx(pitch, abs=1e-7)
    np.testing.assert_allclose(euler_to_rotation(euler), R, atol=1e-7)


def test_rotation_to_euler_clips_round_off_past_one() -> None:
    R = euler_to_rotation([0.0, -math.pi / 2, 0.2])
    R[2, 0] = 1.0 + 1e-12  # −R31 slightly beyond −1 by round-off
    euler = rotation_to_euler(R)
    assert np.all(np.isfinite(euler))
    assert euler[1] == pytest.approx(-math.pi / 2)


def test_integrate_body_rates_constant_yaw_rate() -> None:
    R = np.eye(3)
    for _ in range(20):
        R = integrate_body_rates(R, [0.0, 0.0, 0.2], 0.1)
    # 2 s at 0.2 rad/s about down = 0.4 rad of yaw.
    np.testing.assert_allclose(rotation_to_euler(R), [0.0, 0.0, 0.4], atol=1e-12)


def test_integrate_body_rates_is_right_multiplication() -> None:
    R0 = euler_to_rotation([0.1, -0.4, 2.0])
    omega = np.array([0.3, -0.7, 0.2])
    R1 = integrate_body_rates(R0, omega, 0.5)
    expected = R0 @ Rotation.from_rotvec(omega * 0.5).as_matrix()
    np.testing.assert_allclose(R1, expected, atol=1e-14)


def test_integrate_body_rates_never_drifts() -> None:
    rng = np.random.default_rng(5)
    R = np.broadcast_to(np.eye(3), (8, 3, 3)).copy()
    for _ in range(5000):
        R = integrate_body_rates(R, rng.uniform(-1, 1, size=(8, 3)), 0.1)
    gram = np.swapaxes(R, -1, -2) @ R
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)


def test_integrate_body_rates_repairs_a_slightly_skewed_input() -> None:
    R = euler_to_rotation([0.2, 0.1, -1.0]) * (1.0 + 1e-8)
    out = integrate_body_rates(R, [0.0, 0.0, 0.0], 0.1)
    np.testing.assert_allclose(out.T @ out, np.eye(3), atol=1e-15)


def test_euler_rates_hand_values() -> None:
    # Level: Euler rates equal body rates.
    np.testing.assert_allclose(euler_rates([0, 0, 0.7], [0.1, 0.2, 0.3]), [0.1, 0.2, 0.3])
    # Rolled 90° right: body q turns into yaw rate, body r into negative pitch rate.
    np.testing.assert_allclose(
        euler_rates([math.pi / 2, 0, 0], [0.1, 0.2, 0.3]), [0.1, -0.3, 0.2], atol=1e-15
    )
    # Pitched 45°, level wings: φ̇ = p + tan θ · r, ψ̇ = r / cos θ.
    np.testing.assert_allclose(
        euler_rates([0, math.pi / 4, 0], [0.0, 0.0, 0.3]), [0.3, 0.0, 0.3 * math.sqrt(2)]
    )


@pytest.mark.parametrize(
    "call",
    [
        lambda: skew([np.nan, 0, 0]),
        lambda: so3_exp([0, np.inf, 0]),
        lambda: euler_to_rotation([0, 0, np.nan]),
        lambda: rotation_to_euler(np.full((3, 3), np.nan)),
        lambda: integrate_body_rates(np.eye(3), [0, 0, np.nan], 0.1),
        lambda: integrate_body_rates(np.eye(3), [0, 0, 0], np.nan),
        lambda: euler_rates([0, 0, 0], [np.nan, 0, 0]),
    ],
)
def test_non_finite_inputs_are_rejected(call: object) -> None:
    with pytest.raises(NonFiniteInputError):
        call()  # type: ignore[operator]


def test_wrong_shapes_are_rejected() -> None:
    with pytest.raises(ValueError, match="trailing shape"):
        so3_exp([1.0, 2.0])
    with pytest.raises(ValueError, match="trailing shape"):
        rotation_to_euler(np.eye(2))


@pytest.mark.parametrize("cos_pitch", [1e-6, 3e-8, 1.5e-8, 1e-8, 1e-10, 0.0])
def test_rotation_to_euler_near_gimbal_lock_reproduces_the_matrix(cos_pitch: float) -> None:
    pitch = math.acos(cos_pitch)
    R = euler_to_rotation([0.7, pitch, -2.0])
    np.testing.assert_allclose(euler_to_rotation(rotation_to_euler(R)), R, atol=5e-8)


def test_so3_exp_batch_mixing_tiny_and_large_angles() -> None:
    rotvecs = np.array([[0.0, 0.0, 0.0], [1e-9, -2e-9, 0.0], [0.5, -1.0, 2.0], [5e-5, 0.0, 0.0]])
    np.testing.assert_allclose(
        so3_exp(rotvecs), Rotation.from_rotvec(rotvecs).as_matrix(), atol=1e-15
    )
