"""Run metrics on synthetic runs with hand-computed answers."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from estimator.core.types import NonFiniteInputError
from gcs.metrics import (
    RunData,
    compute_run_metrics,
    horizontal_rmse_series,
    metrics_document,
    path_error_m,
    rmse_series,
    write_time_series_csv,
)

DT_S = 0.1


def make_run(
    *, seeds: int = 2, trackers: int = 2, targets: int = 3, t_end_s: float = 200.0, **arrays: Any
) -> RunData:
    """A well-behaved run: perfect estimates, trackers on their reference, targets inside."""
    t_s = np.arange(round(t_end_s / DT_S) + 1) * DT_S
    S, T, N, M = seeds, t_s.size, trackers, targets
    target = np.zeros((S, T, M, 3))
    target[..., 0] = np.arange(M) * 10.0  # vessels 10 m apart along north
    tracker = np.zeros((S, T, N, 3))
    tracker[..., 1] = 50.0 + np.arange(N) * 30.0  # trackers 30 m apart along east
    tracker[..., 2] = -20.0
    spacing = math.pi / 2 if N == 2 else 2 * math.pi / N
    fields: dict[str, Any] = {
        "case": "spread",
        "trackers": N,
        "target_model": "paper",
        "vehicle_model": "unicycle",
        "initial_state": "paper",
        "seeds": S,
        "t_s": t_s,
        "target_position_ned_m": target,
        "target_velocity_ned_mps": np.zeros((S, T, M, 3)),
        "tracker_position_ned_m": tracker,
        "tracker_attitude_rad": np.zeros((S, T, N, 3)),
        "control_u": np.zeros((S, T, N, 4)),
        "estimate_position_ned_m": np.broadcast_to(target[:, :, None], (S, T, N, M, 3)).copy(),
        "estimate_velocity_ned_mps": np.zeros((S, T, N, M, 3)),
        "sigma_position_m": np.ones((S, T, N, M)),
        "reference_point_ned_m": tracker.copy(),
        "centre_ned_m": np.zeros((S, T, N, 3)),
        "radius_m": np.full((S, T, N), 100.0),
        "gamma_rad": np.zeros((S, T, N)),
        "slot_rad": np.broadcast_to(-spacing * np.arange(N), (S, T, N)).copy(),
        "u_min": np.array([0.0, -1.0, -1.0, -1.0]),
        "u_max": np.array([10.0, 1.0, 1.0, 1.0]),
    }
    fields.update(arrays)
    return RunData(**fields)


def estimate_with_error(run: RunData, error_ned_m: Any) -> np.ndarray:
    """The run's true positions broadcast to every tracker plus ``error_ned_m``."""
    truth = run.target_position_ned_m[:, :, None]
    shape = run.estimate_position_ned_m.shape
    return np.asarray(np.broadcast_to(truth, shape) + np.broadcast_to(error_ned_m, shape))


def with_error(error_ned_m: Any, **kwargs: Any) -> RunData:
    base = make_run(**kwargs)
    return make_run(**kwargs, estimate_position_ned_m=estimate_with_error(base, error_ned_m))


# ---------------------------------------------------------------------------------------------
# RMSE


def test_constant_3_4_0_offset_gives_rmse_5_everywhere() -> None:
    run = with_error([3.0, 4.0, 0.0])
    np.testing.assert_allclose(rmse_series(run), 5.0)
    np.testing.assert_allclose(horizontal_rmse_series(run), 5.0)
    m = compute_run_metrics(run)
    assert m["position_rmse_m"]["t50_200"] == pytest.approx(5.0)
    assert m["position_rmse_m"]["t0_200"] == pytest.approx(5.0)
    assert m["position_rmse_m"]["t50_200_p05"] == pytest.approx(5.0)
    assert m["position_rmse_m"]["t50_200_p95"] == pytest.approx(5.0)
    assert m["horizontal_rmse_m"]["t50_200"] == pytest.approx(5.0)
    assert m["final_position_rmse_m"] == pytest.approx(5.0)
    assert m["diverged_runs"] == 0


