"""The range sensor, eq. (4): ``y = ‖p − q‖ + w``, ``w ~ N(0, σ²)`` (σ a standard deviation).

Measurements are taken every ``interval_s`` (every ``round(interval / Δt)``-th filter step,
step 0 included), optionally dropped with a fixed probability or beyond a maximum range. A
missing measurement is NaN in the output of :func:`measure_ranges` — here, and only here, NaN
means "no measurement"; it is never a value.

Random numbers: one definition shared by the batch runner and the real-time simulator, so
``--seed K`` draws the same noise in both. :func:`sensor_rngs` gives two independent streams
(noise, dropout). Each measurement epoch, in epoch order, draws exactly
``noise_rng.standard_normal((N, M))`` and ``dropout_rng.random((N, M))`` — both, always, even
when the dropout probability is 0, so the streams never shift — indexed [tracker i = sysid − 1,
target j]. Drawing E epochs at once as ``standard_normal((E, N, M))`` gives the same numbers
(:func:`draw_sensor_epochs`).

Multipath outliers (``outlier_probability`` > 0) use a third stream, :func:`outlier_rng`, so the
noise and dropout streams are the same with and without them: each epoch draws
``random((N, M, 2))`` from it (occurrence, size), and a range with ``draw[..., 0] <
outlier_probability`` reads ``outlier_min_m + (outlier_max_m − outlier_min_m)·draw[..., 1]``
metres long.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import overload

import numpy as np
from numpy.typing import ArrayLike

from estimator.core.types import BoolArray, FloatArray, IntArray, as_finite

__all__ = [
    "RangeSensorParams",
    "draw_outlier_epochs",
    "draw_sensor_epoch",
    "draw_sensor_epochs",
    "is_measurement_step",
    "measure_ranges",
    "measurement_period_steps",
    "outlier_rng",
    "sensor_rngs",
]

# How far interval/Δt may be from an integer (relative).
_PERIOD_TOLERANCE = 1e-9


@dataclass(frozen=True, slots=True, kw_only=True)
class RangeSensorParams:
    """Range sensor parameters (Section IV defaults: σ = 10 m, every 2 s).

    Parameters
    ----------
    sigma_m : float
        Standard deviation of the range noise, m (> 0).
    interval_s : float
        Time between measurements, s (> 0; a multiple of the filter step Δt).
    dropout_probability : float
        Probability that a measurement is missing, in [0, 1).
    max_range_m : float
        True ranges beyond this give no measurement, m (> 0; inf = unlimited).
    outlier_probability : float
        Probability that a measured range is a multipath outlier, in [0, 1).
    outlier_min_m, outlier_max_m : float
        An outlier is the range plus U(min, max) m (0 <= min <= max).
    """

    sigma_m: float = 10.0
    interval_s: float = 2.0
    dropout_probability: float = 0.0
    max_range_m: float = math.inf
    outlier_probability: float = 0.0
    outlier_min_m: float = 50.0
    outlier_max_m: float = 200.0

    def __post_init__(self) -> None:
        for name in ("sigma_m", "interval_s", "dropout_probability", "max_range_m"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool) or math.isnan(value):
                raise ValueError(f"{name} must be a number, got {value!r}")
        if not (math.isfinite(self.sigma_m) and self.sigma_m > 0.0):
            raise ValueError(f"sigma_m must be finite and > 0, got {self.sigma_m!r}")
        if not (math.isfinite(self.interval_s) and self.interval_s > 0.0):
            raise ValueError(f"interval_s must be finite and > 0, got {self.interval_s!r}")
        if not 0.0 <= self.dropout_probability < 1.0:
            raise ValueError(
                f"dropout_probability must be in [0, 1), got {self.dropout_probability!r}"
            )
        if not self.max_range_m > 0.0:
            raise ValueError(f"max_range_m must be > 0, got {self.max_range_m!r}")
        if not 0.0 <= self.outlier_probability < 1.0:
            raise ValueError(
                f"outlier_probability must be in [0, 1), got {self.outlier_probability!r}"
            )
        if not (
            math.isfinite(self.outlier_min_m)
            and math.isfinite(self.outlier_max_m)
            and 0.0 <= self.outlier_min_m <= self.outlier_max_m
        ):
            raise ValueError("outlier_min_m/outlier_max_m must satisfy 0 <= min <= max")


def measurement_period_steps(dt_s: float, interval_s: float) -> int:
    """Filter steps between measurements, ``round(interval / Δt)``.

    Raises
    ------
    ValueError
        If Δt ≤ 0, interval < Δt, or interval / Δt is not an integer (within 1e-9, relative).
    """
    dt = float(as_finite("dt_s", dt_s))
    interval = float(as_finite("interval_s", interval_s))
    if dt <= 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    ratio = interval / dt
    period = round(ratio)
    if interval < dt * (1.0 - _PERIOD_TOLERANCE):
        raise ValueError(f"interval_s ({interval_s}) must be >= dt_s ({dt_s})")
    if abs(ratio - period) > _PERIOD_TOLERANCE * max(1.0, ratio):
        raise ValueError(f"interval_s ({interval_s}) must be an integer multiple of dt_s ({dt_s})")
    return max(int(period), 1)


@overload
def is_measurement_step(k: int, dt_s: float, interval_s: float) -> bool: ...
@overload
def is_measurement_step(k: IntArray, dt_s: float, interval_s: float) -> BoolArray: ...
def is_measurement_step(k: int | IntArray, dt_s: float, interval_s: float) -> bool | BoolArray:
    """Whether filter step ``k`` is a measurement epoch: ``k mod round(interval / Δt) == 0``.

    Parameters
    ----------
    k : int or integer array
        Filter step(s), k = round(t / Δt); k = 0 is an epoch.
    dt_s : float
        Filter step Δt, s.
    interval_s : float
        Measurement interval, s (an integer multiple of Δt, ≥ Δt).

    Returns
    -------
    bool or bool array
    """
    period = measurement_period_steps(dt_s, interval_s)
    if isinstance(k, int | np.integer):
        return int(k) % period == 0
    steps = np.asarray(k)
    if not np.issubdtype(steps.dtype, np.integer):
        raise ValueError(f"k must be an integer or an integer array, got dtype {steps.dtype}")
    result: BoolArray = np.mod(steps, period) == 0
    return result


def sensor_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """The (noise, dropout) generators of run seed ``seed``.

    ``np.random.default_rng([seed, 0])`` and ``np.random.default_rng([seed, 1])``.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.default_rng([int(seed), 0]), np.random.default_rng([int(seed), 1])


