"""``hullwatch-gcs batch --compare A B …``: estimation presets side by side on the same seeds.

Every preset (:mod:`estimator.core.presets`) flies the same configurations (case × N) and seeds
through :func:`gcs.batch.run_batch`; the table gives per configuration each preset's RMSE over
t ∈ [50, 200] s, its ratio to the first preset's, the position ANEES against its 95 % χ² band
and the diverged runs. :func:`write_comparison` writes ``compare.json``, ``compare.csv`` and
``compare.png`` (the RMSE per configuration, one bar per preset).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from gcs.cli_base import EXIT_FAILURE, EXIT_OK, EXIT_USAGE

__all__ = ["COLUMNS", "cmd_compare", "comparison_rows", "write_comparison"]

#: Columns of compare.csv (one row per configuration and preset).
COLUMNS = (
    "case",
    "trackers",
    "preset",
    "target_model",
    "seeds",
    "rmse_t50_200_m",
    "ratio_to_first",
    "anees_position",
    "anees_band_low",
    "anees_band_high",
    "anees_inside_band",
    "anees_state",
    "nis",
    "diverged_runs",
)


def comparison_rows(
    names: Sequence[str], metrics_by_name: Mapping[str, Sequence[Mapping[str, Any]]]
) -> list[dict[str, Any]]:
    """One row per configuration and preset from each preset's run metrics (same order).

    ``metrics_by_name[name]`` are :func:`gcs.metrics.compute_run_metrics` results, one per
    configuration, in the same configuration order for every preset.
    """
    first = list(metrics_by_name[names[0]])
    rows: list[dict[str, Any]] = []
    for i, reference in enumerate(first):
        ref_rmse = reference["position_rmse_m"]["t50_200"]
        for name in names:
            m = metrics_by_name[name][i]
            if (m["case"], m["trackers"]) != (reference["case"], reference["trackers"]):
                raise ValueError("every preset must fly the same configurations in order")
            rmse = m["position_rmse_m"]["t50_200"]
            nees = m["consistency"]["nees_position"]
            low, high = nees["band"]
            mean = nees["mean"]
            rows.append(
                {
                    "case": m["case"],
                    "trackers": m["trackers"],
                    "preset": name,
                    "target_model": m["target_model"],
                    "seeds": m["seeds"],
                    "rmse_t50_200_m": rmse,
                    "ratio_to_first": None if not ref_rmse else rmse / ref_rmse,
                    "anees_position": mean,
                    "anees_band_low": low,
                    "anees_band_high": high,
                    "anees_inside_band": None if mean is None else bool(low <= mean <= high),
                    "anees_state": m["consistency"]["nees_state"]["mean"],
                    "nis": m["consistency"]["nis"]["mean"],
                    "diverged_runs": m["diverged_runs"],
                }
            )
    return rows


def write_comparison(
    out_dir: Path,
    names: Sequence[str],
    rows: Sequence[Mapping[str, Any]],
    parameters: Mapping[str, Any],
    *,
    make_figure: bool = True,
) -> list[Path]:
    """Write compare.json (rows and parameters), compare.csv and compare.png; their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    path = out_dir / "compare.json"
    document = {"presets": list(names), "rows": list(rows), "parameters": dict(parameters)}
    path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    written.append(path)
    path = out_dir / "compare.csv"
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row[k] is None else row[k]) for k in COLUMNS})
    written.append(path)
    if make_figure:
        written.append(_plot(out_dir / "compare.png", names, rows))
    return written


