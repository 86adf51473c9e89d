"""One tracker step in two pure phases — the same calls in the batch runner and a companion.

Order inside filter step k (every peer's step-k message must exist before anyone fuses):

1. :func:`correct` — Algorithm 1 lines 5–11 on the ranges of step k, giving the tracker's
   message ``M_e(k)`` (line 13) to send to its neighbours, along with its (γ, γ̇).
2. :func:`fuse_predict_control` — fusion with the neighbours' messages of step k (lines 14–17),
   centre/radius (eq. 7–8), reference point (eq. 9–10), consensus (eq. 11–13), pursuit error
   (eq. 15), control law (eq. 16–17) with saturation, γ dynamics (eq. 14), prediction to k+1
   (lines 18–21).

The batch runner calls both with leading axes (seeds, trackers); a companion with none.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from estimator.core import dekf, guidance, iekf
from estimator.core.consistency import RobustMethod, range_innovation, robust_weights
from estimator.core.geometry import centre_and_radius
from estimator.core.models import TargetModel
from estimator.core.reference_path import path_tangent, reference_point
from estimator.core.types import BoolArray, FloatArray, as_finite

GammaDynamics = Literal["normalised", "literal"]
CentreMethod = Literal["mean", "hull_centroid", "min_circle"]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TrackerParams:
    """Everything one tracker's step needs; build it with :func:`make_tracker_params`."""

    model: TargetModel
    dt_s: float
    range_sigma_m: float
    transition: FloatArray
    process_noise: FloatArray
    q_tilde: float
    epsilon_body_m: FloatArray
    delta_bar: FloatArray
    k_p: FloatArray
    k_c: float
    k_gamma: float
    omega_bar_rad_s: float
    alpha_m: float
    r_z_m: float
    u_min: FloatArray
    u_max: FloatArray
    gamma_dynamics: GammaDynamics
    literal_substep_max: float
    centre_method: CentreMethod
    convergence_sigma_m: float
    #: κ: circle margin α(k) = α₀ + κ·σ_h(k) (0 = the paper's fixed α).
    margin_sigma_gain: float = 0.0
    #: Lower ω̄ to 0.8·v_max/r when ω̄·r would exceed 0.8·v_max.
    feasible_omega: bool = False
    #: Robust correction of the ranges: none, χ² gate, or Huber weights.
    robust: RobustMethod = "none"
    #: NIS above which ``gate`` drops a range.
    gate_nis: float = 9.0
    #: Huber threshold k in innovation standard deviations.
    huber_k: float = 1.5
    #: ω: gain on the own ranges' information before fusion (1 = Algorithm 1; N = hybrid
    #: consensus, the centralised correction on a complete graph).
    measurement_scale: float = 1.0
    #: Linearisations of the range correction (1 = EKF; > 1 = iterated EKF, :mod:`iekf`).
    iterations: int = 1


#: Share of the surge limit the path speed ω̄·r may use with ``feasible_omega``.
FEASIBLE_SPEED_SHARE = 0.8


