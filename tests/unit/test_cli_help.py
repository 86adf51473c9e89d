"""Every program's command line documents itself: each option has help that shows its default,
each ``hullwatch-gcs`` subcommand ends its help with examples, every program has ``--version``,
and a bare ``hullwatch-gcs`` lists its commands (exit 2, a usage error)."""

from __future__ import annotations

import argparse
import contextlib
import io
from collections.abc import Iterator

import pytest

from estimator import cli as companion_cli
from estimator.core import cli_values
from gcs import cli as gcs_cli
from vehicle_sim import cli as sim_cli


def _walk(
    parser: argparse.ArgumentParser, name: str
) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _walk(sub, f"{name} {sub_name}")


def _parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    return [
        *_walk(gcs_cli.build_parser(), "hullwatch-gcs"),
        ("hullwatch-sim", sim_cli.build_parser()),
        ("hullwatch-companion", companion_cli.build_parser()),
    ]


PARSERS = _parsers()


def test_every_subcommand_is_walked() -> None:
    names = {n for n, _ in PARSERS}
    assert {"hullwatch-gcs up", "hullwatch-gcs arm", "hullwatch-gcs router"} <= names
    assert len(names) >= 17


@pytest.mark.parametrize(("name", "parser"), PARSERS, ids=[n for n, _ in PARSERS])
def test_every_option_has_help_showing_its_default(
    name: str, parser: argparse.ArgumentParser
) -> None:
    formatter = parser._get_formatter()
    assert isinstance(formatter, cli_values.HelpFormatter), f"{name}: formatter"
    missing, no_default = [], []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction | argparse._HelpAction):
            continue
        label = "/".join(action.option_strings) or action.dest
        if not action.help or action.help == argparse.SUPPRESS:
            missing.append(label)
            continue
        shown = formatter._get_help_string(action)
        is_option = action.option_strings and action.default is not argparse.SUPPRESS
        if is_option and "default" not in shown:
            no_default.append(label)
    assert not missing, f"{name}: options without help: {missing}"
    assert not no_default, f"{name}: help without its default: {no_default}"
    assert "--version" in parser.format_help() or name.count(" ") > 0


@pytest.mark.parametrize(("name", "parser"), PARSERS, ids=[n for n, _ in PARSERS])
def test_help_ends_with_two_examples(name: str, parser: argparse.ArgumentParser) -> None:
    assert parser.epilog and parser.epilog.startswith("examples:"), f"{name}: no examples"
    lines = [line.strip() for line in parser.epilog.splitlines()[1:] if line.strip()]
    assert len(lines) >= 2, f"{name}: {lines}"
    program = name.split()[0]
    assert all(line.startswith(program) for line in lines), lines
    text = parser.format_help()
    assert text.rstrip().endswith(lines[-1]), f"{name}: examples are not the end of the help"
    if " " in name:  # a subcommand's examples run that subcommand
        assert all(line.split()[1] == name.split()[1] for line in lines), lines


def test_a_default_in_the_help_is_the_parser_default() -> None:
    sub = dict(PARSERS)["hullwatch-gcs monitor"]
    assert "refresh period in wall seconds (default: 0.5)" in " ".join(sub.format_help().split())
    sim = dict(PARSERS)["hullwatch-sim"]
    flat = " ".join(sim.format_help().split())
    assert "(default: airborne)" in flat and "--no-zenoh MAVLink only" in flat


@pytest.mark.parametrize("main", [gcs_cli.main, sim_cli.main, companion_cli.main])
def test_version(main: object, capsys: pytest.CaptureFixture[str]) -> None:
    try:
        code = main(["--version"])  # type: ignore[operator]
    except SystemExit as exc:  # argparse's exit, or main's return value
        code = exc.code
    assert code == 0
    out = capsys.readouterr().out.strip()
    assert out.endswith(cli_values.package_version()) and out.startswith("hullwatch-")


def test_bare_gcs_lists_its_commands_as_a_usage_error() -> None:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = gcs_cli.main([])
    assert code == 2
    for command in ("batch", "up", "monitor", "arm", "track", "record", "router"):
        assert f"\n    {command} " in err.getvalue()


def test_simulator_gcs_endpoints_take_host_port_or_a_mavlink_url() -> None:
    parser = sim_cli.build_parser()
    args = parser.parse_args(
        ["--gcs-target", "udpout://10.0.0.2:14551", "--gcs-bind", "udpin::18571"]
    )
    assert args.gcs_target == ("10.0.0.2", 14551) and args.gcs_bind == ("0.0.0.0", 18571)
    args = parser.parse_args(["--gcs-target", "10.0.0.3:14552"])  # the plain form still works
    assert args.gcs_target == ("10.0.0.3", 14552)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit):
        parser.parse_args(["--gcs-target", "tcp:1.2.3.4:5760"])  # wrong kind for a target
    assert "expected a udpout: URL" in err.getvalue() and err.getvalue().count("\n") == 1
