"""The options the fleet subcommands share: which fleet (``--fleet``, ``--scenario``), how to
reach it over Zenoh (``--zenoh-*``) and MAVLink (the command port, signing keys).

Used by ``arm``/``track`` & co. (:mod:`gcs.commands`), :mod:`gcs.monitor` and
:mod:`gcs.record`; it imports the Zenoh adapter (:mod:`estimator.peer_bus`), so the light
:mod:`gcs.cli_base` does not hold it.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from estimator.core import cli_values
from estimator.core.mavlink_url import mavlink_url_arg, sysid_arg
from estimator.peer_bus import ZenohOptions, add_zenoh_arguments, zenoh_options_from_args

__all__ = [
    "DEFAULT_COMMAND_URL",
    "DEFAULT_ZENOH_CONNECT",
    "build_zenoh_options",
    "fleet_arg",
    "mavlink_url_arg",
    "resolve_fleet",
    "signing_key",
    "sysid_arg",
    "zenoh_options",
]

DEFAULT_COMMAND_URL = "udpout:127.0.0.1:18570"
DEFAULT_ZENOH_CONNECT = "tcp/127.0.0.1:7448"


def fleet_arg(text: str) -> str:
    from estimator.wire import validate_fleet

    try:
        return validate_fleet(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def signing_key(args: argparse.Namespace) -> bytes | None:
    """The key of ``--signing-key`` / ``--signing-passphrase`` / the environment, or None."""
    return cli_values.signing_key_from_args(args, read_bytes=Path.read_bytes, environ=os.environ)


def zenoh_options(p: argparse.ArgumentParser) -> None:
    """--fleet and the Zenoh options (shared with the monitor and the recorder)."""
    p.add_argument(
        "--fleet",
        type=fleet_arg,
        default=None,
        help="fleet name (default: the --scenario's fleet, else 'default')",
    )
    p.add_argument(
        "--scenario",
        type=Path,
        default=None,
        metavar="FILE",
        help="scenario TOML file whose fleet name is the default of --fleet (default: none)",
    )
    add_zenoh_arguments(
        p,
        listen_help="zenoh endpoint to listen on (default tcp/127.0.0.1:0)",
        connect_help=f"zenoh endpoint to connect to (repeatable; default {DEFAULT_ZENOH_CONNECT})",
    )


def resolve_fleet(args: argparse.Namespace) -> str | None:
    """Set ``args.fleet``: ``--fleet``, else the ``--scenario``'s fleet, else ``default``.

    Returns None, or the one-line error of a scenario that cannot be read.
    """
    if getattr(args, "fleet", None) is not None:
        return None
    args.fleet = "default"
    if getattr(args, "scenario", None) is not None:
        from estimator.core.scenario import ScenarioError, load_scenario

        try:
            args.fleet = load_scenario(args.scenario).fleet
        except (ScenarioError, OSError, ValueError) as exc:
            return str(exc)
    return None


def build_zenoh_options(args: argparse.Namespace) -> ZenohOptions:
    return zenoh_options_from_args(
        args, ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(DEFAULT_ZENOH_CONNECT,))
    )
