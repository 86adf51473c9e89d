"""Write batch_reference.json: a small ``--paper``-like batch as the batch runner computed it.

The reference is the runner's own numbers (numpy path, one worker), rewritten on purpose
whenever the runner's arithmetic changes; tests/unit/gcs/test_batch_reference.py holds the
runner to them, and tests/unit/gcs/test_batch_statistics.py holds it to the older runner's
statistics. Run from the repository root to rewrite it (only on purpose)::

    python tests/data/batch_reference.py
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from estimator.core.scenario import paper_scenario
from gcs.batch import BatchConfig, run_batch
from gcs.metrics import compute_run_metrics

#: Both cases × N = 1, 2, 3 as ``--paper``, short: 2 seeds × 10 s (101 steps, 6 range epochs).
SEEDS = 2
DURATION_S = 10.0
#: The recorded series (RunData fields), every STRIDE-th sample.
FIELDS = ("estimate_position_ned_m", "sigma_position_m", "control_u", "tracker_position_ned_m")
STRIDE = 20


def paper_configs(seeds: int, duration_s: float) -> list[BatchConfig]:
    """Both cases × N = 1, 2, 3 as ``--paper``, shortened to ``duration_s``."""
    return [
        BatchConfig(scenario=replace(paper_scenario(case, n), duration_s=duration_s), seeds=seeds)
        for case in ("sync", "spread")
        for n in (1, 2, 3)
    ]


def reference_configs() -> list[BatchConfig]:
    return paper_configs(SEEDS, DURATION_S)


def reference_document(workers: int = 1) -> dict[str, object]:
    runs, _ = run_batch(reference_configs(), workers=workers)
    return {
        "seeds": SEEDS,
        "duration_s": DURATION_S,
        "stride": STRIDE,
        "runs": [
            {
                "label": f"{r.case}-n{r.trackers}",
                "metrics": compute_run_metrics(r),
                "series": {f: getattr(r, f)[:, ::STRIDE].tolist() for f in FIELDS},
            }
            for r in runs
        ],
    }


if __name__ == "__main__":
    path = Path(__file__).with_name("batch_reference.json")
    path.write_text(json.dumps(reference_document(), allow_nan=False) + "\n")
    print(f"wrote {path}")