def make_tracker_params(
    *,
    model: TargetModel,
    dt_s: float = 0.1,
    range_sigma_m: float = 10.0,
    q_tilde: float = 0.05**2,
    epsilon_body_m: tuple[float, float, float] = (-1.0, -1.0, 0.0),
    k_p: tuple[float, float, float] = (0.5, 0.5, 0.5),
    k_c: float = 0.5,
    k_gamma: float = 1.0,
    omega_bar_rad_s: float = 0.1,
    alpha_m: float = 10.0,
    r_z_m: float = 20.0,
    u_min: tuple[float, float, float, float] = (0.0, -1.0, -1.0, -1.0),
    u_max: tuple[float, float, float, float] = (10.0, 1.0, 1.0, 1.0),
    gamma_dynamics: GammaDynamics = "normalised",
    literal_substep_max: float = 0.5,
    centre_method: CentreMethod = "mean",
    convergence_sigma_m: float = 30.0,
    margin_sigma_gain: float = 0.0,
    feasible_omega: bool = False,
    robust: RobustMethod = "none",
    gate_nis: float = 9.0,
    huber_k: float = 1.5,
    measurement_scale: float = 1.0,
    iterations: int = 1,
) -> TrackerParams:
    """Validated tracker parameters with the precomputed F, Q and Δ̄ (Section IV defaults)."""
    for name, value in (
        ("dt_s", dt_s),
        ("range_sigma_m", range_sigma_m),
        ("q_tilde", q_tilde),
        ("k_c", k_c),
        ("k_gamma", k_gamma),
        ("literal_substep_max", literal_substep_max),
        ("convergence_sigma_m", convergence_sigma_m),
    ):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0")
    if not (np.isfinite(alpha_m) and alpha_m >= 0):
        raise ValueError("alpha_m must be finite and >= 0")
    if not (np.isfinite(margin_sigma_gain) and margin_sigma_gain >= 0):
        raise ValueError("margin_sigma_gain must be finite and >= 0")
    if robust not in ("none", "gate", "huber"):
        raise ValueError("robust must be 'none', 'gate' or 'huber'")
    if not (isinstance(iterations, int) and iterations >= 1):
        raise ValueError("iterations must be an integer >= 1")
    for name, value in (
        ("gate_nis", gate_nis),
        ("huber_k", huber_k),
        ("measurement_scale", measurement_scale),
    ):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0")
    kp = as_finite("k_p", k_p)
    if kp.shape != (3,) or np.any(kp <= 0):
        raise ValueError("k_p must be 3 positive gains (K_p positive definite)")
    lo, hi = as_finite("u_min", u_min), as_finite("u_max", u_max)
    if lo.shape != (4,) or hi.shape != (4,) or np.any(lo > hi):
        raise ValueError("u_min/u_max must be 4 values with u_min <= u_max")
    if gamma_dynamics not in ("normalised", "literal"):
        raise ValueError("gamma_dynamics must be 'normalised' or 'literal'")
    if centre_method not in ("mean", "hull_centroid", "min_circle"):
        raise ValueError("centre_method must be 'mean', 'hull_centroid' or 'min_circle'")
    eps = as_finite("epsilon_body_m", epsilon_body_m)
    if eps.shape != (3,) or eps[0] == 0:
        raise ValueError("epsilon_body_m: ε₁ must be non-zero (Δ of eq. 17 needs full row rank)")
    return TrackerParams(
        model=model,
        dt_s=float(dt_s),
        range_sigma_m=float(range_sigma_m),
        transition=model.transition_matrix(dt_s),
        process_noise=model.process_noise(dt_s, q_tilde),
        q_tilde=float(q_tilde),
        epsilon_body_m=eps,
        delta_bar=guidance.delta_pseudo_inverse(eps),
        k_p=kp,
        k_c=float(k_c),
        k_gamma=float(k_gamma),
        omega_bar_rad_s=float(omega_bar_rad_s),
        alpha_m=float(alpha_m),
        r_z_m=float(r_z_m),
        u_min=lo,
        u_max=hi,
        gamma_dynamics=gamma_dynamics,
        literal_substep_max=float(literal_substep_max),
        centre_method=centre_method,
        convergence_sigma_m=float(convergence_sigma_m),
        margin_sigma_gain=float(margin_sigma_gain),
        feasible_omega=bool(feasible_omega),
        robust=robust,
        gate_nis=float(gate_nis),
        huber_k=float(huber_k),
        measurement_scale=float(measurement_scale),
        iterations=int(iterations),
    )


@dataclass(frozen=True, slots=True, eq=False)
class TrackerState:
    """A tracker's state between steps: predicted filter, path parameter, held circle.

    Shapes: mean (..., M, n) = x̂_{k|k-1}, covariance (..., M, n, n) = P_{k|k-1},
    gamma_rad / gamma_rate_rad_s (...), held_centre_ned_m (..., 3), held_radius_m (...).
    """

    mean: FloatArray
    covariance: FloatArray
    gamma_rad: FloatArray
    gamma_rate_rad_s: FloatArray
    held_centre_ned_m: FloatArray
    held_radius_m: FloatArray


