"""The bounds replay of a batch run: fields of metrics.json, one tracker = the DEKF, padding."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from estimator.core.scenario import paper_scenario
from gcs.batch import BatchConfig, run_batch
from gcs.bounds_report import with_bounds
from gcs.metrics import RunData, centralised_rmse_series, compute_run_metrics, pcrb_series
from gcs.outputs import results_markdown

BOUND_KEYS = [
    "window_s",
    "distributed_rmse_m",
    "centralised_rmse_m",
    "pcrb_m",
    "distributed_over_centralised",
    "centralised_over_pcrb",
    "distributed_over_pcrb",
]


def _config(n: int, duration_s: float, seeds: int = 2, model: str = "paper") -> BatchConfig:
    sc = replace(paper_scenario("spread", n), duration_s=duration_s)
    sc = replace(sc, filter=replace(sc.filter, target_model=model))
    return BatchConfig(scenario=sc, seeds=seeds)


@pytest.fixture(scope="module")
def mixed_runs() -> list[RunData]:
    """N = 1 and N = 3 flown in one group (the replay pads N = 1 to three trackers)."""
    runs, _ = run_batch([_config(1, 60.0), _config(3, 60.0)])
    return runs


def test_centralised_ekf_with_one_tracker_is_the_dekf(mixed_runs: list[RunData]) -> None:
    one = mixed_runs[0]
    assert one.centralised_position_ned_m is not None
    np.testing.assert_allclose(
        one.centralised_position_ned_m, one.estimate_position_ned_m[:, :, 0], rtol=0, atol=1e-9
    )
    three = mixed_runs[1]  # with three trackers the centralised filter is not any tracker's
    assert three.centralised_position_ned_m is not None
    assert not np.allclose(three.centralised_position_ned_m, three.estimate_position_ned_m[:, :, 0])


def test_on_the_complete_graph_the_dekf_is_the_centralised_ekf_with_n_sigma2(
    mixed_runs: list[RunData],
) -> None:
    """N = 3, complete graph: Metropolis weights 1/3 average the N corrections of one shared
    prediction, i.e. a centralised EKF that counts each range with variance Nσ²."""
    three = mixed_runs[1]
    sc = _config(3, 60.0).scenario
    inflated = replace(sc, sensor=replace(sc.sensor, sigma_m=sc.sensor.sigma_m * np.sqrt(3.0)))
    (replayed,) = with_bounds([inflated], [three])
    assert replayed.centralised_position_ned_m is not None
    for i in range(3):
        np.testing.assert_allclose(
            replayed.centralised_position_ned_m,
            three.estimate_position_ned_m[:, :, i],
            rtol=0,
            atol=1e-9,
        )


def test_metrics_carry_the_bounds_in_order(mixed_runs: list[RunData]) -> None:
    for run in mixed_runs:
        m = compute_run_metrics(run)
        assert list(m)[-1] == "bounds"
        b = m["bounds"]
        assert list(b) == BOUND_KEYS
        assert b["window_s"] == [50.0, 200.0]
        assert b["distributed_rmse_m"] == m["position_rmse_m"]["t50_200"]
        assert all(isinstance(b[k], float) and b[k] > 0 for k in BOUND_KEYS[1:])
        assert b["distributed_over_pcrb"] == pytest.approx(
            b["distributed_rmse_m"] / b["pcrb_m"], rel=1e-12
        )
        assert centralised_rmse_series(run).shape == pcrb_series(run).shape == run.t_s.shape
    one = compute_run_metrics(mixed_runs[0])["bounds"]
    assert one["distributed_over_centralised"] == pytest.approx(1.0, abs=1e-9)
    # PCRB: information only adds, so three trackers' bound is below one tracker's
    assert np.all(pcrb_series(mixed_runs[1]) <= pcrb_series(mixed_runs[0]) * (1 + 1e-12))


def test_padding_the_trackers_changes_nothing(mixed_runs: list[RunData]) -> None:
    """The N = 1 run replayed alone gives the numbers it got stacked with N = 3 (to rounding:
    a smaller batch inverts by LAPACK instead of the unrolled Cholesky)."""
    alone = with_bounds([_config(1, 60.0).scenario], [replace(mixed_runs[0])])[0]
    for name in ("centralised_position_ned_m", "pcrb_position_variance_m2"):
        np.testing.assert_allclose(getattr(alone, name), getattr(mixed_runs[0], name), rtol=1e-9)


def test_a_run_without_recorded_ranges_has_no_bounds(mixed_runs: list[RunData]) -> None:
    bare = replace(
        mixed_runs[0], range_m=None, centralised_position_ned_m=None, pcrb_position_variance_m2=None
    )
    (same,) = with_bounds([_config(1, 60.0).scenario], [bare])
    assert same.centralised_position_ned_m is None
    assert "bounds" not in compute_run_metrics(same)
    with pytest.raises(ValueError, match="pcrb_position_variance_m2 must have shape"):
        replace(mixed_runs[0], pcrb_position_variance_m2=np.ones((2, 3)))


def test_results_table_shows_the_centralised_rmse_and_the_bound(
    mixed_runs: list[RunData],
) -> None:
    document = {"runs": [compute_run_metrics(r) for r in mixed_runs]}
    lines = results_markdown([document]).splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert "centralised t50–200 (m)" in header and "PCRB t50–200 (m)" in header
    row = [c.strip() for c in lines[3].strip("|").split("|")]
    b = document["runs"][1]["bounds"]
    assert row[header.index("PCRB t50–200 (m)")] == f"{b['pcrb_m']:.2f}"
