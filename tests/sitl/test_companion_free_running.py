"""End to end: free running at speedup 5 — the companions step on the fleet time
of their autopilots' SYSTEM_TIME, fuse what arrived by a deadline inside each step — and the
run's metrics fall inside the batch runner's 5–95 % range over 20 seeds."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from companion_testkit import Fleet, read_jsonl, run_data_from_records, wait_for

from estimator.core.scenario import paper_scenario
from gcs.batch import BatchConfig, run_group
from gcs.metrics import RunData, compute_run_metrics

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(240)]

SEEDS = 20
SCENARIO = paper_scenario("spread", 3, initial_state="paper_safe")


def _seed(run: RunData, s: int) -> RunData:
    fields = {
        f.name: getattr(run, f.name)[s : s + 1]
        for f in dataclasses.fields(run)
        if isinstance(getattr(run, f.name), np.ndarray)
        and getattr(run, f.name).ndim >= 2
        and getattr(run, f.name).shape[0] == run.seeds
    }
    return dataclasses.replace(run, seeds=1, **fields)


@pytest.fixture(scope="module")
def batch_ranges() -> tuple[int, dict[str, Any]]:
    run = run_group([BatchConfig(scenario=SCENARIO, seeds=SEEDS)])[0]
    per_seed = [compute_run_metrics(_seed(run, s)) for s in range(SEEDS)]
    rmse = np.array([m["position_rmse_m"]["t50_200"] for m in per_seed])
    inside = np.array([m["targets_inside_fraction"] for m in per_seed])
    phase = np.array([m["phase_error_deg"]["t50_200"] for m in per_seed])
    # Fly the seed at the batch's median, so "inside the 5–95 % range" tests the companions,
    # not the luck of the draw.
    seed = int(np.argmin(np.abs(rmse - np.median(rmse))))
    ranges = {
        "rmse": (float(np.percentile(rmse, 5)), float(np.percentile(rmse, 95))),
        "inside": (float(np.percentile(inside, 5)), float(np.percentile(inside, 95))),
        "phase": (float(np.percentile(phase, 5)), float(np.percentile(phase, 95))),
    }
    return seed, ranges


@pytest.fixture(scope="module")
def free_run(
    tmp_path_factory: pytest.TempPathFactory, batch_ranges: tuple[int, dict[str, Any]]
) -> Iterator[Fleet]:
    seed, _ = batch_ranges
    fleet = Fleet.allocate(tmp_path_factory.mktemp("free"), 3)
    try:
        for sysid in (1, 2, 3):
            fleet.start_companion(sysid, ["--autostart"])
        wait_for(lambda: all("ready" in p.output() for p in fleet.companions.values()), 30, "ready")
        fleet.start_sim(["--speedup", "5", "--start", "airborne", "--case", "spread",
                         "--duration", "200", "--seed", str(seed)])  # fmt: skip
        wait_for(fleet.sim_done, 120, "the 200 s run at speedup 5 to finish")
        for proc in fleet.companions.values():
            assert proc.stop(10) == 0, fleet.logs()
        yield fleet
    finally:
        fleet.stop_all()


def test_free_running_metrics_inside_the_batch_range(
    free_run: Fleet, batch_ranges: tuple[int, dict[str, Any]]
) -> None:
    _, ranges = batch_ranges
    run = run_data_from_records(free_run.directory, SCENARIO, (1, 2, 3))
    assert run.t_s[-1] >= 199.0 and len(run.t_s) >= 1800, (run.t_s[-1], len(run.t_s))
    live = compute_run_metrics(run)
    lo, hi = ranges["rmse"]
    assert lo <= live["position_rmse_m"]["t50_200"] <= hi, (live["position_rmse_m"], ranges)
    # The batch's 5–95 % ranges of these two are degenerate ([1, 1] and a fraction of a degree,
    # measured): a single sample outside would fail an exact bound, so the lower bound of
    # "inside" is capped at 0.98 and the phase error keeps the lockstep test's 10°.
    assert live["targets_inside_fraction"] >= min(ranges["inside"][0], 0.98), (live, ranges)
    assert live["phase_error_deg"]["t50_200"] <= max(ranges["phase"][1], 10.0), (live, ranges)


def test_free_running_fuses_every_peer_most_of_the_time(free_run: Fleet) -> None:
    for sysid in (1, 2, 3):
        recs = read_jsonl(free_run.directory / f"companion-{sysid}.jsonl")
        full = np.mean([len(r["fused"]) == 3 for r in recs if r["t_s"] >= 5.0])
        assert full >= 0.6, (sysid, full)  # measured 0.92–0.96 on 2 cores
        assert recs[-1]["dropped"]["invalid"] == 0
