"""``hullwatch-sim``: a multi-vehicle MAVLink 2 SITL (argparse; ``main(argv) -> int``).

Bad flags or a bad scenario exit with code 2 and one line; Ctrl-C / SIGTERM stop cleanly with
the records flushed.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType

from estimator.core import cli_values
from estimator.core.mavlink_url import UrlError, parse_url
from estimator.core.scenario import Scenario, ScenarioError, load_scenario, paper_scenario
from estimator.peer_bus import (
    BusError,
    ZenohOptions,
    add_zenoh_arguments,
    describe,
    zenoh_options_from_args,
)
from vehicle_sim.core.pose_check import DEFAULT_MAX_POSE_DISTANCE_M, LIMIT_MAX_POSE_DISTANCE_M
from vehicle_sim.core.world import home_line_ned_m
from vehicle_sim.mavlink_endpoint import EndpointConfig
from vehicle_sim.runtime import SimOptions, Simulator, TargetsOnly

__all__ = ["build_parser", "main"]

logger = logging.getLogger("vehicle_sim")


class _Parser(argparse.ArgumentParser):
    """argparse that fails with one line and exit code 2 (no usage dump)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"hullwatch-sim: error: {message}", file=sys.stderr)
        raise SystemExit(2)


_positive_float = cli_values.positive_float
_non_negative_float = cli_values.non_negative_float
_vehicles = cli_values.integer_in(1, 250)
_non_negative_int = cli_values.integer_in(0)
_port = cli_values.port


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"{text!r} must be HOST:PORT")
    return host, _port(port)


def _endpoint(kind: str) -> Callable[[str], tuple[str, int]]:
    """HOST:PORT, or a MAVLink URL of ``kind`` (udpin: where the simulator listens, udpout:
    where it sends; pymavlink or MAVSDK form, see estimator.core.mavlink_url)."""

    def parse(text: str) -> tuple[str, int]:
        if text.count(":") == 1:  # HOST:PORT
            return _address(text)
        try:
            url = parse_url(text)
        except UrlError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        if url.kind != kind:
            raise argparse.ArgumentTypeError(f"MAVLink URL {text!r}: expected a {kind}: URL here")
        return url.host, url.port

    return parse


def _hosts(text: str) -> tuple[str, ...]:
    hosts = tuple(h.strip() for h in text.split(","))
    if not all(hosts):
        raise argparse.ArgumentTypeError(f"{text!r} must be HOST or HOST,HOST,... (no empty host)")
    return hosts


def _bind_host(hosts: Sequence[str]) -> str:
    """Loopback companions: bind loopback; any other host: every interface (the route picks
    the source address the companion answers)."""
    loopback = all(h == "localhost" or h.startswith("127.") or h == "::1" for h in hosts)
    return "127.0.0.1" if loopback else "0.0.0.0"


def _pose_distance(text: str) -> float:
    value = _positive_float(text)
    if value > LIMIT_MAX_POSE_DISTANCE_M:
        raise argparse.ArgumentTypeError(
            f"{text!r} must be <= {LIMIT_MAX_POSE_DISTANCE_M:.0f} m (ranges must fit the wire)"
        )
    return value


def _home(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} must be LAT,LON,ALT (degrees, metres)"
        ) from None
    if not (all(math.isfinite(x) for x in (lat, lon, alt)) and abs(lat) < 90 and abs(lon) <= 180):
        raise argparse.ArgumentTypeError(
            f"{text!r}: latitude must be in (-90, 90), longitude in [-180, 180]"
        )
    return lat, lon, alt


