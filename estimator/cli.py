"""``hullwatch-companion``: the per-vehicle companion process.

Bad flags or a bad scenario exit with code 2 and one line; Ctrl-C / SIGTERM stop cleanly with
the records flushed. The defaults fly vehicle ``--sysid`` of a ``hullwatch-sim`` on this machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from estimator.core import cli_values
from estimator.core.link_ports import DEFAULT_COMPANION_BASE_PORT, companion_link_port
from estimator.core.mavlink_url import mavlink_url_arg, parse_url, sysid_arg
from estimator.core.scenario import Scenario, ScenarioError, load_scenario, paper_scenario
from estimator.mavlink_link import LinkError
from estimator.peer_bus import (
    BusError,
    add_zenoh_arguments,
    default_endpoints,
    describe,
    zenoh_options_from_args,
)
from estimator.runtime import Companion, CompanionOptions
from estimator.wire import validate_fleet

__all__ = ["build_parser", "main"]

_LOG = logging.getLogger("estimator")
_PROG = "hullwatch-companion"


class _Parser(argparse.ArgumentParser):
    """argparse that fails with one line and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{_PROG}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


_positive = cli_values.positive_float
_non_negative = cli_values.non_negative_float
_finite = cli_values.finite_float
_count = cli_values.integer_in(1, 250)


def _baud(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"baud {value} must be > 0")
    return value


