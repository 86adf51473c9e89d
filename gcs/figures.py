"""Figures of a batch run: inputs (Fig. 4), average estimation error (Fig. 5–6)
and a top view per case.

Each function selects matplotlib's Agg backend before importing pyplot, so it works on a
headless machine, writes one PNG (9 × 6 in at 120 dpi = 1080 × 720 px) and returns its path.
Plots are in the fleet NED frame; the top view puts north up and east right.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from estimator.core.consistency import chi2_band
from estimator.core.geometry import convex_hull_2d
from estimator.core.types import FloatArray
from gcs.metrics import (
    HORIZON_S,
    WINDOW_START_S,
    RunData,
    centralised_rmse_series,
    nees_series,
    path_error_m,
    pcrb_series,
    phase_deviation_rad,
    position_dof,
    rmse_series,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "FIGURE_DPI",
    "FIGURE_SIZE_IN",
    "plot_bounds",
    "plot_inputs",
    "plot_nees",
    "plot_path_phase",
    "plot_rmse",
    "plot_top_view",
]

FIGURE_SIZE_IN = (9.0, 6.0)
FIGURE_DPI = 120
# Snapshots drawn in the top view (hull and circle), as fractions of the run.
_SNAPSHOT_FRACTIONS = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
# RMSE(t) y-axis: the initial transient (prior errors of tens of metres) would flatten the
# settled part; cap the axis at a multiple of the settled values after this share of the run.
_RMSE_SETTLE_FRACTION = 0.1
_RMSE_CAP_FACTOR = 3.0


def _new_figure(rows: int = 1, *, sharex: bool = False) -> tuple[Figure, list[Axes]]:
    import matplotlib

    # Before pyplot's first import, so a headless machine never needs a display.
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(
        rows, 1, figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI, sharex=sharex, squeeze=False
    )
    return figure, list(axes[:, 0])


def _save(figure: Figure, path: str | Path) -> Path:
    import matplotlib.pyplot as plt

    out = Path(path)
    try:
        figure.savefig(out, dpi=FIGURE_DPI, format="png")
    finally:
        plt.close(figure)
    return out


def _trackers_label(trackers: int) -> str:
    return f"{trackers} tracker" + ("" if trackers == 1 else "s")


def _check_seed(run: RunData, seed_index: int) -> int:
    if isinstance(seed_index, bool) or not 0 <= int(seed_index) < run.seeds:
        raise ValueError(f"seed_index must be in [0, {run.seeds}), got {seed_index!r}")
    return int(seed_index)


def plot_inputs(run: RunData, path: str | Path, seed_index: int = 0) -> Path:
    """Applied inputs v, p, q, r of every tracker vs time, limits dashed (the paper's Fig. 4).

    Parameters
    ----------
    run : RunData
        The batch runner passes the dual-tracker spreading run.
    path : str or Path
        PNG to write.
    seed_index : int
        Seed whose inputs are drawn.

    Returns
    -------
    Path
        ``path``.
    """
    s = _check_seed(run, seed_index)
    figure, axes = _new_figure(4, sharex=True)
    labels = ("v [m/s]", "p [rad/s]", "q [rad/s]", "r [rad/s]")
    for channel, (ax, label) in enumerate(zip(axes, labels, strict=True)):
        for i in range(run.trackers):
            ax.plot(run.t_s, run.control_u[s, :, i, channel], lw=1.0, label=f"tracker {i + 1}")
        limits = (float(run.u_min[channel]), float(run.u_max[channel]))
        for number, bound in enumerate(limits):
            ax.axhline(
                bound, color="k", ls="--", lw=0.8, label="limits u_min, u_max" if number else None
            )
        # Limits and data both in view (a multirotor's u may be reported unsaturated).
        low = min(limits[0], float(np.min(run.control_u[s, :, :, channel])))
        high = max(limits[1], float(np.max(run.control_u[s, :, :, channel])))
        margin = 0.1 * (high - low) if high > low else 1.0
        ax.set_ylim(low - margin, high + margin)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.4)
    # Above the top panel, so it never hides a signal riding on a limit.
    axes[0].legend(
        loc="lower right",
        bbox_to_anchor=(1.0, 1.0),
        fontsize="small",
        ncols=run.trackers + 1,
        frameon=False,
    )
    axes[-1].set_xlabel("t [s]")
    figure.suptitle(
        f"Tracker inputs — {run.case} targets, {_trackers_label(run.trackers)} "
        f"({run.target_model} model), seed {s}"
    )
    figure.tight_layout()
    return _save(figure, path)


def _rmse_label(run: RunData, runs: Sequence[RunData]) -> str:
    label = _trackers_label(run.trackers)
    extras = [
        getattr(run, field)
        for field in ("target_model", "case", "vehicle_model", "initial_state")
        if len({getattr(other, field) for other in runs}) > 1
    ]
    return label + (f" ({', '.join(extras)})" if extras else "")


def _rmse_ylim_top(series: Sequence[tuple[FloatArray, FloatArray]]) -> float:
    """Upper y-limit: all of RMSE(t), capped at a multiple of its settled part's maximum."""
    overall = max(float(np.max(rmse)) for _, rmse in series)
    settled = []
    for t_s, rmse in series:
        start = t_s[0] + _RMSE_SETTLE_FRACTION * (t_s[-1] - t_s[0])
        settled.append(float(np.max(rmse[t_s >= start])))
    top = min(overall, _RMSE_CAP_FACTOR * max(settled))
    return 1.05 * top if top > 0 else 1.0


def plot_rmse(runs: Sequence[RunData], path: str | Path, title: str) -> Path:
    """Average estimation error RMSE(t) vs time, one line per run (the paper's Fig. 5–6).

    Lines are labelled "N trackers", plus the fields (target model, case, …) in which the
    runs differ. The linear y-axis starts at 0 and is capped at 3× the largest value after
    the first 10 % of the run, so the initial transient does not flatten the settled part.

    Parameters
    ----------
    runs : sequence of RunData
        At least one run.
    path : str or Path
        PNG to write.
    title : str
        Figure title.

    Returns
    -------
    Path
        ``path``.
    """
    if not runs:
        raise ValueError("runs must hold at least one RunData")
    figure, axes = _new_figure()
    ax = axes[0]
    series = [(run.t_s, rmse_series(run)) for run in runs]
    for run, (t_s, rmse) in zip(runs, series, strict=True):
        ax.plot(t_s, rmse, lw=1.2, label=_rmse_label(run, runs))
    ax.set_ylim(0.0, _rmse_ylim_top(series))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("average estimation error RMSE [m]")
    ax.set_title(title)
    ax.grid(True, alpha=0.4)
    ax.legend(loc="upper right")
    figure.tight_layout()
    return _save(figure, path)


def plot_bounds(run: RunData, path: str | Path, title: str) -> Path:
    """RMSE(t) of the distributed filter, of a centralised EKF given every range, and the PCRB.

    One configuration; the window t ∈ [50, 200] s of the ``bounds`` metrics is shaded. Same
    y-axis cap as :func:`plot_rmse`.
    """
    if run.centralised_position_ned_m is None or run.pcrb_position_variance_m2 is None:
        raise ValueError("the run has no bounds replay")
    figure, axes = _new_figure()
    ax = axes[0]
    series = [
        (rmse_series(run), "distributed EKF (each tracker, Algorithm 1)", "-"),
        (centralised_rmse_series(run), "centralised EKF (every tracker's ranges)", "--"),
        (pcrb_series(run), "PCRB along the flown paths", ":"),
    ]
    for values, label, style in series:
        ax.plot(run.t_s, values, lw=1.4, ls=style, label=label)
    ax.axvspan(WINDOW_START_S, min(HORIZON_S, float(run.t_s[-1])), color="0.9", zorder=0)
    ax.set_ylim(0.0, _rmse_ylim_top([(run.t_s, v) for v, _, _ in series]))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position RMSE [m]")
    ax.set_title(title)
    ax.grid(True, alpha=0.4)
    ax.legend(loc="upper right")
    figure.tight_layout()
    return _save(figure, path)


def plot_nees(runs: Sequence[RunData], path: str | Path, title: str) -> Path:
    """Position NEES vs time (log scale), one line per run, with the 95 % band of each dof.

    Each line is the NEES averaged over seeds, then over trackers and targets; the dashed
    lines are the 95 % χ² band of an average over S seeds (its expected value is the dof).
    """
    if not runs or any(r.nees_position is None for r in runs):
        raise ValueError("runs must hold at least one RunData with NEES")
    figure, axes = _new_figure()
    ax = axes[0]
    bands: set[tuple[int, int]] = set()
    for run in runs:
        series = np.maximum(nees_series(run, "position"), 1e-3)
        ax.plot(run.t_s, series, lw=1.0, label=_rmse_label(run, runs))
        bands.add((position_dof(run), run.seeds))
    for dof, seeds in sorted(bands):
        lo, hi = chi2_band(dof, seeds)
        ax.axhline(dof, color="k", lw=0.8)
        for y in (lo, hi):
            ax.axhline(y, color="k", lw=0.8, ls="--")
        ax.text(run.t_s[-1], hi, f" 95 % band, dof {dof}, {seeds} seeds", va="bottom", ha="right")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("average position NEES")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right")
    figure.tight_layout()
    return _save(figure, path)


def plot_path_phase(
    runs: Sequence[RunData], labels: Sequence[str], path: str | Path, title: str
) -> Path:
    """Path error (mean over seeds and trackers) and |phase error| vs time, one line per run."""
    if not runs or len(labels) != len(runs):
        raise ValueError("one label per run is required")
    figure, axes = _new_figure(2, sharex=True)
    for run, label in zip(runs, labels, strict=True):
        axes[0].plot(run.t_s, np.mean(path_error_m(run), axis=(0, 2)), lw=1.0, label=label)
        if run.trackers > 1:
            phase = np.degrees(np.mean(np.abs(phase_deviation_rad(run)), axis=(0, 2)))
            axes[1].plot(run.t_s, phase, lw=1.0, label=label)
    axes[0].set_ylabel("path error [m]")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("|phase error| [deg]")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("t [s]")
    axes[0].set_title(title)
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right")
    figure.tight_layout()
    return _save(figure, path)


def _closed(points_ne: FloatArray) -> FloatArray:
    return np.asarray(np.vstack([points_ne, points_ne[:1]]), dtype=np.float64)


def plot_top_view(run: RunData, path: str | Path, seed_index: int = 0) -> Path:
    """Top view (east right, north up): vessel tracks and hull, tracker 1's circle, paths.

    The hull of the true vessel positions (eq. 7's convex hull) and the circle tracker 1
    flies (centre and radius, eqs. 7–8) are drawn at the start, one third, two thirds and the
    end of the run; markers show where each vessel and tracker starts.

    Parameters
    ----------
    run : RunData
    path : str or Path
        PNG to write.
    seed_index : int
        Seed drawn.

    Returns
    -------
    Path
        ``path``.
    """
    s = _check_seed(run, seed_index)
    figure, axes = _new_figure()
    ax = axes[0]
    targets = run.target_position_ned_m[s]  # (T, M, 3)
    trackers = run.tracker_position_ned_m[s]  # (T, N, 3)

    for j in range(run.targets):
        (line,) = ax.plot(targets[:, j, 1], targets[:, j, 0], lw=1.5, label=f"vessel {j + 1}")
        ax.plot(targets[0, j, 1], targets[0, j, 0], "s", color=line.get_color(), ms=6)
    for i in range(run.trackers):
        (line,) = ax.plot(
            trackers[:, i, 1], trackers[:, i, 0], lw=0.7, alpha=0.8, label=f"tracker {i + 1}"
        )
        ax.plot(trackers[0, i, 1], trackers[0, i, 0], "^", color=line.get_color(), ms=7)

    n_samples = run.t_s.shape[0]
    snapshots = sorted({round(f * (n_samples - 1)) for f in _SNAPSHOT_FRACTIONS})
    angle = np.linspace(0.0, 2.0 * np.pi, 181)
    for number, k in enumerate(snapshots):
        points_ne = targets[k, :, :2]
        hull = _closed(points_ne[convex_hull_2d(points_ne)])
        centre = run.centre_ned_m[s, k, 0]
        radius = float(run.radius_m[s, k, 0])
        first = number == 0
        ax.plot(
            hull[:, 1], hull[:, 0], "k-", lw=0.9, alpha=0.7, label="vessel hull" if first else None
        )
        ax.plot(
            centre[1] + radius * np.sin(angle),
            centre[0] + radius * np.cos(angle),
            "--",
            color="tab:gray",
            lw=0.9,
            label="tracker 1 circle" if first else None,
        )
        ax.plot(centre[1], centre[0], "k+", ms=8)
        ax.annotate(
            f"t = {run.t_s[k]:.0f} s",
            (centre[1] + radius * np.sin(np.pi / 4), centre[0] + radius * np.cos(np.pi / 4)),
            fontsize="x-small",
            color="tab:gray",
        )

    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(
        f"Top view — {run.case} targets, {_trackers_label(run.trackers)}, seed {s} "
        "(squares/triangles: starts)"
    )
    ax.grid(True, alpha=0.4)
    ax.legend(loc="best", fontsize="small")
    figure.tight_layout()
    return _save(figure, path)
