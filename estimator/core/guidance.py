"""Cooperative pursuit: consensus on γ (eq. 11–14), pursuit error (eq. 15), control law (eq. 16–17).

All functions are batched over leading axes and use the fleet NED frame; the body frame is FRD
and ε is in body FRD, unconverted (docs/design.md §2). ``rotation`` is R(p₂), body → NED.
"""

from __future__ import annotations

import numpy as np

from estimator.core.types import FloatArray


def delta_matrix(epsilon_body_m: FloatArray) -> FloatArray:
    """Δ of eq. (17): ė_p = Δ u + … maps u = [v, p, q, r] to the error rate of the offset point."""
    e1, e2, e3 = (float(x) for x in np.asarray(epsilon_body_m, dtype=np.float64))
    return np.array(
        [
            [1.0, 0.0, -e3, e2],
            [0.0, e3, 0.0, -e1],
            [0.0, -e2, e1, 0.0],
        ]
    )


def delta_pseudo_inverse(epsilon_body_m: FloatArray) -> FloatArray:
    """Δ̄ = Δᵀ (Δ Δᵀ)⁻¹ (eq. 16); needs Δ of full row rank, i.e. ε₁ ≠ 0.

    The 3×3 minors of Δ are ε₁², ε₁ε₃, −ε₁ε₂ and 0, so the rank is full exactly when ε₁ ≠ 0.
    """
    delta = delta_matrix(epsilon_body_m)
    gram = delta @ delta.T
    if np.linalg.cond(gram) > 1e12:
        raise ValueError("epsilon_body_m makes Δ rank-deficient: ε₁ must be non-zero")
    return np.asarray(delta.T @ np.linalg.inv(gram))


def consensus_speed(
    gamma_rad: FloatArray,
    neighbour_gamma_rad: FloatArray,
    neighbour_mask: FloatArray,
    k_c: float,
) -> FloatArray:
    """Eq. (11): v_c = −k_c Σ_{n ∈ N_in} (γ_i − γ_n), over the neighbours flagged in the mask.

    ``gamma_rad`` (...), ``neighbour_gamma_rad`` and ``neighbour_mask`` (..., K). γ is unwrapped.
    """
    mask = np.asarray(neighbour_mask, dtype=np.float64)
    diff = np.asarray(gamma_rad)[..., None] - neighbour_gamma_rad
    return np.asarray(-k_c * (mask * diff).sum(axis=-1))


def pursuit_error(
    position_ned_m: FloatArray,
    rotation: FloatArray,
    reference_point_ned_m: FloatArray,
    epsilon_body_m: FloatArray,
) -> FloatArray:
    """Eq. (15): ê_p = Rᵀ (p₁ − r(γ) − q̄̂₁) − ε, in body FRD (reference point = r(γ) + q̄̂₁)."""
    offset = position_ned_m - reference_point_ned_m
    return np.asarray(np.einsum("...ba,...b->...a", rotation, offset) - epsilon_body_m)


def control_law(
    rotation: FloatArray,
    path_tangent_ned: FloatArray,
    omega_d_rad_s: FloatArray,
    centre_velocity_ned_mps: FloatArray,
    pursuit_error_body_m: FloatArray,
    k_p: FloatArray,
    delta_bar: FloatArray,
) -> FloatArray:
    """Eq. (16): u = Δ̄ (Rᵀ (r′(γ) ω_d + q̄̂₂) − K_p ê_p), unsaturated, u = [v, p, q, r].

    ``k_p`` is the diagonal of K_p (3,).
    """
    feedforward = path_tangent_ned * np.asarray(omega_d_rad_s)[..., None] + centre_velocity_ned_mps
    body = np.einsum("...ba,...b->...a", rotation, feedforward) - k_p * pursuit_error_body_m
    return np.asarray(np.einsum("ua,...a->...u", delta_bar, body))


def gamma_acceleration(
    gamma_error_rad_s: FloatArray,
    pursuit_error_body_m: FloatArray,
    rotation: FloatArray,
    path_tangent_ned: FloatArray,
    consensus_speed_rate: FloatArray,
    k_gamma: float,
    normalised: bool,
) -> FloatArray:
    """Eq. (14): γ̈ = −k_γ e_γ + ê_pᵀ Rᵀ r′(γ) [/ ‖r′(γ)‖²] + v̇_c.

    With ``normalised`` (the default reading, docs/design.md §3) the coupling term is divided by
    ‖r′‖² = r², which makes V = ½‖ê_p‖² + ½ r² e_γ² a Lyapunov function (V̇ = −ê_pᵀK_pê_p −
    k_γ r² e_γ²) and keeps the loop stable at a 10 Hz control rate.
    """
    tangent_body = np.einsum("...ba,...b->...a", rotation, path_tangent_ned)
    coupling = (pursuit_error_body_m * tangent_body).sum(axis=-1)
    if normalised:
        norm2 = (path_tangent_ned * path_tangent_ned).sum(axis=-1)
        coupling = coupling / np.maximum(norm2, 1e-9)
    return np.asarray(-k_gamma * gamma_error_rad_s + coupling + consensus_speed_rate)


def saturate(u: FloatArray, u_min: FloatArray, u_max: FloatArray) -> FloatArray:
    """Clip u = [v, p, q, r] to [u_min, u_max] (the paper's input limits)."""
    return np.asarray(np.clip(u, u_min, u_max))
