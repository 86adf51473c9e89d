"""Write a run folder's products: metrics.json, the figures (PNG) and CSV time series.

Shared by ``batch`` and (later) ``report``, so both leave the same files with the same
definitions (docs/design.md §6). The files are independent of one another, so they are written
by ``workers`` forked processes (each inherits the runs; only file names and the small metric
dictionaries travel back), giving the same bytes as one process does.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import Any

from estimator.core.consistency import chi2_band
from estimator.core.scenario import Scenario
from gcs import figures
from gcs.metrics import (
    RunData,
    compute_run_metrics,
    metrics_document,
    nees_series,
    position_dof,
    write_time_series_csv,
)


def scenario_parameters(scenario: Scenario, vehicle_model: str) -> dict[str, Any]:
    """The parameter values of a run, JSON-ready (for metrics.json and the README table)."""
    params: dict[str, Any] = {
        "dt_s": scenario.dt_s,
        "duration_s": scenario.duration_s,
        "vehicle_model": vehicle_model,
        "initial_state": scenario.initial_state,
        "graph": asdict(scenario.graph),
        "sensor": asdict(scenario.sensor),
        "filter": {
            k: v for k, v in asdict(scenario.filter).items() if not k.startswith("prior_mean")
        },
        "control": asdict(scenario.control),
        "unicycle": asdict(scenario.unicycle),
    }
    if vehicle_model == "multirotor":
        params["multirotor"] = asdict(scenario.multirotor)
    if params["sensor"]["max_range_m"] == float("inf"):
        params["sensor"]["max_range_m"] = None  # JSON has no Infinity
    return params


def run_label(run: RunData) -> str:
    """File-name stem of one run: case, N, and non-default models."""
    label = f"{run.case}-n{run.trackers}"
    if run.target_model != "paper":
        label += f"-{run.target_model}"
    if run.vehicle_model != "unicycle":
        label += f"-{run.vehicle_model}"
    if run.label:
        label += f"-{run.label}"
    return label


def default_output_workers() -> int:
    """Processes writing a run folder by default: one per core, at most two."""
    return min(2, os.cpu_count() or 1)


def write_outputs(
    out_dir: Path,
    runs: Sequence[RunData],
    wall_s: float,
    parameters: dict[str, Any],
    *,
    make_figures: bool = True,
    workers: int | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """Write metrics.json, one CSV (seed 0) per run and the figures; return the document and
    the files written (in that order). ``workers`` processes share the work (default
    :func:`default_output_workers`); the files do not depend on it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    figure_jobs = figure_jobs_for(out_dir, runs) if make_figures else []
    csv_jobs: list[Callable[[], Any]] = [
        partial(write_time_series_csv, run, 0, out_dir / f"timeseries-{run_label(run)}-seed0.csv")
        for run in runs
    ]
    metric_jobs: list[Callable[[], Any]] = [partial(compute_run_metrics, run) for run in runs]
    # The slowest jobs (figures) first, so the last ones to finish are short.
    results = run_jobs([*figure_jobs, *metric_jobs, *csv_jobs], workers)
    figure_paths = results[: len(figure_jobs)]
    metrics = results[len(figure_jobs) : len(figure_jobs) + len(runs)]
    csv_paths = results[len(figure_jobs) + len(runs) :]
    document = metrics_document(metrics, wall_s, parameters)
    path = out_dir / "metrics.json"
    path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    return document, [path, *csv_paths, *figure_paths]


#: The jobs of the current :func:`run_jobs` call, inherited by its forked workers.
_JOBS: Sequence[Callable[[], Any]] = ()


def _run_job(index: int) -> Any:
    return _JOBS[index]()


def run_jobs(jobs: Sequence[Callable[[], Any]], workers: int | None = None) -> list[Any]:
    """``[job() for job in jobs]``, shared by ``workers`` forked processes when there are
    several (the jobs and their data are inherited, not pickled; results come back pickled,
    in order). An exception in a job is raised here."""
    global _JOBS
    n = default_output_workers() if workers is None else workers
    if n <= 1 or len(jobs) < 2 or "fork" not in mp.get_all_start_methods():
        return [job() for job in jobs]
    _JOBS = jobs
    try:
        with mp.get_context("fork").Pool(min(n, len(jobs))) as pool:
            return pool.map(_run_job, range(len(jobs)), chunksize=1)
    finally:
        _JOBS = ()


def write_figures(out_dir: Path, runs: Sequence[RunData]) -> list[Path]:
    """Fig. 4 (inputs of the dual trackers, spreading case), Fig. 5/6 (RMSE vs time per case),
    a top view per case and, for its largest N, the distributed / centralised / PCRB figure (in
    this process)."""
    return [job() for job in figure_jobs_for(out_dir, runs)]