def _fleet(text: str) -> str:
    try:
        return validate_fleet(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _epoch(text: str) -> str | float:
    if text in ("auto", "scenario"):
        return text
    return _non_negative(text)


def build_parser() -> argparse.ArgumentParser:
    """The command line (every address and port is an option)."""
    p = _Parser(
        prog=_PROG,
        description="Per-vehicle companion: DEKF + pursuit over MAVLink and Zenoh.",
        formatter_class=cli_values.HelpFormatter,
        epilog=cli_values.examples(
            "hullwatch-companion --sysid 2 --lockstep",
            "hullwatch-companion --sysid 1 --mavlink tcp:127.0.0.1:5760 --autostart",
        ),
    )
    cli_values.add_version(p)
    p.add_argument(
        "--sysid", type=sysid_arg, default=1, help="vehicle system id, 1-255 (default 1)"
    )
    p.add_argument(
        "--mavlink",
        type=mavlink_url_arg,
        default=None,
        metavar="URL",
        help="the autopilot's MAVLink URL: pymavlink (udpin:HOST:PORT, tcp:HOST:PORT, "
        "/dev/ttyUSB0,57600) or MAVSDK form (udp://:14540, serial:///dev/ttyUSB0:57600) "
        "(default udpin:127.0.0.1:<14539+sysid>, skipping 14550: 14551+ from sysid 11)",
    )
    p.add_argument(
        "--baud", type=_baud, default=115200, help="serial baud rate, unless the URL gives one"
    )
    world = p.add_mutually_exclusive_group()
    world.add_argument(
        "--case", choices=("sync", "spread"), default=None, help="paper case (default spread)"
    )
    world.add_argument(
        "--scenario", type=Path, default=None, help="scenario TOML file (default: the paper case)"
    )
    p.add_argument(
        "--trackers", type=_count, default=None, help="fleet size N (default: the scenario's, 3)"
    )
    p.add_argument("--fleet", type=_fleet, default=None, help="fleet name (default: scenario's)")
    p.add_argument(
        "--profile",
        choices=("auto", "rates", "velocity"),
        default="auto",
        help="setpoints: body rates (the Hullwatch unicycle) or NED velocity + yaw rate; auto "
        "(default): rates on the Hullwatch simulator's unicycle, velocity on anything else",
    )
    p.add_argument(
        "--target-model",
        choices=("auto", "paper", "surface"),
        default="auto",
        help="vessel model of the filter; auto (default): the scenario's on the Hullwatch "
        "simulator, surface (vessels on the sea) on ArduPilot, PX4 and others",
    )
    p.add_argument(
        "--origin",
        type=cli_values.origin,
        default=None,
        metavar="LAT,LON,ALT",
        help="fleet origin (decimal degrees, m AMSL); default: the scenario's [origin]",
    )
    p.add_argument(
        "--autostart", action="store_true", help="engage without `track start` (default: off)"
    )
    p.add_argument(
        "--lockstep", action="store_true", help="answer the simulator's clock (default: off)"
    )
    p.add_argument(
        "--clock",
        choices=("auto", "host", "autopilot"),
        default="auto",
        help="fleet time from this computer's clock (host) or the autopilot's SYSTEM_TIME; "
        "auto (default): autopilot on the Hullwatch simulator, host on anything else",
    )
    p.add_argument(
        "--speedup",
        type=_positive,
        default=1.0,
        metavar="X",
        help="--clock host: fleet seconds per wall second, as the SITL autopilots' --speedup "
        "(default 1)",
    )
    p.add_argument(
        "--epoch",
        type=_epoch,
        default="auto",
        help="fleet epoch: auto (default), scenario, or Unix seconds",
    )
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="write companion-<sysid>.jsonl to DIR (default: no record)")  # fmt: skip
    p.add_argument("--takeoff-height", type=_positive, default=None, metavar="M",
                   help="NAV_TAKEOFF height above home in m (default: the tracker's start "
                   "height)")  # fmt: skip
    p.add_argument("--fence-radius", type=_positive, default=1000.0, metavar="M",
                   help="geofence radius about the fleet origin, m")  # fmt: skip
    p.add_argument("--fence-min-height", type=_finite, default=10.0, metavar="M",
                   help="geofence floor above the origin, m")  # fmt: skip
    p.add_argument("--fence-max-height", type=_finite, default=120.0, metavar="M",
                   help="geofence ceiling above the origin, m")  # fmt: skip
    p.add_argument("--height-offset", type=_finite, default=0.0, metavar="M",
                   help="added to this tracker's flying height, m")  # fmt: skip
    p.add_argument("--min-separation", type=_positive, default=5.0, metavar="M",
                   help="warn when a peer is closer than M m")  # fmt: skip
    p.add_argument("--peer-poses", choices=("auto", "all", "neighbours"), default="auto",
                   help="whose poses to receive for the separation watch: all peers, the graph "
                   "neighbours, or auto: the neighbours on a sparse graph of more than 10 "
                   "trackers, else all (default auto)")  # fmt: skip
    p.add_argument(
        "--fusion-deadline",
        type=_positive,
        default=0.5,
        metavar="FRACTION",
        help="free running: fuse after this fraction of a step (default 0.5)",
    )
    p.add_argument(
        "--lockstep-peer-wait",
        type=_positive,
        default=5.0,
        metavar="S",
        help="lockstep: wall s to wait for a step's peer messages, then fuse without (default 5)",
    )
    p.add_argument(
        "--lockstep-pose-wait",
        type=_positive,
        default=1.0,
        metavar="S",
        help="lockstep: wall s to wait for a STEP's telemetry, then use the last pose (default 1)",
    )
    cli_values.add_signing_arguments(p)
    add_zenoh_arguments(
        p.add_argument_group("zenoh"),
        listen_help="default tcp/127.0.0.1:<7448+sysid>",
        connect_help="default tcp/127.0.0.1:7448",
    )
    p.add_argument(
        "--check-config",
        action="store_true",
        help="check the arguments, scenario, key and zenoh config, print the resolved endpoints, "
        "then exit 0 without opening the MAVLink link or a Zenoh session",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    return p


def _read_key(args: argparse.Namespace) -> bytes | None:
    return cli_values.signing_key_from_args(args, read_bytes=Path.read_bytes, environ=os.environ)


def _scenario(args: argparse.Namespace) -> Scenario:
    if args.scenario is not None:
        scenario = load_scenario(args.scenario)
        if args.trackers is not None:
            scenario = dataclasses.replace(scenario, trackers=args.trackers)
    else:
        scenario = paper_scenario(args.case or "spread", trackers=args.trackers or 3)
    if args.fleet is not None:
        scenario = dataclasses.replace(scenario, fleet=args.fleet)
    if args.origin is not None:
        scenario = dataclasses.replace(scenario, origin=args.origin)
    return scenario


def options_from_args(args: argparse.Namespace) -> CompanionOptions:
    """Build the companion's options; raises ScenarioError / ValueError / OSError (one line)."""
    scenario = _scenario(args)
    defaults = default_endpoints("companion", args.sysid)
    zenoh = zenoh_options_from_args(args, defaults)
    default_port = companion_link_port(DEFAULT_COMPANION_BASE_PORT, args.sysid - 1)
    url = parse_url(args.mavlink or f"udpin:127.0.0.1:{default_port}")
    return CompanionOptions(
        sysid=args.sysid,
        mavlink_url=url.connection,
        baud=url.baud_or(args.baud),
        scenario=scenario,
        zenoh=zenoh,
        profile=args.profile,
        clock=args.clock,
        speedup=args.speedup,
        target_model=args.target_model,
        autostart=args.autostart,
        lockstep=args.lockstep,
        epoch=args.epoch,
        signing_key=_read_key(args),
        record_dir=args.record,
        takeoff_height_m=args.takeoff_height,
        fence_radius_m=args.fence_radius,
        fence_min_height_m=args.fence_min_height,
        fence_max_height_m=args.fence_max_height,
        height_offset_m=args.height_offset,
        min_separation_m=args.min_separation,
        peer_poses=args.peer_poses,
        fusion_deadline_fraction=min(1.0, args.fusion_deadline),
        lockstep_peer_wait_s=args.lockstep_peer_wait,
        lockstep_pose_wait_s=args.lockstep_pose_wait,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run a companion; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    # pymavlink logs "sig mismatch" at INFO for every badly signed packet (10+ a second); the
    # link counts them and refusal() says what to check instead.
    logging.getLogger("pymavlink").setLevel(logging.WARNING)
    try:
        options = options_from_args(args)
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return 2
    if args.check_config:
        try:
            zenoh_summary = describe(options.zenoh)  # reads and checks the config file
        except BusError as exc:
            print(f"{_PROG}: error: {exc}", file=sys.stderr)
            return 2
        print(
            f"{_PROG}: config ok: sysid {options.sysid}, MAVLink {options.mavlink_url}, fleet "
            f"{options.scenario.fleet!r}, zenoh {zenoh_summary}"
        )
        return 0
    try:
        companion = Companion(options)
    except (LinkError, BusError, OSError, ValueError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return 1

    def stop(signum: int, frame: FrameType | None) -> None:
        companion.stop_event.set()

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(
            f"{_PROG}: sysid {options.sysid}, MAVLink {options.mavlink_url}, profile "
            f"{options.profile}, fleet {options.scenario.fleet!r}, zenoh listen "
            f"{', '.join(options.zenoh.listen)}" + (", lockstep" if options.lockstep else ""),
            flush=True,
        )
        print("ready", flush=True)
        companion.run()
    except KeyboardInterrupt:
        pass
    finally:
        companion.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
        print(
            f"{_PROG}: stopped at k = {companion.last_k}; dropped {companion.dropped()}; "
            f"counters {companion.counters}",
            flush=True,
        )
    return 0
