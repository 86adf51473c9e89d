"""``hullwatch-gcs record DIR``: the MAVLink stream as a tlog, the companions' status as JSONL.

``DIR/mavlink.tlog`` is pymavlink's logfile format (8-byte big-endian µs Unix time + the raw
packet), readable by ``mavlogdump.py`` and ``mavutil.mavlink_connection``. The default link is
the simulator's command port (``udpout:127.0.0.1:18570``), which streams to every GCS that
heartbeats to it, so a recorder and a monitor on 14550 run side by side. ``--mavlink`` may be
given once per link (all of them go to the one tlog; ``tcp:`` links are retried quietly).
``DIR/status.jsonl`` holds one line per Zenoh ``…/uav/<sysid>/status`` message:
``{"sysid", "k", "t_s", "received_unix_s", "body"}`` (``t_s`` is fleet time; the receive
stamp is for debugging only).

Stops on SIGINT/SIGTERM or after ``--duration`` seconds of fleet time (wall seconds while no
companion status is heard), files flushed.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import signal
import sys
import time
from pathlib import Path
from types import FrameType
from typing import Any

from estimator.core import cli_values
from estimator.peer_bus import BusError, PeerBus
from estimator.wire import StatusMessage, WireError, decode_sample, key_all
from gcs.cli_base import EXIT_FAILURE, EXIT_OK, EXIT_USAGE
from gcs.fleet_args import (
    DEFAULT_COMMAND_URL,
    build_zenoh_options,
    mavlink_url_arg,
    resolve_fleet,
    zenoh_options,
)
from gcs.mavlink_client import LinkError, TlogRecorder, UrlError
from gcs.progress import FleetDuration

__all__ = ["STATUS_FILE", "TLOG_FILE", "register", "run"]

TLOG_FILE = "mavlink.tlog"
STATUS_FILE = "status.jsonl"
_PROG = "hullwatch-gcs record"


_positive = cli_values.positive_float
_rate = cli_values.integer_in(0, 50, unit=" Hz")


def register(subparsers: Any) -> None:
    """Add the ``record`` subcommand."""
    p = subparsers.add_parser(
        "record",
        help="record the MAVLink stream (tlog) and the companions' Zenoh status (JSONL)",
        description="Write DIR/mavlink.tlog (readable by mavlogdump.py) and DIR/status.jsonl "
        "until Ctrl-C, SIGTERM or --duration.",
        epilog=cli_values.examples(
            "hullwatch-gcs record runs/flight1",
            "hullwatch-gcs record runs/sitl --mavlink tcp:127.0.0.1:5760 --request-streams 4",
        ),
    )
    p.add_argument("dir", type=Path, metavar="DIR", help="run folder (created if needed)")
    p.add_argument(
        "--mavlink",
        type=mavlink_url_arg,
        action="append",
        default=None,
        metavar="URL",
        help="MAVLink URL (pymavlink or MAVSDK form), once per link "
        f"(default {DEFAULT_COMMAND_URL}, the simulator's "
        "command port; tcp: links are retried until the vehicle is up)",
    )
    zenoh_options(p)
    p.add_argument("--no-zenoh", action="store_true", help="MAVLink only (no status.jsonl)")
    p.add_argument(
        "--duration",
        type=_positive,
        default=None,
        metavar="S",
        help="stop after S seconds of fleet time (the companions' status; wall seconds while "
        "none is heard, e.g. with --no-zenoh; default: until Ctrl-C)",
    )
    p.add_argument(
        "--request-streams",
        type=_rate,
        default=0,
        metavar="HZ",
        help="ask each new vehicle for its streams at HZ (ArduPilot needs it; default 0: never)",
    )
    p.set_defaults(func=run)


class _Stop:
    def __init__(self) -> None:
        self.flag = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.flag = True


class _StatusSink:
    """Zenoh callback → queue (the loop writes the file)."""

    def __init__(self, fleet: str) -> None:
        self.fleet = fleet
        self.lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.invalid = 0
        self.fleet_time_s: float | None = None  # the latest status's (zenoh thread writes)

    def on_status(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=StatusMessage)
        except WireError:
            self.invalid += 1
            return
        self.fleet_time_s = (
            msg.t_s if self.fleet_time_s is None else max(self.fleet_time_s, msg.t_s)
        )
        line = {
            "sysid": msg.sender,
            "k": msg.k,
            "t_s": msg.t_s,
            "received_unix_s": time.time(),
            "body": msg.body,
        }
        try:
            self.lines.put(json.dumps(line, separators=(",", ":"), allow_nan=False))
        except (TypeError, ValueError):
            self.invalid += 1


def run(args: argparse.Namespace) -> int:
    """Record until stopped; returns the exit code."""
    error = resolve_fleet(args)
    if error is not None:
        print(f"{_PROG}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    directory: Path = args.dir
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"{_PROG}: error: cannot create {directory}: {exc.strerror}", file=sys.stderr)
        return EXIT_FAILURE
    try:
        recorder = TlogRecorder(
            args.mavlink or [DEFAULT_COMMAND_URL], directory / TLOG_FILE, reconnect=True
        )
    except UrlError as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (LinkError, OSError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    bus: PeerBus | None = None
    sink: _StatusSink | None = None
    status_file = None
    if not args.no_zenoh:
        sink = _StatusSink(args.fleet)
        try:
            bus = PeerBus(build_zenoh_options(args))
            bus.subscribe(key_all(args.fleet, "status"), sink.on_status)
        except (BusError, ValueError) as exc:
            print(f"{_PROG}: warning: Zenoh unavailable ({exc}); MAVLink only", file=sys.stderr)
            bus, sink = None, None
        else:
            status_file = (directory / STATUS_FILE).open("w", encoding="utf-8")
    stop = _Stop()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    print(f"{_PROG}: recording {recorder.url} → {directory / TLOG_FILE}", flush=True)
    clock = FleetDuration(args.duration, time.monotonic())
    end = time.monotonic() + args.duration if args.duration is not None else math.inf
    asked: set[tuple[int, int]] = set()
    last_flush = time.monotonic()
    try:
        while not stop.flag and not clock.done(time.monotonic()):
            if sink is not None:
                clock.see(sink.fleet_time_s, time.monotonic())
                if clock.first_fleet_s is not None:
                    end = math.inf  # fleet time decides from now on
            recorder.send_heartbeat()
            recorder.poll()
            if args.request_streams > 0:
                for sysid in recorder.heartbeats:
                    key = (sysid, recorder.connects)  # again after a tcp: link reconnected
                    if key not in asked:
                        asked.add(key)
                        recorder.request_streams(sysid, args.request_streams)
            if sink is not None and status_file is not None:
                while True:
                    try:
                        status_file.write(sink.lines.get_nowait() + "\n")
                    except queue.Empty:
                        break
            now = time.monotonic()
            if now - last_flush >= 1.0:  # readable while running
                recorder.flush()
                if status_file is not None:
                    status_file.flush()
                last_flush = now
            recorder.wait_readable(min(0.05, max(end - now, 0.0)))
    except KeyboardInterrupt:
        pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        recorder.close()
        if bus is not None:
            bus.close()
        if sink is not None and status_file is not None:
            while True:
                try:
                    status_file.write(sink.lines.get_nowait() + "\n")
                except queue.Empty:
                    break
        if status_file is not None:
            status_file.close()
    seen = ", ".join(f"{s}: {n}" for s, n in sorted(recorder.heartbeats.items())) or "none"
    counters = recorder.counters
    print(
        f"{_PROG}: {recorder.packets} packets ({recorder.bytes_written} bytes); "
        f"heartbeats per sysid {seen}; bad data {counters.get('bad_data', 0)}, "
        f"unknown ids {counters.get('unknown_id', 0)}",
        flush=True,
    )
    return EXIT_OK
