"""The paper preset, 50 seeds, closed loop, one parameter set for every case and N."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest

from estimator.core.scenario import FilterConfig, paper_scenario
from gcs.batch import BatchConfig, run_batch
from gcs.metrics import compute_run_metrics, path_error_m

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def results() -> dict[tuple[str, int, str], dict[str, Any]]:
    configs = [
        BatchConfig(
            scenario=replace(paper_scenario(case, n), filter=FilterConfig(target_model=model)),
            seeds=50,
        )
        for model in ("paper", "surface")
        for case in ("sync", "spread")
        for n in (1, 2, 3)
    ]
    runs, _ = run_batch(configs, workers=2)
    out = {}
    for run in runs:
        m = compute_run_metrics(run)
        late = path_error_m(run)[:, run.t_s >= 150.0]
        m["late_path_error_median_m"] = float(sorted(late.ravel())[late.size // 2])
        out[(run.case, run.trackers, run.target_model)] = m
    return out


@pytest.mark.parametrize("case", ["sync", "spread"])
def test_paper_model_accuracy(
    case: str, results: dict[tuple[str, int, str], dict[str, Any]]
) -> None:
    one, two, three = (results[(case, n, "paper")] for n in (1, 2, 3))
    assert three["position_rmse_m"]["t50_200"] <= 7.0
    assert two["position_rmse_m"]["t50_200"] <= 9.5
    assert one["position_rmse_m"]["t50_200"] >= 1.8 * three["position_rmse_m"]["t50_200"]
    assert two["diverged_runs"] == 0 and three["diverged_runs"] == 0


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("case", ["sync", "spread"])
def test_path_error_settles_near_epsilon(
    case: str, n: int, results: dict[tuple[str, int, str], dict[str, Any]]
) -> None:
    """|ε| = √2 m: the tracker holds the offset point ε from p_d (eq. 15); the moving, noisy
    centre estimate adds a little on top."""
    m = results[(case, n, "paper")]
    assert 1.2 <= m["late_path_error_median_m"] <= 2.5


@pytest.mark.parametrize(("case", "gain"), [("spread", 0.25), ("sync", 0.10)])
@pytest.mark.parametrize("n", [2, 3])
def test_surface_model_beats_the_6_state_model(
    case: str, gain: float, n: int, results: dict[tuple[str, int, str], dict[str, Any]]
) -> None:
    paper = results[(case, n, "paper")]["position_rmse_m"]["t50_200"]
    surface = results[(case, n, "surface")]["position_rmse_m"]["t50_200"]
    assert surface <= (1.0 - gain) * paper