def outlier_rng(seed: int) -> np.random.Generator:
    """The multipath-outlier generator of run seed ``seed``: ``default_rng([seed, 3])``."""
    return np.random.default_rng([int(seed), 3])


def draw_outlier_epochs(
    rng: np.random.Generator, n_epochs: int, n_trackers: int, n_targets: int
) -> FloatArray:
    """Outlier draws of ``n_epochs`` epochs, (E, N, M, 2) uniforms [occurrence, size]."""
    return rng.random((n_epochs, n_trackers, n_targets, 2))


def draw_sensor_epoch(
    rngs: tuple[np.random.Generator, np.random.Generator], n_trackers: int, n_targets: int
) -> tuple[FloatArray, FloatArray]:
    """The draws of one measurement epoch: ``(standard_normal((N, M)), random((N, M)))``."""
    noise_rng, dropout_rng = rngs
    return (
        noise_rng.standard_normal((n_trackers, n_targets)),
        dropout_rng.random((n_trackers, n_targets)),
    )


def draw_sensor_epochs(
    rngs: tuple[np.random.Generator, np.random.Generator],
    n_epochs: int,
    n_trackers: int,
    n_targets: int,
) -> tuple[FloatArray, FloatArray]:
    """The draws of ``n_epochs`` consecutive epochs at once, shapes (E, N, M).

    Identical to calling :func:`draw_sensor_epoch` E times and stacking (numpy fills arrays in
    C order from the stream), which the tests check.
    """
    noise_rng, dropout_rng = rngs
    shape = (n_epochs, n_trackers, n_targets)
    return noise_rng.standard_normal(shape), dropout_rng.random(shape)


def measure_ranges(
    tracker_position_ned_m: ArrayLike,
    target_position_ned_m: ArrayLike,
    noise: ArrayLike,
    uniform: ArrayLike,
    params: RangeSensorParams,
    outlier: ArrayLike | None = None,
) -> FloatArray:
    """Noisy ranges, eq. (4): ``y[i, j] = ‖p_i − q_j‖ + σ · noise[i, j]``.

    ``y[i, j]`` is NaN — no measurement — where ``uniform[i, j] < dropout_probability`` or the
    true range exceeds ``max_range_m``. A noisy range can be negative at very short range (the
    Gaussian model of eq. 4 is kept as written).

    Parameters
    ----------
    tracker_position_ned_m : array_like, shape (..., N, 3)
    target_position_ned_m : array_like, shape (..., M, 3)
    noise : array_like, shape (..., N, M)
        Standard-normal draws.
    uniform : array_like, shape (..., N, M)
        Uniform [0, 1) draws for the dropout.
    params : RangeSensorParams
    outlier : array_like, shape (..., N, M, 2), optional
        :func:`draw_outlier_epochs` draws; needed when ``params.outlier_probability`` > 0.

    Returns
    -------
    FloatArray, shape (..., N, M)
        Ranges in m, NaN where no measurement was made.
    """
    trackers = as_finite("tracker_position_ned_m", tracker_position_ned_m)
    targets = as_finite("target_position_ned_m", target_position_ned_m)
    z = as_finite("noise", noise)
    u = as_finite("uniform", uniform)
    for name, array in (("tracker_position_ned_m", trackers), ("target_position_ned_m", targets)):
        if array.ndim < 2 or array.shape[-1] != 3:
            raise ValueError(f"{name} must have shape (..., K, 3), got {array.shape}")
    true_range = np.linalg.norm(trackers[..., :, None, :] - targets[..., None, :, :], axis=-1)
    measured = true_range + params.sigma_m * z
    if params.outlier_probability > 0.0:
        if outlier is None:
            raise ValueError("outlier draws are required when outlier_probability > 0")
        o = as_finite("outlier", outlier)
        excess = params.outlier_min_m + (params.outlier_max_m - params.outlier_min_m) * o[..., 1]
        measured = np.where(o[..., 0] < params.outlier_probability, true_range + excess, measured)
    missing = (u < params.dropout_probability) | (true_range > params.max_range_m)
    result: FloatArray = np.where(missing, np.nan, measured)
    return result
