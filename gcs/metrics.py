"""Run metrics of the closed loop (docs/design.md §6 ``metrics.json``; the definitions are in
docs/results/estimation.md).

Pure: numpy only, no clocks or I/O except :func:`write_time_series_csv`, which writes the
file it is given. Every metric is a function of one :class:`RunData`, the arrays a run leaves
behind (S seeds, T samples, N trackers, M targets), so the batch runner and a later ``report``
command that rebuilds the same arrays from recorded runs give the same numbers.

Conventions
-----------
- Frames: fleet NED [m]; angles [rad]; fleet time ``t_s`` [s].
- The analysis horizon is 200 s (Section IV): windowed metrics use ``t <= 200 s``, and the
  "final" sample is the last one at or before 200 s. A shorter run uses what exists: the
  windows are clipped to its samples, and a window with no sample (a run shorter than 50 s)
  gives ``None``. ``max_surge_mps`` and ``min_separation_m`` use every sample of the run.
- Window edges compare with a tolerance of 1e-6 s, so ``t = k·Δt`` rounding (49.99999…) does
  not drop the sample at 50 s.
- ``q̂₁ − q₁`` is the estimated minus the true target position; errors are pooled over seeds,
  trackers and targets as the issue defines them.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from estimator.core.consistency import consistency_summary
from estimator.core.types import BoolArray, FloatArray, as_finite

__all__ = [
    "DIVERGENCE_THRESHOLD_M",
    "HORIZON_S",
    "WINDOW_START_S",
    "RunData",
    "centralised_rmse_series",
    "compute_run_metrics",
    "horizontal_rmse_series",
    "metrics_document",
    "path_error_m",
    "pcrb_series",
    "phase_deviation_rad",
    "rmse_series",
    "time_series_header",
    "write_time_series_csv",
]

HORIZON_S = 200.0
WINDOW_START_S = 50.0
DIVERGENCE_THRESHOLD_M = 100.0
_TIME_TOL_S = 1e-6

# (field name, expected shape as symbols); "S", "T", "N", "M" are fixed by the arrays.
_ARRAY_SHAPES: tuple[tuple[str, tuple[str | int, ...]], ...] = (
    ("target_position_ned_m", ("S", "T", "M", 3)),
    ("target_velocity_ned_mps", ("S", "T", "M", 3)),
    ("tracker_position_ned_m", ("S", "T", "N", 3)),
    ("tracker_attitude_rad", ("S", "T", "N", 3)),
    ("control_u", ("S", "T", "N", 4)),
    ("estimate_position_ned_m", ("S", "T", "N", "M", 3)),
    ("estimate_velocity_ned_mps", ("S", "T", "N", "M", 3)),
    ("sigma_position_m", ("S", "T", "N", "M")),
    ("reference_point_ned_m", ("S", "T", "N", 3)),
    ("centre_ned_m", ("S", "T", "N", 3)),
    ("radius_m", ("S", "T", "N")),
    ("gamma_rad", ("S", "T", "N")),
    ("slot_rad", ("S", "T", "N")),
)


#: Optional (S, T, N, M) arrays; NaN allowed (no range at that sample).
_OPTIONAL_SNM = ("nees_position", "nees_state", "nis", "range_weight", "range_m")
#: Optional arrays of the bounds replay (:mod:`gcs.bounds_report`), finite.
_OPTIONAL_BOUNDS: tuple[tuple[str, tuple[str | int, ...]], ...] = (
    ("centralised_position_ned_m", ("S", "T", "M", 3)),
    ("pcrb_position_variance_m2", ("S", "T", "M")),
)


@dataclass(frozen=True, slots=True, kw_only=True)
class RunData:
    """Everything one configuration's run (all its seeds) leaves behind, sampled every Δt.

    Shapes use S seeds, T samples, N trackers, M targets. Arrays are stored as float64 and
    must be finite.

    Attributes
    ----------
    case, target_model, vehicle_model, initial_state : str
        The configuration's labels, copied to ``metrics.json`` (design §6).
    trackers, seeds : int
        N and S; must match the arrays.
    t_s : (T,)
        Fleet time of each sample [s], strictly increasing.
    target_position_ned_m, target_velocity_ned_mps : (S, T, M, 3)
        True vessel states (NED, m and m/s).
    tracker_position_ned_m : (S, T, N, 3)
        Tracker positions (NED, m).
    tracker_attitude_rad : (S, T, N, 3)
        ZYX Euler angles [φ, θ, ψ] (rad).
    control_u : (S, T, N, 4)
        Applied (saturated) input [v (m/s), p, q, r (rad/s)], eq. (1).
    estimate_position_ned_m, estimate_velocity_ned_mps : (S, T, N, M, 3)
        Each tracker's DEKF estimate q̂₁, q̂₂ of each target (NED).
    sigma_position_m : (S, T, N, M)
        √tr(P_pos) of each estimate (m).
    reference_point_ned_m : (S, T, N, 3)
        Reference point p_d of eq. (9)–(10) each tracker steers to (NED, m).
    centre_ned_m : (S, T, N, 3), radius_m : (S, T, N)
        The circle each tracker flies, eqs. (7)–(8) (NED, m).
    gamma_rad, slot_rad : (S, T, N)
        Unwrapped path parameter γ and phase slot γ₀ (rad).
    u_min, u_max : (4,)
        Input saturation limits, same order as ``control_u``.
    nees_position, nees_state : (S, T, N, M), optional
        NEES of each fused estimate x̂_{k|k} against the truth, position and full state.
    nis : (S, T, N, M), optional
        NIS ν²/S of each range before its correction; NaN where no range was measured.
    range_weight : (S, T, N, M), optional
        Robust weight w of each range (1 = used, 0 = gated); NaN where none was measured.
    range_m : (S, T, N, M), optional
        The range tracker i measured to target j at sample k (m); NaN where none.
    centralised_position_ned_m : (S, T, M, 3), optional
        A centralised EKF's estimate x̂_{k|k} given every tracker's ranges (NED, m).
    pcrb_position_variance_m2 : (S, T, M), optional
        Posterior Cramér–Rao bound on E‖q̂₁ − q₁‖² along the flown run (m²).
    label : str
        Non-default estimation options ("" for none), appended to file names.
    """

    case: str
    trackers: int
    target_model: str
    vehicle_model: str
    initial_state: str
    seeds: int
    t_s: FloatArray
    target_position_ned_m: FloatArray
    target_velocity_ned_mps: FloatArray
    tracker_position_ned_m: FloatArray
    tracker_attitude_rad: FloatArray
    control_u: FloatArray
    estimate_position_ned_m: FloatArray
    estimate_velocity_ned_mps: FloatArray
    sigma_position_m: FloatArray
    reference_point_ned_m: FloatArray
    centre_ned_m: FloatArray
    radius_m: FloatArray
    gamma_rad: FloatArray
    slot_rad: FloatArray
    u_min: FloatArray
    u_max: FloatArray
    nees_position: FloatArray | None = None
    nees_state: FloatArray | None = None
    nis: FloatArray | None = None
    range_weight: FloatArray | None = None
    range_m: FloatArray | None = None
    centralised_position_ned_m: FloatArray | None = None
    pcrb_position_variance_m2: FloatArray | None = None
    label: str = ""

    def __post_init__(self) -> None:
        for name in ("case", "target_model", "vehicle_model", "initial_state"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ValueError(f"{name} must be a non-empty string, got {value!r}")
        for name in ("trackers", "seeds"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")

        # Frozen: store the float64 views through object.__setattr__.
        for name in ("t_s", "u_min", "u_max", *(n for n, _ in _ARRAY_SHAPES)):
            object.__setattr__(self, name, as_finite(name, getattr(self, name)))

        if self.t_s.ndim != 1 or self.t_s.shape[0] < 1:
            raise ValueError(f"t_s must have shape (T,) with T >= 1, got {self.t_s.shape}")
        if self.t_s.shape[0] > 1 and not np.all(np.diff(self.t_s) > 0.0):
            raise ValueError("t_s must be strictly increasing")
        for name in ("u_min", "u_max"):
            shape = getattr(self, name).shape
            if shape != (4,):
                raise ValueError(f"{name} must have shape (4,), got {shape}")
        if np.any(self.u_min > self.u_max):
            raise ValueError("u_min must not exceed u_max")

        target = self.target_position_ned_m
        if target.ndim != 4:
            raise ValueError(
                f"target_position_ned_m must have shape (S, T, M, 3), got {target.shape}"
            )
        sizes: dict[str | int, int] = {
            "S": self.seeds,
            "T": self.t_s.shape[0],
            "N": self.trackers,
            "M": target.shape[2],
        }
        if sizes["M"] < 1:
            raise ValueError("target_position_ned_m must hold at least one target (M >= 1)")
        for name, symbols in _ARRAY_SHAPES:
            expected = tuple(sizes[s] if isinstance(s, str) else s for s in symbols)
            shape = getattr(self, name).shape
            if shape != expected:
                labels = ", ".join(str(s) for s in symbols)
                raise ValueError(
                    f"{name} must have shape ({labels}) = {expected} "
                    f"(S = seeds, T = len(t_s), N = trackers, M = targets), got {shape}"
                )
        expected_snm = (sizes["S"], sizes["T"], sizes["N"], sizes["M"])
        for name in _OPTIONAL_SNM:
            value = getattr(self, name)
            if value is None:
                continue
            array = np.asarray(value, dtype=np.float64)
            if array.shape != expected_snm:
                raise ValueError(f"{name} must have shape (S, T, N, M), got {array.shape}")
            object.__setattr__(self, name, array)
        for name, symbols in _OPTIONAL_BOUNDS:
            if getattr(self, name) is None:
                continue
            array = as_finite(name, getattr(self, name))
            expected = tuple(sizes[s] if isinstance(s, str) else s for s in symbols)
            if array.shape != expected:
                labels = ", ".join(str(s) for s in symbols)
                raise ValueError(f"{name} must have shape ({labels}), got {array.shape}")
            object.__setattr__(self, name, array)

    @property
    def targets(self) -> int:
        """Number of targets M."""
        return int(self.target_position_ned_m.shape[2])


# ----------------------------------------------------------------------------------------------
# Series and per-sample quantities


def _estimate_error_ned_m(run: RunData) -> FloatArray:
    """q̂₁ − q₁ per (seed, sample, tracker, target), shape (S, T, N, M, 3) [m]."""
    truth = run.target_position_ned_m[:, :, np.newaxis, :, :]
    return np.asarray(run.estimate_position_ned_m - truth, dtype=np.float64)


def _squared_error_m2(run: RunData, *, horizontal: bool) -> FloatArray:
    """‖q̂₁ − q₁‖² (3-D or north/east only), shape (S, T, N, M) [m²]."""
    error = _estimate_error_ned_m(run)
    if horizontal:
        error = error[..., :2]
    return np.asarray(np.sum(error * error, axis=-1), dtype=np.float64)


def rmse_series(run: RunData) -> FloatArray:
    """Average estimation error RMSE(t) in 3-D (the paper's Fig. 5–6).

    ``RMSE(t) = sqrt(mean_{seeds, trackers, targets} ‖q̂₁ − q₁‖²)`` at every sample.

    Parameters
    ----------
    run : RunData

    Returns
    -------
    FloatArray, shape (T,)
        RMSE at each sample of ``run.t_s`` [m].
    """
    return np.asarray(
        np.sqrt(np.mean(_squared_error_m2(run, horizontal=False), axis=(0, 2, 3))),
        dtype=np.float64,
    )


def horizontal_rmse_series(run: RunData) -> FloatArray:
    """RMSE(t) as :func:`rmse_series`, on the north/east components only, shape (T,) [m]."""
    return np.asarray(
        np.sqrt(np.mean(_squared_error_m2(run, horizontal=True), axis=(0, 2, 3))),
        dtype=np.float64,
    )


def path_error_m(run: RunData) -> FloatArray:
    """Distance from each tracker to its reference point p_d (eq. 15), shape (S, T, N) [m]."""
    offset = run.tracker_position_ned_m - run.reference_point_ned_m
    return np.asarray(np.sqrt(np.sum(offset * offset, axis=-1)), dtype=np.float64)


def _wrap_rad(angle_rad: FloatArray) -> FloatArray:
    """Wrap to (−π, π] with atan2(sin, cos) (design §3: only phase errors wrap)."""
    return np.asarray(np.arctan2(np.sin(angle_rad), np.cos(angle_rad)), dtype=np.float64)


def phase_deviation_rad(run: RunData) -> FloatArray:
    """Deviation of adjacent trackers' phase differences from their slots' differences.

    Trackers are ordered by slot rank at each (seed, sample): slot 0 first, then −spacing,
    −2·spacing, … (the order of ``(−slot) mod 2π``). The phase of tracker i is γ_i + γ₀_i
    (eq. 9), and for the rank-adjacent pair (a, b) = (rank r, rank r + 1)

    ``deviation = wrap((γ_a + γ₀_a) − (γ_b + γ₀_b) − (γ₀_a − γ₀_b))``,

    which is zero when the formation holds its slots (eqs. 11–13 drive γ_a − γ_b to 0).

    Parameters
    ----------
    run : RunData

    Returns
    -------
    FloatArray, shape (S, T, N − 1)
        Signed deviation in (−π, π] [rad]; empty last axis for N = 1.
    """
    order = np.argsort(np.mod(-run.slot_rad, 2.0 * np.pi), axis=-1, kind="stable")
    gamma = np.take_along_axis(run.gamma_rad, order, axis=-1)
    slot = np.take_along_axis(run.slot_rad, order, axis=-1)
    phase = gamma + slot
    phase_difference = phase[..., :-1] - phase[..., 1:]
    slot_difference = slot[..., :-1] - slot[..., 1:]
    return _wrap_rad(phase_difference - slot_difference)


def _targets_inside(run: RunData) -> BoolArray:
    """Every true vessel horizontally inside the tracker's circle, shape (S, T, N)."""
    centre = run.centre_ned_m[:, :, :, np.newaxis, :2]  # (S, T, N, 1, 2)
    target = run.target_position_ned_m[:, :, np.newaxis, :, :2]  # (S, T, 1, M, 2)
    distance = np.hypot(target[..., 0] - centre[..., 0], target[..., 1] - centre[..., 1])
    inside = distance <= run.radius_m[..., np.newaxis]
    return np.asarray(np.all(inside, axis=-1), dtype=np.bool_)


def _min_separation_m(run: RunData) -> float | None:
    """Smallest 3-D distance between two trackers over all samples and seeds [m]."""
    n = run.trackers
    if n < 2:
        return None
    i, j = np.triu_indices(n, k=1)
    offset = run.tracker_position_ned_m[:, :, i, :] - run.tracker_position_ned_m[:, :, j, :]
    return float(np.sqrt(np.min(np.sum(offset * offset, axis=-1))))


# ----------------------------------------------------------------------------------------------
# Scalar metrics


def _masks(t_s: FloatArray) -> tuple[BoolArray, BoolArray, int]:
    """(t <= 200 s, 50 <= t <= 200 s, index of the final sample <= 200 s)."""
    horizon = t_s <= HORIZON_S + _TIME_TOL_S
    if not np.any(horizon):
        raise ValueError(f"the run has no sample at or before {HORIZON_S} s (t_s[0] = {t_s[0]})")
    window = horizon & (t_s >= WINDOW_START_S - _TIME_TOL_S)
    final = int(np.flatnonzero(horizon)[-1])
    return horizon, window, final


def _mean_or_none(values: FloatArray) -> float | None:
    return float(np.mean(values)) if values.size else None


def compute_run_metrics(run: RunData) -> dict[str, Any]:
    """One ``runs[]`` entry of ``metrics.json`` (design §6), as docs/results/estimation.md
    defines it.

    - ``position_rmse_m.t50_200`` / ``t0_200``: mean of RMSE(t) (:func:`rmse_series`) over
      50 ≤ t ≤ 200 s / over t ≤ 200 s; ``t50_200_p05`` / ``t50_200_p95``: 5th / 95th
      percentiles (linear interpolation) over seeds of each seed's own t50_200, whose RMSE(t)
      pools that seed's trackers and targets.
    - ``horizontal_rmse_m.t50_200``: the same as t50_200 on north/east only.
    - ``final_position_rmse_m``: RMSE at the last sample ≤ 200 s.
    - ``diverged_runs``: seeds whose mean error (mean over trackers and targets of ‖q̂₁ − q₁‖)
      at that final sample exceeds 100 m.
    - ``path_error_m.t50_200``: mean distance tracker ↔ p_d over seeds, trackers and samples
      with 50 ≤ t ≤ 200 s.
    - ``targets_inside_fraction``: share of (seed, tracker, sample) with 50 ≤ t ≤ 200 s in
      which every true vessel is horizontally within (≤) that tracker's radius of its centre.
    - ``phase_error_deg.t50_200``: mean |:func:`phase_deviation_rad`| over seeds, adjacent
      pairs and samples with 50 ≤ t ≤ 200 s, in degrees; ``None`` for N = 1.
    - ``max_surge_mps``: largest applied v; ``min_separation_m``: smallest 3-D distance between
      two trackers (``None`` for N = 1) — both over every sample of the run.
    - ``bounds`` (runs with the bounds replay, :mod:`gcs.bounds_report`): the distributed
      filter's t50_200 beside a centralised EKF's (every tracker's ranges) and the PCRB's
      (:func:`centralised_rmse_series`, :func:`pcrb_series`, same window and averaging), and
      their ratios.

    Windowed values with no sample in their window are ``None``.

    Parameters
    ----------
    run : RunData

    Returns
    -------
    dict
        JSON-serialisable (plain ``float``, ``int``, ``str`` and ``None``).

    Raises
    ------
    ValueError
        If the run has no sample at or before 200 s.
    """
    horizon, window, final = _masks(run.t_s)

    squared = _squared_error_m2(run, horizontal=False)  # (S, T, N, M)
    rmse = np.sqrt(np.mean(squared, axis=(0, 2, 3)))
    horizontal_rmse = horizontal_rmse_series(run)
    per_seed_rmse = np.sqrt(np.mean(squared[:, window], axis=(2, 3)))  # (S, T_window)
    if per_seed_rmse.shape[1]:
        per_seed_t50_200 = np.mean(per_seed_rmse, axis=1)
        p05: float | None = float(np.percentile(per_seed_t50_200, 5.0))
        p95: float | None = float(np.percentile(per_seed_t50_200, 95.0))
    else:
        p05 = p95 = None

    final_mean_error = np.mean(np.sqrt(squared[:, final]), axis=(1, 2))  # (S,)
    diverged = int(np.count_nonzero(final_mean_error > DIVERGENCE_THRESHOLD_M))

    path_window = path_error_m(run)[:, window]
    inside_window = _targets_inside(run)[:, window]
    phase_error: float | None = None
    if run.trackers > 1:
        deviation = phase_deviation_rad(run)[:, window]
        mean_deviation = _mean_or_none(np.abs(deviation))
        phase_error = None if mean_deviation is None else math.degrees(mean_deviation)

    return {
        "case": run.case,
        "trackers": int(run.trackers),
        "target_model": run.target_model,
        "vehicle_model": run.vehicle_model,
        "initial_state": run.initial_state,
        "seeds": int(run.seeds),
        "position_rmse_m": {
            "t50_200": _mean_or_none(rmse[window]),
            "t0_200": float(np.mean(rmse[horizon])),
            "t50_200_p05": p05,
            "t50_200_p95": p95,
        },
        "horizontal_rmse_m": {"t50_200": _mean_or_none(horizontal_rmse[window])},
        "final_position_rmse_m": float(rmse[final]),
        "diverged_runs": diverged,
        "path_error_m": {"t50_200": _mean_or_none(path_window)},
        "targets_inside_fraction": (float(np.mean(inside_window)) if inside_window.size else None),
        "phase_error_deg": {"t50_200": phase_error},
        "max_surge_mps": float(np.max(run.control_u[..., 0])),
        "min_separation_m": _min_separation_m(run),
        "radius_m": {"t50_200": _mean_or_none(run.radius_m[:, window])},
        "options": run.label,
        **_consistency_metrics(run, window),
        **_bounds_metrics(run, rmse, window),
    }


def centralised_rmse_series(run: RunData) -> FloatArray:
    """RMSE(t) of the centralised EKF (pooled over seeds and targets), shape (T,) [m]."""
    if run.centralised_position_ned_m is None:
        raise ValueError("the run has no centralised EKF replay")
    error = run.centralised_position_ned_m - run.target_position_ned_m
    return np.asarray(np.sqrt(np.mean(np.sum(error * error, axis=-1), axis=(0, 2))))


def pcrb_series(run: RunData) -> FloatArray:
    """PCRB(t) on the position RMSE: sqrt(mean over seeds and targets of tr J⁻¹_pos), (T,) [m]."""
    if run.pcrb_position_variance_m2 is None:
        raise ValueError("the run has no PCRB")
    return np.asarray(np.sqrt(np.mean(run.pcrb_position_variance_m2, axis=(0, 2))))


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b <= 0 else a / b


def _bounds_metrics(run: RunData, rmse: FloatArray, window: BoolArray) -> dict[str, Any]:
    """``bounds``: the distributed filter beside a centralised EKF and the PCRB (t ∈ [50, 200] s).

    Each is the mean over the window of its RMS over seeds (trackers) and targets at each sample,
    as ``position_rmse_m.t50_200``; absent when the run carries no bounds replay.
    """
    if run.centralised_position_ned_m is None or run.pcrb_position_variance_m2 is None:
        return {}
    distributed = _mean_or_none(rmse[window])
    centralised = _mean_or_none(centralised_rmse_series(run)[window])
    bound = _mean_or_none(pcrb_series(run)[window])
    return {
        "bounds": {
            "window_s": [WINDOW_START_S, HORIZON_S],
            "distributed_rmse_m": distributed,
            "centralised_rmse_m": centralised,
            "pcrb_m": bound,
            "distributed_over_centralised": _ratio(distributed, centralised),
            "centralised_over_pcrb": _ratio(centralised, bound),
            "distributed_over_pcrb": _ratio(distributed, bound),
        }
    }


def position_dof(run: RunData) -> int:
    """Degrees of freedom of the position NEES: 2 (surface model) or 3."""
    return 2 if run.target_model == "surface" else 3


def _consistency_metrics(run: RunData, window: BoolArray) -> dict[str, Any]:
    """``consistency`` (NEES/NIS over 50–200 s) and ``ranges`` (counts over the whole run).

    Each summary (:func:`estimator.core.consistency.consistency_summary`) averages over seeds
    first: ``mean`` is the mean of the seed-averaged values over samples, trackers and targets
    in the window; ``band`` is the 95 % χ² band of an average over S seeds; ``outside_fraction``
    the share of (sample, tracker, target) whose seed average lies outside it. NIS uses the
    ranges' epochs only.
    """
    out: dict[str, Any] = {}
    if run.nees_position is not None and run.nees_state is not None:
        d = position_dof(run)
        nis = None if run.nis is None else consistency_summary(run.nis[:, window], 1)
        out["consistency"] = {
            "window_s": [WINDOW_START_S, HORIZON_S],
            "nees_position": consistency_summary(run.nees_position[:, window], d),
            "nees_state": consistency_summary(run.nees_state[:, window], 2 * d),
            "nis": nis,
        }
    if run.range_weight is not None:
        w = run.range_weight
        present = np.isfinite(w)
        out["ranges"] = {
            "measured": int(np.count_nonzero(present)),
            "gated": int(np.count_nonzero(present & (np.where(present, w, 1.0) <= 0.0))),
            "down_weighted": int(np.count_nonzero(present & (np.where(present, w, 1.0) < 1.0))),
        }
    return out


def nees_series(run: RunData, which: str = "position") -> FloatArray:
    """Seed-averaged NEES at each sample, then averaged over trackers and targets, (T,)."""
    values = run.nees_position if which == "position" else run.nees_state
    if values is None:
        raise ValueError("the run has no NEES")
    return np.asarray(np.mean(values, axis=(0, 2, 3)), dtype=np.float64)


def metrics_document(
    runs: Sequence[dict[str, Any]], wall_s: float, parameters: dict[str, Any]
) -> dict[str, Any]:
    """The whole ``metrics.json`` (design §6): ``{"runs", "wall_s", "parameters"}``.

    Parameters
    ----------
    runs : sequence of dict
        :func:`compute_run_metrics` outputs, in run order.
    wall_s : float
        Simulation wall time [s], figure-making excluded.
    parameters : dict
        The parameter values used (JSON-serialisable), an added key the design allows.
    """
    return {"runs": list(runs), "wall_s": float(wall_s), "parameters": parameters}


# ----------------------------------------------------------------------------------------------
# CSV time series (imperative: writes the file it is given)


def time_series_header(trackers: int, targets: int) -> list[str]:
    """Column names of :func:`write_time_series_csv` (1-based tracker/target numbers)."""
    header = ["t_s"]
    for i in range(1, trackers + 1):
        p = f"tracker{i}_"
        header += [f"{p}north_m", f"{p}east_m", f"{p}down_m"]
        header += [f"{p}roll_rad", f"{p}pitch_rad", f"{p}yaw_rad"]
        header += [f"{p}v_mps", f"{p}p_rad_s", f"{p}q_rad_s", f"{p}r_rad_s"]
        header += [f"{p}gamma_rad", f"{p}radius_m", f"{p}path_error_m"]
    for j in range(1, targets + 1):
        header += [f"target{j}_north_m", f"target{j}_east_m", f"target{j}_down_m"]
    for i in range(1, trackers + 1):
        for j in range(1, targets + 1):
            p = f"tracker{i}_target{j}_estimate_"
            header += [f"{p}north_m", f"{p}east_m", f"{p}down_m", f"{p}sigma_m"]
    return header


def write_time_series_csv(run: RunData, seed_index: int, path: str | Path) -> Path:
    """Write one seed's time series as CSV, one row per sample.

    Columns (see :func:`time_series_header`): ``t_s``; per tracker i its NED position, Euler
    angles, applied input v, p, q, r, γ, radius and path error; per target j its true NED
    position; per (tracker i, target j) the estimated NED position and σ. Floats are written
    with ``repr`` so they parse back exactly.

    Parameters
    ----------
    run : RunData
    seed_index : int
        0-based index into the run's seeds.
    path : str or Path
        Output file; its parent folder must exist.

    Returns
    -------
    Path
        ``path``.
    """
    if isinstance(seed_index, bool) or not 0 <= int(seed_index) < run.seeds:
        raise ValueError(f"seed_index must be in [0, {run.seeds}), got {seed_index!r}")
    s = int(seed_index)
    n_samples = run.t_s.shape[0]
    per_tracker = np.concatenate(
        [
            run.tracker_position_ned_m[s],
            run.tracker_attitude_rad[s],
            run.control_u[s],
            run.gamma_rad[s][..., np.newaxis],
            run.radius_m[s][..., np.newaxis],
            path_error_m(run)[s][..., np.newaxis],
        ],
        axis=-1,
    )  # (T, N, 13)
    estimates = np.concatenate(
        [run.estimate_position_ned_m[s], run.sigma_position_m[s][..., np.newaxis]], axis=-1
    )  # (T, N, M, 4)
    table = np.concatenate(
        [
            run.t_s[:, np.newaxis],
            per_tracker.reshape(n_samples, -1),
            run.target_position_ned_m[s].reshape(n_samples, -1),
            estimates.reshape(n_samples, -1),
        ],
        axis=1,
    )
    out = Path(path)
    with out.open("w", newline="", encoding="utf-8") as handle:
        csv.writer(handle).writerow(time_series_header(run.trackers, run.targets))
        # The rows as csv.writer writes them (a float's repr needs no quoting), joined directly:
        # the same bytes in about half the time.
        handle.writelines(",".join(map(repr, row)) + "\r\n" for row in table.tolist())
    return out
