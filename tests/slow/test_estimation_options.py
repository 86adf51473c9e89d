"""The estimation options at 50 seeds (docs/results/estimation.md): the covariances of the paper
preset are pessimistic with fusion, the circle margin keeps every vessel inside, and the χ² gate
keeps the RMSE within 1.2× of the outlier-free run with 5 % multipath outliers."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest

from estimator.core.scenario import Scenario, paper_scenario
from gcs.batch import BatchConfig, run_batch
from gcs.metrics import compute_run_metrics

pytestmark = pytest.mark.slow

SEEDS = 50
Key = tuple[str, int]


def _metrics(**sections: dict[str, Any]) -> dict[Key, dict[str, Any]]:
    configs = []
    for case in ("sync", "spread"):
        for n in (1, 2, 3):
            sc: Scenario = paper_scenario(case, n)
            for name, values in sections.items():
                sc = replace(sc, **{name: replace(getattr(sc, name), **values)})
            configs.append(BatchConfig(scenario=sc, seeds=SEEDS))
    runs, _ = run_batch(configs, workers=1)
    return {(r.case, r.trackers): compute_run_metrics(r) for r in runs}


@pytest.fixture(scope="module")
def paper() -> dict[Key, dict[str, Any]]:
    return _metrics()


def test_fused_covariances_are_pessimistic_and_single_ones_are_not(
    paper: dict[Key, dict[str, Any]],
) -> None:
    for (_case, n), m in paper.items():
        nees = m["consistency"]["nees_position"]
        if n >= 2:
            assert nees["mean"] < nees["band"][0], (n, nees)
        else:  # control: one tracker's 6-state covariance is optimistic, not pessimistic
            assert nees["mean"] > nees["band"][1], (n, nees)
        assert 0.6 < m["consistency"]["nis"]["mean"] < 1.2


def test_margin_half_sigma_keeps_every_vessel_inside(paper: dict[Key, dict[str, Any]]) -> None:
    wide = _metrics(control={"margin_sigma_gain": 0.5})
    for key, m in wide.items():
        goal = 0.99 if key[1] == 1 else 0.999
        assert m["targets_inside_fraction"] >= goal, (key, m["targets_inside_fraction"])
        assert paper[key]["radius_m"]["t50_200"] < m["radius_m"]["t50_200"]
    # control: the paper's fixed α misses the N = 1 goal
    assert min(paper[(c, 1)]["targets_inside_fraction"] for c in ("sync", "spread")) < 0.99


def test_gate_keeps_the_rmse_near_the_outlier_free_run(paper: dict[Key, dict[str, Any]]) -> None:
    dirty = {"outlier_probability": 0.05}
    plain = _metrics(sensor=dirty)
    gated = _metrics(sensor=dirty, filter={"robust": "gate"})
    for key, m in gated.items():
        clean = paper[key]["position_rmse_m"]["t50_200"]
        assert m["position_rmse_m"]["t50_200"] <= 1.2 * clean, key
        # control: without the gate the outliers cost more than 20 %
        assert plain[key]["position_rmse_m"]["t50_200"] > 1.2 * clean, key
