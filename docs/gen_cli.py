"""Write docs/cli.md from the argparse parsers of every Hullwatch program.

Regenerate after changing an option::

    .venv/bin/python docs/gen_cli.py            # writes docs/cli.md
    .venv/bin/python docs/gen_cli.py --check    # exit 1 if docs/cli.md is out of date

``tests/test_docs.py`` fails, naming the first command, when docs/cli.md and the parsers differ.
Defaults that depend on the machine (the number of CPUs) are rendered with the value they take on
a 2-core machine, so the page is the same everywhere.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]
CLI_MD = ROOT / "docs" / "cli.md"
REGENERATE = ".venv/bin/python docs/gen_cli.py"
#: The CPU count the page is rendered for (``--workers`` defaults to min(2, CPUs)).
RENDER_CPUS = 2


def _programs() -> list[tuple[str, Callable[[], argparse.ArgumentParser]]]:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from estimator.cli import build_parser as companion_parser
    from gcs.cli import build_parser as gcs_parser
    from vehicle_sim.cli import build_parser as sim_parser

    return [
        ("hullwatch-gcs", gcs_parser),
        ("hullwatch-sim", sim_parser),
        ("hullwatch-companion", companion_parser),
    ]


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _default(action: argparse.Action) -> str:
    if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction):
        return "off" if action.default is False else "on"
    default = action.default
    if default is None or default is argparse.SUPPRESS:
        return "—"
    if isinstance(default, list | tuple):
        if not default:
            return "—"
        many = action.nargs in ("+", "*") or isinstance(action.nargs, int)
        return "`" + (" " if many else ":").join(str(d) for d in default) + "`"
    return f"`{default}`"


def _name(action: argparse.Action) -> str:
    if not action.option_strings:
        name = action.metavar or action.dest
        return f"`{name if isinstance(name, str) else ' '.join(name)}`"
    takes_value = action.nargs != 0
    metavar = ""
    if takes_value:
        if action.choices is not None and action.metavar is None:
            metavar = "{" + ",".join(str(c) for c in action.choices) + "}"
        elif isinstance(action.metavar, tuple):
            metavar = " ".join(action.metavar)
        else:
            metavar = str(action.metavar or action.dest.upper())
        if action.nargs in ("+", "*"):
            metavar += " …"
    names = ", ".join(f"`{o}{' ' + metavar if metavar else ''}`" for o in action.option_strings)
    return names


def _help(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    if action.help is None:
        text = ""
    else:
        formatter = parser._get_formatter()
        text = formatter._expand_help(action)
    if action.choices is not None and action.metavar is not None and action.option_strings:
        text = (text + "; " if text else "") + "one of " + ", ".join(map(str, action.choices))
    if action.required and action.option_strings:
        text = (text + " " if text else "") + "(required)"
    return _cell(text)


def _subcommands(
    parser: argparse.ArgumentParser,
) -> Iterator[tuple[str, str, argparse.ArgumentParser]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield name, helps.get(name, ""), sub


def _section(
    title: str, summary: str, parser: argparse.ArgumentParser, depth: int
) -> Iterator[str]:
    yield f"{'#' * depth} `{title}`"
    yield ""
    description = parser.description or summary
    if description:
        yield _cell(description).replace("\\|", "|")
        yield ""
    rows = [
        a
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)
        and a.help is not argparse.SUPPRESS
    ]
    if rows:
        yield "| option | default | help |"
        yield "|---|---|---|"
        for action in rows:
            yield f"| {_name(action)} | {_default(action)} | {_help(parser, action)} |"
        yield ""
    subs = list(_subcommands(parser))
    if subs:
        yield "| subcommand | what it does |"
        yield "|---|---|"
        for name, text, _ in subs:
            yield f"| `{title} {name}` | {_cell(text)} |"
        yield ""
        for name, text, sub in subs:
            yield from _section(f"{title} {name}", text, sub, depth + 1)


def render() -> str:
    """The text of docs/cli.md for the parsers as they are now."""
    lines = [
        "# Command-line reference",
        "",
        "Every program, subcommand and option of Hullwatch, with its default and help.",
        f"Generated from the argparse parsers by `{REGENERATE}`; do not edit by hand.",
        "Exit codes of `hullwatch-gcs`: 0 ok, 1 failure, 2 bad input, 3 refused/denied,",
        "4 timeout, 5 no such vehicle — each with one line on stderr.",
        "",
    ]
    with mock.patch.object(os, "cpu_count", lambda: RENDER_CPUS):
        for program, build in _programs():
            parser = build()
            parser.prog = program
            lines.extend(_section(program, "", parser, 2))
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    args = argparse.ArgumentParser(description="write docs/cli.md from the parsers")
    args.add_argument("--check", action="store_true", help="exit 1 if docs/cli.md is stale")
    check = args.parse_args(argv).check
    text = render()
    if check:
        if not CLI_MD.exists() or CLI_MD.read_text() != text:
            print(f"docs/cli.md is out of date: run {REGENERATE}", file=sys.stderr)
            return 1
        return 0
    CLI_MD.write_text(text)
    print(f"wrote {CLI_MD.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
