"""Fast start: ``hullwatch-gcs --help``, ``arm`` and ``track`` import none of the heavy libraries
they do not use (a module-presence check in a fresh interpreter, not a timing), and the list of
subcommands shown without importing them is the one their modules register."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gcs import cli

ROOT = Path(__file__).resolve().parents[3]
HEAVY = ("scipy", "matplotlib", "rich", "pymavlink", "numpy", "zenoh")

_PROBE = """
import json, sys
from gcs import cli
parser = cli.build_parser(sys.argv[1])
try:
    parser.parse_args(sys.argv[2:])
except SystemExit:
    pass
print(json.dumps(sorted({m.split(".")[0] for m in sys.modules})))
"""


def _loaded(*argv: str) -> set[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, *argv], cwd=ROOT, env=env, capture_output=True,
        text=True, timeout=60, check=True,
    ).stdout  # fmt: skip
    return set(json.loads(out.strip().splitlines()[-1]))


@pytest.mark.parametrize(
    ("argv", "allowed"),
    [
        (("", "--help"), set()),
        (("arm", "arm", "--help"), {"zenoh"}),
        (("track", "track", "--help"), {"zenoh"}),
        (("mode", "mode", "--help"), {"zenoh"}),
    ],
)
def test_help_and_light_commands_import_no_heavy_library(
    argv: tuple[str, ...], allowed: set[str]
) -> None:
    heavy = _loaded(*argv) & set(HEAVY)
    assert heavy <= allowed, f"{' '.join(argv[1:])} imports {sorted(heavy - allowed)}"


def test_control_the_probe_sees_heavy_imports() -> None:
    """The same probe does see them where a command needs them (``up`` reads scenarios)."""
    assert "numpy" in _loaded("up", "up", "--help")


def test_listed_commands_are_the_registered_ones() -> None:
    full = cli.build_parser()
    sub = next(a for a in full._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    assert helps == {name: text for name, (_, text) in cli.COMMANDS.items()}
    light = cli.build_parser("")
    light_sub = next(a for a in light._actions if isinstance(a, argparse._SubParsersAction))
    assert list(light_sub.choices) == list(sub.choices) == list(cli.COMMANDS)


_WITHOUT_EXTRA = """
import sys
for name in ("rich", "matplotlib"):
    sys.modules[name] = None  # as on a companion computer: the gcs extra is not installed
from gcs.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _without_extra(*argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", _WITHOUT_EXTRA, *argv], cwd=ROOT, env=env, capture_output=True,
        text=True, timeout=60,
    )  # fmt: skip


def test_a_command_of_the_gcs_extra_says_so_in_one_line() -> None:
    result = _without_extra("monitor", "--once")
    assert result.returncode == 1
    assert result.stderr.strip() == (
        "hullwatch-gcs monitor: error: needs rich, of the gcs extra: pip install 'hullwatch[gcs]'"
    )
    control = _without_extra("arm", "--help")  # a command without the extra still works
    assert control.returncode == 0 and "--sysid" in control.stdout, control.stderr


def test_companion_and_simulator_need_no_gcs_extra() -> None:
    probe = (
        "import sys, json\n"
        "import estimator.cli, estimator.runtime, vehicle_sim.cli, vehicle_sim.runtime\n"
        "estimator.cli.build_parser(); vehicle_sim.cli.build_parser()\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=60, check=True,
    ).stdout  # fmt: skip
    loaded = set(json.loads(out.strip().splitlines()[-1]))
    assert "zenoh" in loaded and "pymavlink" in loaded  # control: the probe sees imports
    assert not loaded & {"rich", "matplotlib"}
