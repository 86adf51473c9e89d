"""``hullwatch-gcs arm | disarm | mode | takeoff | land | rtl | track``.

MAVLink commands go to the simulator's command port (``udpout:127.0.0.1:18570``, design §4) as
the GCS (sysid 255) and wait for COMMAND_ACK; ``--all`` first discovers the vehicles from their
heartbeats. ``track start|stop`` query each companion's ``…/uav/<sysid>/cmd`` queryable over
Zenoh. Every failure is one line on stderr with a distinct exit code:

=====  =====================================================================
code   meaning
=====  =====================================================================
0      accepted (by every vehicle addressed)
1      other failure (port in use, host unknown, a malformed reply)
2      bad input (malformed URL, unknown mode, bad sysid …)
3      refused (a COMMAND_ACK other than ACCEPTED, or a companion's denial)
4      timeout (no acknowledgement, or nothing heard on the link)
5      no such vehicle
=====  =====================================================================

With several vehicles the exit code is the worst outcome (4 over 3 over 0).
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from estimator.core import cli_values
from estimator.core.cli_values import examples
from estimator.core.mavlink_url import UrlError, mavlink_url_arg, sysid_arg
from estimator.peer_bus import BusError, ZenohOptions
from gcs.cli_base import (
    EXIT_FAILURE,
    EXIT_NO_VEHICLE,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_TIMEOUT,
    EXIT_USAGE,
    OneLineParser,
)
from gcs.fleet_args import (
    DEFAULT_COMMAND_URL,
    DEFAULT_ZENOH_CONNECT,
    build_zenoh_options,
    fleet_arg,
    resolve_fleet,
    signing_key,
    zenoh_options,
)

if TYPE_CHECKING:  # pymavlink and numpy (wire) are imported where a command runs: fast start
    from estimator.peer_bus import PeerBus
    from gcs.mavlink_client import AckResult

__all__ = [
    "DEFAULT_COMMAND_URL",
    "DEFAULT_ZENOH_CONNECT",
    "EXIT_FAILURE",
    "EXIT_NO_VEHICLE",
    "EXIT_OK",
    "EXIT_REFUSED",
    "EXIT_TIMEOUT",
    "EXIT_USAGE",
    "build_zenoh_options",
    "fleet_arg",
    "mavlink_url_arg",
    "register",
    "resolve_fleet",
    "run_mavlink",
    "run_track",
    "sysid_arg",
    "zenoh_options",
]

_FORCE_MAGIC = 21196.0  # ArduPilot's "force" value of ARM_DISARM param2
# Zenoh: after the first peer connects, liveliness history needs this long to arrive.
_ZENOH_SETTLE_S = 0.5
_QUERY_ATTEMPT_S = 2.0  # a cmd query not answered within this is asked again
_PROG = "hullwatch-gcs"


# --------------------------------------------------------------------------- argument types


def _timeout_arg(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"timeout {text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"timeout {text!r} must be a finite number > 0")
    return value


def _altitude_arg(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"altitude {text!r} is not a number") from None
    if not (math.isfinite(value) and 0 < value <= 10_000):
        raise argparse.ArgumentTypeError(f"altitude {text!r} must be in (0, 10000] m")
    return value


def _mode_arg(text: str) -> str:
    from gcs.mavlink_client import known_mode_names

    key = text.strip().upper()
    if key not in known_mode_names():
        raise argparse.ArgumentTypeError(
            f"unknown mode {text!r}; known: {', '.join(known_mode_names())}"
        )
    return key


# --------------------------------------------------------------------------- parsers


def _targets(p: argparse.ArgumentParser) -> None:
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument(
        "--sysid",
        type=sysid_arg,
        metavar="N",
        help="the vehicle's system id (1-255; 0 is broadcast: use --all)",
    )
    who.add_argument("--all", action="store_true", help="every vehicle heard (or live companion)")
    p.add_argument(
        "--timeout",
        type=_timeout_arg,
        default=5.0,
        metavar="S",
        help="seconds to wait for the answers (default 5)",
    )


def _mavlink_options(p: argparse.ArgumentParser) -> None:
    _targets(p)
    p.add_argument(
        "--mavlink",
        type=mavlink_url_arg,
        default=DEFAULT_COMMAND_URL,
        metavar="URL",
        help="MAVLink URL of the command port (pymavlink or MAVSDK form; default "
        f"{DEFAULT_COMMAND_URL})",
    )
    cli_values.add_signing_arguments(p)


@dataclass(frozen=True, slots=True)
class _Action:
    name: str
    command: int
    # params for a vehicle given its autopilot number (ValueError: bad input for it)
    params: Callable[[int], tuple[float, ...]]


def register(subparsers: Any) -> None:
    """Add ``arm``, ``disarm``, ``mode``, ``takeoff``, ``land``, ``rtl`` and ``track``."""
    simple = {
        "arm": "arm the motors (COMMAND_LONG ARM_DISARM)",
        "disarm": "disarm the motors",
        "land": "land where it is (NAV_LAND)",
        "rtl": "return to launch (NAV_RETURN_TO_LAUNCH)",
    }
    for name, text in simple.items():
        p = subparsers.add_parser(
            name,
            help=text,
            description=text,
            epilog=examples(f"hullwatch-gcs {name} --all", f"hullwatch-gcs {name} --sysid 2"),
        )
        _mavlink_options(p)
        if name in ("arm", "disarm"):
            p.add_argument("--force", action="store_true", help="skip the autopilot's checks")
        p.set_defaults(func=run_mavlink, action=name)
    p = subparsers.add_parser(
        "mode",
        help="change flight mode (DO_SET_MODE)",
        description="Change the flight mode of one vehicle or all (DO_SET_MODE, by the "
        "autopilot's own mode names).",
        epilog=examples(
            "hullwatch-gcs mode GUIDED --all",
            "hullwatch-gcs mode RTL --sysid 2 --mavlink tcp:127.0.0.1:5762",
        ),
    )
    p.add_argument("mode", type=_mode_arg, metavar="MODE", help="e.g. GUIDED, LOITER, RTL, LAND")
    _mavlink_options(p)
    p.set_defaults(func=run_mavlink, action="mode")
    p = subparsers.add_parser(
        "takeoff",
        help="take off to ALT m above home (armed, GUIDED)",
        description="Take off to ALT m above home (NAV_TAKEOFF); the vehicle must be armed "
        "in a mode that takes it (GUIDED).",
        epilog=examples("hullwatch-gcs takeoff 30 --all", "hullwatch-gcs takeoff 20 --sysid 1"),
    )
    p.add_argument("altitude", type=_altitude_arg, metavar="ALT", help="metres above home")
    _mavlink_options(p)
    p.set_defaults(func=run_mavlink, action="takeoff")
    p = subparsers.add_parser(
        "track",
        help="ask the companions to start/stop tracking (Zenoh)",
        description="Ask the companions of a fleet to start or stop tracking, over Zenoh; "
        "each answers, and the command waits for the answers up to --timeout (a query not "
        f"answered within {_QUERY_ATTEMPT_S:g} s is asked again: start and stop are idempotent).",
        epilog=examples(
            "hullwatch-gcs track start --all",
            "hullwatch-gcs track stop --sysid 2 --zenoh-connect tcp/10.0.0.5:7447",
        ),
    )
    p.add_argument("what", choices=("start", "stop"), help="start or stop")
    _targets(p)
    zenoh_options(p)
    p.set_defaults(func=run_track)


def _action(args: argparse.Namespace) -> _Action:
    from gcs import mavlink_client as mc

    name = args.action
    force = _FORCE_MAGIC if getattr(args, "force", False) else 0.0
    if name == "arm":
        return _Action(name, mc.MAV_CMD_COMPONENT_ARM_DISARM, lambda _a: (1.0, force))
    if name == "disarm":
        return _Action(name, mc.MAV_CMD_COMPONENT_ARM_DISARM, lambda _a: (0.0, force))
    if name == "land":
        return _Action(name, mc.MAV_CMD_NAV_LAND, lambda _a: ())
    if name == "rtl":
        return _Action(name, mc.MAV_CMD_NAV_RETURN_TO_LAUNCH, lambda _a: ())
    if name == "takeoff":
        alt = float(args.altitude)
        return _Action(f"takeoff {alt:g}", mc.MAV_CMD_NAV_TAKEOFF, lambda _a: (0.0,) * 6 + (alt,))
    if name == "mode":
        mode = str(args.mode)
        return _Action(
            f"mode {mode}",
            mc.MAV_CMD_DO_SET_MODE,
            lambda autopilot: mc.mode_request(autopilot, mode).params,
        )
    raise ValueError(f"unknown action {name!r}")


def _err(prog: str, text: str) -> None:
    print(f"{prog}: error: {text}", file=sys.stderr, flush=True)


def _worst(codes: Sequence[int]) -> int:
    for code in (EXIT_FAILURE, EXIT_TIMEOUT, EXIT_REFUSED):
        if code in codes:
            return code
    return EXIT_OK


def run_mavlink(args: argparse.Namespace) -> int:
    """One MAVLink command to ``--sysid N`` or ``--all``; returns the exit code."""
    from gcs.mavlink_client import LinkError, MavlinkClient

    action = _action(args)
    prog = f"{_PROG} {args.action}"
    try:
        client = MavlinkClient(args.mavlink, signing_key=signing_key(args))
    except (UrlError, ValueError, OSError) as exc:
        _err(prog, str(exc))
        return EXIT_USAGE
    except LinkError as exc:
        _err(prog, str(exc))
        return EXIT_FAILURE
    with client:
        seen = client.discover(args.timeout, want=args.sysid)
        if not seen:
            _err(
                prog,
                f"timeout: no vehicle heard on {args.mavlink} within {args.timeout:g} s "
                "(is the simulator or autopilot running?)",
            )
            return EXIT_TIMEOUT
        if args.all:
            targets = sorted(seen)
        elif args.sysid not in seen:
            heard = ", ".join(str(s) for s in sorted(seen))
            _err(prog, f"no such vehicle: sysid {args.sysid} (heard sysid {heard})")
            return EXIT_NO_VEHICLE
        else:
            targets = [args.sysid]
        keys = []
        for sysid in targets:
            try:
                params = action.params(seen[sysid].autopilot or 0)
            except ValueError as exc:
                _err(prog, f"sysid {sysid}: {exc}")
                return EXIT_USAGE
            client.vehicles[sysid].last_text = None
            client.send_command(sysid, action.command, params)
            keys.append((sysid, action.command))
        results = client.wait_acks(keys, args.timeout)
        codes = [
            _report(prog, action.name, r, client.vehicles[r.sysid].last_text, args.timeout)
            for r in results
        ]
    return _worst(codes)


def _report(prog: str, what: str, result: AckResult, text: str | None, timeout_s: float) -> int:
    if result.accepted:
        print(f"sysid {result.sysid}: {what}: accepted", flush=True)
        return EXIT_OK
    why = f": {text}" if text else ""
    if result.result is None:
        _err(
            prog, f"sysid {result.sysid}: timeout: no COMMAND_ACK for {what} within {timeout_s:g} s"
        )
        return EXIT_TIMEOUT
    _err(prog, f"sysid {result.sysid}: {what} refused ({result.result_name}){why}")
    return EXIT_REFUSED


# --------------------------------------------------------------------------- track (Zenoh)


class _Alive:
    """Live companions from liveliness tokens (filled on a zenoh thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sysids: set[int] = set()

    def __call__(self, key: str, alive: bool) -> None:
        from estimator.wire import sysid_from_key

        sysid = sysid_from_key(key)
        if sysid is None:
            return
        with self._lock:
            if alive:
                self._sysids.add(sysid)
            else:
                self._sysids.discard(sysid)

    def sysids(self) -> list[int]:
        with self._lock:
            return sorted(self._sysids)


def run_track(args: argparse.Namespace) -> int:
    """``track start|stop`` through the companions' ``…/cmd`` queryables."""
    from estimator.peer_bus import PeerBus

    command = f"track {args.what}"
    prog = f"{_PROG} track"
    error = resolve_fleet(args)
    if error is not None:
        _err(prog, error)
        return EXIT_USAGE
    try:
        options = build_zenoh_options(args)
        bus = PeerBus(options)
    except (BusError, ValueError) as exc:
        _err(prog, str(exc))
        return EXIT_FAILURE
    try:
        return _track(bus, args, command, prog, options)
    finally:
        bus.close()


def _track(
    bus: PeerBus, args: argparse.Namespace, command: str, prog: str, options: ZenohOptions
) -> int:
    from estimator.wire import encode_command, key_alive_all, key_cmd

    fleet: str = args.fleet
    timeout_s: float = args.timeout
    deadline = time.monotonic() + timeout_s
    alive = _Alive()
    bus.watch_liveliness(key_alive_all(fleet), alive)
    payload = encode_command(command)
    connected_at: float | None = None
    where = ", ".join(options.connect) or "the configured endpoints"
    while True:
        now = time.monotonic()
        if connected_at is None and (bus.peer_count() > 0 or bus.connected_sessions()):
            connected_at = now
        settled = connected_at is not None and now - connected_at >= _ZENOH_SETTLE_S
        if args.sysid is not None and args.sysid in alive.sysids():
            return _query_all(bus, fleet, [args.sysid], payload, command, prog, deadline)
        if settled:
            break
        if now >= deadline:
            _err(
                prog,
                f"timeout: no Zenoh peer reachable at {where} within {timeout_s:g} s "
                "(is the fleet running?)",
            )
            return EXIT_TIMEOUT
        time.sleep(0.02)
    live = alive.sysids()
    if args.all:
        if not live:
            _err(prog, f"no such vehicle: no live companion on fleet {fleet!r}")
            return EXIT_NO_VEHICLE
        return _query_all(bus, fleet, live, payload, command, prog, deadline)
    # Not announced by a token: a queryable may still answer (a companion without liveliness).
    remaining = max(deadline - time.monotonic(), 0.05)
    replies = bus.query(key_cmd(fleet, args.sysid), payload, min(remaining, 1.0))
    if replies:
        return _answer(prog, args.sysid, command, replies[0])
    known = ", ".join(str(s) for s in live) or "none"
    _err(
        prog,
        f"no such vehicle: no companion with sysid {args.sysid} on fleet {fleet!r} (live: {known})",
    )
    return EXIT_NO_VEHICLE


def _query_all(
    bus: PeerBus,
    fleet: str,
    sysids: list[int],
    payload: bytes,
    command: str,
    prog: str,
    deadline: float,
) -> int:
    from estimator.wire import key_cmd

    codes = []
    for sysid in sysids:
        replies: list[bytes] = []
        while not replies:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            # One attempt is at most _QUERY_ATTEMPT_S: a query or reply lost on a loaded
            # machine is asked again (track start/stop are idempotent) instead of using up
            # the whole --timeout waiting for it.
            attempt_s = min(remaining, _QUERY_ATTEMPT_S)
            replies = bus.query(key_cmd(fleet, sysid), payload, attempt_s)
            if not replies:
                time.sleep(0.05)  # no route yet (declarations still propagating)
        if replies:
            codes.append(_answer(prog, sysid, command, replies[0]))
        else:
            _err(prog, f"sysid {sysid}: timeout: no reply to {command!r} from its companion")
            codes.append(EXIT_TIMEOUT)
    return _worst(codes)


def _answer(prog: str, sysid: int, command: str, payload: bytes) -> int:
    from estimator.wire import WireError, decode_reply

    try:
        reply = decode_reply(payload)
    except WireError as exc:
        _err(prog, f"sysid {sysid}: malformed reply to {command!r}: {exc}")
        return EXIT_FAILURE
    if reply.accepted:
        print(f"sysid {sysid}: {command}: accepted ({reply.reason})", flush=True)
        return EXIT_OK
    _err(prog, f"sysid {sysid}: {command} denied: {reply.reason}")
    return EXIT_REFUSED


def _standalone(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(prog=_PROG)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    register(sub)
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_standalone())
