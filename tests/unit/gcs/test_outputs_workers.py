"""A run folder written by forked workers holds the same bytes as one written in-process."""

from __future__ import annotations

from dataclasses import replace
from functools import partial
from pathlib import Path

import pytest

from estimator.core.scenario import paper_scenario
from gcs.batch import BatchConfig, run_batch
from gcs.outputs import run_jobs, scenario_parameters, write_outputs


def test_jobs_come_back_in_order_and_a_failure_is_raised_here() -> None:
    jobs = [partial(pow, 2, k) for k in range(7)]
    assert run_jobs(jobs, workers=2) == [2**k for k in range(7)] == run_jobs(jobs, workers=1)
    with pytest.raises(ValueError, match="invalid literal"):
        run_jobs([partial(int, "1"), partial(int, "x")], workers=2)


def test_metrics_and_csv_do_not_depend_on_the_workers(tmp_path: Path) -> None:
    configs = [
        BatchConfig(scenario=replace(paper_scenario(case, n), duration_s=3.0), seeds=2)
        for case, n in (("sync", 1), ("spread", 2))
    ]
    runs, wall = run_batch(configs)
    params = scenario_parameters(configs[0].scenario, "unicycle")
    written = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        document, files = write_outputs(
            out, runs, wall, params, make_figures=False, workers=workers
        )
        written[workers] = (document, [(p.name, p.read_bytes()) for p in files])
    assert written[1] == written[2]
    assert written[1][1][0][0] == "metrics.json"
    assert len(written[1][1]) == 1 + len(runs)
