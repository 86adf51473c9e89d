"""``hullwatch-gcs report DIR``: a recorded run → ``metrics.json``, CSV and figures.

The records (``truth.jsonl``, ``companion-<sysid>.jsonl``) become one seed of the batch runner's
:class:`gcs.metrics.RunData` (:func:`gcs.records.run_data_from_records`, aligned on fleet time)
and go through :func:`gcs.outputs.write_outputs`, so a live run and a batch run are measured by
the same definitions. The scenario comes from the folder's ``run.json`` (written by ``up``)
unless ``--case`` / ``--scenario`` say otherwise; without either it is the paper's spreading
case with as many trackers as companion files.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from estimator.core.cli_values import examples
from estimator.core.scenario import Scenario, ScenarioError, load_scenario, paper_scenario
from gcs.metrics import RunData
from gcs.outputs import scenario_parameters, write_outputs
from gcs.records import RecordError, RunRecords, load_run_records, run_data_from_records

__all__ = [
    "MANIFEST_FILE",
    "RunSettings",
    "add_scenario_options",
    "build_run_data",
    "read_manifest",
    "register",
    "resolve_settings",
    "run",
    "summary",
    "write_report",
]

MANIFEST_FILE = "run.json"
_PROG = "hullwatch-gcs report"
EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class RunSettings:
    """What a recorded run was: its scenario and the labels metrics.json carries."""

    scenario: Scenario
    vehicle_model: str = "unicycle"
    initial_state: str = "paper_safe"
    profile: str = "rates"
    height_offset_m: float = 0.0
    wall_s: float | None = None
    #: "fleet": t = k·Δt; "engagement": t = 0 when every companion streams (real autopilots).
    align: str = "fleet"

    def __post_init__(self) -> None:
        if self.align not in ("fleet", "engagement"):
            raise ValueError(f"align {self.align!r} must be fleet or engagement")
        if self.vehicle_model not in ("unicycle", "multirotor"):
            raise ValueError(f"vehicle_model {self.vehicle_model!r} must be unicycle or multirotor")
        if self.profile not in ("rates", "velocity"):
            raise ValueError(f"profile {self.profile!r} must be rates or velocity")
        if not self.initial_state:
            raise ValueError("initial_state must be a non-empty string")
        if not math.isfinite(self.height_offset_m):
            raise ValueError("height_offset_m must be finite")


def read_manifest(directory: Path) -> dict[str, Any]:
    """``run.json`` of a run folder ({} if there is none)."""
    path = directory / MANIFEST_FILE
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordError(f"{path}: unreadable ({exc})") from None
    if not isinstance(data, dict):
        raise RecordError(f"{path}: expected a JSON object")
    return data


def add_scenario_options(p: argparse.ArgumentParser) -> None:
    """--case / --scenario / --trackers / --vehicle-model (override run.json)."""
    world = p.add_mutually_exclusive_group()
    world.add_argument(
        "--case",
        choices=("sync", "spread"),
        default=None,
        help="paper case (default: the run's run.json)",
    )
    world.add_argument(
        "--scenario",
        type=Path,
        default=None,
        metavar="FILE",
        help="scenario TOML file (default: the run's run.json)",
    )
    p.add_argument(
        "--trackers",
        type=int,
        default=None,
        metavar="N",
        help="fleet size N (default: the run's run.json)",
    )
    p.add_argument("--vehicle-model", choices=("unicycle", "multirotor"), default=None,
                   help="the trackers' dynamics (default: the run's run.json)")  # fmt: skip


def resolve_settings(
    directory: Path,
    *,
    case: str | None = None,
    scenario_path: Path | None = None,
    trackers: int | None = None,
    vehicle_model: str | None = None,
    default_trackers: int | None = None,
    align: str | None = None,
) -> RunSettings:
    """The run's settings: explicit arguments, else ``run.json``, else the paper's spreading
    case with ``default_trackers`` (or 3) trackers."""
    manifest = read_manifest(directory)
    scenario: Scenario
    n = trackers or manifest.get("trackers") or default_trackers or 3
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"trackers must be an integer >= 1, got {n!r}")
    if scenario_path is None and case is None and manifest.get("scenario_file"):
        scenario_path = directory / str(manifest["scenario_file"])
    if scenario_path is not None:
        scenario = dataclasses.replace(load_scenario(scenario_path), trackers=n)
    else:
        scenario = paper_scenario(case or manifest.get("case") or "spread", trackers=n)  # type: ignore[arg-type]
    wall = manifest.get("wall_s")
    model = manifest.get("target_model")
    if model in ("paper", "surface") and model != scenario.filter.target_model:
        # What the companions flew (on real autopilots "auto" resolves to surface).
        scenario = dataclasses.replace(
            scenario, filter=dataclasses.replace(scenario.filter, target_model=model)
        )
    return RunSettings(
        scenario=scenario,
        vehicle_model=vehicle_model or manifest.get("vehicle_model") or "unicycle",
        initial_state=manifest.get("initial_state") or "paper_safe",
        profile=manifest.get("profile") or "rates",
        height_offset_m=float(manifest.get("height_offset_m") or 0.0),
        wall_s=float(wall) if isinstance(wall, int | float) else None,
        align=align or manifest.get("align") or "fleet",
    )


def build_run_data(records: RunRecords, settings: RunSettings) -> RunData:
    """The records as one seed of :class:`RunData`, with the batch runner's labels."""
    sc = settings.scenario
    return run_data_from_records(
        records,
        dt_s=sc.dt_s,
        u_min=sc.unicycle.u_min,
        u_max=sc.unicycle.u_max,
        case=sc.name,
        target_model=sc.filter.target_model,
        vehicle_model=settings.vehicle_model,
        initial_state=settings.initial_state,
        align=settings.align,
    )


