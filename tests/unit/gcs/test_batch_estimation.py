"""Batch runs with the estimation options: each changes what it should, against a control."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from estimator.core.scenario import paper_scenario
from gcs.batch import BatchConfig, run_batch
from gcs.metrics import RunData, compute_run_metrics


def _run(n: int, duration: float, seeds: int, **sections: dict[str, Any]) -> RunData:
    sc = replace(paper_scenario("spread", n), duration_s=duration)
    for name, values in sections.items():
        sc = replace(sc, **{name: replace(getattr(sc, name), **values)})
    (run,), _ = run_batch([BatchConfig(scenario=sc, seeds=seeds)], workers=1)
    return run


def test_nees_and_nis_are_recorded_and_the_range_noise_is_consistent() -> None:
    run = _run(2, 100.0, 2)
    m = compute_run_metrics(run)
    c = m["consistency"]
    assert c["nees_position"]["dof"] == 3 and c["nees_state"]["dof"] == 6
    assert c["nees_position"]["samples"] == 501 * 2 * 3  # 50–100 s, N = 2, M = 3
    assert 0.0 < c["nees_position"]["mean"] < 50.0
    assert 0.3 < c["nis"]["mean"] < 3.0  # σ = 10 m ranges against their predicted spread
    assert m["ranges"] == {"measured": 51 * 2 * 2 * 3, "gated": 0, "down_weighted": 0}
    assert run.nees_position is not None and np.isfinite(run.nees_position).all()


def test_margin_gain_widens_the_circle_and_keeps_more_vessels_inside() -> None:
    plain = compute_run_metrics(_run(1, 100.0, 3))
    wide = compute_run_metrics(_run(1, 100.0, 3, control={"margin_sigma_gain": 3.0}))
    growth = wide["radius_m"]["t50_200"] - plain["radius_m"]["t50_200"]
    assert 5.0 < growth < 60.0  # 3·σ_h with σ_h of a few metres to ~15 m
    assert wide["targets_inside_fraction"] >= plain["targets_inside_fraction"]
    assert wide["targets_inside_fraction"] > 0.99
    assert wide["options"] == "kappa3" and plain["options"] == ""


def test_feasible_omega_lets_a_fast_slot_be_held_and_changes_nothing_when_slow() -> None:
    fast = {"omega_bar_rad_s": 0.3}  # ω̄·r ≈ 0.3 · 45 m > v_max = 10 m/s
    behind_run = _run(1, 100.0, 1, control=fast)
    held_run = _run(1, 100.0, 1, control={**fast, "feasible_omega": True})
    behind, held = compute_run_metrics(behind_run), compute_run_metrics(held_run)
    assert behind["path_error_m"]["t50_200"] > 2.0 * held["path_error_m"]["t50_200"]
    late = slice(500, None)  # t >= 50 s
    assert np.mean(behind_run.control_u[:, late, :, 0] >= 9.999) > 0.9  # surge saturated
    assert np.mean(held_run.control_u[:, late, :, 0] >= 9.999) < 0.05
    # control: at the paper's ω̄ = 0.1 rad/s the cap is never reached
    a = _run(1, 60.0, 1)
    b = _run(1, 60.0, 1, control={"feasible_omega": True})
    np.testing.assert_array_equal(a.tracker_position_ned_m, b.tracker_position_ned_m)


def test_outliers_hurt_the_paper_filter_and_the_gate_drops_them() -> None:
    dirty = {"outlier_probability": 0.1}
    plain = compute_run_metrics(_run(2, 100.0, 2, sensor=dirty))
    gated = compute_run_metrics(_run(2, 100.0, 2, sensor=dirty, filter={"robust": "gate"}))
    clean = compute_run_metrics(_run(2, 100.0, 2, filter={"robust": "gate"}))
    assert plain["ranges"]["gated"] == 0
    measured = gated["ranges"]["measured"]
    assert 0.05 * measured < gated["ranges"]["gated"] < 0.2 * measured
    assert clean["ranges"]["gated"] < 0.03 * clean["ranges"]["measured"]  # control: few
    rmse = {k: m["position_rmse_m"]["t50_200"] for k, m in (("p", plain), ("g", gated))}
    assert rmse["g"] < 0.8 * rmse["p"]
    assert rmse["g"] < 1.3 * clean["position_rmse_m"]["t50_200"]
