"""``hullwatch-gcs scenario``: print the default scenario as a commented TOML file, or check one.

``--defaults`` prints every key of the default scenario (the paper's Section IV) with its
value, unit and allowed choices: a file to copy and edit. ``--check FILE`` reads a scenario
file as every program does and prints one line per error (exit 1) or ``ok`` (exit 0).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from estimator.core import cli_values

__all__ = ["register", "run"]

_PROG = "hullwatch-gcs scenario"
EXIT_OK, EXIT_INVALID, EXIT_USAGE = 0, 1, 2


def register(subparsers: Any) -> None:
    """Add the ``scenario`` subcommand."""
    p = subparsers.add_parser(
        "scenario",
        help="print the default scenario as commented TOML, or check a scenario file",
        description="Print the full default scenario (the paper's Section IV) as a commented "
        "TOML file that every program reads back to the same scenario, or check a scenario "
        "file: one line per error and exit 1, or 'ok' and exit 0.",
        epilog=cli_values.examples(
            "hullwatch-gcs scenario --defaults > harbour.toml",
            "hullwatch-gcs scenario --check harbour.toml",
        ),
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--defaults", action="store_true", help="print the default scenario as commented TOML"
    )
    what.add_argument(
        "--check", type=Path, default=None, metavar="FILE", help="check the scenario file FILE"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """The ``scenario`` subcommand; returns the exit code."""
    from estimator.core.scenario_toml import check_scenario_text, scenario_toml

    if args.defaults:
        sys.stdout.write(scenario_toml())
        return EXIT_OK
    path: Path = args.check
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        print(f"{path}: error: cannot read: {reason}", file=sys.stderr)
        return EXIT_INVALID
    scenario, errors = check_scenario_text(text)
    if scenario is None:
        for line in errors:
            print(f"{path}: error: {line}", file=sys.stderr)
        return EXIT_INVALID
    print(
        f"ok: {path}: scenario {scenario.name!r}, fleet {scenario.fleet!r}, "
        f"{scenario.trackers} tracker(s), {len(scenario.vessels)} vessel(s), "
        f"{scenario.duration_s:g} s"
    )
    return EXIT_OK
