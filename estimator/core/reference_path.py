"""Reference path (eq. 9), spatio-temporal reference curve (eq. 10) and phase slots, in NED.

The paper writes eq. (9) in (x, y, h) with h up: r(γ) = [r cos(γ+γ₀), r sin(γ+γ₀), r_z]ᵀ.
In the fleet's NED frame (design §2) the third coordinate is down, so

    r(γ) = [r cos(γ+γ₀), r sin(γ+γ₀), −r_z]ᵀ,

and increasing γ runs north → east (clockwise seen from above). The path parameter γ is kept
unwrapped everywhere (design §3); only phase *errors* are wrapped, with atan2(sin, cos).

Phase slots γ₀ (paper, after eq. 10): γ₀^[i₁] − γ₀^[i₂] = π/2 for N = 2 and 2π/N for N ≥ 3 for
adjacent trackers. Here the trackers are ordered by the rank of their sysid among the live
trackers and γ₀ = −rank·spacing, so that rank r and r + 1 differ by +spacing as written.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from estimator.core.types import FloatArray, as_finite

__all__ = [
    "path_offset",
    "path_tangent",
    "phase_errors_rad",
    "phase_slots",
    "rank_among_live",
    "reference_point",
    "slot_spacing_rad",
    "wrap_angle",
]


def _radius(radius_m: npt.ArrayLike) -> FloatArray:
    radius = as_finite("radius_m", radius_m)
    if (radius < 0.0).any():
        raise ValueError("radius_m must be >= 0")
    return radius


def path_offset(
    gamma_rad: npt.ArrayLike, slot_rad: npt.ArrayLike, radius_m: npt.ArrayLike, r_z_m: float
) -> FloatArray:
    """Path point relative to the focal point, eq. (9) in NED.

    r(γ) = [r cos(γ+γ₀), r sin(γ+γ₀), −r_z]ᵀ.

    Parameters
    ----------
    gamma_rad : array_like, shape (...)
        Path parameter γ [rad], unwrapped.
    slot_rad : array_like, shape (...)
        Phase slot γ₀ [rad] (see :func:`phase_slots`).
    radius_m : array_like, shape (...)
        Circle radius r [m] (eq. 8), >= 0.
    r_z_m : float
        Height r_z of the path above the targets [m] (paper: 20 m).

    Returns
    -------
    FloatArray, shape (..., 3)
        r(γ) in NED [m]; the three inputs are broadcast together.

    Raises
    ------
    NonFiniteInputError
        If an input contains NaN or Inf.
    ValueError
        If a radius is negative.
    """
    gamma = as_finite("gamma_rad", gamma_rad)
    slot = as_finite("slot_rad", slot_rad)
    radius = _radius(radius_m)
    r_z = float(as_finite("r_z_m", r_z_m))
    phase, radius = np.broadcast_arrays(gamma + slot, radius)
    down = np.full(phase.shape, -r_z, dtype=np.float64)
    return np.stack([radius * np.cos(phase), radius * np.sin(phase), down], axis=-1)


def path_tangent(
    gamma_rad: npt.ArrayLike, slot_rad: npt.ArrayLike, radius_m: npt.ArrayLike
) -> FloatArray:
    """Path tangent r′(γ) = ∂r/∂γ of eq. (9) in NED (used by eq. 14).

    r′(γ) = [−r sin(γ+γ₀), r cos(γ+γ₀), 0]ᵀ, with ‖r′(γ)‖ = r; the radius is treated as
    constant in γ.

    Parameters
    ----------
    gamma_rad, slot_rad, radius_m : array_like, shape (...)
        As in :func:`path_offset`.

    Returns
    -------
    FloatArray, shape (..., 3)
        r′(γ) in NED [m/rad].

    Raises
    ------
    NonFiniteInputError
        If an input contains NaN or Inf.
    ValueError
        If a radius is negative.
    """
    gamma = as_finite("gamma_rad", gamma_rad)
    slot = as_finite("slot_rad", slot_rad)
    radius = _radius(radius_m)
    phase, radius = np.broadcast_arrays(gamma + slot, radius)
    zero = np.zeros(phase.shape, dtype=np.float64)
    return np.stack([-radius * np.sin(phase), radius * np.cos(phase), zero], axis=-1)


def reference_point(
    gamma_rad: npt.ArrayLike,
    slot_rad: npt.ArrayLike,
    radius_m: npt.ArrayLike,
    r_z_m: float,
    centre_ned_m: npt.ArrayLike,
) -> FloatArray:
    """Spatio-temporal reference point p_d = r(γ) + q̄, eq. (10) in NED.

    Parameters
    ----------
    gamma_rad, slot_rad, radius_m : array_like, shape (...)
        As in :func:`path_offset`.
    r_z_m : float
        Height of the path above the targets [m].
    centre_ned_m : array_like, shape (..., 3)
        Focal point q̄ (eq. 7) in NED [m].

    Returns
    -------
    FloatArray, shape (..., 3)
        p_d in NED [m].

    Raises
    ------
    NonFiniteInputError
        If an input contains NaN or Inf.
    ValueError
        If a radius is negative or ``centre_ned_m`` is not (..., 3).
    """
    centre = as_finite("centre_ned_m", centre_ned_m)
    if centre.ndim < 1 or centre.shape[-1] != 3:
        raise ValueError(f"centre_ned_m must have shape (..., 3), got {centre.shape}")
    return path_offset(gamma_rad, slot_rad, radius_m, r_z_m) + centre


def slot_spacing_rad(n_live: int) -> float:
    """Phase spacing between adjacent trackers' slots (paper, after eq. 10).

    Parameters
    ----------
    n_live : int
        Number of live trackers N >= 1.

    Returns
    -------
    float
        0 for N = 1, π/2 for N = 2, 2π/N for N >= 3 [rad].

    Raises
    ------
    ValueError
        If ``n_live`` is not an integer >= 1.
    """
    if isinstance(n_live, bool) or not isinstance(n_live, int | np.integer) or n_live < 1:
        raise ValueError(f"n_live must be an integer >= 1, got {n_live!r}")
    n = int(n_live)
    if n == 1:
        return 0.0
    if n == 2:
        return math.pi / 2.0
    return 2.0 * math.pi / n


def phase_slots(ranks: npt.ArrayLike, n_live: int) -> FloatArray:
    """Phase slots γ₀ = −rank · spacing (eq. 9), so that γ₀^[r] − γ₀^[r+1] = +spacing.

    Parameters
    ----------
    ranks : array_like of int, shape (...)
        Rank of each tracker's sysid among the live trackers, in [0, n_live).
    n_live : int
        Number of live trackers N >= 1.

    Returns
    -------
    FloatArray, shape (...)
        γ₀ [rad].

    Raises
    ------
    ValueError
        If a rank is not an integer in [0, n_live) or ``n_live`` is invalid.
    """
    spacing = slot_spacing_rad(n_live)
    rank_array = np.asarray(ranks)
    if rank_array.dtype.kind not in "iu":
        raise ValueError(f"ranks must be integers, got dtype {rank_array.dtype}")
    if np.any(rank_array < 0) or np.any(rank_array >= n_live):
        raise ValueError(f"ranks must lie in [0, {n_live}), got {rank_array}")
    return np.asarray(-rank_array.astype(np.float64) * spacing, dtype=np.float64)


def rank_among_live(sysid: int, live_sysids: Sequence[int]) -> int:
    """Rank (0-based) of ``sysid`` in the sorted set of live sysids.

    Parameters
    ----------
    sysid : int
        This tracker's MAVLink system id.
    live_sysids : sequence of int
        The live trackers' sysids (duplicates ignored), including ``sysid``.

    Returns
    -------
    int
        Number of live sysids smaller than ``sysid``.

    Raises
    ------
    ValueError
        If ``sysid`` is not among ``live_sysids``.
    """
    live = sorted({int(s) for s in live_sysids})
    if int(sysid) not in live:
        raise ValueError(f"sysid {sysid} is not among the live sysids {live}")
    return live.index(int(sysid))


def wrap_angle(angle_rad: npt.ArrayLike) -> FloatArray:
    """Wrap angles to (−π, π] as atan2(sin x, cos x) (phase errors only; γ is never wrapped).

    Parameters
    ----------
    angle_rad : array_like, shape (...)
        Angles [rad].

    Returns
    -------
    FloatArray, shape (...)
        Wrapped angles [rad].

    Raises
    ------
    NonFiniteInputError
        If an input contains NaN or Inf.
    """
    x = as_finite("angle_rad", angle_rad)
    return np.asarray(np.arctan2(np.sin(x), np.cos(x)), dtype=np.float64)


def phase_errors_rad(gamma_rad: npt.ArrayLike, slot_rad: npt.ArrayLike) -> FloatArray:
    """Deviation of adjacent trackers' phase differences from their slot differences.

    For trackers given in rank order along the last axis, pair (r, r+1):
    e = wrap(wrap((γ_r + γ₀_r) − (γ_{r+1} + γ₀_{r+1})) − (γ₀_r − γ₀_{r+1})).
    Used by the metric ``phase_error_deg``; zero when the formation of eqs. (9)–(13) is reached.

    Parameters
    ----------
    gamma_rad : array_like, shape (..., N)
        Unwrapped path parameters γ of the trackers, sorted by rank [rad].
    slot_rad : array_like, shape (..., N)
        Their phase slots γ₀ [rad].

    Returns
    -------
    FloatArray, shape (..., N-1)
        Phase errors in (−π, π] [rad]; empty for N = 1.

    Raises
    ------
    NonFiniteInputError
        If an input contains NaN or Inf.
    ValueError
        If the inputs do not broadcast to (..., N) with N >= 1.
    """
    gamma = as_finite("gamma_rad", gamma_rad)
    slot = as_finite("slot_rad", slot_rad)
    if gamma.ndim < 1 or slot.ndim < 1:
        raise ValueError("gamma_rad and slot_rad must have shape (..., N)")
    gamma, slot = np.broadcast_arrays(gamma, slot)
    if gamma.shape[-1] < 1:
        raise ValueError("gamma_rad and slot_rad need N >= 1 trackers")
    phase = gamma + slot
    actual = wrap_angle(phase[..., :-1] - phase[..., 1:])
    desired = slot[..., :-1] - slot[..., 1:]
    return wrap_angle(actual - desired)