@dataclass(frozen=True, slots=True, eq=False)
class InformationMessage:
    """M_e(k) of Algorithm 1 line 13: z̃ (..., M, n) and Ω̃ (..., M, n, n)."""

    information_vector: FloatArray
    information_matrix: FloatArray


@dataclass(frozen=True, slots=True, eq=False)
class StepDiagnostics:
    """What a step computed, for records, metrics and the monitor (all at step k)."""

    estimate_mean: FloatArray  # x̂_{k|k} (..., M, n)
    estimate_covariance: FloatArray  # P_{k|k}
    estimate_position_ned_m: FloatArray  # (..., M, 3)
    estimate_velocity_ned_mps: FloatArray
    sigma_position_m: FloatArray  # (..., M)
    converged: BoolArray  # (...): every target's σ below the threshold
    centre_ned_m: FloatArray  # circle flown (held while not converged)
    centre_velocity_ned_mps: FloatArray
    radius_m: FloatArray
    reference_point_ned_m: FloatArray  # p_d (eq. 10)
    pursuit_error_body_m: FloatArray  # ê_p (eq. 15)
    omega_d_rad_s: FloatArray  # eq. (12)
    u_unsaturated: FloatArray  # eq. (16)
    horizontal_sigma_m: FloatArray  # σ_h (...): largest horizontal σ among the targets
    omega_bar_rad_s: FloatArray  # ω̄ used (...): lowered with feasible_omega
    estimate_information_matrix: FloatArray  # Ω_{k|k} = P_{k|k}⁻¹ (..., M, n, n)


@dataclass(frozen=True, slots=True, eq=False)
class RangeCheck:
    """Each range of a correction against the prediction, all (..., M); NaN/0 where none.

    innovation_m = y − d(x̂_{k|k-1}); innovation_variance_m2 = C P Cᵀ + σ²;
    nis = ν²/S; weight = the robust weight w applied (1 = full range, 0 = dropped).
    """

    innovation_m: FloatArray
    innovation_variance_m2: FloatArray
    nis: FloatArray
    weight: FloatArray

    @property
    def present(self) -> BoolArray:
        """Where a range was measured."""
        return np.asarray(np.isfinite(self.innovation_m))

    @property
    def gated(self) -> BoolArray:
        """Ranges measured but dropped (w = 0) by the gate."""
        return np.asarray(self.present & (self.weight <= 0.0))

    @property
    def down_weighted(self) -> BoolArray:
        """Ranges measured with w < 1 (gated or Huber-weighted)."""
        return np.asarray(self.present & (self.weight < 1.0))


def initial_tracker_state(
    params: TrackerParams,
    prior_mean: FloatArray,
    prior_covariance: FloatArray,
    gamma0_rad: FloatArray,
) -> TrackerState:
    """Algorithm 1 lines 1–4 plus γ(0), γ̇(0) = ω̄ (docs/design.md §3).

    ``prior_mean`` (..., M, n) and ``prior_covariance`` (..., M, n, n) broadcast against
    ``gamma0_rad`` (...). The first held circle is the one around the prior means.
    """
    gamma0 = as_finite("gamma0_rad", gamma0_rad)
    mean = as_finite("prior_mean", prior_mean)
    cov = as_finite("prior_covariance", prior_covariance)
    batch = gamma0.shape
    mean = np.broadcast_to(mean, (*batch, *mean.shape[-2:])).copy()
    cov = np.broadcast_to(cov, (*batch, *cov.shape[-3:])).copy()
    centre, radius = centre_and_radius(
        params.model.positions(mean), params.alpha_m, params.centre_method
    )
    return TrackerState(
        mean=mean,
        covariance=cov,
        gamma_rad=gamma0.astype(np.float64, copy=True),
        gamma_rate_rad_s=np.full(batch, params.omega_bar_rad_s),
        held_centre_ned_m=centre,
        held_radius_m=radius,
    )


