"""How far the distributed filter is from the best possible: a centralised EKF and the PCRB.

Both run as a *replay* over what a closed-loop run left behind — the trackers' positions and the
ranges each of them measured (NaN = none) — batched over leading axes (seeds, …):

* :func:`centralised_ekf` — one EKF that receives every tracker's ranges at once. Its
  correction is Algorithm 1 lines 6–11 (:func:`estimator.core.dekf.correct`) once per tracker
  from the same prediction, the N messages then summed in information form
  (:func:`estimator.core.dekf.fuse` with weights 1 and −(N − 1) on the prior's own information,
  so the prior counts once): ``Ω = Ω_{k|k-1} + Σᵢ Cᵢᵀ Cᵢ / σ²``. Its prediction is line 19–21
  (:func:`estimator.core.dekf.predict`). A robust run's weights (χ² gate, Huber) apply to each
  range against the centralised prediction. With one tracker it *is* the DEKF.
* :func:`pcrb_position_variance` — the posterior Cramér–Rao bound (Tichavský, Muravchik and
  Nehorai 1998): ``J_{k+1} = D²² − D²¹ (J_k + D¹¹)⁻¹ D¹²``. With the linear model of
  eq. (2) and additive Gaussian noise, ``D¹¹ = Fᵀ Q⁻¹ F``, ``D¹² = (D²¹)ᵀ = −Fᵀ Q⁻¹`` and
  ``D²² = Q⁻¹ + E[Σᵢ Hᵢᵀ R⁻¹ Hᵢ]`` — here along the one flown run, no expectation — so
  (matrix inversion lemma)
  ``J_{k+1} = (F J_k⁻¹ Fᵀ + Q)⁻¹ + Σᵢ Hᵢᵀ R⁻¹ Hᵢ``: a Kalman information recursion with the
  range Jacobians ``Hᵢ`` at the TRUE target state and tracker i's flown position. The literal
  form (:func:`pcrb_information_literal`) subtracts two matrices of size Q⁻¹ ≈ 5·10⁶ at
  Δt = 0.1 s and loses digits (the same reason as Algorithm 1 line 20, docs/design.md §3); it is
  kept for tests. ``J_0 = P_0⁻¹``, the prior the run starts from.

Along the flown path the bound is conditional on that path: a bound for any estimator *given*
those tracker positions and that measurement pattern (docs/results/estimation.md). Every measured
range counts as Gaussian with σ, multipath outliers included.
"""

from __future__ import annotations

import numpy as np

from estimator.core import dekf
from estimator.core.consistency import range_innovation, robust_weights
from estimator.core.models import TargetModel
from estimator.core.tracker import TrackerParams
from estimator.core.types import FloatArray, IntArray, as_finite

__all__ = [
    "centralised_correct",
    "centralised_ekf",
    "pcrb_covariance_step",
    "pcrb_information_literal",
    "pcrb_position_variance",
    "range_information",
]


