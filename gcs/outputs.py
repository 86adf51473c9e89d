"""Write a run folder's products: metrics.json, the figures (PNG) and CSV time series.

Shared by ``batch`` and (later) ``report``, so both leave the same files with the same
definitions (docs/design.md §6).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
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


def write_outputs(
    out_dir: Path,
    runs: Sequence[RunData],
    wall_s: float,
    parameters: dict[str, Any],
    *,
    make_figures: bool = True,
) -> tuple[dict[str, Any], list[Path]]:
    """Write metrics.json, one CSV (seed 0) per run and the figures; return the document and
    the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = [compute_run_metrics(r) for r in runs]
    document = metrics_document(metrics, wall_s, parameters)
    written: list[Path] = []
    path = out_dir / "metrics.json"
    path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    written.append(path)
    for run in runs:
        written.append(
            write_time_series_csv(run, 0, out_dir / f"timeseries-{run_label(run)}-seed0.csv")
        )
    if make_figures:
        written.extend(write_figures(out_dir, runs))
    return document, written


def write_figures(out_dir: Path, runs: Sequence[RunData]) -> list[Path]:
    """Fig. 4 (inputs of the dual trackers, spreading case), Fig. 5/6 (RMSE vs time per case),
    a top view per case and, for its largest N, the distributed / centralised / PCRB figure."""
    written: list[Path] = []
    by_case: dict[str, list[RunData]] = {}
    for run in runs:
        by_case.setdefault(run.case, []).append(run)
    # Fig. 4: the paper plots the dual trackers of the spreading case; fall back sensibly.
    dual = [r for r in runs if r.trackers == 2]
    preferred = (
        [r for r in dual if r.case == "spread"] or dual or [max(runs, key=lambda r: r.trackers)]
    )
    fig4 = preferred[0]
    written.append(figures.plot_inputs(fig4, out_dir / f"fig4_inputs_{run_label(fig4)}.png"))
    titles = {"sync": "synchronized targets (Fig. 5)", "spread": "spreading targets (Fig. 6)"}
    case_names = {"sync": "synchronized targets", "spread": "spreading targets"}
    for case, case_runs in by_case.items():
        number = {"sync": "fig5", "spread": "fig6"}.get(case, "rmse")
        title = f"Average estimation error, {titles.get(case, case)}"
        written.append(figures.plot_rmse(case_runs, out_dir / f"{number}_rmse_{case}.png", title))
        top = max(case_runs, key=lambda r: r.trackers)
        written.append(figures.plot_top_view(top, out_dir / f"top_view_{run_label(top)}.png"))
        if top.centralised_position_ned_m is not None:
            bounds_title = f"Distributed, centralised and PCRB, {case_names.get(case, case)}, "
            bounds_title += f"N = {top.trackers}"
            path = out_dir / f"bounds_{run_label(top)}.png"
            written.append(figures.plot_bounds(top, path, bounds_title))
        if all(r.nees_position is not None for r in case_runs):
            nees_title = f"Position NEES, {case_names.get(case, case)}"
            written.append(figures.plot_nees(case_runs, out_dir / f"nees_{case}.png", nees_title))
            written.append(write_nees_series(case_runs, out_dir / f"nees_{case}.json"))
    return written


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