def correct(
    params: TrackerParams,
    state: TrackerState,
    ranges_m: FloatArray,
    position_ned_m: FloatArray,
) -> tuple[TrackerState, InformationMessage]:
    """Phase 1: correction with this step's ranges (NaN = none), Algorithm 1 lines 5–11.

    The state is returned unchanged (the corrected information is the message itself); the
    message is what the tracker sends to its neighbours and fuses with their messages.
    """
    new_state, message, _ = correct_with_check(params, state, ranges_m, position_ned_m)
    return new_state, message


def correct_with_check(
    params: TrackerParams,
    state: TrackerState,
    ranges_m: FloatArray,
    position_ned_m: FloatArray,
    measurement_scale: FloatArray | None = None,
) -> tuple[TrackerState, InformationMessage, RangeCheck]:
    """:func:`correct`, plus each range's innovation, NIS and robust weight (``params.robust``).

    ``measurement_scale`` (broadcast against ``ranges_m``'s leading axes, e.g. (A, 1) in the
    batch runner) overrides ``params.measurement_scale``: the hybrid-consensus gain ω that
    multiplies the own ranges' information (Battistelli et al., 2015, HCMCI with L = 1), so
    that the fused weighted average counts every tracker's ranges once.
    """
    ranges = np.asarray(ranges_m, dtype=np.float64)
    position = as_finite("position_ned_m", position_ned_m)
    if np.isfinite(ranges).any():
        innovation, variance = range_innovation(
            params.model, state.mean, state.covariance, ranges, position, params.range_sigma_m
        )
    else:  # no range this step (most steps): nothing to check
        innovation = np.full(ranges.shape, np.nan)
        variance = np.full(ranges.shape, np.nan)
    weight = robust_weights(params.robust, innovation, variance, params.gate_nis, params.huber_k)
    scale = params.measurement_scale if measurement_scale is None else measurement_scale
    plain = params.robust == "none" and measurement_scale is None and scale == 1.0
    info_weight = None if plain else weight * np.asarray(scale, dtype=np.float64)
    if params.iterations > 1:
        z, omega = iekf.iterated_correct(
            params.model,
            state.mean,
            state.covariance,
            ranges,
            position,
            params.range_sigma_m,
            info_weight,
            params.iterations,
        )
    else:
        z, omega = dekf.correct(
            params.model,
            state.mean,
            state.covariance,
            ranges,
            position,
            params.range_sigma_m,
            info_weight,
        )
    check = RangeCheck(
        innovation_m=innovation,
        innovation_variance_m2=variance,
        nis=innovation * innovation / variance,
        weight=weight,
    )
    return state, InformationMessage(information_vector=z, information_matrix=omega), check


def horizontal_sigma_m(model: TargetModel, covariance: FloatArray) -> FloatArray:
    """σ_h (...): the largest horizontal position σ among the targets, sqrt(λ_max(P_ne)).

    ``covariance`` (..., M, n, n); north/east are the first two states of both models.
    """
    a = covariance[..., 0, 0]
    b = covariance[..., 0, 1]
    c = covariance[..., 1, 1]
    lam = 0.5 * (a + c) + np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
    return np.asarray(np.sqrt(np.maximum(lam, 0.0)).max(axis=-1), dtype=np.float64)


def feasible_omega_bar(
    omega_bar_rad_s: float, radius_m: FloatArray, max_speed_mps: float
) -> FloatArray:
    """ω̄ lowered so the slot's path speed ω̄·r stays ≤ 0.8·v_max: min(ω̄, 0.8·v_max / r)."""
    r = np.maximum(np.asarray(radius_m, dtype=np.float64), 1e-9)
    cap = FEASIBLE_SPEED_SHARE * max_speed_mps / r
    return np.asarray(np.minimum(omega_bar_rad_s, cap), dtype=np.float64)


