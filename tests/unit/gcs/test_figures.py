"""Batch-runner figures: each writes a readable 1080 × 720 PNG, headless."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np
import pytest

from gcs.figures import plot_inputs, plot_rmse, plot_top_view
from gcs.metrics import RunData

EXPECTED_SHAPE = (720, 1080)  # 9 × 6 in at 120 dpi


def circling_run(*, trackers: int, targets: int = 3, target_model: str = "paper") -> RunData:
    """Vessels spreading from the origin, trackers circling their mean, errors decaying."""
    rng = np.random.default_rng(trackers)
    S = 2
    t_s = np.arange(0.0, 60.0 + 1e-9, 0.5)
    T, N, M = t_s.size, trackers, targets
    heading = 2 * math.pi * np.arange(M) / M
    target = np.zeros((S, T, M, 3))
    target[..., 0] = t_s[:, None] * 0.5 * np.cos(heading)
    target[..., 1] = t_s[:, None] * 0.5 * np.sin(heading)
    centre = np.zeros((S, T, N, 3))
    centre[..., :2] = target[..., :2].mean(axis=2)[:, :, None]
    spread = np.max(np.hypot(*(target[..., :2] - centre[:, :, :1, :2]).transpose(3, 0, 1, 2)), -1)
    radius = np.broadcast_to((spread + 10.0)[..., None], (S, T, N)).copy()
    slot = -2 * math.pi * np.arange(N) / max(N, 1)
    gamma = np.broadcast_to(0.1 * t_s[None, :, None], (S, T, N))
    phase = gamma + slot
    reference = centre.copy()
    reference[..., 0] += radius * np.cos(phase)
    reference[..., 1] += radius * np.sin(phase)
    reference[..., 2] = -20.0
    error = (
        rng.normal(size=(S, T, N, M, 3)) * (2.0 + 40.0 * np.exp(-t_s / 10.0))[:, None, None, None]
    )
    u = np.zeros((S, T, N, 4))
    u[..., 0] = np.clip(2.0 + 0.2 * t_s, 0.0, 10.0)[:, None]
    u[..., 1:] = np.clip(rng.normal(size=(S, T, N, 3)) * 0.5, -1.0, 1.0)
    fields: dict[str, Any] = {
        "case": "spread",
        "trackers": N,
        "target_model": target_model,
        "vehicle_model": "unicycle",
        "initial_state": "paper",
        "seeds": S,
        "t_s": t_s,
        "target_position_ned_m": target,
        "target_velocity_ned_mps": np.zeros((S, T, M, 3)),
        "tracker_position_ned_m": reference + 1.0,
        "tracker_attitude_rad": np.zeros((S, T, N, 3)),
        "control_u": u,
        "estimate_position_ned_m": target[:, :, None] + error,
        "estimate_velocity_ned_mps": np.zeros((S, T, N, M, 3)),
        "sigma_position_m": np.abs(error[..., 0]),
        "reference_point_ned_m": reference,
        "centre_ned_m": centre,
        "radius_m": radius,
        "gamma_rad": np.array(gamma),
        "slot_rad": np.broadcast_to(slot, (S, T, N)).copy(),
        "u_min": np.array([0.0, -1.0, -1.0, -1.0]),
        "u_max": np.array([10.0, 1.0, 1.0, 1.0]),
    }
    return RunData(**fields)


def assert_png(path: Path) -> None:
    assert path.is_file() and path.stat().st_size > 10_000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = matplotlib.image.imread(path)
    assert image.shape[:2] == EXPECTED_SHAPE
    assert float(np.std(image[..., :3])) > 0.01  # not a blank canvas


def test_plot_inputs_writes_png(tmp_path: Path) -> None:
    path = plot_inputs(circling_run(trackers=2), tmp_path / "inputs.png", seed_index=1)
    assert path == tmp_path / "inputs.png"
    assert_png(path)


def test_plot_rmse_writes_png(tmp_path: Path) -> None:
    runs = [circling_run(trackers=n) for n in (1, 2, 3)] + [
        circling_run(trackers=3, target_model="surface")
    ]
    path = plot_rmse(runs, tmp_path / "rmse.png", title="Average estimation error — spreading")
    assert_png(path)


@pytest.mark.parametrize(("trackers", "targets"), [(3, 3), (1, 1), (2, 2)])
def test_plot_top_view_writes_png(tmp_path: Path, trackers: int, targets: int) -> None:
    # One and two vessels exercise the degenerate hulls (a point, a segment).
    run = circling_run(trackers=trackers, targets=targets)
    assert_png(plot_top_view(run, tmp_path / "top.png"))


def test_bad_arguments_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="seed_index"):
        plot_inputs(circling_run(trackers=1), tmp_path / "x.png", seed_index=2)
    with pytest.raises(ValueError, match="runs"):
        plot_rmse([], tmp_path / "x.png", title="none")


def test_plot_bounds_writes_png_and_needs_the_replay(tmp_path: Path) -> None:
    from dataclasses import replace

    from gcs.figures import plot_bounds

    run = circling_run(trackers=3)
    with pytest.raises(ValueError, match="no bounds replay"):
        plot_bounds(run, tmp_path / "none.png", title="bounds")
    S, T, M = run.seeds, run.t_s.size, run.targets
    run = replace(
        run,
        centralised_position_ned_m=run.target_position_ned_m + 1.0,
        pcrb_position_variance_m2=np.full((S, T, M), 0.5),
    )
    assert_png(plot_bounds(run, tmp_path / "bounds.png", title="bounds"))