def build_parser() -> argparse.ArgumentParser:
    """The command line (every address and port is an option)."""
    p = _Parser(
        prog="hullwatch-sim",
        description="Multi-vehicle MAVLink 2 SITL: N UAVs (ArduCopter-like), M vessels, range "
        "sensors on Zenoh.",
        formatter_class=cli_values.HelpFormatter,
        epilog=cli_values.examples(
            "hullwatch-sim --vehicles 3 --lockstep --duration 200",
            "hullwatch-sim --targets-only --scenario harbour.toml --zenoh-listen tcp/0.0.0.0:7448",
        ),
    )
    cli_values.add_version(p)
    p.add_argument(
        "--vehicles",
        type=_vehicles,
        default=None,
        help="number of UAVs N (default: the scenario's, 3)",
    )
    world = p.add_mutually_exclusive_group()
    world.add_argument(
        "--case", choices=("sync", "spread"), default=None, help="paper case (default spread)"
    )
    world.add_argument(
        "--scenario", type=Path, default=None, help="scenario TOML file (default: the paper case)"
    )
    p.add_argument("--vehicle-model", choices=("unicycle", "multirotor"), default="unicycle",
                   help="the UAVs' dynamics")  # fmt: skip
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--speedup", type=_positive_float, default=1.0, help="fleet seconds per wall second"
    )
    pace.add_argument(
        "--lockstep", action="store_true", help="step with the companions (default: off)"
    )
    p.add_argument(
        "--lockstep-wait",
        type=_non_negative_float,
        default=30.0,
        metavar="S",
        help="wall s to wait for the companions before step 0 (default 30)",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=_positive_float,
        default=10.0,
        metavar="S",
        help="wall s to wait for one step's acknowledgements (default 10)",
    )
    p.add_argument(
        "--lockstep-setpoint-wait",
        type=_positive_float,
        default=0.25,
        metavar="S",
        help="wall s to wait for the setpoint an acknowledgement names; a lost one leaves the "
        "previous setpoint held (default 0.25)",
    )
    p.add_argument(
        "--duration",
        type=_positive_float,
        default=None,
        metavar="S",
        help="stop after S seconds of fleet time (default: run until stopped)",
    )
    p.add_argument("--start", choices=("airborne", "ground"), default="airborne",
                   help="the UAVs start airborne at their start height, as in the paper, or "
                   "landed and disarmed, as a real autopilot")  # fmt: skip
    p.add_argument(
        "--home",
        type=_home,
        default=None,
        metavar="LAT,LON,ALT",
        help="home of vehicle 1 (others 5 m apart to the east); default: origin",
    )
    p.add_argument(
        "--link",
        choices=("udp", "tcp"),
        default="udp",
        help="companion links: UDP to each companion, or a TCP server each",
    )
    p.add_argument("--seed", type=_non_negative_int, default=0, help="sensor noise seed")
    p.add_argument(
        "--origin",
        type=cli_values.origin,
        default=None,
        metavar="LAT,LON,ALT",
        help="fleet origin (decimal degrees, m AMSL); default: the scenario's [origin]",
    )
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="write truth.jsonl to DIR (default: no record)",
    )
    cli_values.add_signing_arguments(p)
    p.add_argument(
        "--readiness-delay",
        type=_non_negative_float,
        default=0.0,
        metavar="S",
        help="sim s after boot before arming is allowed (HW_READY_DELAY)",
    )
    p.add_argument("--substeps", type=_vehicles, default=1, help="physics substeps per Δt")
    p.add_argument("--fleet", default=None, help="fleet name (default: the scenario's)")
    p.add_argument(
        "--host",
        type=_hosts,
        default=("127.0.0.1",),
        metavar="HOST[,HOST...]",
        help="host of the companion links: one for every vehicle, or one per vehicle "
        "(companions on several machines)",
    )
    p.add_argument(
        "--companion-bind-host",
        default=None,
        metavar="HOST",
        help="source address of the companion links (default 127.0.0.1 when every companion "
        "host is a loopback address, else 0.0.0.0)",
    )
    p.add_argument("--companion-port", type=_port, default=14540, help="companion base port")
    p.add_argument(
        "--companion-bind-port",
        type=_port,
        default=14580,
        help="source base port of companion links (0: ephemeral)",
    )
    p.add_argument(
        "--gcs-bind",
        type=_endpoint("udpin"),
        default=("127.0.0.1", 18570),
        metavar="HOST:PORT",
        help="the GCS/command port, HOST:PORT or udpin:HOST:PORT: ground stations send here "
        "(default 127.0.0.1:18570)",
    )
    p.add_argument(
        "--gcs-target",
        type=_endpoint("udpout"),
        default=("127.0.0.1", 14550),
        metavar="HOST:PORT",
        help="where telemetry for ground stations goes, HOST:PORT or udpout:HOST:PORT, as "
        "SITL's 14550 (default 127.0.0.1:14550)",
    )
    p.add_argument("--tcp-port", type=_port, default=5760, help="TCP base port (--link tcp)")
    z = p.add_argument_group("zenoh")
    z.add_argument("--no-zenoh", action="store_true", help="MAVLink only (no ranges, no lockstep)")
    add_zenoh_arguments(z, listen_help="default tcp/127.0.0.1:7448", connect_help="none by default")
    p.add_argument(
        "--targets-only",
        action="store_true",
        help="vessels and range sensors only, from the fleet's …/pose (ArduPilot/PX4 SITL)",
    )
    p.add_argument(
        "--max-pose-distance",
        type=_pose_distance,
        default=DEFAULT_MAX_POSE_DISTANCE_M,
        metavar="M",
        help="--targets-only: drop (and count) poses more than M m from the fleet origin "
        f"horizontally (default {DEFAULT_MAX_POSE_DISTANCE_M:.0f}; at most "
        f"{LIMIT_MAX_POSE_DISTANCE_M:.0f})",
    )
    p.add_argument(
        "--check-config",
        action="store_true",
        help="check the arguments, scenario, key and zenoh config, print the resolved links, "
        "then exit 0 without opening sockets or sessions",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    return p


def _read_key(args: argparse.Namespace) -> bytes | None:
    return cli_values.signing_key_from_args(args, read_bytes=Path.read_bytes, environ=os.environ)


def _scenario(args: argparse.Namespace) -> Scenario:
    if args.scenario is not None:
        scenario = load_scenario(args.scenario)
    else:
        scenario = paper_scenario(args.case or "spread", trackers=args.vehicles or 3)
    if args.vehicles is None:
        args.vehicles = scenario.trackers
    changes: dict[str, object] = {"trackers": args.vehicles}
    if args.fleet is not None:
        changes["fleet"] = args.fleet
    if args.origin is not None:
        changes["origin"] = args.origin
    return dataclasses.replace(scenario, **changes)  # type: ignore[arg-type]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the simulator; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad flag (2, one line already printed)
        return int(exc.code) if isinstance(exc.code, int) else 2
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    if args.verbose is False:
        logging.getLogger("vehicle_sim.runtime").setLevel(logging.WARNING)
    if (args.lockstep or args.targets_only) and args.no_zenoh:
        flag = "--lockstep" if args.lockstep else "--targets-only"
        print(f"hullwatch-sim: error: {flag} needs Zenoh (drop --no-zenoh)", file=sys.stderr)
        return 2
    if args.lockstep and args.targets_only:
        print(
            "hullwatch-sim: error: --targets-only steps on the poses' fleet time; drop --lockstep",
            file=sys.stderr,
        )
        return 2
    try:
        scenario = _scenario(args)
        key = _read_key(args)
        home = home_line_ned_m(args.home, scenario.origin, args.vehicles)
        endpoint = EndpointConfig(
            vehicles=args.vehicles,
            link=args.link,
            companion_host=args.host[0],
            companion_hosts=args.host if len(args.host) > 1 else (),
            companion_bind_host=args.companion_bind_host or _bind_host(args.host),
            companion_base_port=args.companion_port,
            companion_bind_base_port=args.companion_bind_port,
            gcs_bind=args.gcs_bind,
            gcs_target=args.gcs_target,
            tcp_base_port=args.tcp_port,
            signing_key=key,
        )
        zenoh = None
        if not args.no_zenoh:
            zenoh = zenoh_options_from_args(
                args, ZenohOptions(listen=("tcp/127.0.0.1:7448",), connect=())
            )
        options = SimOptions(
            scenario=scenario,
            vehicles=args.vehicles,
            vehicle_model=args.vehicle_model,
            speedup=args.speedup,
            lockstep=args.lockstep,
            duration_s=args.duration,
            start=args.start,
            home_ned_m=home,
            seed=args.seed,
            record_dir=args.record,
            endpoint=endpoint,
            zenoh=zenoh,
            lockstep_wait_s=args.lockstep_wait,
            lockstep_step_timeout_s=args.lockstep_timeout,
            lockstep_setpoint_wait_s=args.lockstep_setpoint_wait,
            substeps=args.substeps,
            readiness_delay_s=args.readiness_delay,
            max_pose_distance_m=args.max_pose_distance,
        )
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"hullwatch-sim: error: {exc}", file=sys.stderr)
        return 2
    if args.check_config:
        return _check_config(options, args)
    if args.targets_only:
        return _run_targets_only(options, args)
    try:
        sim = Simulator(options)
    except (OSError, BusError, ValueError) as exc:
        print(f"hullwatch-sim: error: {exc}", file=sys.stderr)
        return 1

    def stop(signum: int, frame: FrameType | None) -> None:
        sim.stop_event.set()

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        mode = "lockstep" if args.lockstep else f"speedup {args.speedup:g}"
        print(
            f"hullwatch-sim: {args.vehicles} {args.vehicle_model} vehicle(s), scenario "
            f"{scenario.name!r}, fleet {scenario.fleet!r}, {mode}, start {args.start}",
            flush=True,
        )
        for line in sim.endpoint.addresses():
            print(line, flush=True)
        if zenoh is not None:
            print(f"zenoh: {zenoh.mode} listening on {', '.join(zenoh.listen)}", flush=True)
        print("ready", flush=True)
        sim.run()
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
        drops = sim.dropped()
        lockstep = {k: v for k, v in sim.counters.items() if k.startswith("lockstep")}
        print(f"hullwatch-sim: stopped at t = {sim.world.t_s:.1f} s; dropped {drops}"
              + (f"; lockstep {lockstep}" if lockstep else ""), flush=True)  # fmt: skip
        mavlink_in = {k: sim.endpoint.counters.get(k, 0) for k in ("datagrams", "received")}
        print(f"hullwatch-sim: MAVLink input {mavlink_in}", flush=True)
    return 0