def fuse_predict_control(
    params: TrackerParams,
    state: TrackerState,
    fusion_weights: FloatArray,
    messages: InformationMessage,
    neighbour_gamma_rad: FloatArray,
    neighbour_gamma_rate_rad_s: FloatArray,
    neighbour_mask: FloatArray,
    slot_rad: FloatArray,
    position_ned_m: FloatArray,
    rotation: FloatArray,
    t_s: float,
) -> tuple[TrackerState, FloatArray, FloatArray, StepDiagnostics]:
    """Phase 2: fuse, build the circle, run the pursuit law, advance γ and predict to k+1.

    Parameters
    ----------
    fusion_weights:
        (..., K) weights of the K messages (own message included), rows summing to 1.
    messages:
        The K messages of step k, (..., K, M, n) / (..., K, M, n, n) (see :func:`dekf.fuse`).
    neighbour_gamma_rad, neighbour_gamma_rate_rad_s, neighbour_mask:
        (..., K') the neighbours' γ, γ̇ of step k and which of them count (eq. 11).
    slot_rad:
        γ₀ (...) of eq. (9), from the tracker's rank among the live trackers.
    position_ned_m, rotation:
        The tracker's pose at step k: position (..., 3) and R (..., 3, 3) body → NED.
    t_s:
        Fleet time of step k (the law is time-invariant; kept for the record and checks).

    Returns
    -------
    (state at k+1, u (..., 4) saturated, γ_{k+1} (...), diagnostics at k)
    """
    if not np.isfinite(t_s):
        raise ValueError("t_s must be finite")
    position = as_finite("position_ned_m", position_ned_m)
    R = as_finite("rotation", rotation)
    gamma_n = as_finite("neighbour_gamma_rad", neighbour_gamma_rad)
    gamma_rate_n = as_finite("neighbour_gamma_rate_rad_s", neighbour_gamma_rate_rad_s)
    slot = as_finite("slot_rad", slot_rad)
    model = params.model

    # Fusion (lines 14–17)
    z, omega = dekf.fuse(fusion_weights, messages.information_vector, messages.information_matrix)
    mean_kk, cov_kk = dekf.state_form(z, omega)
    positions = model.positions(mean_kk)
    velocities = model.velocities(mean_kk)
    sigma = model.position_sigma(cov_kk)

    # Centre and radius (eq. 7–8); hold the last trusted circle until every σ is small.
    centre_now, radius_now = centre_and_radius(positions, params.alpha_m, params.centre_method)
    sigma_h = horizontal_sigma_m(model, cov_kk)
    if params.margin_sigma_gain > 0:  # α(k) = α₀ + κ·σ_h(k)
        radius_now = radius_now + params.margin_sigma_gain * sigma_h
    converged: BoolArray = np.asarray((sigma <= params.convergence_sigma_m).all(axis=-1))
    centre = np.where(converged[..., None], centre_now, state.held_centre_ned_m)
    radius = np.where(converged, radius_now, state.held_radius_m)
    centre_velocity = np.where(
        converged[..., None], velocities.sum(axis=-2) / velocities.shape[-2], 0.0
    )

    # Consensus on γ (eq. 11–13)
    gamma = state.gamma_rad
    gamma_rate = state.gamma_rate_rad_s
    v_c = guidance.consensus_speed(gamma, gamma_n, neighbour_mask, params.k_c)
    v_c_rate = guidance.consensus_speed(gamma_rate, gamma_rate_n, neighbour_mask, params.k_c)
    if params.feasible_omega:
        omega_bar = feasible_omega_bar(params.omega_bar_rad_s, radius, float(params.u_max[0]))
    else:
        omega_bar = np.full(np.shape(radius), params.omega_bar_rad_s)
    omega_d = omega_bar + v_c

    # Pursuit error and law (eq. 15–17)
    p_d = reference_point(gamma, slot, radius, params.r_z_m, centre)
    tangent = path_tangent(gamma, slot, radius)
    e_p = guidance.pursuit_error(position, R, p_d, params.epsilon_body_m)
    u_raw = guidance.control_law(
        R, tangent, omega_d, centre_velocity, e_p, params.k_p, params.delta_bar
    )
    u = guidance.saturate(u_raw, params.u_min, params.u_max)

    # γ dynamics (eq. 14), semi-implicit Euler; the literal form needs substeps (docs/design.md §3),
    # counted per element so a row never depends on the rest of the batch.
    normalised = params.gamma_dynamics == "normalised"
    if normalised:
        n_sub = np.ones(np.shape(radius), dtype=np.int64)
    else:
        n_sub = np.maximum(1, np.ceil(radius * params.dt_s / params.literal_substep_max))
        n_sub = n_sub.astype(np.int64)
    h = params.dt_s / n_sub
    g, g_rate = gamma, gamma_rate
    for i in range(int(np.max(n_sub)) if n_sub.size else 1):
        if i > 0:  # the pose is held; p_d and r′ move with γ inside the step
            p_d_i = reference_point(g, slot, radius, params.r_z_m, centre)
            tangent_i = path_tangent(g, slot, radius)
            e_p_i = guidance.pursuit_error(position, R, p_d_i, params.epsilon_body_m)
        else:
            tangent_i, e_p_i = tangent, e_p
        e_gamma = g_rate - omega_d
        g_acc = guidance.gamma_acceleration(
            e_gamma, e_p_i, R, tangent_i, v_c_rate, params.k_gamma, normalised
        )
        active = i < n_sub
        g_rate = np.where(active, g_rate + h * g_acc, g_rate)
        g = np.where(active, g + h * g_rate, g)

    # Prediction (lines 18–21): F is the constant-velocity transition of every target model,
    # so F P Fᵀ + Q is written out by blocks (no batched matmul, exactly symmetric).
    mean_next, cov_next = dekf.predict_constant_velocity(
        mean_kk, cov_kk, params.dt_s, model.axes, params.process_noise
    )
    new_state = TrackerState(
        mean=mean_next,
        covariance=cov_next,
        gamma_rad=np.asarray(g, dtype=np.float64),
        gamma_rate_rad_s=np.asarray(g_rate, dtype=np.float64),
        held_centre_ned_m=np.asarray(centre, dtype=np.float64),
        held_radius_m=np.asarray(radius, dtype=np.float64),
    )
    diagnostics = StepDiagnostics(
        estimate_mean=mean_kk,
        estimate_covariance=cov_kk,
        estimate_position_ned_m=positions,
        estimate_velocity_ned_mps=velocities,
        sigma_position_m=sigma,
        converged=converged,
        centre_ned_m=centre,
        centre_velocity_ned_mps=centre_velocity,
        radius_m=radius,
        reference_point_ned_m=p_d,
        pursuit_error_body_m=e_p,
        omega_d_rad_s=omega_d,
        u_unsaturated=u_raw,
        horizontal_sigma_m=sigma_h,
        omega_bar_rad_s=omega_bar,
        estimate_information_matrix=omega,
    )
    return new_state, u, new_state.gamma_rad, diagnostics


def predict_only(params: TrackerParams, state: TrackerState, steps: int) -> TrackerState:
    """One n·Δt prediction with no fusion (a companion that missed n > 1 steps)."""
    if steps < 1:
        raise ValueError("steps must be >= 1")
    dt = params.dt_s * steps
    F = params.model.transition_matrix(dt)
    Q = params.model.process_noise(dt, params.q_tilde)
    mean, cov = dekf.predict(state.mean, state.covariance, F, Q)
    return TrackerState(
        mean=mean,
        covariance=cov,
        gamma_rad=state.gamma_rad + dt * state.gamma_rate_rad_s,
        gamma_rate_rad_s=state.gamma_rate_rad_s,
        held_centre_ned_m=state.held_centre_ned_m,
        held_radius_m=state.held_radius_m,
    )