def test_horizontal_rmse_ignores_down() -> None:
    run = with_error([3.0, 4.0, 12.0])
    m = compute_run_metrics(run)
    assert m["position_rmse_m"]["t50_200"] == pytest.approx(13.0)
    assert m["horizontal_rmse_m"]["t50_200"] == pytest.approx(5.0)


def test_rmse_pools_squares_over_trackers_and_targets() -> None:
    # Tracker 1 is 3 m off on every target, tracker 2 is 4 m off: sqrt((9 + 16) / 2).
    error = np.zeros((2, 2001, 2, 3, 3))
    error[:, :, 0, :, 0] = 3.0
    error[:, :, 1, :, 1] = 4.0
    run = with_error(error)
    np.testing.assert_allclose(rmse_series(run), math.sqrt(12.5))
    # One target of three 6 m off, the others exact: sqrt(36 / 3).
    error = np.zeros((2, 2001, 2, 3, 3))
    error[..., 1, 2] = 6.0
    np.testing.assert_allclose(rmse_series(with_error(error)), math.sqrt(12.0))


def test_windows_final_sample_and_horizon() -> None:
    # 1 m before 50 s, 10 m from 50 s to 200 s, 1000 m after the 200 s horizon.
    run = make_run(t_end_s=250.0)
    t = run.t_s
    magnitude = np.where(t < 50.0 - 1e-9, 1.0, 10.0)
    magnitude = np.where(t > 200.0 + 1e-9, 1000.0, magnitude)
    error = np.zeros(run.estimate_position_ned_m.shape)
    error[..., 0] = magnitude[None, :, None, None]
    m = compute_run_metrics(
        make_run(t_end_s=250.0, estimate_position_ned_m=run.estimate_position_ned_m + error)
    )
    # t ≤ 200 s at 0.1 s: 2001 samples, 500 of them before 50 s.
    assert m["position_rmse_m"]["t50_200"] == pytest.approx(10.0)
    assert m["position_rmse_m"]["t0_200"] == pytest.approx((500 * 1.0 + 1501 * 10.0) / 2001)
    assert m["final_position_rmse_m"] == pytest.approx(10.0)
    assert m["diverged_runs"] == 0


def test_sample_at_50_s_counts_despite_rounding() -> None:
    base = make_run()
    t_s = base.t_s.copy()
    t_s[500] = 50.0 - 1e-9  # k·Δt rounding below 50 s
    error = np.zeros(base.estimate_position_ned_m.shape)
    error[:, 500:, ..., 0] = 2.0
    error[:, 500, ..., 0] = 1502 * 2.0  # only sample 500 differs
    run = make_run(t_s=t_s, estimate_position_ned_m=base.estimate_position_ned_m + error)
    # Window = samples 500..2000 (1501): (3004 + 1500·2) / 1501 = 4.
    assert compute_run_metrics(run)["position_rmse_m"]["t50_200"] == pytest.approx(4.0)


def test_p05_p95_are_percentiles_of_per_seed_t50_200() -> None:
    # Seed s is (s + 1) m off everywhere: per-seed t50_200 = 1, 2, 3, 4, 5.
    shape = (5, 2001, 2, 3, 3)
    error = np.zeros(shape)
    error[..., 0] = (np.arange(5) + 1.0)[:, None, None, None]
    m = compute_run_metrics(with_error(error, seeds=5))
    # Linear interpolation on [1, 2, 3, 4, 5]: 1 + 0.05·4 and 1 + 0.95·4.
    assert m["position_rmse_m"]["t50_200_p05"] == pytest.approx(1.2)
    assert m["position_rmse_m"]["t50_200_p95"] == pytest.approx(4.8)
    # The pooled RMSE squares over seeds: sqrt((1 + 4 + 9 + 16 + 25) / 5).
    assert m["position_rmse_m"]["t50_200"] == pytest.approx(math.sqrt(11.0))


