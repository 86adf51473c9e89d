"""``hullwatch-gcs``: the ground-station command line.

Every subcommand is listed in :data:`COMMANDS` with the module that registers it; ``batch`` (the
in-process reproduction of the paper's Section IV) lives here. Errors are one line and exit
with code 2 (bad input) or 1 (failure), never a traceback. A bare ``hullwatch-gcs`` prints the
commands and exits 2, as a usage error (argparse's convention, as git's missing-subcommand
exit is non-zero).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from estimator.core import cli_values
from estimator.core.presets import preset_names
from gcs.cli_base import EXIT_FAILURE, EXIT_OK, EXIT_USAGE, OneLineParser

if TYPE_CHECKING:  # the scenario pulls in numpy and the tracker: imported where it is used
    from estimator.core.scenario import GraphConfig, Scenario

#: Every subcommand, in the order of the help: the module whose ``register(subparsers)`` adds
#: it (with ``set_defaults(func=...)``, ``func(args) -> int`` being the exit code) and its
#: one-line help. ``main`` imports only the module of the command it runs, so that ``--help``,
#: ``arm`` or ``track`` do not pay for scipy, matplotlib, rich or pymavlink they do not use.
COMMANDS: dict[str, tuple[str, str]] = {
    "batch": ("gcs.cli", "run the closed loop in-process for many seeds (reproduces Section IV)"),
    "up": ("gcs.launch", "run the demo: simulator, one companion per UAV, recorder, live monitor"),
    "monitor": ("gcs.monitor", "live table of a MAVLink fleet (and Hullwatch's Zenoh status)"),
    "arm": ("gcs.commands", "arm the motors (COMMAND_LONG ARM_DISARM)"),
    "disarm": ("gcs.commands", "disarm the motors"),
    "land": ("gcs.commands", "land where it is (NAV_LAND)"),
    "rtl": ("gcs.commands", "return to launch (NAV_RETURN_TO_LAUNCH)"),
    "mode": ("gcs.commands", "change flight mode (DO_SET_MODE)"),
    "takeoff": ("gcs.commands", "take off to ALT m above home (armed, GUIDED)"),
    "track": ("gcs.commands", "ask the companions to start/stop tracking (Zenoh)"),
    "record": (
        "gcs.record",
        "record the MAVLink stream (tlog) and the companions' Zenoh status (JSONL)",
    ),
    "report": (
        "gcs.report",
        "turn a recorded run into metrics.json and the figures (batch definitions)",
    ),
    "replay": (
        "gcs.replay",
        "re-run the estimator core from a run's recorded inputs and compare the estimates",
    ),
    "router": (
        "gcs.router",
        "a Zenoh router for fleets on several machines (TLS, mTLS, user/password)",
    ),
    "scenario": (
        "gcs.scenario_tool",
        "print the default scenario as commented TOML, or check a scenario file",
    ),
    "sweep": (
        "gcs.sweep",
        "batches over a grid of scenario parameters (local pool or a Dask cluster)",
    ),
}


def _register(module: str) -> Callable[[Any], None]:
    """The ``register`` of a subcommand module (imported only when its command is wanted)."""
    return cast("Callable[[Any], None]", importlib.import_module(module).register)


_positive_int = cli_values.integer_in(1)
_north_east = cli_values.north_east
_positive_float = cli_values.positive_float


def parse_graph(text: str) -> GraphConfig:
    """``complete`` | ``ring`` | ``path`` | ``geometric:RADIUS[:SEED]`` | edges ``1-2,2-3``."""
    from estimator.core.scenario import GraphConfig, ScenarioError

    if text in ("complete", "ring", "path"):
        return GraphConfig(kind=text)  # type: ignore[arg-type]
    if text.startswith("geometric"):
        parts = text.split(":")
        try:
            if not 2 <= len(parts) <= 3 or parts[0] != "geometric":
                raise ValueError
            radius = float(parts[1])
            seed = int(parts[2]) if len(parts) == 3 else 0
            return GraphConfig(kind="geometric", radius=radius, seed=seed)
        except ScenarioError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"a geometric graph is geometric:RADIUS or geometric:RADIUS:SEED; got {text!r}"
            ) from None
    edges = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("-")
        if not sep or not a.isdigit() or not b.isdigit():
            raise argparse.ArgumentTypeError(
                "graph must be complete, ring, path, geometric:RADIUS[:SEED] or edges like "
                f"1-2,2-3; got {text!r}"
            )
        edges.append((int(a), int(b)))
    return GraphConfig(kind="edges", edges=tuple(edges))


def build_parser(command: str | None = None) -> OneLineParser:
    """The command line; with ``command``, only that subcommand's module is imported (the
    others are listed by name and help, from :data:`COMMANDS`), else every module is."""
    parser = OneLineParser(
        prog="hullwatch-gcs",
        description="Hullwatch ground station: batch experiments, monitor, commands, router.",
        epilog=cli_values.examples(
            "hullwatch-gcs up --lockstep --duration 200",
            "hullwatch-gcs arm --all && hullwatch-gcs track start --all",
        ),
    )
    cli_values.add_version(parser)
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", title="commands", parser_class=OneLineParser
    )
    b = sub.add_parser(
        "batch",
        help=COMMANDS["batch"][1],
        description=(
            "Fly N trackers with the DEKF and the pursuit law in one process, for S Monte-Carlo "
            "seeds (seed k = the noise of hullwatch-sim --seed k); write metrics.json, figures "
            "and CSV. --paper runs the whole of Section IV; other options override its preset."
        ),
        epilog=cli_values.examples(
            "hullwatch-gcs batch --paper --out runs/paper",
            "hullwatch-gcs batch --case spread --trackers 2 3 --seeds 20 --no-figures",
            "hullwatch-gcs batch --paper --compare paper best surface --out runs/compare",
        ),
    )
    b.add_argument("--paper", action="store_true", help="both cases × N = 1, 2, 3, 50 seeds")
    src = b.add_mutually_exclusive_group()
    src.add_argument(
        "--case",
        nargs="+",
        choices=["sync", "spread"],
        help="paper case(s) (default: spread; --paper: both)",
    )
    src.add_argument(
        "--scenario", type=Path, metavar="FILE", help="scenario TOML file (default: the paper case)"
    )
    b.add_argument(
        "--trackers",
        nargs="+",
        type=_positive_int,
        metavar="N",
        help="N (several ok; default: the scenario's, 3 for a paper case; --paper: 1 2 3)",
    )
    b.add_argument(
        "--seeds",
        type=_positive_int,
        metavar="S",
        help="Monte-Carlo seeds 0…S−1 (default: 10; --paper: 50)",
    )
    b.add_argument(
        "--filter",
        choices=preset_names(),
        metavar="PRESET",
        help="estimation option set (the scenario's preset key); the flags below override it "
        "(default: the scenario's values)",
    )
    b.add_argument(
        "--compare",
        nargs="+",
        choices=preset_names(),
        metavar="PRESET",
        help="fly these option sets side by side on the same seeds: a table, and "
        "compare.json, compare.csv, compare.png in --out",
    )
    b.add_argument(
        "--target-model",
        choices=["paper", "surface"],
        help="the filter's vessel model (default: the scenario's)",
    )
    b.add_argument(
        "--vehicle-model",
        choices=["unicycle", "multirotor"],
        help="the trackers' dynamics (default: unicycle)",
    )
    b.add_argument(
        "--initial-state",
        choices=["paper", "paper_safe"],
        help="initial positions (default: the scenario's)",
    )
    b.add_argument(
        "--graph",
        type=parse_graph,
        help="communication graph: complete | ring | path | geometric:RADIUS[:SEED] (random "
        "geometric, connected; RADIUS a fraction of the unit square) | 1-2,2-3,… "
        "(default: the scenario's)",
    )
    b.add_argument(
        "--gamma-dynamics",
        choices=["normalised", "literal"],
        help="phase (γ) dynamics of the pursuit law (default: the scenario's)",
    )
    b.add_argument(
        "--centre",
        choices=["mean", "hull_centroid", "min_circle"],
        help="centre of the vessels' estimates (default: the scenario's)",
    )
    b.add_argument(
        "--duration",
        type=_positive_float,
        metavar="S",
        help="seconds of fleet time to simulate (default: the scenario's)",
    )
    b.add_argument(
        "--margin-sigma-gain",
        type=float,
        metavar="K",
        help="circle margin α = α₀ + K·σ_h (control.margin_sigma_gain; default: the scenario's)",
    )
    b.add_argument(
        "--feasible-omega",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="lower ω̄ so ω̄·r <= 0.8·v_max (control.feasible_omega; default: the scenario's)",
    )
    b.add_argument(
        "--outlier-probability",
        type=float,
        metavar="P",
        help="share of multipath outlier ranges, +50…200 m (sensor.outlier_probability; "
        "default: the scenario's)",
    )
    b.add_argument(
        "--robust",
        choices=["none", "gate", "huber"],
        help="robust range correction (filter.robust; default: the scenario's)",
    )
    b.add_argument(
        "--prior",
        choices=["given", "none"],
        help="target prior: the scenario's priors, or none (search a disc, fit each vessel from "
        "the first ranges; filter.prior; default: the scenario's)",
    )
    b.add_argument(
        "--search-centre",
        type=_north_east,
        metavar="N,E",
        help="centre of the search disc [m] with --prior none (filter.search_centre_ne_m)",
    )
    b.add_argument(
        "--search-radius",
        type=cli_values.positive_float,
        metavar="M",
        help="radius of the search disc [m], at most 500 (filter.search_radius_m)",
    )
    b.add_argument("--out", type=Path, metavar="DIR", help="output folder (default runs/batch-…)")
    b.add_argument(
        "--workers",
        type=_positive_int,
        default=min(2, os.cpu_count() or 1),
        help="worker processes",
    )
    b.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.set_defaults(func=cmd_batch)
    wanted = None if command is None else COMMANDS.get(command, ("", ""))[0]
    registered = {"gcs.cli"}
    for name, (module, text) in COMMANDS.items():
        if module in registered:
            continue
        if wanted is None or module == wanted:
            _register(module)(sub)
            registered.add(module)
        else:  # listed only: main never parses a command other than ``command``
            sub.add_parser(name, help=text, add_help=False)
    return parser


def _configs(args: argparse.Namespace, preset: str | None = None) -> tuple[list[Any], Scenario]:
    from estimator.core.scenario import apply_preset, load_scenario, paper_scenario
    from gcs.batch import BatchConfig

    preset = preset or args.filter

    paper = bool(args.paper)
    trackers = args.trackers or ([1, 2, 3] if paper else None)
    seeds = args.seeds or (50 if paper else 10)
    vehicle_model = args.vehicle_model or "unicycle"
    if args.scenario is not None:
        base_list = [load_scenario(args.scenario)]
    else:
        cases = args.case or (["sync", "spread"] if paper else ["spread"])
        base_list = [paper_scenario(c) for c in cases]
    configs = []
    for base in base_list:
        for n in trackers or [base.trackers]:  # default: the scenario's (3 for the paper's)
            sc = replace(base, trackers=n)
            if preset:
                sc = apply_preset(sc, preset)
            if args.target_model:
                sc = replace(sc, filter=replace(sc.filter, target_model=args.target_model))
            if args.initial_state:
                sc = replace(sc, initial_state=args.initial_state)
            if args.graph is not None:
                sc = replace(sc, graph=args.graph)
            if args.gamma_dynamics:
                sc = replace(sc, control=replace(sc.control, gamma_dynamics=args.gamma_dynamics))
            if args.centre:
                sc = replace(sc, control=replace(sc.control, centre_method=args.centre))
            if args.duration:
                sc = replace(sc, duration_s=args.duration)
            if args.margin_sigma_gain is not None:
                gain = args.margin_sigma_gain
                sc = replace(sc, control=replace(sc.control, margin_sigma_gain=gain))
            if args.feasible_omega is not None:
                feasible = bool(args.feasible_omega)
                sc = replace(sc, control=replace(sc.control, feasible_omega=feasible))
            if args.outlier_probability is not None:
                p_out = args.outlier_probability
                sc = replace(sc, sensor=replace(sc.sensor, outlier_probability=p_out))
            if args.robust:
                sc = replace(sc, filter=replace(sc.filter, robust=args.robust))
            if args.prior:
                sc = replace(sc, filter=replace(sc.filter, prior=args.prior))
            if args.search_centre is not None:
                sc = replace(sc, filter=replace(sc.filter, search_centre_ne_m=args.search_centre))
            if args.search_radius is not None:
                sc = replace(sc, filter=replace(sc.filter, search_radius_m=args.search_radius))
            configs.append(BatchConfig(scenario=sc, seeds=seeds, vehicle_model=vehicle_model))
    return configs, configs[0].scenario


def cmd_batch(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.table import Table

    from estimator.core.scenario import ScenarioError
    from gcs.batch import run_batch, total_progress_units
    from gcs.outputs import scenario_parameters, write_outputs

    console = Console(stderr=True)
    if args.compare:
        from gcs.compare import cmd_compare

        return cmd_compare(args, _configs)
    try:
        configs, first = _configs(args)
    except (ScenarioError, ValueError) as exc:
        print(f"hullwatch-gcs batch: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    out_dir: Path = args.out or Path("runs") / datetime.now().strftime("batch-%Y%m%d-%H%M%S")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(
            f"hullwatch-gcs batch: error: cannot create {out_dir}: {exc.strerror}", file=sys.stderr
        )
        return EXIT_FAILURE
    n_runs = len(configs)
    console.print(
        f"[bold]hullwatch batch[/]: {n_runs} configuration(s) × {configs[0].seeds} seeds, "
        f"{first.steps} steps of {first.dt_s} s → {out_dir}"
    )
    total = total_progress_units(configs)
    with Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=bool(args.no_progress),
        transient=False,
    ) as progress:
        task = progress.add_task("simulating", total=total)
        runs, wall_s = run_batch(
            configs, progress=lambda units: progress.advance(task, units), workers=args.workers
        )
        progress.update(task, completed=total)
    params = scenario_parameters(first, configs[0].vehicle_model)
    params["seeds"] = configs[0].seeds
    document, written = write_outputs(
        out_dir, runs, wall_s, params, make_figures=not args.no_figures
    )

    table = Table(title=f"Hullwatch batch — simulation {wall_s:.1f} s wall")
    for col in _TABLE_COLUMNS:
        table.add_column(col, justify="right")
    for r in document["runs"]:
        rm = r["position_rmse_m"]
        table.add_row(
            str(r["case"]),
            str(r["trackers"]),
            str(r["target_model"]),
            _fmt(rm["t50_200"], ".2f"),
            f"{_fmt(rm['t50_200_p05'], '.1f')}–{_fmt(rm['t50_200_p95'], '.1f')}",
            _fmt(r["final_position_rmse_m"], ".2f"),
            f"{r['diverged_runs']}/{r['seeds']}",
            _fmt(r["path_error_m"]["t50_200"], ".2f"),
            _fmt(r["targets_inside_fraction"], ".3f"),
            _fmt(r["phase_error_deg"]["t50_200"], ".2f"),
            _fmt(r["max_surge_mps"], ".1f"),
            _fmt(r["min_separation_m"], ".1f"),
            _fmt(r.get("bounds", {}).get("centralised_rmse_m"), ".2f"),
            _fmt(r.get("bounds", {}).get("pcrb_m"), ".2f"),
        )
    Console(width=max(140, Console().width)).print(table)
    console.print(f"wrote {len(written)} files to {out_dir} (metrics.json, figures, CSV)")
    return EXIT_OK


_TABLE_COLUMNS = (
    *("case", "N", "target model", "RMSE t50–200 m", "p05–p95", "final m"),
    *("diverged", "path err m", "inside", "phase err °", "max v", "min sep m"),
    *("central m", "PCRB m"),
)


def _fmt(value: float | None, spec: str) -> str:
    return "—" if value is None else format(value, spec)


#: Libraries of the ``gcs`` extra (``pip install 'hullwatch[gcs]'``), absent on a companion.
GCS_EXTRA = ("rich", "matplotlib")


def missing_extra(exc: ModuleNotFoundError, command: str) -> str | None:
    """The one line for a library of the gcs extra that is not installed, else None."""
    name = (exc.name or "").split(".")[0]
    if name not in GCS_EXTRA:
        return None
    what = f"hullwatch-gcs {command}".rstrip()
    return f"{what}: error: needs {name}, of the gcs extra: pip install 'hullwatch[gcs]'"


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), "")
    try:
        parser = build_parser(command)
        args = parser.parse_args(argv)
        if args.command is None:  # bare hullwatch-gcs: the commands, as a usage error (exit 2)
            parser.print_help(sys.stderr)
            return EXIT_USAGE
        code: int = args.func(args)
    except KeyboardInterrupt:
        print("hullwatch-gcs: interrupted", file=sys.stderr)
        return 130
    except ModuleNotFoundError as exc:
        line = missing_extra(exc, command)
        if line is None:
            raise
        print(line, file=sys.stderr)
        return EXIT_FAILURE
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
