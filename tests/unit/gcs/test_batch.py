"""The in-process batch runner: determinism, seeds, graphs, closed-loop behaviour."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from estimator.core import dekf
from estimator.core.scenario import GraphConfig, paper_scenario, target_priors, tracker_params
from estimator.core.tracker import initial_tracker_state
from gcs.batch import BatchConfig, run_batch, vessels_from_config
from gcs.metrics import compute_run_metrics
from vehicle_sim.core.range_sensor import draw_sensor_epoch, measure_ranges, sensor_rngs
from vehicle_sim.core.vessel import vessel_state_at


def _short(case: str = "spread", n: int = 3, duration: float = 20.0, **kw: object) -> BatchConfig:
    sc = replace(paper_scenario(case, n), duration_s=duration)
    return BatchConfig(scenario=sc, **kw)  # type: ignore[arg-type]


def test_same_seed_same_numbers_and_workers_do_not_matter() -> None:
    configs = [_short("sync", 2, seeds=2), _short("spread", 3, seeds=2)]
    a, _ = run_batch(configs, workers=1)
    b, _ = run_batch(configs, workers=2)
    for ra, rb in zip(a, b, strict=True):
        assert compute_run_metrics(ra) == compute_run_metrics(rb)
        np.testing.assert_array_equal(ra.estimate_position_ned_m, rb.estimate_position_ned_m)


def test_seed_k_draws_the_sensor_noise_of_sensor_rngs_k() -> None:
    """Row k's first fused estimate is the correction with sensor_rngs(k)'s first epoch."""
    config = _short("spread", 1, duration=1.0, seeds=3)
    (run,), _ = run_batch([config])
    sc = config.scenario
    params = tracker_params(sc)
    prior_mean, prior_cov = target_priors(sc)
    truth, _ = vessel_state_at(vessels_from_config(sc.vessels), 0.0)
    position = np.array([55.0, -60.0, -25.0])  # paper tracker 1, down = −h
    for seed in range(3):
        noise, uniform = draw_sensor_epoch(sensor_rngs(seed), 1, 3)
        ranges = measure_ranges(position[None], truth, noise, uniform, _sensor(sc))[0]
        state = initial_tracker_state(params, prior_mean, prior_cov, np.float64(5.49))
        z, omega = dekf.correct(params.model, state.mean, state.covariance, ranges, position, 10.0)
        mean, _ = dekf.state_form(z, omega)
        np.testing.assert_allclose(run.estimate_position_ned_m[seed, 0, 0], mean[:, :3], atol=1e-9)
    # and the seeds really differ
    assert not np.allclose(run.estimate_position_ned_m[0, 0], run.estimate_position_ned_m[1, 0])


def _sensor(sc):  # type: ignore[no-untyped-def]
    from gcs.batch import sensor_params

    return sensor_params(sc)


def test_ring_of_three_is_the_complete_graph_and_a_path_is_not() -> None:
    complete = _short("spread", 3, seeds=1)
    ring = replace(complete, scenario=replace(complete.scenario, graph=GraphConfig(kind="ring")))
    path = replace(complete, scenario=replace(complete.scenario, graph=GraphConfig(kind="path")))
    (rc,), _ = run_batch([complete])
    (rr,), _ = run_batch([ring])
    (rp,), _ = run_batch([path])
    np.testing.assert_array_equal(rc.estimate_position_ned_m, rr.estimate_position_ned_m)
    assert not np.allclose(rc.estimate_position_ned_m, rp.estimate_position_ned_m)


@pytest.mark.parametrize("case", ["sync", "spread"])
def test_three_trackers_track_and_encircle(case: str) -> None:
    (run,), _ = run_batch([_short(case, 3, duration=200.0, seeds=3)])
    m = compute_run_metrics(run)
    assert m["diverged_runs"] == 0
    assert m["position_rmse_m"]["t50_200"] < 9.0
    assert m["path_error_m"]["t50_200"] < 3.0
    assert m["targets_inside_fraction"] > 0.95
    assert m["phase_error_deg"]["t50_200"] < 5.0
    # the inputs respect the paper's limits
    u = run.control_u
    assert np.all(u >= run.u_min - 1e-12) and np.all(u <= run.u_max + 1e-12)


def test_more_trackers_estimate_better() -> None:
    runs, _ = run_batch([_short("spread", n, duration=200.0, seeds=4) for n in (1, 3)])
    one, three = (compute_run_metrics(r)["position_rmse_m"]["t50_200"] for r in runs)
    assert one > 1.5 * three


def test_multirotor_velocity_profile_flies_the_law() -> None:
    (run,), _ = run_batch(
        [_short("spread", 2, duration=120.0, seeds=2, vehicle_model="multirotor")]
    )
    m = compute_run_metrics(run)
    assert m["diverged_runs"] == 0
    assert m["path_error_m"]["t50_200"] < 6.0
    assert m["targets_inside_fraction"] > 0.9


def test_literal_gamma_dynamics_with_substeps_stays_stable() -> None:
    config = _short("spread", 2, duration=100.0, seeds=1)
    sc = config.scenario
    literal = replace(
        config, scenario=replace(sc, control=replace(sc.control, gamma_dynamics="literal"))
    )
    (run,), _ = run_batch([literal])
    assert compute_run_metrics(run)["path_error_m"]["t50_200"] < 10.0