def test_diverged_runs_use_mean_error_at_200_s() -> None:
    shape = (4, 2001, 2, 3, 3)
    error = np.zeros(shape)
    error[0, -1, ..., 0] = 150.0  # diverged
    error[1, -1, 0, :, 0] = 101.0  # one tracker only: mean 50.5 m, not diverged
    error[2, -1, ..., 0] = 100.0  # exactly the threshold: not diverged (strictly above)
    error[3, -2, ..., 0] = 1e4  # huge at 199.9 s only: judged at 200 s, not diverged
    assert compute_run_metrics(with_error(error, seeds=4))["diverged_runs"] == 1


def test_mean_error_not_rms_decides_divergence() -> None:
    # Errors 0 and 190 m on two trackers: mean 95 m (not diverged) though RMS is 134 m.
    error = np.zeros((1, 2001, 2, 1, 3))
    error[0, -1, 1, 0, 0] = 190.0
    m = compute_run_metrics(with_error(error, seeds=1, targets=1))
    assert m["diverged_runs"] == 0
    assert m["final_position_rmse_m"] == pytest.approx(190.0 / math.sqrt(2.0))


# ---------------------------------------------------------------------------------------------
# Path, circle, phase, inputs, separation


def test_path_error_zero_on_reference_and_known_offset() -> None:
    run = make_run()
    np.testing.assert_array_equal(path_error_m(run), 0.0)
    assert compute_run_metrics(run)["path_error_m"]["t50_200"] == 0.0

    offset = np.zeros(run.tracker_position_ned_m.shape)
    offset[:, 500:, :, :] = [1.0, -1.0, 0.0]  # |ε| = √2 from 50 s on
    offset[:, :500, :, 0] = 80.0  # large before the window
    moved = make_run(tracker_position_ned_m=run.reference_point_ned_m + offset)
    m = compute_run_metrics(moved)
    assert m["path_error_m"]["t50_200"] == pytest.approx(math.sqrt(2.0))


def test_targets_inside_fraction_half_of_trackers() -> None:
    # Tracker 2's circle is centred 200 m north: it never holds the vessels.
    base = make_run()
    centre = base.centre_ned_m.copy()
    centre[:, :, 1, 0] = 200.0
    assert compute_run_metrics(make_run(centre_ned_m=centre))["targets_inside_fraction"] == 0.5


def test_targets_inside_fraction_over_time_and_horizontal_only() -> None:
    base = make_run(trackers=1, targets=2)
    target = base.target_position_ned_m.copy()
    target[:, :, 0] = [3.0, 4.0, 500.0]  # on the 5 m circle, far below: inside (horizontal)
    target[:, :, 1] = [0.0, 0.0, 0.0]
    target[:, 1::2, 1, 1] = 5.1  # vessel 2 outside at odd samples
    radius = np.full(base.radius_m.shape, 5.0)
    run = make_run(trackers=1, targets=2, target_position_ned_m=target, radius_m=radius)
    # Window samples 500..2000: 1501, of which 750 odd.
    assert compute_run_metrics(run)["targets_inside_fraction"] == pytest.approx(751 / 1501)


def test_phase_error_two_trackers_known_offset() -> None:
    base = make_run()
    gamma = base.gamma_rad.copy()
    gamma[..., 0] = 5.0 + 0.1  # slot 0
    gamma[..., 1] = 5.0  # slot −π/2
    gamma[:, :500, 0] += 1.0  # before 50 s: ignored
    m = compute_run_metrics(make_run(gamma_rad=gamma))
    assert m["phase_error_deg"]["t50_200"] == pytest.approx(math.degrees(0.1))