def write_report(
    directory: Path,
    settings: RunSettings,
    *,
    out_dir: Path | None = None,
    make_figures: bool = True,
) -> tuple[dict[str, Any], list[Path]]:
    """Read the records of ``directory``, write metrics.json, CSV and figures to ``out_dir``
    (default: the run folder); return the metrics document and the files written."""
    records = load_run_records(directory)
    run = build_run_data(records, settings)
    params = scenario_parameters(settings.scenario, settings.vehicle_model)
    params["seeds"] = 1
    params["source"] = "records"
    params["profile"] = settings.profile
    params["samples"] = int(run.t_s.shape[0])
    params["align"] = settings.align
    params["t_first_s"] = float(run.t_s[0])
    params["t_last_s"] = float(run.t_s[-1])
    params["sysids"] = sorted(records.companions)
    # wall_s is the simulation's wall time; unknown for a folder not written by `up`.
    params["wall_s_known"] = settings.wall_s is not None
    wall = settings.wall_s if settings.wall_s is not None else 0.0
    # In this process (`up` calls it with its Zenoh and MAVLink threads alive: no fork).
    return write_outputs(
        out_dir or directory, [run], wall, params, make_figures=make_figures, workers=1
    )


def register(subparsers: Any) -> None:
    """Add the ``report`` subcommand."""
    p = subparsers.add_parser(
        "report",
        help="turn a recorded run into metrics.json and the figures (batch definitions)",
        description="Read DIR's truth.jsonl and companion-<sysid>.jsonl, align them on fleet "
        "time and write metrics.json, the CSV time series and the figures.",
        epilog=examples(
            "hullwatch-gcs report runs/20260101-120000",
            "hullwatch-gcs report runs/sitl --align engagement --no-figures",
        ),
    )
    p.add_argument("dir", type=Path, metavar="DIR", help="run folder")
    add_scenario_options(p)
    p.add_argument(
        "--out", type=Path, default=None, metavar="DIR", help="output folder (default: DIR)"
    )
    p.add_argument(
        "--align",
        choices=("fleet", "engagement"),
        default=None,
        help="t = 0 at fleet time 0, or when every companion streams setpoints (real "
        "autopilots take off first); default: the run's run.json, else fleet",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=run)


def summary(document: Mapping[str, Any]) -> str:
    """One line of the key metrics of the first run."""
    r = document["runs"][0]

    def f(value: Any, spec: str) -> str:
        return "—" if value is None else format(value, spec)

    return (
        f"{r['case']} N={r['trackers']}: RMSE t0–200 {f(r['position_rmse_m']['t0_200'], '.2f')} m"
        f", t50–200 {f(r['position_rmse_m']['t50_200'], '.2f')} m, final "
        f"{f(r['final_position_rmse_m'], '.2f')} m, path error "
        f"{f(r['path_error_m']['t50_200'], '.2f')} m, inside "
        f"{f(r['targets_inside_fraction'], '.3f')}, phase error "
        f"{f(r['phase_error_deg']['t50_200'], '.2f')}°, min separation "
        f"{f(r['min_separation_m'], '.1f')} m"
    )


def run(args: argparse.Namespace) -> int:
    """The ``report`` subcommand; returns the exit code."""
    directory: Path = args.dir
    try:
        records_n = None
        if directory.is_dir():
            records_n = len(list(directory.glob("companion-*.jsonl"))) or None
        settings = resolve_settings(
            directory,
            case=args.case,
            scenario_path=args.scenario,
            trackers=args.trackers,
            vehicle_model=args.vehicle_model,
            default_trackers=records_n,
            align=args.align,
        )
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        document, written = write_report(
            directory, settings, out_dir=args.out, make_figures=not args.no_figures
        )
    except (RecordError, ValueError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except OSError as exc:
        print(f"{_PROG}: error: cannot write the report: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    print(summary(document), flush=True)
    print(f"wrote {len(written)} files to {args.out or directory}", flush=True)
    return EXIT_OK