def figure_jobs_for(out_dir: Path, runs: Sequence[RunData]) -> list[Callable[[], Path]]:
    """The figure files of :func:`write_figures`, each as a job writing one file."""
    jobs: list[Callable[[], Path]] = []
    by_case: dict[str, list[RunData]] = {}
    for run in runs:
        by_case.setdefault(run.case, []).append(run)
    # Fig. 4: the paper plots the dual trackers of the spreading case; fall back sensibly.
    dual = [r for r in runs if r.trackers == 2]
    preferred = (
        [r for r in dual if r.case == "spread"] or dual or [max(runs, key=lambda r: r.trackers)]
    )
    fig4 = preferred[0]
    jobs.append(partial(figures.plot_inputs, fig4, out_dir / f"fig4_inputs_{run_label(fig4)}.png"))
    titles = {"sync": "synchronized targets (Fig. 5)", "spread": "spreading targets (Fig. 6)"}
    case_names = {"sync": "synchronized targets", "spread": "spreading targets"}
    for case, case_runs in by_case.items():
        number = {"sync": "fig5", "spread": "fig6"}.get(case, "rmse")
        title = f"Average estimation error, {titles.get(case, case)}"
        jobs.append(
            partial(figures.plot_rmse, case_runs, out_dir / f"{number}_rmse_{case}.png", title)
        )
        top = max(case_runs, key=lambda r: r.trackers)
        jobs.append(partial(figures.plot_top_view, top, out_dir / f"top_view_{run_label(top)}.png"))
        if top.centralised_position_ned_m is not None:
            bounds_title = f"Distributed, centralised and PCRB, {case_names.get(case, case)}, "
            bounds_title += f"N = {top.trackers}"
            path = out_dir / f"bounds_{run_label(top)}.png"
            jobs.append(partial(figures.plot_bounds, top, path, bounds_title))
        if all(r.nees_position is not None for r in case_runs):
            nees_title = f"Position NEES, {case_names.get(case, case)}"
            jobs.append(
                partial(figures.plot_nees, case_runs, out_dir / f"nees_{case}.png", nees_title)
            )
            jobs.append(partial(write_nees_series, case_runs, out_dir / f"nees_{case}.json"))
    return jobs


def write_nees_series(runs: Sequence[RunData], path: Path) -> Path:
    """The series of a NEES figure (one sample a second) as JSON: per run, the position and
    full-state NEES averaged over seeds, trackers and targets, with their 95 % χ² bands."""
    first = runs[0]
    step = max(1, round(1.0 / float(first.t_s[1] - first.t_s[0]))) if first.t_s.size > 1 else 1
    document: dict[str, Any] = {"t_s": first.t_s[::step].tolist(), "runs": []}
    for run in runs:
        d = position_dof(run)
        document["runs"].append(
            {
                "label": run_label(run),
                "trackers": run.trackers,
                "target_model": run.target_model,
                "seeds": run.seeds,
                "nees_position": nees_series(run, "position")[::step].tolist(),
                "nees_position_band": list(chi2_band(d, run.seeds)),
                "nees_state": nees_series(run, "state")[::step].tolist(),
                "nees_state_band": list(chi2_band(2 * d, run.seeds)),
            }
        )
    path.write_text(json.dumps(document, allow_nan=False) + "\n")
    return path


def results_markdown(documents: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of the runs of one or more metrics.json documents (for the README)."""

    def f(value: float | None, spec: str) -> str:
        return "—" if value is None else format(value, spec)

    lines = [
        "| case | N | target model | RMSE t50–200 (m) | p05–p95 (m) | final RMSE (m) | "
        "horizontal t50–200 (m) | diverged | path error (m) | targets inside | "
        "phase error (°) | max v (m/s) | min separation (m) | centralised t50–200 (m) | "
        "PCRB t50–200 (m) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for doc in documents:
        for r in doc["runs"]:
            rm = r["position_rmse_m"]
            b = r.get("bounds", {})
            lines.append(
                f"| {r['case']} | {r['trackers']} | {r['target_model']} | "
                f"{f(rm['t50_200'], '.2f')} | {f(rm['t50_200_p05'], '.1f')}–"
                f"{f(rm['t50_200_p95'], '.1f')} | {f(r['final_position_rmse_m'], '.2f')} | "
                f"{f(r['horizontal_rmse_m']['t50_200'], '.2f')} | "
                f"{r['diverged_runs']}/{r['seeds']} | {f(r['path_error_m']['t50_200'], '.2f')} | "
                f"{f(r['targets_inside_fraction'], '.3f')} | "
                f"{f(r['phase_error_deg']['t50_200'], '.2f')} | {f(r['max_surge_mps'], '.1f')} | "
                f"{f(r['min_separation_m'], '.1f')} | {f(b.get('centralised_rmse_m'), '.2f')} | "
                f"{f(b.get('pcrb_m'), '.2f')} |"
            )
    return "\n".join(lines) + "\n"
