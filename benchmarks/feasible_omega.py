"""Spreading case, N trackers, 400 s, without and with ``[control] feasible_omega``: path and
phase error vs time (PNG) and the series they come from (JSON, one sample a second).

    PYTHONPATH=. .venv/bin/python benchmarks/feasible_omega.py --seeds 50 \
        --out docs/results/estimation
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from estimator.core.scenario import paper_scenario
from gcs.batch import BatchConfig, run_batch
from gcs.figures import plot_path_phase
from gcs.metrics import path_error_m, phase_deviation_rad


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--trackers", type=int, default=3)
    parser.add_argument("--duration", type=float, default=400.0)
    parser.add_argument("--omega-bar", type=float, default=0.1, help="ω̄ (rad/s)")
    parser.add_argument("--out", type=Path, default=Path("runs/feasible_omega"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    base = replace(paper_scenario("spread", args.trackers), duration_s=args.duration)
    base = replace(base, control=replace(base.control, omega_bar_rad_s=args.omega_bar))
    stem = "feasible_omega" if args.omega_bar == 0.1 else f"feasible_omega_{args.omega_bar:g}"
    runs, labels, series, summary = [], [], {}, {}
    for feasible in (False, True):
        sc = replace(base, control=replace(base.control, feasible_omega=feasible))
        (run,), wall = run_batch([BatchConfig(scenario=sc, seeds=args.seeds)], workers=1)
        label = f"feasible ω̄ ≤ {args.omega_bar:g}" if feasible else f"ω̄ = {args.omega_bar:g} rad/s"
        runs.append(run)
        labels.append(label)
        every = max(1, round(1.0 / sc.dt_s))
        path = np.mean(path_error_m(run), axis=(0, 2))
        phase = np.degrees(np.mean(np.abs(phase_deviation_rad(run)), axis=(0, 2)))
        radius = np.mean(run.radius_m, axis=(0, 2))
        saturated = np.mean(run.control_u[..., 0] >= sc.unicycle.u_max[0] - 1e-9, axis=(0, 2))
        key = "feasible" if feasible else "paper"
        series[key] = {
            "path_error_m": path[::every].tolist(),
            "phase_error_deg": phase[::every].tolist(),
            "radius_m": radius[::every].tolist(),
            "surge_saturated_fraction": saturated[::every].tolist(),
        }
        late = run.t_s >= 50.0 - 1e-6
        end = run.t_s >= run.t_s[-1] - 100.0 - 1e-6
        summary[key] = {
            "path_error_m_t50_end": float(np.mean(path[late])),
            "phase_error_deg_t50_end": float(np.mean(phase[late])),
            "path_error_m_last100s": float(np.mean(path[end])),
            "phase_error_deg_last100s": float(np.mean(phase[end])),
            "radius_m_final": float(radius[-1]),
            "surge_saturated_fraction_t50_end": float(np.mean(saturated[late])),
            "wall_s": wall,
        }
        print(key, json.dumps(summary[key]))
    document = {
        "case": "spread",
        "trackers": args.trackers,
        "seeds": args.seeds,
        "duration_s": args.duration,
        "omega_bar_rad_s": args.omega_bar,
        "t_s": runs[0].t_s[:: max(1, round(1.0 / base.dt_s))].tolist(),
        "series": series,
        "summary": summary,
    }
    (args.out / f"{stem}.json").write_text(json.dumps(document, indent=1) + "\n")
    title = (
        f"Spreading case, N = {args.trackers}, {args.seeds} seeds, ω̄ = {args.omega_bar:g} rad/s:"
        " path and phase error"
    )
    plot_path_phase(runs, labels, args.out / f"{stem}.png", title)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