def test_phase_error_three_trackers_adjacent_pairs_by_slot_rank() -> None:
    base = make_run(trackers=3)
    # Indices hold slots −4π/3 (written as the equivalent +2π/3), 0, −2π/3: ranks 2, 0, 1.
    slot = np.broadcast_to([2 * math.pi / 3, 0.0, -2 * math.pi / 3], base.slot_rad.shape).copy()
    # γ by rank 0, 1, 2 = 0.3, 0.1, 0.0 → adjacent deviations 0.2 and 0.1 (pair 0–2 excluded,
    # which would make the mean 0.2); rank 0 carries 2π extra, since γ is unwrapped.
    gamma = np.broadcast_to([0.0, 0.3 + 2 * math.pi, 0.1], base.gamma_rad.shape).copy()
    m = compute_run_metrics(make_run(trackers=3, slot_rad=slot, gamma_rad=gamma))
    assert m["phase_error_deg"]["t50_200"] == pytest.approx(math.degrees(0.15))


def test_phase_error_zero_when_gammas_agree() -> None:
    base = make_run(trackers=3)
    gamma = np.broadcast_to(base.t_s[None, :, None] * 0.1, base.gamma_rad.shape).copy()
    m = compute_run_metrics(make_run(trackers=3, gamma_rad=gamma))
    assert m["phase_error_deg"]["t50_200"] == pytest.approx(0.0, abs=1e-12)


def test_max_surge_and_min_separation() -> None:
    base = make_run(trackers=3)
    u = base.control_u.copy()
    u[..., 0] = 4.0
    u[1, 700, 2, 0] = 9.5
    u[0, 10, 0, 1] = 20.0  # another channel: ignored
    tracker = base.tracker_position_ned_m.copy()  # 30 m apart along east
    tracker[1, 321, 2] = tracker[1, 321, 1] + [3.0, 4.0, 12.0]  # 13 m once, trackers 2 and 3
    m = compute_run_metrics(make_run(trackers=3, control_u=u, tracker_position_ned_m=tracker))
    assert m["max_surge_mps"] == 9.5
    assert m["min_separation_m"] == pytest.approx(13.0)
    assert compute_run_metrics(base)["min_separation_m"] == pytest.approx(30.0)


def test_single_tracker_gives_nulls() -> None:
    m = compute_run_metrics(make_run(trackers=1))
    assert m["phase_error_deg"]["t50_200"] is None
    assert m["min_separation_m"] is None
    assert m["targets_inside_fraction"] == 1.0


# ---------------------------------------------------------------------------------------------
# Output document, short runs, validation


def test_output_keys_and_json_serialisable() -> None:
    m = compute_run_metrics(with_error([1.0, 2.0, 2.0]))
    assert set(m) == {
        "case",
        "trackers",
        "target_model",
        "vehicle_model",
        "initial_state",
        "seeds",
        "position_rmse_m",
        "horizontal_rmse_m",
        "final_position_rmse_m",
        "diverged_runs",
        "path_error_m",
        "targets_inside_fraction",
        "phase_error_deg",
        "max_surge_mps",
        "min_separation_m",
        "radius_m",
        "options",
    }
    assert set(m["position_rmse_m"]) == {"t50_200", "t0_200", "t50_200_p05", "t50_200_p95"}
    assert (m["case"], m["trackers"], m["seeds"]) == ("spread", 2, 2)
    assert type(m["trackers"]) is int and type(m["diverged_runs"]) is int
    assert type(m["position_rmse_m"]["t50_200"]) is float

    document = metrics_document([m, m], wall_s=1.5, parameters={"sigma_m": 10.0})
    assert json.loads(json.dumps(document, allow_nan=False)) == {
        "runs": [m, m],
        "wall_s": 1.5,
        "parameters": {"sigma_m": 10.0},
    }


def test_short_run_clips_windows() -> None:
    run = with_error([3.0, 4.0, 0.0], t_end_s=30.0)
    m = compute_run_metrics(run)
    assert m["position_rmse_m"]["t0_200"] == pytest.approx(5.0)
    assert m["final_position_rmse_m"] == pytest.approx(5.0)
    assert m["position_rmse_m"]["t50_200"] is None
    assert m["position_rmse_m"]["t50_200_p05"] is None
    assert m["path_error_m"]["t50_200"] is None
    assert m["targets_inside_fraction"] is None
    assert m["phase_error_deg"]["t50_200"] is None
    json.dumps(m, allow_nan=False)


