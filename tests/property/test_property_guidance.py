"""Hypothesis properties of the pursuit law (estimator.core.guidance).

V = ½‖ê_p‖² + ½ r² e_γ² is a Lyapunov function of the normalised eq. (14) with the law of
eq. (16), unsaturated: V̇ = −ê_pᵀ K_p ê_p − k_γ r² e_γ² ≤ 0 (docs/design.md §3). ė_p is computed
here from the unicycle kinematics (ṗ = R[v, 0, 0]ᵀ, Ṙ = R S(ω)) and the moving reference point
(ṗ_d = r′(γ) γ̇ + q̄̇), not from the code's own formulas.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.core import guidance
from estimator.core.reference_path import path_tangent, reference_point
from estimator.core.rotation import euler_to_rotation, skew

finite = st.floats(allow_nan=False, allow_infinity=False)
angle = st.floats(-3.0, 3.0)
coord = st.floats(-200.0, 200.0)
EPS = np.array([-1.0, -1.0, 0.0])


@settings(max_examples=200, deadline=None)
@given(
    euler=st.tuples(st.floats(-3.1, 3.1), st.floats(-1.4, 1.4), st.floats(-3.1, 3.1)),
    p=st.tuples(coord, coord, st.floats(-80.0, 0.0)),
    centre=st.tuples(coord, coord, st.just(0.0)),
    centre_velocity=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.just(0.0)),
    gamma=st.floats(-50.0, 50.0),
    slot=angle,
    radius=st.floats(10.0, 80.0),
    omega_d=st.floats(-0.5, 0.5),
    e_gamma=st.floats(-1.0, 1.0),
    v_c_rate=st.floats(-0.5, 0.5),
    k_p=st.tuples(st.floats(0.05, 2.0), st.floats(0.05, 2.0), st.floats(0.05, 2.0)),
    k_gamma=st.floats(0.05, 3.0),
)
def test_normalised_gamma_dynamics_has_lyapunov_function(
    euler: tuple[float, float, float],
    p: tuple[float, float, float],
    centre: tuple[float, float, float],
    centre_velocity: tuple[float, float, float],
    gamma: float,
    slot: float,
    radius: float,
    omega_d: float,
    e_gamma: float,
    v_c_rate: float,
    k_p: tuple[float, float, float],
    k_gamma: float,
) -> None:
    R = euler_to_rotation(np.array(euler))
    position = np.array(p)
    cv = np.array(centre_velocity)
    kp = np.array(k_p)
    delta_bar = guidance.delta_pseudo_inverse(EPS)
    p_d = reference_point(gamma, slot, radius, 20.0, np.array(centre))
    tangent = path_tangent(gamma, slot, radius)
    e_p = guidance.pursuit_error(position, R, p_d, EPS)
    u = guidance.control_law(R, tangent, np.asarray(omega_d), cv, e_p, kp, delta_bar)
    gamma_acc = guidance.gamma_acceleration(
        np.asarray(e_gamma), e_p, R, tangent, np.asarray(v_c_rate), k_gamma, normalised=True
    )
    # kinematics, eq. (1): ṗ = R [v, 0, 0]ᵀ, d(Rᵀ)/dt = −S(ω) Rᵀ
    v, omega = u[0], u[1:]
    gamma_rate = omega_d + e_gamma
    p_dot = R[:, 0] * v
    p_d_dot = tangent * gamma_rate + cv
    e_p_dot = -skew(omega) @ (R.T @ (position - p_d)) + R.T @ (p_dot - p_d_dot)
    e_gamma_dot = float(gamma_acc) - v_c_rate  # ω̇_d = v̇_c
    V_dot = float(e_p @ e_p_dot) + radius**2 * e_gamma * e_gamma_dot
    expected = -float(e_p @ (kp * e_p)) - k_gamma * radius**2 * e_gamma**2
    scale = 1.0 + float(e_p @ e_p) + radius**2 + float(np.abs(u).max()) * 100.0
    assert abs(V_dot - expected) <= 1e-9 * scale
    assert expected - 1e-9 * scale <= V_dot <= 1e-9 * scale


@settings(max_examples=300, deadline=None)
@given(
    u=st.lists(st.floats(-1e12, 1e12), min_size=4, max_size=4),
    lo=st.lists(st.floats(-1e6, 1e6), min_size=4, max_size=4),
    width=st.lists(st.floats(0.0, 1e6), min_size=4, max_size=4),
)
def test_saturation_always_holds(u: list[float], lo: list[float], width: list[float]) -> None:
    u_min = np.array(lo)
    u_max = u_min + np.array(width)
    out = guidance.saturate(np.array(u), u_min, u_max)
    assert np.all(out >= u_min) and np.all(out <= u_max)
    np.testing.assert_array_equal(guidance.saturate(out, u_min, u_max), out)  # idempotent
    inside = (np.array(u) >= u_min) & (np.array(u) <= u_max)
    np.testing.assert_array_equal(out[inside], np.array(u)[inside])


@settings(max_examples=100, deadline=None)
@given(
    batch=st.lists(st.lists(st.floats(-1e3, 1e3), min_size=4, max_size=4), min_size=1, max_size=5)
)
def test_saturation_batched_with_paper_limits(batch: list[list[float]]) -> None:
    u_min, u_max = np.array([0.0, -1.0, -1.0, -1.0]), np.array([10.0, 1.0, 1.0, 1.0])
    out = guidance.saturate(np.array(batch), u_min, u_max)
    assert out.shape == (len(batch), 4)
    assert np.all(out >= u_min) and np.all(out <= u_max)
