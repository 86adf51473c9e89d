"""Unit tests of eqs. (9)–(10), phase slots and phase errors (estimator.core.reference_path)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.core.reference_path import (
    path_offset,
    path_tangent,
    phase_errors_rad,
    phase_slots,
    rank_among_live,
    reference_point,
    slot_spacing_rad,
    wrap_angle,
)
from estimator.core.types import NonFiniteInputError

# Paper (x, y, h) → NED (n, e, d): d = −h, i.e. diag(1, 1, −1) (design §2).
PAPER_TO_NED = np.diag([1.0, 1.0, -1.0])


def paper_eq9(gamma: float, gamma0: float, r: float, r_z: float) -> np.ndarray:
    """Literal eq. (9): r(γ) = [r cos(γ + γ₀), r sin(γ + γ₀), r_z]ᵀ, third coordinate = height."""
    return np.array([r * math.cos(gamma + gamma0), r * math.sin(gamma + gamma0), r_z])


def paper_eq10(
    gamma: float, gamma0: float, r: float, r_z: float, q_bar_xyh: np.ndarray
) -> np.ndarray:
    """Literal eq. (10): p_d(γ, t) = r(γ) + q̄₁(t), in the paper's (x, y, h)."""
    return np.asarray(paper_eq9(gamma, gamma0, r, r_z) + q_bar_xyh, dtype=np.float64)


def test_ned_matches_literal_paper_transcription() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        gamma = float(rng.uniform(-50.0, 50.0))  # unwrapped γ
        gamma0 = float(rng.uniform(-2 * math.pi, 0.0))
        r = float(rng.uniform(10.0, 60.0))
        r_z = 20.0
        q_bar_xyh = rng.normal(scale=30.0, size=3)
        expected_ned = PAPER_TO_NED @ paper_eq10(gamma, gamma0, r, r_z, q_bar_xyh)
        got = reference_point(
            np.float64(gamma), np.float64(gamma0), np.float64(r), r_z, PAPER_TO_NED @ q_bar_xyh
        )
        np.testing.assert_allclose(got, expected_ned, atol=1e-12)
        np.testing.assert_allclose(
            path_offset(np.float64(gamma), np.float64(gamma0), np.float64(r), r_z),
            PAPER_TO_NED @ paper_eq9(gamma, gamma0, r, r_z),
            atol=1e-12,
        )


def test_path_is_20_m_above_targets_and_runs_north_to_east() -> None:
    r = np.float64(30.0)
    zero = np.float64(0.0)
    np.testing.assert_allclose(path_offset(zero, zero, r, 20.0), [30.0, 0.0, -20.0], atol=1e-12)
    # A quarter turn of γ moves the point from north to east: clockwise seen from above.
    quarter = np.float64(math.pi / 2)
    np.testing.assert_allclose(path_offset(quarter, zero, r, 20.0), [0.0, 30.0, -20.0], atol=1e-12)
    # Tangent at γ = 0 points east.
    np.testing.assert_allclose(path_tangent(zero, zero, r), [0.0, 30.0, 0.0], atol=1e-12)
    # The slot shifts the phase: γ₀ = −π/2 at γ = π/2 is back at north.
    np.testing.assert_allclose(
        path_offset(quarter, np.float64(-math.pi / 2), r, 20.0), [30.0, 0.0, -20.0], atol=1e-12
    )


def test_reference_point_adds_centre() -> None:
    centre = np.array([100.0, -50.0, 2.0])
    got = reference_point(np.float64(math.pi), np.float64(0.0), np.float64(10.0), 20.0, centre)
    np.testing.assert_allclose(got, [90.0, -50.0, -18.0], atol=1e-12)


def test_tangent_is_numerical_derivative() -> None:
    rng = np.random.default_rng(11)
    gamma = rng.uniform(-20.0, 20.0, size=(4, 3))
    slot = np.array([0.0, -2 * math.pi / 3, -4 * math.pi / 3])
    radius = rng.uniform(10.0, 60.0, size=(4, 1))
    h = 1e-6
    numeric = (
        path_offset(gamma + h, slot, radius, 20.0) - path_offset(gamma - h, slot, radius, 20.0)
    ) / (2 * h)
    tangent = path_tangent(gamma, slot, radius)
    assert tangent.shape == (4, 3, 3)
    np.testing.assert_allclose(tangent, numeric, atol=1e-6)
    # ‖r′‖ = r and r′ ⟂ r in the horizontal plane.
    np.testing.assert_allclose(np.linalg.norm(tangent, axis=-1), np.broadcast_to(radius, (4, 3)))
    offset = path_offset(gamma, slot, radius, 20.0)
    np.testing.assert_allclose(np.sum(offset[..., :2] * tangent[..., :2], axis=-1), 0.0, atol=1e-9)


def test_broadcasting_shapes() -> None:
    gamma = np.zeros((5, 3))
    slot = phase_slots(np.arange(3), 3)
    radius = np.full((5, 1), 25.0)
    centre = np.zeros((5, 1, 3))
    assert path_offset(gamma, slot, radius, 20.0).shape == (5, 3, 3)
    assert reference_point(gamma, slot, radius, 20.0, centre).shape == (5, 3, 3)
    assert path_offset(np.float64(0.0), np.float64(0.0), np.float64(1.0), 20.0).shape == (3,)