def centralised_correct(
    params: TrackerParams,
    mean: FloatArray,
    covariance: FloatArray,
    ranges_m: FloatArray,
    tracker_position_ned_m: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """One centralised correction with every tracker's ranges (Algorithm 1 lines 6–11, summed).

    Parameters
    ----------
    params:
        The run's tracker parameters (model, σ, robust method).
    mean, covariance:
        Predicted ``x̂_{k|k-1}`` (..., M, n) and ``P_{k|k-1}`` (..., M, n, n).
    ranges_m:
        Every tracker's ranges (..., N, M); NaN = none.
    tracker_position_ned_m:
        The trackers' positions (..., N, 3).

    Returns
    -------
    x̂_{k|k} (..., M, n), P_{k|k} (..., M, n, n)
    """
    ranges = np.asarray(ranges_m, dtype=np.float64)
    n = ranges.shape[-2]
    shape = (*ranges.shape[:-2], n, *mean.shape[-2:])
    mean_i = np.broadcast_to(mean[..., None, :, :], shape)
    cov_i = np.broadcast_to(covariance[..., None, :, :, :], (*shape, shape[-1]))
    weight = None
    if params.robust != "none":  # the run's robust weights, against the centralised prediction
        innovation, variance = range_innovation(
            params.model, mean_i, cov_i, ranges, tracker_position_ned_m, params.range_sigma_m
        )
        weight = robust_weights(
            params.robust, innovation, variance, params.gate_nis, params.huber_k
        )
    z_i, omega_i = dekf.correct(
        params.model, mean_i, cov_i, ranges, tracker_position_ned_m, params.range_sigma_m, weight
    )
    z0, omega0 = dekf.information_form(mean, covariance)
    # Σᵢ (Ω + ΔΩᵢ) − (N − 1) Ω = Ω + Σᵢ ΔΩᵢ: each tracker's information once, the prior once.
    weights = np.array([*([1.0] * n), 1.0 - n])
    z, omega = dekf.fuse(
        weights,
        np.concatenate([z_i, z0[..., None, :, :]], axis=-3),
        np.concatenate([omega_i, omega0[..., None, :, :, :]], axis=-4),
    )
    return dekf.state_form(z, omega)


def _propagated(
    params: TrackerParams, mean: FloatArray, covariance: FloatArray, tau_s: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Positions (J, ..., M, 3) and tr P_pos (J, ..., M) predicted τ = ``tau_s`` (J,) ahead.

    Lines 19–21 over τ in closed form (eq. 2 discretised exactly): with P = [[A, B], [Bᵀ, D]],
    tr P_pos(τ) = tr A + 2τ tr B + τ² tr D + axes·q̃τ³/3; τ = 0 gives the state itself.
    """
    a = params.model.axes
    idx = np.arange(a)
    tau = np.asarray(tau_s, dtype=np.float64).reshape(-1, *([1] * (mean.ndim - 1)))
    positions = np.zeros((tau.shape[0], *mean.shape[:-1], 3))  # surface targets: down = 0
    positions[..., :a] = mean[..., :a] + tau[..., None] * mean[..., a:]
    tr_a = covariance[..., idx, idx].sum(axis=-1)
    tr_b = covariance[..., idx, idx + a].sum(axis=-1)
    tr_d = covariance[..., idx + a, idx + a].sum(axis=-1)
    trace = tr_a + tau * (2.0 * tr_b + tau * tr_d) + a * params.q_tilde * tau**3 / 3.0
    return positions, np.asarray(trace, dtype=np.float64)


def _jump(params: TrackerParams, steps: int) -> tuple[FloatArray, FloatArray]:
    """F and Q of ``steps`` filter steps at once (eq. 2 discretised exactly over steps·Δt)."""
    if steps == 1:
        return params.transition, params.process_noise
    dt = steps * params.dt_s
    return params.model.transition_matrix(dt), params.model.process_noise(dt, params.q_tilde)


def _check_epochs(epoch_steps: IntArray, epochs: int, steps: int) -> list[int]:
    """The measurement steps as ints: strictly increasing in [0, steps), one per epoch."""
    k = np.asarray(epoch_steps)
    if k.ndim != 1 or k.shape[0] != epochs:
        raise ValueError(f"epoch_steps must have one step per epoch ({epochs}), got {k.shape}")
    if k.size and (k[0] < 0 or k[-1] >= steps or np.any(np.diff(k) <= 0)):
        raise ValueError(f"epoch_steps must increase strictly within [0, {steps})")
    return [int(x) for x in k]


def _segments(epochs: list[int], steps: int) -> list[tuple[int, int, int]]:
    """(epoch index or −1, k₀, k₁): the steps [k₀, k₁) that start at an epoch (or at 0)."""
    starts = [(e, k) for e, k in enumerate(epochs)]
    if not epochs or epochs[0] > 0:
        starts.insert(0, (-1, 0))
    ends = [k for _, k in starts[1:]] + [steps]
    return [(e, k0, k1) for (e, k0), k1 in zip(starts, ends, strict=True)]


def centralised_ekf(
    params: TrackerParams,
    prior_mean: FloatArray,
    prior_covariance: FloatArray,
    epoch_steps: IntArray,
    ranges_m: FloatArray,
    tracker_position_ned_m: FloatArray,
    steps: int,
) -> tuple[FloatArray, FloatArray]:
    """Replay a centralised EKF over a run's ranges, at every step k = 0 … steps − 1 of the run.

    Between two measurement epochs the filter only predicts, so the samples in between are
    predicted from the last correction in one go (:func:`_propagated`) and the next correction
    starts from one prediction over the whole gap (:func:`dekf.predict` with F, Q of the gap:
    the same numbers as the run's step-by-step predictions, to rounding).

    Parameters
    ----------
    params:
        The run's tracker parameters (F, Q, σ, model, robust method).
    prior_mean, prior_covariance:
        ``x̂_{0|-1}`` (..., M, n) and ``P_{0|-1}`` (..., M, n, n), the run's prior.
    epoch_steps:
        (E,) the steps k at which ranges were measured, increasing.
    ranges_m:
        (..., E, N, M) the ranges tracker i measured at each epoch (NaN = none).
    tracker_position_ned_m:
        (..., E, N, 3) tracker i's position at each epoch (where it measured).
    steps:
        T, the run's number of samples.

    Returns
    -------
    Positions of x̂_{k|k} (..., T, M, 3) [NED m] and tr P_pos,k|k (..., T, M) [m²].
    """
    ranges = np.asarray(ranges_m, dtype=np.float64)
    if np.isinf(ranges).any():
        raise ValueError("ranges_m contains Inf (use NaN for a missing range)")
    positions = as_finite("tracker_position_ned_m", tracker_position_ned_m)
    epochs = _check_epochs(epoch_steps, ranges.shape[-3], steps)
    batch = ranges.shape[:-3]
    mean = np.broadcast_to(as_finite("prior_mean", prior_mean), (*batch, *prior_mean.shape[-2:]))
    cov = np.broadcast_to(
        as_finite("prior_covariance", prior_covariance), (*batch, *prior_covariance.shape[-3:])
    )
    m = mean.shape[-2]
    out_pos = np.empty((steps, *batch, m, 3))  # time-major while filling: contiguous blocks
    out_var = np.empty((steps, *batch, m))
    k_prev = 0
    for e, k0, k1 in _segments(epochs, steps):
        if k0 > k_prev:  # predict over the gap, then correct with the epoch's ranges
            mean, cov = dekf.predict(mean, cov, *_jump(params, k0 - k_prev))
        if e >= 0:
            mean, cov = centralised_correct(
                params, mean, cov, ranges[..., e, :, :], positions[..., e, :, :]
            )
        k_prev = k0
        tau = np.arange(k1 - k0, dtype=np.float64) * params.dt_s
        out_pos[k0:k1], out_var[k0:k1] = _propagated(params, mean, cov, tau)
    return np.moveaxis(out_pos, 0, -3), np.moveaxis(out_var, 0, -2)


def range_information(
    model: TargetModel,
    true_state: FloatArray,
    tracker_position_ned_m: FloatArray,
    weight: FloatArray,
    range_sigma_m: float,
) -> FloatArray:
    """Σᵢ wᵢ Hᵢᵀ Hᵢ / σ² (..., M, n, n), Hᵢ = ∂dᵢ/∂q at the TRUE state (eq. 3).

    ``true_state`` (..., M, n); ``tracker_position_ned_m`` (..., N, 3); ``weight`` (..., N, M)
    is 1 where tracker i measured target j and 0 where it did not.
    """
    _, H = model.range_and_jacobian(
        true_state[..., None, :, :], tracker_position_ned_m[..., None, :]
    )
    Hw = H * (np.asarray(weight, dtype=np.float64) / range_sigma_m**2)[..., None]  # (..., N, M, n)
    return np.asarray(np.einsum("...imp,...imq->...mpq", Hw, H), dtype=np.float64)


def pcrb_covariance_step(
    predicted_bound: FloatArray, measurement_information: FloatArray | None
) -> FloatArray:
    """The bound after step k's measurements: ``(J_{k|k-1} + Σ Hᵀ R⁻¹ H)⁻¹``.

    ``predicted_bound`` = J_{k|k-1}⁻¹ = F J_{k-1}⁻¹ Fᵀ + Q (..., n, n); None = no measurement.
    """
    if measurement_information is None:
        return predicted_bound
    return dekf.inverse_spd(dekf.inverse_spd(predicted_bound) + measurement_information)


def pcrb_information_literal(
    information: FloatArray, F: FloatArray, Q: FloatArray, measurement_information: FloatArray
) -> FloatArray:
    """Tichavský's recursion as written, ``J_{k+1} = D²² − D²¹ (J_k + D¹¹)⁻¹ D¹²`` (for tests).

    D¹¹ = Fᵀ Q⁻¹ F, D¹² = −Fᵀ Q⁻¹, D²¹ = −Q⁻¹ F, D²² = Q⁻¹ + ``measurement_information``.
    """
    W = np.linalg.inv(Q)
    d11 = F.T @ W @ F
    d12 = -F.T @ W
    d21 = -W @ F
    d22 = W + measurement_information
    return dekf.symmetrize(d22 - d21 @ np.linalg.inv(information + d11) @ d12)


def pcrb_position_variance(
    params: TrackerParams,
    prior_covariance: FloatArray,
    epoch_steps: IntArray,
    true_state: FloatArray,
    measured: FloatArray,
    tracker_position_ned_m: FloatArray,
    steps: int,
) -> FloatArray:
    """PCRB of each target's position along a flown run: tr of the position block of J_{k|k}⁻¹.

    Parameters
    ----------
    params:
        The run's tracker parameters (F, Q, σ, model).
    prior_covariance:
        P_0 (..., M, n, n): J_0 = P_0⁻¹.
    epoch_steps:
        (E,) the steps k at which ranges were measured, increasing.
    true_state:
        (..., E, M, n) the targets' true states at the epochs (:func:`consistency.true_state`).
    measured:
        (..., E, N, M) 1 where tracker i measured target j at that epoch, else 0.
    tracker_position_ned_m:
        (..., E, N, 3).
    steps:
        T, the run's number of samples.

    Returns
    -------
    (..., T, M) the bound on E‖q̂ − q‖² of each target's position [m²] after step k's ranges.
    """
    truth = as_finite("true_state", true_state)
    positions = as_finite("tracker_position_ned_m", tracker_position_ned_m)
    weight = as_finite("measured", measured)
    epochs = _check_epochs(epoch_steps, truth.shape[-3], steps)
    batch = truth.shape[:-3]
    bound = np.broadcast_to(
        as_finite("prior_covariance", prior_covariance), (*batch, *prior_covariance.shape[-3:])
    )
    out = np.empty((steps, *batch, truth.shape[-2]))
    zero_mean = np.zeros(bound.shape[:-1])
    k_prev = 0
    for e, k0, k1 in _segments(epochs, steps):
        if k0 > k_prev:  # J_{k|k-1}⁻¹ = F J⁻¹ Fᵀ + Q over the gap (no ranges in between)
            _, bound = dekf.predict(zero_mean, bound, *_jump(params, k0 - k_prev))
        if e >= 0:
            info = range_information(
                params.model,
                truth[..., e, :, :],
                positions[..., e, :, :],
                weight[..., e, :, :],
                params.range_sigma_m,
            )
            bound = pcrb_covariance_step(bound, info)
        k_prev = k0
        tau = np.arange(k1 - k0, dtype=np.float64) * params.dt_s
        _, out[k0:k1] = _propagated(params, zero_mean, bound, tau)
    return np.moveaxis(out, 0, -2)
