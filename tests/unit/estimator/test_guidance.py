"""Unit tests of the pursuit law, eq. (11)–(17) (estimator.core.guidance)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.core import guidance
from estimator.core.reference_path import path_tangent, reference_point
from estimator.core.rotation import euler_to_rotation
from estimator.core.types import FloatArray
from vehicle_sim.core.kinematics import UnicycleLimits, unicycle_step

EPS = np.array([-1.0, -1.0, 0.0])
WIDE = UnicycleLimits(u_min=(-1e6, -1e6, -1e6, -1e6), u_max=(1e6, 1e6, 1e6, 1e6))


def test_delta_by_hand_for_paper_epsilon() -> None:
    # eq. (17) with ε = [−1, −1, 0]: [[1, 0, −ε₃, ε₂], [0, ε₃, 0, −ε₁], [0, −ε₂, ε₁, 0]]
    expected = np.array([[1.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.0, 1.0], [0.0, 1.0, -1.0, 0.0]])
    np.testing.assert_array_equal(guidance.delta_matrix(EPS), expected)
    # a general ε, entry by entry
    np.testing.assert_array_equal(
        guidance.delta_matrix(np.array([2.0, 3.0, 5.0])),
        [[1.0, 0.0, -5.0, 3.0], [0.0, 5.0, 0.0, -2.0], [0.0, -3.0, 2.0, 0.0]],
    )


def test_delta_pseudo_inverse_by_hand() -> None:
    # ΔΔᵀ = [[2, −1, 0], [−1, 1, 0], [0, 0, 2]], (ΔΔᵀ)⁻¹ = [[1, 1, 0], [1, 2, 0], [0, 0, ½]]
    expected = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 0.5], [0.0, 0.0, -0.5], [0.0, 1.0, 0.0]])
    delta_bar = guidance.delta_pseudo_inverse(EPS)
    np.testing.assert_allclose(delta_bar, expected, atol=1e-15)
    np.testing.assert_allclose(guidance.delta_matrix(EPS) @ delta_bar, np.eye(3), atol=1e-15)
    for eps in ([1.0, 0.0, 0.0], [-2.0, 0.0, 0.5], [0.3, -0.7, 1.1]):
        d, db = guidance.delta_matrix(np.array(eps)), guidance.delta_pseudo_inverse(np.array(eps))
        np.testing.assert_allclose(d @ db, np.eye(3), atol=1e-12)


def test_delta_pseudo_inverse_rejects_rank_deficient_epsilon() -> None:
    # Every 3×3 minor of Δ is a multiple of ε₁ (e.g. columns 1, 3, 4 give ε₁²): Δ has full row
    # rank iff ε₁ ≠ 0 — ε₂ ≠ 0 alone is not enough (rows 2 and 3 become parallel).
    for eps in ([0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [0.0, -2.0, 0.5]):
        assert np.linalg.matrix_rank(guidance.delta_matrix(np.array(eps))) < 3
        with pytest.raises(ValueError, match="rank"):
            guidance.delta_pseudo_inverse(np.array(eps))


def test_pursuit_error_hand_example_yawed_tracker() -> None:
    # ψ = 90°: body x points east, body y points south.
    R = euler_to_rotation(np.array([0.0, 0.0, math.pi / 2]))
    p = np.array([10.0, 5.0, -20.0])
    p_d = np.array([7.0, 1.0, -20.0])  # offset (3 north, 4 east) → body (4, −3, 0)
    e = guidance.pursuit_error(p, R, p_d, EPS)
    np.testing.assert_allclose(e, [5.0, -2.0, 0.0], atol=1e-14)


def test_pursuit_error_hand_example_inverted_tracker_batched() -> None:
    # φ = π (paper tracker 1): R = diag(1, −1, −1); offset (3, 4, −2) → body (3, −4, 2)
    R = np.stack([euler_to_rotation(np.array([math.pi, 0.0, 0.0])), np.eye(3)])
    p = np.array([[3.0, 4.0, -2.0], [1.0, 1.0, 1.0]])
    e = guidance.pursuit_error(p, R, np.zeros(3), EPS)
    np.testing.assert_allclose(e, [[4.0, -3.0, 2.0], [2.0, 2.0, 1.0]], atol=1e-14)


def _setup() -> dict[str, FloatArray]:
    R = euler_to_rotation(np.array([0.1, -0.2, 0.7]))
    gamma, slot, radius = np.asarray(1.0), np.asarray(-2.0 * math.pi / 3), np.asarray(40.0)
    centre = np.array([5.0, -3.0, 0.0])
    centre_velocity = np.array([0.1, 0.2, 0.0])
    return {
        "R": R,
        "p": np.array([30.0, 20.0, -15.0]),
        "gamma": gamma,
        "slot": slot,
        "radius": radius,
        "centre": centre,
        "cv": centre_velocity,
        "omega_d": np.asarray(0.12),
        "k_p": np.array([0.5, 0.3, 0.7]),
    }


def test_control_law_gives_exponential_error_dynamics() -> None:
    """ė_p = −K_p e_p + e_p × ω for the unicycle (eq. 1) flying u of eq. (16), γ̇ = ω_d."""
    s = _setup()
    delta_bar = guidance.delta_pseudo_inverse(EPS)
    p_d = reference_point(s["gamma"], s["slot"], s["radius"], 20.0, s["centre"])
    s["p"] = p_d + s["R"] @ (EPS + np.array([2.0, -1.0, 0.5]))  # ê_p = (2, −1, 0.5)
    tangent = path_tangent(s["gamma"], s["slot"], s["radius"])
    e_p = guidance.pursuit_error(s["p"], s["R"], p_d, EPS)
    u = guidance.control_law(s["R"], tangent, s["omega_d"], s["cv"], e_p, s["k_p"], delta_bar)
    dt = 1e-6
    p1, R1 = unicycle_step(s["p"], s["R"], u, dt, WIDE)
    p_d1 = reference_point(
        s["gamma"] + s["omega_d"] * dt, s["slot"], s["radius"], 20.0, s["centre"] + s["cv"] * dt
    )
    body0 = s["R"].T @ (s["p"] - p_d)
    body1 = R1.T @ (p1 - p_d1)
    numeric = (body1 - body0) / dt
    omega = u[1:]
    np.testing.assert_allclose(e_p, [2.0, -1.0, 0.5], atol=1e-12)
    expected = -s["k_p"] * e_p + np.cross(e_p, omega)
    np.testing.assert_allclose(numeric, expected, rtol=0, atol=1e-4)
    # and it is not trivially small: the error really moves
    assert float(np.linalg.norm(expected)) > 1.0


def test_control_law_batched_matches_single() -> None:
    s = _setup()
    delta_bar = guidance.delta_pseudo_inverse(EPS)
    R2 = np.stack([s["R"], np.eye(3)])
    tangent = np.stack([path_tangent(1.0, 0.0, 40.0), path_tangent(2.0, 0.5, 30.0)])
    e_p = np.array([[1.0, -2.0, 0.5], [0.0, 3.0, -1.0]])
    omega_d = np.array([0.1, 0.2])
    cv = np.array([[0.1, 0.0, 0.0], [0.0, -0.2, 0.0]])
    u = guidance.control_law(R2, tangent, omega_d, cv, e_p, s["k_p"], delta_bar)
    for b in range(2):
        ff = R2[b].T @ (tangent[b] * omega_d[b] + cv[b]) - s["k_p"] * e_p[b]
        np.testing.assert_allclose(u[b], delta_bar @ ff, atol=1e-12)


def test_consensus_speed_hand_values_with_masks() -> None:
    # eq. (11): −k_c Σ (γᵢ − γₙ) over the masked neighbours
    v = guidance.consensus_speed(
        np.asarray(1.0), np.array([0.5, 2.0, 3.0]), np.array([1, 1, 0]), 0.5
    )
    assert float(v) == pytest.approx(-0.5 * ((1.0 - 0.5) + (1.0 - 2.0)))  # = 0.25
    gamma = np.array([1.0, 4.0])
    neighbours = np.array([[0.5, 2.0, 3.0], [1.0, 2.0, 10.0]])
    mask = np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    v2 = guidance.consensus_speed(gamma, neighbours, mask, 2.0)
    np.testing.assert_allclose(v2, [-2.0 * (1.0 - 3.0), -2.0 * (3.0 + 2.0 - 6.0)])
    # no neighbours: no correction; γ is unwrapped (no wrapping of 2π differences)
    assert float(guidance.consensus_speed(np.asarray(7.0), np.zeros(0), np.zeros(0), 0.5)) == 0.0
    far = guidance.consensus_speed(np.asarray(2 * math.pi), np.array([0.0]), np.array([1.0]), 1.0)
    assert float(far) == pytest.approx(-2 * math.pi)


def test_gamma_acceleration_hand_values() -> None:
    # e_γ = 0.2, ê_p = (1, 2, 3), R = I, r′ = (0, 40, 0), v̇_c = 0.05, k_γ = 1
    args = (np.asarray(0.2), np.array([1.0, 2.0, 3.0]), np.eye(3), np.array([0.0, 40.0, 0.0]))
    literal = guidance.gamma_acceleration(*args, np.asarray(0.05), 1.0, normalised=False)
    assert float(literal) == pytest.approx(-0.2 + 80.0 + 0.05)
    normalised = guidance.gamma_acceleration(*args, np.asarray(0.05), 1.0, normalised=True)
    assert float(normalised) == pytest.approx(-0.2 + 80.0 / 1600.0 + 0.05)
    # the coupling uses Rᵀ r′: yawed by 90°, r′ = (0, 40, 0) NED is body (40, 0, 0)
    R = euler_to_rotation(np.array([0.0, 0.0, math.pi / 2]))
    yawed = guidance.gamma_acceleration(
        np.asarray(0.0), np.array([1.0, 2.0, 3.0]), R, args[3], np.asarray(0.0), 1.0, False
    )
    assert float(yawed) == pytest.approx(40.0)


def test_saturate_hand_values() -> None:
    lo, hi = np.array([0.0, -1.0, -1.0, -1.0]), np.array([10.0, 1.0, 1.0, 1.0])
    u = np.array([[12.0, -3.0, 0.5, 1.0], [-1.0, 0.0, 2.0, -1.5]])
    np.testing.assert_array_equal(
        guidance.saturate(u, lo, hi), [[10.0, -1.0, 0.5, 1.0], [0.0, 0.0, 1.0, -1.0]]
    )
