"""Target motion and measurement models (paper eq. 2–4) in the fleet NED frame.

Two models (docs/design.md §3):

* ``"paper"`` — the paper's 6-state 3-D constant-velocity model, state
  ``[north, east, down, v_north, v_east, v_down]``.
* ``"surface"`` — vessels on the sea surface (down = 0, known), 4-state planar model,
  state ``[north, east, v_north, v_east]``.

The continuous model eq. (2) ``q̇ = A q + w`` is discretised exactly: ``F = expm(A Δt)`` and the
white-noise-acceleration covariance ``Q = q̃ [[Δt³/3, Δt²/2], [Δt²/2, Δt]] ⊗ I`` (docs/design.md §3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from estimator.core.types import FloatArray, as_finite

TargetModelName = Literal["paper", "surface"]

#: Smallest range used in the Jacobian, so a tracker sitting on its estimate cannot divide by 0.
_MIN_RANGE_M = 1e-6


@dataclass(frozen=True, slots=True)
class TargetModel:
    """A constant-velocity target model: ``axes`` position coordinates then ``axes`` velocities.

    Attributes
    ----------
    name:
        ``"paper"`` (3 axes, 6 states) or ``"surface"`` (2 axes, 4 states, down = 0 known).
    axes:
        Number of position axes estimated (3 or 2).
    """

    name: TargetModelName
    axes: int

    @property
    def dim(self) -> int:
        """State dimension n = 2 · axes."""
        return 2 * self.axes

    def transition_matrix(self, dt_s: float) -> FloatArray:
        """F = expm(A Δt) of eq. (2), A = [[0, I], [0, 0]] (Algorithm 1 line 19)."""
        _check_dt(dt_s)
        eye = np.eye(self.axes)
        F = np.eye(self.dim)
        F[: self.axes, self.axes :] = dt_s * eye
        return F

    def process_noise(self, dt_s: float, q_tilde: float) -> FloatArray:
        """Q_t: white-noise acceleration of intensity q̃ (m²/s³), docs/design.md §3."""
        _check_dt(dt_s)
        if not (np.isfinite(q_tilde) and q_tilde > 0):
            raise ValueError("q_tilde must be finite and > 0 (W = Q⁻¹ must exist)")
        block = np.array([[dt_s**3 / 3.0, dt_s**2 / 2.0], [dt_s**2 / 2.0, dt_s]])
        return np.asarray(q_tilde * np.kron(block, np.eye(self.axes)), dtype=np.float64)

    def positions(self, state: FloatArray) -> FloatArray:
        """Target positions (..., 3) in NED from states (..., n); surface targets have down = 0."""
        if self.axes == 3:
            return np.asarray(state[..., :3])
        out = np.zeros((*state.shape[:-1], 3))
        out[..., :2] = state[..., :2]
        return out

    def velocities(self, state: FloatArray) -> FloatArray:
        """Target velocities (..., 3) in NED from states (..., n)."""
        if self.axes == 3:
            return np.asarray(state[..., 3:6])
        out = np.zeros((*state.shape[:-1], 3))
        out[..., :2] = state[..., 2:4]
        return out

    def position_sigma(self, covariance: FloatArray) -> FloatArray:
        """σ_pos = sqrt(tr P_pos) (m) for covariances (..., n, n)."""
        idx = np.arange(self.axes)
        return np.asarray(np.sqrt(np.maximum(covariance[..., idx, idx].sum(axis=-1), 0.0)))

    def range_and_jacobian(
        self, state: FloatArray, tracker_position_ned_m: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Predicted range d(q̂) (eq. 3) and its Jacobian C = ∂d/∂q (Algorithm 1 line 7).

        Parameters
        ----------
        state:
            Target states (..., n).
        tracker_position_ned_m:
            Tracker positions (..., 3), broadcast against ``state[..., :]``.

        Returns
        -------
        range_m (...,), jacobian (..., n)
        """
        diff = self.positions(state) - tracker_position_ned_m
        range_m = np.sqrt((diff * diff).sum(axis=-1))
        unit = diff / np.maximum(range_m, _MIN_RANGE_M)[..., None]
        jac = np.zeros((*range_m.shape, self.dim))
        jac[..., : self.axes] = unit[..., : self.axes]
        return range_m, jac

    def from_paper_prior(
        self, mean_ned: FloatArray, variance_ned: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Reduce a 6-state NED prior (mean (..., 6), variances (..., 6)) to this model.

        Returns the mean (..., n) and a diagonal covariance (..., n, n).
        """
        mean_ned = as_finite("prior mean", mean_ned)
        variance_ned = as_finite("prior variance", variance_ned)
        if (variance_ned <= 0).any():
            raise ValueError("prior variances must be > 0")
        keep = [0, 1, 2, 3, 4, 5] if self.axes == 3 else [0, 1, 3, 4]
        mean = mean_ned[..., keep]
        var = np.broadcast_to(variance_ned, mean_ned.shape)[..., keep]
        cov = np.zeros((*var.shape, var.shape[-1]))
        idx = np.arange(var.shape[-1])
        cov[..., idx, idx] = var
        return np.asarray(mean, dtype=np.float64), cov


PAPER_MODEL = TargetModel(name="paper", axes=3)
SURFACE_MODEL = TargetModel(name="surface", axes=2)


def target_model(name: str) -> TargetModel:
    """The model called ``name`` (``"paper"`` or ``"surface"``)."""
    if name == "paper":
        return PAPER_MODEL
    if name == "surface":
        return SURFACE_MODEL
    raise ValueError(f"target_model must be 'paper' or 'surface', got {name!r}")


def _check_dt(dt_s: float) -> None:
    if not (np.isfinite(dt_s) and dt_s > 0):
        raise ValueError("dt_s must be finite and > 0")
