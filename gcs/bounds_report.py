"""The bounds replay of a batch run: a centralised EKF and the PCRB beside the distributed filter.

After the closed loop has flown, every configuration's run holds the trackers' positions and the
ranges each measured (``RunData.range_m``). :func:`with_bounds` replays the centralised EKF
and the PCRB of :mod:`estimator.core.bounds` over them — no simulation: same truth, same noise
draws, same flown trajectories — for all the configurations of one batch group at once (their
seeds stacked on one axis, the trackers padded to the largest N with rows that never measure),
and returns the runs with the two results set.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from estimator.core.bounds import centralised_ekf, pcrb_position_variance
from estimator.core.consistency import true_state
from estimator.core.scenario import Scenario, target_priors, tracker_params
from estimator.core.types import FloatArray
from gcs.metrics import RunData

__all__ = ["with_bounds"]


def _padded(array: FloatArray, n: int, fill: float) -> FloatArray:
    """(S, T, N, …) → (S, T, n, …), the added trackers filled with ``fill``."""
    pad = [(0, 0)] * array.ndim
    pad[2] = (0, n - array.shape[2])
    return np.pad(array, pad, constant_values=fill)


def with_bounds(scenarios: Sequence[Scenario], runs: Sequence[RunData]) -> list[RunData]:
    """``runs`` (one per scenario, all sharing F, Q, σ, M and T) with the bounds replay set.

    Runs without recorded ranges are returned unchanged.
    """
    if len(scenarios) != len(runs):
        raise ValueError("with_bounds needs one scenario per run")
    recorded = {i: r.range_m for i, r in enumerate(runs) if r.range_m is not None}
    todo = list(recorded)
    if not todo:
        return list(runs)
    params = tracker_params(scenarios[todo[0]])
    model = params.model
    steps = runs[todo[0]].t_s.shape[0]
    n_max = max(runs[i].trackers for i in todo)
    # The epochs: the steps at which any tracker of any run measured (every sensing interval).
    epochs = np.flatnonzero(
        np.any([np.isfinite(recorded[i]).any(axis=(0, 2, 3)) for i in todo], axis=0)
    )
    ranges = np.concatenate([_padded(recorded[i][:, epochs], n_max, np.nan) for i in todo])
    positions = np.concatenate(
        [_padded(runs[i].tracker_position_ned_m[:, epochs], n_max, 0.0) for i in todo]
    )
    truth = np.concatenate(
        [
            true_state(
                model,
                runs[i].target_position_ned_m[:, epochs],
                runs[i].target_velocity_ned_mps[:, epochs],
            )
            for i in todo
        ]
    )
    seeds = [runs[i].seeds for i in todo]
    priors = [target_priors(scenarios[i]) for i in todo]
    prior_mean = np.concatenate(
        [np.broadcast_to(m, (s, *m.shape)) for (m, _), s in zip(priors, seeds, strict=True)]
    )
    prior_cov = np.concatenate(
        [np.broadcast_to(c, (s, *c.shape)) for (_, c), s in zip(priors, seeds, strict=True)]
    )

    centralised, _ = centralised_ekf(
        params, prior_mean, prior_cov, epochs, ranges, positions, steps
    )
    measured = np.isfinite(ranges).astype(np.float64)
    bound = pcrb_position_variance(params, prior_cov, epochs, truth, measured, positions, steps)

    out = list(runs)
    row = 0
    for i, s in zip(todo, seeds, strict=True):
        out[i] = dataclasses.replace(
            runs[i],
            centralised_position_ned_m=centralised[row : row + s],
            pcrb_position_variance_m2=bound[row : row + s],
        )
        row += s
    return out