def _check_config(options: SimOptions, args: argparse.Namespace) -> int:
    """``--check-config``: build the zenoh config (reads the config file) and print the links.

    Host names are not looked up: in a container they resolve only on the fleet's network.
    """
    zenoh_summary = "off"
    if options.zenoh is not None:
        try:
            zenoh_summary = describe(options.zenoh)
        except BusError as exc:
            print(f"hullwatch-sim: error: {exc}", file=sys.stderr)
            return 2
    c = options.endpoint
    mode = "lockstep" if args.lockstep else f"speedup {args.speedup:g}"
    what = (
        f"targets only (poses within {options.max_pose_distance_m:g} m)"
        if args.targets_only
        else f"{args.vehicles} {args.vehicle_model} vehicle(s)"
    )
    print(
        f"hullwatch-sim: config ok: {what}, scenario {options.scenario.name!r}, fleet "
        f"{options.scenario.fleet!r}, {mode}"
    )
    if not args.targets_only and c is not None:
        gcs_target = f"{c.gcs_target[0]}:{c.gcs_target[1]}" if c.gcs_target else "none"
        for i in range(args.vehicles):
            if c.link == "tcp":
                port = c.tcp_base_port + c.tcp_port_step * i
                print(f"vehicle sysid {i + 1}: would serve tcp:{c.tcp_host}:{port}")
                continue
            bind = c.companion_bind_base_port + i if c.companion_bind_base_port else 0
            host, port = c.companion_address(i)
            print(
                f"vehicle sysid {i + 1}: would send to companion udpin:{host}:"
                f"{port} (from {c.companion_bind_host}:{bind}), GCS "
                f"udpin:{gcs_target} (from {c.gcs_bind[0]}:{c.gcs_bind[1]})"
            )
    print(f"zenoh: {zenoh_summary}")
    return 0


def _run_targets_only(options: SimOptions, args: argparse.Namespace) -> int:
    try:
        sim = TargetsOnly(options)
    except (OSError, BusError, ValueError) as exc:
        print(f"hullwatch-sim: error: {exc}", file=sys.stderr)
        return 1

    def stop(signum: int, frame: FrameType | None) -> None:
        sim.stop_event.set()

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert options.zenoh is not None
        print(
            f"hullwatch-sim: targets only: {len(options.scenario.vessels)} vessel(s), range "
            f"sensors for sysids 1..{args.vehicles} from "
            f"hullwatch/{options.scenario.fleet}/uav/*/pose (within "
            f"{options.max_pose_distance_m:g} m of the origin); zenoh {options.zenoh.mode} on "
            f"{', '.join(options.zenoh.listen)}",
            flush=True,
        )
        print("ready", flush=True)
        sim.run()
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
        k = sim.next_k if sim.next_k is not None else 0
        print(
            f"hullwatch-sim: stopped at t = {k * sim.dt_s:.1f} s; dropped {sim.dropped()}",
            flush=True,
        )
    return 0
