"""One companion on one autopilot: a single UAV flown by a single companion tracks
with the batch runner's single-tracker accuracy (RMSE t50_200 within 5 % for the same seed).

The autopilot is the Hullwatch simulator: no ArduPilot or PX4 SITL binary can be installed on
the machines this project builds on (README, "Real autopilots")."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from companion_testkit import Fleet, run_data_from_records, wait_for
from test_companion_lockstep import _batch_seed

from estimator.core.scenario import paper_scenario
from gcs.metrics import compute_run_metrics

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(200)]

SEED = 5


@pytest.fixture(scope="module")
def single_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    fleet = Fleet.allocate(tmp_path_factory.mktemp("single"), 1)
    try:
        fleet.start_companion(1, ["--lockstep", "--autostart"])
        fleet.start_sim(
            ["--lockstep", "--vehicles", "1", "--start", "airborne", "--case", "spread",
             "--duration", "200", "--seed", str(SEED), "--lockstep-timeout", "5"]
        )  # fmt: skip
        wait_for(fleet.sim_done, 150, "the 200 s single-UAV lockstep run to finish")
        assert fleet.companions[1].stop(10) == 0, fleet.logs()
        yield fleet
    finally:
        fleet.stop_all()


def test_a_single_companion_tracks_like_the_batch_single_tracker(single_run: Fleet) -> None:
    scenario = paper_scenario("spread", 1, initial_state="paper_safe")
    run = run_data_from_records(single_run.directory, scenario, (1,))
    assert len(run.t_s) >= 1999 and run.t_s[-1] >= 199.8
    live = compute_run_metrics(run)
    batch = compute_run_metrics(_batch_seed(scenario, SEED))
    rmse, rmse_batch = live["position_rmse_m"]["t50_200"], batch["position_rmse_m"]["t50_200"]
    assert abs(rmse - rmse_batch) <= 0.05 * rmse_batch, (rmse, rmse_batch)
    assert live["targets_inside_fraction"] >= 0.9, live["targets_inside_fraction"]