def test_slot_spacing() -> None:
    assert slot_spacing_rad(1) == 0.0
    assert slot_spacing_rad(2) == pytest.approx(math.pi / 2)
    assert slot_spacing_rad(3) == pytest.approx(2 * math.pi / 3)
    assert slot_spacing_rad(5) == pytest.approx(2 * math.pi / 5)
    for bad in (0, -2, True, 2.0):
        with pytest.raises(ValueError, match="n_live"):
            slot_spacing_rad(bad)  # type: ignore[arg-type]


def test_phase_slots_follow_the_paper() -> None:
    # Paper: γ₀^[1] − γ₀^[2] = π/2 for N = 2, γ₀^[i1] − γ₀^[i2] = 2π/N for adjacent trackers.
    np.testing.assert_allclose(phase_slots(np.arange(2), 2), [0.0, -math.pi / 2])
    slots3 = phase_slots(np.arange(3), 3)
    np.testing.assert_allclose(slots3, [0.0, -2 * math.pi / 3, -4 * math.pi / 3])
    np.testing.assert_allclose(slots3[:-1] - slots3[1:], 2 * math.pi / 3)
    assert float(phase_slots(np.int64(0), 1)) == 0.0
    with pytest.raises(ValueError, match="ranks"):
        phase_slots(np.array([0, 3]), 3)
    with pytest.raises(ValueError, match="ranks"):
        phase_slots(np.array([-1]), 3)
    with pytest.raises(ValueError, match="ranks"):
        phase_slots(np.array([0.5]), 3)


def test_rank_among_live() -> None:
    assert rank_among_live(3, [5, 3, 1]) == 1
    assert rank_among_live(1, [5, 3, 1]) == 0
    assert rank_among_live(5, [5, 3, 1, 3]) == 2  # duplicates ignored
    assert rank_among_live(7, [7]) == 0
    with pytest.raises(ValueError, match="sysid 4"):
        rank_among_live(4, [5, 3, 1])


def test_wrap_angle() -> None:
    x = np.array([0.1 + 2 * math.pi, -math.pi / 2, 0.3 - 20 * math.pi, 3 * math.pi / 2])
    np.testing.assert_allclose(wrap_angle(x), [0.1, -math.pi / 2, 0.3, -math.pi / 2], atol=1e-12)
    assert abs(float(wrap_angle(np.float64(math.pi)))) == pytest.approx(math.pi)


def test_phase_errors() -> None:
    slot = phase_slots(np.arange(3), 3)
    # Formation reached: equal γ up to whole turns (γ is unwrapped) → zero errors.
    gamma = np.array([10.0, 10.0 + 2 * math.pi, 10.0 - 4 * math.pi])
    np.testing.assert_allclose(phase_errors_rad(gamma, slot), [0.0, 0.0], atol=1e-12)
    # Rank 0 ahead of rank 1 by 0.3 rad, rank 2 ahead of rank 1 by 0.2 rad (plus a turn).
    gamma = np.array([5.3, 5.0, 5.2 + 2 * math.pi])
    np.testing.assert_allclose(phase_errors_rad(gamma, slot), [0.3, -0.2], atol=1e-12)
    # N = 2 with the π/2 slot; N = 1 has no pair.
    slot2 = phase_slots(np.arange(2), 2)
    np.testing.assert_allclose(phase_errors_rad(np.array([1.0, 0.5]), slot2), [0.5], atol=1e-12)
    assert phase_errors_rad(np.array([[1.0], [2.0]]), np.zeros(1)).shape == (2, 0)
    # Batched over seeds.
    batch = np.stack([np.array([5.3, 5.0, 5.2]), np.array([1.0, 1.0, 1.0])])
    np.testing.assert_allclose(phase_errors_rad(batch, slot), [[0.3, -0.2], [0.0, 0.0]], atol=1e-12)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_inputs_rejected(bad: float) -> None:
    ok = np.float64(1.0)
    nan = np.float64(bad)
    with pytest.raises(NonFiniteInputError):
        path_offset(nan, ok, ok, 20.0)
    with pytest.raises(NonFiniteInputError):
        path_offset(ok, ok, ok, bad)
    with pytest.raises(NonFiniteInputError):
        path_tangent(ok, nan, ok)
    with pytest.raises(NonFiniteInputError):
        reference_point(ok, ok, nan, 20.0, np.zeros(3))
    with pytest.raises(NonFiniteInputError):
        reference_point(ok, ok, ok, 20.0, np.array([0.0, bad, 0.0]))
    with pytest.raises(NonFiniteInputError):
        wrap_angle(nan)
    with pytest.raises(NonFiniteInputError):
        phase_errors_rad(np.array([0.0, bad]), np.zeros(2))


def test_bad_arguments_rejected() -> None:
    one = np.float64(1.0)
    with pytest.raises(ValueError, match="radius_m"):
        path_offset(one, one, np.float64(-1.0), 20.0)
    with pytest.raises(ValueError, match="centre_ned_m"):
        reference_point(one, one, one, 20.0, np.zeros(2))
