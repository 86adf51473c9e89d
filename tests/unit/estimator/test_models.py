"""Unit tests of the target models, eq. (2)–(3) (estimator.core.models)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from estimator.core.models import PAPER_MODEL, SURFACE_MODEL, TargetModel, target_model
from estimator.core.types import FloatArray, NonFiniteInputError

MODELS = [PAPER_MODEL, SURFACE_MODEL]
Q_TILDE = 0.05**2


def a_and_g(axes: int) -> tuple[FloatArray, FloatArray]:
    """A = [[0, I], [0, 0]] of eq. (2) and the noise input G = [0; I] (noise on the velocity)."""
    A = np.zeros((2 * axes, 2 * axes))
    A[:axes, axes:] = np.eye(axes)
    G = np.vstack([np.zeros((axes, axes)), np.eye(axes)])
    return A, G


def test_transition_matrix_by_hand_dt_0_1() -> None:
    F = PAPER_MODEL.transition_matrix(0.1)
    expected = np.eye(6)
    expected[0, 3] = expected[1, 4] = expected[2, 5] = 0.1
    np.testing.assert_array_equal(F, expected)
    F4 = SURFACE_MODEL.transition_matrix(0.1)
    expected4 = np.array(
        [[1.0, 0.0, 0.1, 0.0], [0.0, 1.0, 0.0, 0.1], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    )
    np.testing.assert_array_equal(F4, expected4)


def test_process_noise_by_hand_dt_0_1() -> None:
    # q̃·[[Δt³/3, Δt²/2], [Δt²/2, Δt]] ⊗ I with Δt = 0.1: 1/3000, 1/200, 1/10 times q̃ = 0.0025.
    q = 0.0025
    pp, pv, vv = q * 0.001 / 3.0, q * 0.005, q * 0.1
    Q = PAPER_MODEL.process_noise(0.1, q)
    expected = np.zeros((6, 6))
    for i in range(3):
        expected[i, i] = pp
        expected[i, i + 3] = expected[i + 3, i] = pv
        expected[i + 3, i + 3] = vv
    np.testing.assert_allclose(Q, expected, rtol=1e-14, atol=0)
    Q4 = SURFACE_MODEL.process_noise(0.1, q)
    expected4 = np.array(
        [[pp, 0.0, pv, 0.0], [0.0, pp, 0.0, pv], [pv, 0.0, vv, 0.0], [0.0, pv, 0.0, vv]]
    )
    np.testing.assert_allclose(Q4, expected4, rtol=1e-14, atol=0)
    assert np.all(np.linalg.eigvalsh(Q4) > 0)  # full rank: W = Q⁻¹ exists


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
@pytest.mark.parametrize("dt_s", [0.1, 1.0, 2.0])
def test_transition_matrix_is_expm_of_a(model: TargetModel, dt_s: float) -> None:
    A, _ = a_and_g(model.axes)
    np.testing.assert_allclose(
        model.transition_matrix(dt_s), scipy.linalg.expm(A * dt_s), rtol=0, atol=1e-14
    )


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
@pytest.mark.parametrize("dt_s", [0.1, 2.0])
def test_process_noise_is_the_continuous_integral(model: TargetModel, dt_s: float) -> None:
    A, G = a_and_g(model.axes)
    Qc = Q_TILDE * G @ G.T

    def integrand(tau: float) -> FloatArray:
        E = scipy.linalg.expm(A * tau)
        return np.asarray(E @ Qc @ E.T)

    integral, _ = scipy.integrate.quad_vec(integrand, 0.0, dt_s, epsabs=1e-16, epsrel=1e-12)
    np.testing.assert_allclose(model.process_noise(dt_s, Q_TILDE), integral, rtol=1e-10, atol=1e-18)


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_range_jacobian_equals_numerical_derivative(model: TargetModel) -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        state = rng.normal(0.0, 30.0, model.dim)
        tracker = rng.normal(0.0, 60.0, 3)
        rng_m, jac = model.range_and_jacobian(state, tracker)
        numeric = np.zeros(model.dim)
        h = 1e-5
        for a in range(model.dim):
            step = np.zeros(model.dim)
            step[a] = h
            up, _ = model.range_and_jacobian(state + step, tracker)
            down, _ = model.range_and_jacobian(state - step, tracker)
            numeric[a] = (float(up) - float(down)) / (2 * h)
        np.testing.assert_allclose(jac, numeric, atol=1e-8)
        # eq. (3): d = ‖p − q‖ with the surface target on down = 0
        q = np.zeros(3)
        q[: model.axes] = state[: model.axes]
        assert float(rng_m) == pytest.approx(float(np.linalg.norm(q - tracker)), rel=1e-14)


def test_range_jacobian_hand_value_and_batch() -> None:
    # target at (3, 4, 0) with the tracker at the origin: d = 5, C = [0.6, 0.8, 0, 0, 0, 0]
    state = np.array([[3.0, 4.0, 0.0, 1.0, 2.0, 3.0], [0.0, 0.0, 12.0, 0.0, 0.0, 0.0]])
    d, C = PAPER_MODEL.range_and_jacobian(state, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -5.0]]))
    np.testing.assert_allclose(d, [5.0, 17.0])
    np.testing.assert_allclose(C, [[0.6, 0.8, 0, 0, 0, 0], [0, 0, 1.0, 0, 0, 0]])
    # surface: the tracker 12 m above (down = −12) a vessel at (5, 0): d = 13, C = [5/13, 0, 0, 0]
    d4, C4 = SURFACE_MODEL.range_and_jacobian(
        np.array([5.0, 0.0, 9.0, 9.0]), np.array([0, 0, -12.0])
    )
    assert float(d4) == pytest.approx(13.0)
    np.testing.assert_allclose(C4, [5.0 / 13.0, 0.0, 0.0, 0.0])


def test_range_jacobian_finite_on_top_of_the_estimate() -> None:
    d, C = PAPER_MODEL.range_and_jacobian(np.array([1.0, 2.0, 3.0, 0, 0, 0]), np.array([1, 2, 3.0]))
    assert float(d) == 0.0
    assert np.all(np.isfinite(C))


def test_surface_positions_have_down_zero() -> None:
    states = np.array([[[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]]])  # (1, 2, 4)
    np.testing.assert_array_equal(
        SURFACE_MODEL.positions(states), [[[1.0, 2.0, 0.0], [5.0, 6.0, 0.0]]]
    )
    np.testing.assert_array_equal(
        SURFACE_MODEL.velocities(states), [[[3.0, 4.0, 0.0], [7.0, 8.0, 0.0]]]
    )
    paper = np.arange(6.0)
    np.testing.assert_array_equal(PAPER_MODEL.positions(paper), [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(PAPER_MODEL.velocities(paper), [3.0, 4.0, 5.0])


def test_position_sigma_is_root_trace_of_position_block() -> None:
    P = np.diag([100.0, 100.0, 100.0, 1.0, 1.0, 0.1])
    assert float(PAPER_MODEL.position_sigma(P)) == pytest.approx(np.sqrt(300.0))
    assert float(SURFACE_MODEL.position_sigma(np.diag([9.0, 16.0, 1.0, 1.0]))) == 5.0


def test_from_paper_prior_drops_the_down_entries() -> None:
    mean = np.array([[5.0, 0.0, 0.0, 0.2, 0.2, 0.1], [15.0, 10.0, 7.0, 0.3, 0.4, 0.5]])
    var = np.array([100.0, 101.0, 102.0, 1.0, 2.0, 0.1])
    m4, P4 = SURFACE_MODEL.from_paper_prior(mean, var)
    np.testing.assert_array_equal(m4, [[5.0, 0.0, 0.2, 0.2], [15.0, 10.0, 0.3, 0.4]])
    assert P4.shape == (2, 4, 4)
    for j in range(2):
        np.testing.assert_array_equal(P4[j], np.diag([100.0, 101.0, 1.0, 2.0]))
    m6, P6 = PAPER_MODEL.from_paper_prior(mean, var)
    np.testing.assert_array_equal(m6, mean)
    np.testing.assert_array_equal(P6[1], np.diag(var))


def test_from_paper_prior_rejects_bad_input() -> None:
    with pytest.raises(NonFiniteInputError):
        PAPER_MODEL.from_paper_prior(np.full(6, np.nan), np.ones(6))
    with pytest.raises(ValueError, match="> 0"):
        PAPER_MODEL.from_paper_prior(np.zeros(6), np.array([1.0, 1, 1, 1, 1, 0]))


def test_bad_dt_and_q_tilde_and_name() -> None:
    for dt in (0.0, -0.1, np.nan, np.inf):
        with pytest.raises(ValueError, match="dt_s"):
            PAPER_MODEL.transition_matrix(dt)
        with pytest.raises(ValueError, match="dt_s"):
            PAPER_MODEL.process_noise(dt, Q_TILDE)
    for q in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="q_tilde"):
            PAPER_MODEL.process_noise(0.1, q)
    assert target_model("paper") is PAPER_MODEL
    assert target_model("surface").dim == 4
    with pytest.raises(ValueError, match="target_model"):
        target_model("planar")
