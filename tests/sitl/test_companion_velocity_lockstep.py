"""The ``velocity`` profile reproduces the batch runner's multirotor branch number for number:
in lockstep, three airborne multirotors flown by companions that integrate a
virtual attitude from the law's (p, q, r) and command v_NED = R_virtual·[v, 0, 0]ᵀ with
yaw rate ψ̇_virtual follow the batch runner's trajectories to centimetres at first."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from companion_testkit import Fleet, read_jsonl, wait_for

from estimator.core.scenario import paper_scenario
from gcs.batch import BatchConfig, run_group

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(150)]

DURATION_S = 60.0


@pytest.fixture(scope="module")
def velocity_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    fleet = Fleet.allocate(tmp_path_factory.mktemp("velocity"), 3)
    try:
        for sysid in (1, 2, 3):
            fleet.start_companion(sysid, ["--lockstep", "--autostart", "--profile", "velocity"])
        fleet.start_sim(
            ["--lockstep", "--start", "airborne", "--vehicle-model", "multirotor", "--case",
             "spread", "--duration", str(DURATION_S), "--lockstep-timeout", "5"]
        )  # fmt: skip
        wait_for(fleet.sim_done, 100, "the lockstep run to finish")
        for proc in fleet.companions.values():
            assert proc.stop(10) == 0, fleet.logs()
        yield fleet
    finally:
        fleet.stop_all()


def test_velocity_profile_follows_the_batch_multirotor(velocity_run: Fleet) -> None:
    scenario = paper_scenario("spread", 3, initial_state="paper_safe", duration_s=DURATION_S)
    batch = run_group([BatchConfig(scenario=scenario, seeds=1, vehicle_model="multirotor")])[0]
    for sysid in (1, 2, 3):
        recs = {r["k"]: r for r in read_jsonl(velocity_run.directory / f"companion-{sysid}.jsonl")}
        ks = sorted(recs)
        assert ks[0] == 0 and len(ks) >= round(DURATION_S / 0.1) - 1
        assert all(recs[k]["engagement"] == "streaming" for k in ks)  # airborne in GUIDED
        assert all(len(recs[k]["fused"]) == 3 for k in ks)  # lockstep: every peer, every k
        position = np.array([recs[k]["position_ned_m"] for k in ks])
        error = np.linalg.norm(position - batch.tracker_position_ned_m[0, ks, sysid - 1], axis=-1)
        assert error[:11].max() < 0.05, error[:11]  # float32 / 1e-7° telemetry: centimetres
        assert error.max() < 2.0, error.max()  # measured < 0.6 m over 60 s
        sp = recs[ks[-1]]["setpoint"]
        assert set(sp) >= {"velocity_ned_mps", "yaw_rate_rad_s"} and not sp["hold"]


def test_replay_reproduces_the_velocity_profile_gamma(velocity_run: Fleet) -> None:
    """The records carry the law's inputs (virtual attitude, height-offset position), so a
    replay recomputes γ for the velocity profile too, not only the estimates."""
    from gcs.replay import replay_run
    from gcs.report import RunSettings

    scenario = paper_scenario("spread", 3, initial_state="paper_safe", duration_s=DURATION_S)
    results = replay_run(
        velocity_run.directory,
        RunSettings(scenario=scenario, vehicle_model="multirotor", profile="velocity"),
    )
    assert [r.sysid for r in results] == [1, 2, 3]
    for r in results:
        assert r.steps >= round(DURATION_S / 0.1) - 1
        assert r.max_estimate_deviation <= 1e-9, r
        assert r.max_gamma_deviation_rad is not None and r.max_gamma_deviation_rad <= 1e-9, r
    first = read_jsonl(velocity_run.directory / "companion-1.jsonl")[5]
    rotation = np.asarray(first["law_rotation"])
    assert rotation.shape == (3, 3)
    assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