def test_run_starting_after_horizon_is_rejected() -> None:
    base = make_run(t_end_s=1.0)
    with pytest.raises(ValueError, match="200"):
        compute_run_metrics(make_run(t_end_s=1.0, t_s=base.t_s + 300.0))


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("sigma_position_m", np.ones((2, 2001, 2)), "sigma_position_m"),
        ("estimate_position_ned_m", np.zeros((2, 2001, 2, 2, 3)), "estimate_position_ned_m"),
        ("u_max", np.ones(3), "u_max"),
        ("seeds", 3, "seeds"),
        ("trackers", 0, "trackers"),
        ("case", "", "case"),
        ("t_s", np.zeros(2001), "t_s"),
    ],
)
def test_validation_names_the_field(field: str, value: Any, match: str) -> None:
    base = make_run()
    values = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    values[field] = value
    with pytest.raises(ValueError, match=match):
        RunData(**values)


def test_non_finite_input_rejected() -> None:
    base = make_run()
    gamma = base.gamma_rad.copy()
    gamma[0, 3, 1] = np.nan
    with pytest.raises(NonFiniteInputError, match="gamma_rad"):
        make_run(gamma_rad=gamma)


# ---------------------------------------------------------------------------------------------
# CSV


def test_time_series_csv_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    base = make_run(trackers=2, targets=3, t_end_s=5.0)
    arrays = {
        name: rng.normal(size=getattr(base, name).shape)
        for name in (
            "target_position_ned_m",
            "tracker_position_ned_m",
            "tracker_attitude_rad",
            "control_u",
            "estimate_position_ned_m",
            "sigma_position_m",
            "reference_point_ned_m",
            "radius_m",
            "gamma_rad",
        )
    }
    run = make_run(trackers=2, targets=3, t_end_s=5.0, **arrays)
    path = write_time_series_csv(run, 1, tmp_path / "series.csv")
    with path.open(newline="") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], np.array(rows[1:], dtype=np.float64)

    assert len(header) == 1 + 2 * 13 + 3 * 3 + 2 * 3 * 4
    assert header[:4] == ["t_s", "tracker1_north_m", "tracker1_east_m", "tracker1_down_m"]
    assert len(set(header)) == len(header)
    assert body.shape == (run.t_s.size, len(header))
    col = {name: body[:, k] for k, name in enumerate(header)}
    s = 1
    np.testing.assert_array_equal(col["t_s"], run.t_s)
    np.testing.assert_array_equal(col["tracker2_east_m"], run.tracker_position_ned_m[s, :, 1, 1])
    np.testing.assert_array_equal(col["tracker1_yaw_rad"], run.tracker_attitude_rad[s, :, 0, 2])
    np.testing.assert_array_equal(col["tracker2_v_mps"], run.control_u[s, :, 1, 0])
    np.testing.assert_array_equal(col["tracker1_r_rad_s"], run.control_u[s, :, 0, 3])
    np.testing.assert_array_equal(col["tracker2_gamma_rad"], run.gamma_rad[s, :, 1])
    np.testing.assert_array_equal(col["tracker1_radius_m"], run.radius_m[s, :, 0])
    expected_path = np.linalg.norm(
        run.tracker_position_ned_m[s, :, 1] - run.reference_point_ned_m[s, :, 1], axis=-1
    )
    np.testing.assert_allclose(col["tracker2_path_error_m"], expected_path, rtol=1e-15)
    np.testing.assert_array_equal(col["target3_down_m"], run.target_position_ned_m[s, :, 2, 2])
    np.testing.assert_array_equal(
        col["tracker2_target1_estimate_north_m"], run.estimate_position_ned_m[s, :, 1, 0, 0]
    )
    np.testing.assert_array_equal(
        col["tracker1_target3_estimate_sigma_m"], run.sigma_position_m[s, :, 0, 2]
    )


def test_time_series_csv_rejects_bad_seed(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="seed_index"):
        write_time_series_csv(make_run(t_end_s=1.0), 2, tmp_path / "x.csv")