def _plot(path: Path, names: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> Path:
    import matplotlib

    matplotlib.use("Agg")  # before pyplot: no display needed
    import matplotlib.pyplot as plt
    import numpy as np

    configs = list(dict.fromkeys((r["case"], r["trackers"]) for r in rows))
    rmse = {(r["case"], r["trackers"], r["preset"]): r["rmse_t50_200_m"] for r in rows}
    x = np.arange(len(configs), dtype=np.float64)
    width = 0.8 / len(names)
    figure, axes = plt.subplots(figsize=(9.0, 6.0), dpi=120)
    for j, name in enumerate(names):
        values = [rmse[(c, n, name)] or np.nan for c, n in configs]
        axes.bar(x + (j - (len(names) - 1) / 2) * width, values, width, label=name)
    axes.set_xticks(x, [f"{c} N={n}" for c, n in configs])
    axes.set_ylabel("position RMSE over t ∈ [50, 200] s (m)")
    axes.set_title("Estimation presets on the same seeds")
    axes.grid(axis="y", alpha=0.3)
    axes.legend()
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)
    return path


def cmd_compare(args: argparse.Namespace, configs_for: Callable[..., tuple[list[Any], Any]]) -> int:
    """``batch --compare``: fly each preset on the same configurations and seeds; table+files.

    ``configs_for(args, preset)`` builds the batch configurations of ``args`` with ``preset``
    applied (the batch command's own option handling, so every other flag still counts).
    """
    from datetime import datetime

    from rich.console import Console
    from rich.table import Table

    from estimator.core.scenario import ScenarioError
    from gcs.batch import run_batch
    from gcs.metrics import compute_run_metrics
    from gcs.outputs import scenario_parameters

    prog = "hullwatch-gcs batch"
    names = list(dict.fromkeys(args.compare))
    if args.filter:
        print(f"{prog}: error: --compare and --filter exclude each other", file=sys.stderr)
        return EXIT_USAGE
    try:
        configs = {name: configs_for(args, name)[0] for name in names}
    except (ScenarioError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    out_dir: Path = args.out or Path("runs") / datetime.now().strftime("compare-%Y%m%d-%H%M%S")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"{prog}: error: cannot create {out_dir}: {exc.strerror}", file=sys.stderr)
        return EXIT_FAILURE
    console = Console(stderr=True)
    first = configs[names[0]]
    console.print(
        f"[bold]hullwatch batch --compare[/]: {', '.join(names)} × {len(first)} "
        f"configuration(s) × {first[0].seeds} seeds → {out_dir}"
    )
    metrics: dict[str, list[dict[str, Any]]] = {}
    parameters: dict[str, Any] = {"seeds": first[0].seeds, "presets": {}}
    for name in names:
        runs, wall_s = run_batch(configs[name], workers=args.workers)
        metrics[name] = [compute_run_metrics(r) for r in runs]
        sc = configs[name][0].scenario
        parameters["presets"][name] = scenario_parameters(sc, configs[name][0].vehicle_model)
        if not args.no_progress:
            console.print(f"  {name}: {wall_s:.1f} s wall")
    rows = comparison_rows(names, metrics)
    written = write_comparison(out_dir, names, rows, parameters, make_figure=not args.no_figures)
    table = Table(title="Hullwatch batch --compare (RMSE over t ∈ [50, 200] s)")
    for col in ("case", "N", "preset", "RMSE m", "ratio", "ANEES pos", "band", "diverged"):
        table.add_column(col, justify="right")
    for r in rows:
        inside = "" if r["anees_inside_band"] is None else (" ✓" if r["anees_inside_band"] else "")
        table.add_row(
            str(r["case"]),
            str(r["trackers"]),
            str(r["preset"]),
            _fmt(r["rmse_t50_200_m"], ".2f"),
            _fmt(r["ratio_to_first"], ".3f"),
            _fmt(r["anees_position"], ".2f") + inside,
            f"{r['anees_band_low']:.2f}–{r['anees_band_high']:.2f}",
            f"{r['diverged_runs']}/{r['seeds']}",
        )
    Console(width=max(120, Console().width)).print(table)
    console.print(f"wrote {len(written)} files to {out_dir} (compare.json, compare.csv, PNG)")
    return EXIT_OK


def _fmt(value: float | None, spec: str) -> str:
    return "—" if value is None else format(value, spec)
