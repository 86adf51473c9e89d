"""Write batch_statistics.json: per ``--paper`` configuration, statistics of a short 50-seed
run that the batch runner must keep within a small tolerance whatever its rounding.

The stored values were computed by the runner as it was before its arithmetic was rewritten
(the release that kept every number bit for bit equal to the original runner);
tests/unit/gcs/test_batch_statistics.py holds today's runner to them. Run from the
repository root to rewrite it (only on purpose: the point is to keep the old code's values)::

    python tests/data/batch_statistics.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from batch_reference import paper_configs

from gcs.batch import BatchConfig, run_batch
from gcs.metrics import RunData, rmse_series

#: Both cases × N = 1, 2, 3 as ``--paper``: 50 seeds × 10 s (101 steps, 6 range epochs).
SEEDS = 50
DURATION_S = 10.0


def statistics_configs() -> list[BatchConfig]:
    return paper_configs(SEEDS, DURATION_S)


def run_statistics(run: RunData) -> dict[str, float]:
    """The 50-seed mean of the RMSE(t) over the run, its value at the end, and the mean final
    distance of the trackers from their reference points (the closed loop's side)."""
    rmse = rmse_series(run)
    pursuit = np.linalg.norm(run.tracker_position_ned_m - run.reference_point_ned_m, axis=-1)
    return {
        "mean_rmse_m": float(rmse.mean()),
        "final_rmse_m": float(rmse[-1]),
        "final_pursuit_error_m": float(pursuit[:, -1].mean()),
    }


def statistics_document() -> dict[str, object]:
    runs, _ = run_batch(statistics_configs(), workers=1)
    return {
        "seeds": SEEDS,
        "duration_s": DURATION_S,
        "runs": [{"label": f"{r.case}-n{r.trackers}", **run_statistics(r)} for r in runs],
    }


if __name__ == "__main__":
    path = Path(__file__).with_name("batch_statistics.json")
    path.write_text(json.dumps(statistics_document(), indent=2) + "\n")
    print(f"wrote {path}")
