"""Wall time of ``hullwatch-gcs batch --paper`` (issue 2 §5): simulation and figures apart.

6 configurations (sync/spread × N = 1, 2, 3) × 50 seeds × 2000 steps, closed loop. Prints the
median of ``--repeat`` runs of the simulation (``wall_s`` in metrics.json), the time to write
metrics/CSV/figures, and the simulation's rate in (tracker, target) filter steps per second.

    python benchmarks/bench_batch.py [--repeat 3] [--workers 2] [--seeds 50] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from estimator.core.scenario import paper_scenario
from gcs.batch import BatchConfig, run_batch
from gcs.outputs import scenario_parameters, write_outputs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    configs = [
        BatchConfig(scenario=paper_scenario(case, n), seeds=args.seeds)
        for case in ("sync", "spread")
        for n in (1, 2, 3)
    ]
    pairs = sum(c.seeds * c.scenario.trackers * len(c.scenario.vessels) for c in configs)
    steps = configs[0].scenario.steps
    sim_s: list[float] = []
    fig_s: list[float] = []
    for _ in range(args.repeat):
        runs, wall = run_batch(configs, workers=args.workers)
        sim_s.append(wall)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            write_outputs(
                Path(tmp), runs, wall, scenario_parameters(configs[0].scenario, "unicycle")
            )
            fig_s.append(time.perf_counter() - t0)
    sim = statistics.median(sim_s)
    figs = statistics.median(fig_s)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "configurations": len(configs),
        "seeds": args.seeds,
        "steps": steps,
        "workers": args.workers,
        "simulation_s_median": sim,
        "simulation_s_all": sim_s,
        "outputs_s_median": figs,
        "filter_pair_steps_per_s": pairs * (steps + 1) / sim,
        "aim_simulation_s": 5.0,
        "aim_met": sim <= 5.0,
    }
    print(f"machine: {result['machine']}")
    print(f"--paper: {len(configs)} configurations × {args.seeds} seeds × {steps} steps, "
          f"{args.workers} worker(s), {args.repeat} repeats")  # fmt: skip
    print(
        f"simulation (wall_s): median {sim:.2f} s  (runs: {', '.join(f'{s:.2f}' for s in sim_s)})"
    )
    print(f"metrics + CSV + figures: median {figs:.2f} s")
    print(f"rate: {result['filter_pair_steps_per_s'] / 1e6:.2f} M (tracker, target) steps/s")
    print(f"aim ≤ 5 s of simulation on 2 cores → {'PASS' if result['aim_met'] else 'MISS'}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
