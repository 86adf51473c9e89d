"""``batch --graph geometric:RADIUS[:SEED]`` and the scenario's trackers as the default N."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from gcs.cli import parse_graph


def test_cli_graph_geometric() -> None:
    g = parse_graph("geometric:0.25:4")
    assert (g.kind, g.radius, g.seed) == ("geometric", 0.25, 4)
    assert parse_graph("geometric:0.5").seed == 0
    for bad in ("geometric", "geometric:x", "geometric:0.2:1:2", "geometric:3"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_graph(bad)


EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "fleet-20x10.toml"


def test_batch_flies_the_scenario_trackers_unless_told() -> None:
    from gcs.cli import _configs, build_parser

    (config,), _ = _configs(build_parser().parse_args(["batch", "--scenario", str(EXAMPLE)]))
    assert config.scenario.trackers == 20
    flags = ["batch", "--scenario", str(EXAMPLE), "--trackers", "5", "--graph", "geometric:0.9:2"]
    (config,), _ = _configs(build_parser().parse_args(flags))
    assert config.scenario.trackers == 5
    assert (config.scenario.graph.kind, config.scenario.graph.seed) == ("geometric", 2)
    (plain,), _ = _configs(build_parser().parse_args(["batch"]))
    assert plain.scenario.trackers == 3
