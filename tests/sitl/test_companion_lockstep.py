"""End to end: ``hullwatch-sim --lockstep`` with 3 unicycle UAVs and 3 companion
processes (``rates`` profile), spreading case, ``paper_safe`` airborne start, 200 s of fleet
time. From the records: RMSE t50_200 within 5 % of the batch runner for the same seed and
initial state, targets inside the circle in ≥ 95 % of the samples after 50 s, phase error
≤ 10°; plus the step-by-step agreement that lockstep promises."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from companion_testkit import Fleet, read_jsonl, run_data_from_records, wait_for

from estimator.core.scenario import paper_scenario
from gcs.batch import BatchConfig, run_group
from gcs.metrics import compute_run_metrics

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(240)]

SEED = 3


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    fleet = Fleet.allocate(tmp_path_factory.mktemp("lockstep"), 3)
    try:
        for sysid in (1, 2, 3):
            fleet.start_companion(sysid, ["--lockstep", "--autostart"])
        fleet.start_sim(
            ["--lockstep", "--start", "airborne", "--case", "spread", "--duration", "200",
             "--seed", str(SEED), "--lockstep-timeout", "5"]
        )  # fmt: skip
        wait_for(fleet.sim_done, 200, "the 200 s lockstep run to finish")
        for proc in fleet.companions.values():
            assert proc.stop(10) == 0, fleet.logs()
        yield fleet
    finally:
        fleet.stop_all()


def test_lockstep_matches_the_batch_runner(lockstep_run: Fleet) -> None:
    fleet = lockstep_run
    scenario = paper_scenario("spread", 3, initial_state="paper_safe")
    run = run_data_from_records(fleet.directory, scenario, (1, 2, 3))
    assert run.t_s[0] == 0.0 and run.t_s[-1] >= 199.8, (run.t_s[0], run.t_s[-1])
    assert len(run.t_s) >= 1999  # no step lost
    live = compute_run_metrics(run)
    batch = compute_run_metrics(run_group([BatchConfig(scenario=scenario, seeds=1)])[0])
    # Batch seed 0 is `--seed 0`; compare with the same seed.
    batch = compute_run_metrics(_batch_seed(scenario, SEED))
    rmse, rmse_batch = live["position_rmse_m"]["t50_200"], batch["position_rmse_m"]["t50_200"]
    assert abs(rmse - rmse_batch) <= 0.05 * rmse_batch, (rmse, rmse_batch)
    assert live["targets_inside_fraction"] >= 0.95
    assert live["phase_error_deg"]["t50_200"] <= 10.0
    assert "lockstep: step" not in fleet.sim.output(), fleet.sim.output()[-2000:]


def _batch_seed(scenario, seed: int):  # type: ignore[no-untyped-def]
    runs = run_group([BatchConfig(scenario=scenario, seeds=seed + 1)])[0]
    import dataclasses

    pick = slice(seed, seed + 1)
    fields = {
        f.name: getattr(runs, f.name)[pick]
        for f in dataclasses.fields(runs)
        if isinstance(getattr(runs, f.name), np.ndarray) and getattr(runs, f.name).ndim >= 2
        and getattr(runs, f.name).shape[0] == runs.seeds
    }  # fmt: skip
    return dataclasses.replace(runs, seeds=1, **fields)


def test_lockstep_trajectories_agree_step_by_step(lockstep_run: Fleet) -> None:
    scenario = paper_scenario("spread", 3, initial_state="paper_safe")
    batch = _batch_seed(scenario, SEED)
    for sysid in (1, 2, 3):
        recs = {r["k"]: r for r in read_jsonl(lockstep_run.directory / f"companion-{sysid}.jsonl")}
        ks = sorted(recs)
        position = np.array([recs[k]["position_ned_m"] for k in ks])
        error = np.linalg.norm(position - batch.tracker_position_ned_m[0, ks, sysid - 1], axis=-1)
        # MAVLink carries float32 and 1e-7° positions: centimetres at first, then the closed
        # loop amplifies them a little (measured: < 0.5 m over 200 s).
        assert error[:11].max() < 0.05, error[:11]
        assert error.max() < 2.0, error.max()
        assert recs[0]["rank"] == sysid - 1 and recs[0]["live"] == [1, 2, 3]
        assert recs[100]["dropped"]["invalid"] == 0
        # Lockstep fuses every live peer's message of step k, at every k (no deadline).
        assert all(len(recs[k]["fused"]) == 3 for k in ks), [
            k for k in ks if len(recs[k]["fused"]) < 3
        ][:5]
        assert len(recs[100]["fused"]) == 3  # own message and both peers' at the same k
        assert all(f["k"] == 100 for f in recs[100]["fused"])
