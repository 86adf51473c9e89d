"""``hullwatch-gcs monitor``: a live table of any MAVLink fleet, plus Hullwatch's Zenoh status.

MAVLink (any autopilot, ArduPilot SITL included, no Zenoh needed): per sysid the autopilot, mode,
armed, position, height, ground speed, link age and packet loss (per-sysid sequence numbers).
``--mavlink`` may be given once per link (a SITL fleet has one per vehicle): vehicles are merged
by sysid, a ``tcp:`` vehicle not up yet is retried quietly and shown once it answers, and
``--out URL`` forwards every frame received, byte for byte (MAVProxy, QGroundControl).
Zenoh (when companions publish ``…/uav/<sysid>/status`` and the simulator ``…/truth``): per
vehicle engagement, radius, slot, phase error, separation, drop counters; per target the
estimate, its σ and the error against truth. A summary line covers the fleet.

``--once`` collects for ``--window`` seconds and prints one snapshot (exit 5 if no vehicle was
seen); ``--json`` prints one JSON object per refresh instead of the table. :func:`snapshot` and
:func:`render` are pure (the loop passes the time in).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import FrameType
from typing import Any, Literal

from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from estimator.core import cli_values
from estimator.peer_bus import BusError, PeerBus, describe
from estimator.wire import (
    StatusMessage,
    TruthMessage,
    WireError,
    decode_sample,
    key_all,
    key_truth,
)
from gcs.cli_base import EXIT_FAILURE, EXIT_NO_VEHICLE, EXIT_OK, EXIT_USAGE, OneLineParser
from gcs.fleet_args import (
    build_zenoh_options,
    mavlink_url_arg,
    resolve_fleet,
    signing_key,
    zenoh_options,
)
from gcs.mavlink_client import (
    LinkError,
    LinkStatus,
    MavlinkClient,
    UrlError,
    VehicleView,
    autopilot_name,
)
from gcs.monitor_map import MapOutputs, map_options
from gcs.progress import FleetDuration

__all__ = ["DEFAULT_MONITOR_URL", "ZenohFeed", "register", "render", "run", "snapshot"]

DEFAULT_MONITOR_URL = "udpin:0.0.0.0:14550"
_PROG = "hullwatch-gcs monitor"
# A companion status older than this (wall s) is shown as stale.
_STATUS_STALE_S = 3.0


_positive = cli_values.positive_float
_rate = cli_values.integer_in(0, 50, unit=" Hz")


def register(subparsers: Any) -> None:
    """Add the ``monitor`` subcommand."""
    p = subparsers.add_parser(
        "monitor",
        help="live table of a MAVLink fleet (and Hullwatch's Zenoh status)",
        description="Live table of every vehicle heard on the GCS port; with Zenoh, the "
        "companions' estimates, formation and drop counters.",
        epilog=cli_values.examples(
            "hullwatch-gcs monitor",
            "hullwatch-gcs monitor --mavlink tcp:127.0.0.1:5760 --once --json",
        ),
    )
    p.add_argument(
        "--mavlink",
        type=mavlink_url_arg,
        action="append",
        default=None,
        metavar="URL",
        help="MAVLink URL (pymavlink or MAVSDK form), once per link "
        f"(default {DEFAULT_MONITOR_URL}; ArduPilot SITL: "
        "tcp:127.0.0.1:5760, retried until the vehicle is up)",
    )
    p.add_argument(
        "--out",
        type=mavlink_url_arg,
        action="append",
        default=None,
        metavar="URL",
        help="forward every frame received to URL, unchanged (repeatable; e.g. "
        "udpout:127.0.0.1:14551 for MAVProxy or QGroundControl)",
    )
    zenoh_options(p)
    cli_values.add_signing_arguments(p)
    p.add_argument("--no-zenoh", action="store_true", help="MAVLink only (no Zenoh session)")
    p.add_argument("--once", action="store_true", help="one snapshot after --window s, then exit")
    p.add_argument("--json", action="store_true", help="one JSON line per refresh (no table)")
    p.add_argument(
        "--interval",
        type=_positive,
        default=0.5,
        metavar="S",
        help="refresh period in wall seconds",
    )
    p.add_argument(
        "--window", type=_positive, default=2.5, metavar="S", help="--once: collect S wall seconds"
    )
    p.add_argument(
        "--duration",
        type=_positive,
        default=None,
        metavar="S",
        help="stop after S seconds of fleet time (the companions' status, the simulator's "
        "truth; wall seconds while neither is heard, e.g. with --no-zenoh; default: until "
        "Ctrl-C)",
    )
    p.add_argument(
        "--request-streams",
        type=_rate,
        default=4,
        metavar="HZ",
        help="ask each new vehicle for its streams at HZ (ArduPilot needs it; 0: never)",
    )
    map_options(p)
    p.add_argument(
        "--check-config",
        action="store_true",
        help="check the arguments and zenoh config, print the resolved endpoints, then exit 0 "
        "without opening a link or a session",
    )
    p.set_defaults(func=run)


# --------------------------------------------------------------------------- Zenoh side


@dataclass
class _Status:
    body: Mapping[str, Any]
    t_s: float
    k: int
    arrived_s: float


@dataclass
class ZenohFeed:
    """Latest companion status per sysid and the latest truth, filled on zenoh threads."""

    fleet: str
    lock: threading.Lock = field(default_factory=threading.Lock)
    statuses: dict[int, _Status] = field(default_factory=dict)
    truth: TruthMessage | None = None
    truth_arrived_s: float | None = None
    invalid: int = 0

    def on_status(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=StatusMessage)
        except WireError:
            with self.lock:
                self.invalid += 1
            return
        with self.lock:
            self.statuses[msg.sender] = _Status(msg.body, msg.t_s, msg.k, time.monotonic())

    def fleet_time_s(self) -> float | None:
        """The latest fleet time heard (companions' status, simulator's truth), or None."""
        with self.lock:
            times = [st.t_s for st in self.statuses.values()]
            if self.truth is not None:
                times.append(self.truth.t_s)
        return max(times) if times else None

    def on_truth(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=TruthMessage)
        except WireError:
            with self.lock:
                self.invalid += 1
            return
        with self.lock:
            self.truth, self.truth_arrived_s = msg, time.monotonic()

    def read(self) -> tuple[dict[int, _Status], TruthMessage | None, int]:
        with self.lock:
            return dict(self.statuses), self.truth, self.invalid


# --------------------------------------------------------------------------- pure: snapshot


def _num(value: Any) -> float | None:
    """A finite float, or None for anything else (status bodies are not trusted)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _vec3(value: Any) -> list[float] | None:
    if not isinstance(value, list | tuple) or len(value) != 3:
        return None
    out = [_num(x) for x in value]
    return None if any(x is None for x in out) else [x for x in out if x is not None]


def _wrap(angle_rad: float) -> float:
    return math.atan2(math.sin(angle_rad), math.cos(angle_rad))


def _drops_total(dropped: Any) -> int | None:
    if not isinstance(dropped, Mapping):
        return None
    return int(sum(v for v in dropped.values() if isinstance(v, int) and not isinstance(v, bool)))


def _clock_off_s(clock: Any, dt_s: float = 0.1) -> float | None:
    """The worst clock disagreement a companion reports [s]: its autopilot's lag against the
    fleet clock, or a peer's step offset × Δt (None without figures)."""
    if not isinstance(clock, Mapping):
        return None
    values = [abs(v) for v in [_num(clock.get("autopilot_lag_s"))] if v is not None]
    offsets = clock.get("peer_step_offset")
    if isinstance(offsets, Mapping):
        values += [abs(v) * dt_s for v in (_num(x) for x in offsets.values()) if v is not None]
    return max(values) if values else None


def _companion(status: _Status, now_s: float, phase_error_rad: float | None) -> dict[str, Any]:
    body = status.body
    engagement = body.get("engagement")
    dropped = body.get("dropped")
    return {
        "age_s": max(now_s - status.arrived_s, 0.0),
        "k": status.k,
        "t_s": status.t_s,
        "engagement": engagement if isinstance(engagement, str) else None,
        "reason": body.get("reason") if isinstance(body.get("reason"), str) else None,
        "radius_m": _num(body.get("radius_m")),
        "slot_rad": _num(body.get("slot_rad")),
        "gamma_rad": _num(body.get("gamma_rad")),
        "phase_error_rad": phase_error_rad,
        "min_separation_m": _num(body.get("min_separation_m")),
        "neighbours": [n for n in body.get("neighbours", []) if isinstance(n, int)]
        if isinstance(body.get("neighbours"), list)
        else None,
        "dropped": dict(dropped) if isinstance(dropped, Mapping) else None,
        "dropped_total": _drops_total(dropped),
        "clock_off_s": _clock_off_s(body.get("clock")),
    }


def _clock_cell(off_s: float | None) -> RenderableType:
    """Red once the clocks disagree by more than a step (0.1 s): the companions cannot fuse."""
    if off_s is None:
        return "—"
    return Text(f"{off_s:.2f}", style="red" if off_s > 0.1 else "")


def _phase_errors(statuses: Mapping[int, _Status]) -> dict[int, float]:
    """wrap(γ_i − circular mean of γ): eqs. (11)–(13) drive γ_i − γ_j to 0 (slots are in r(γ))."""
    gammas = {s: _num(st.body.get("gamma_rad")) for s, st in statuses.items()}
    known = {s: g for s, g in gammas.items() if g is not None}
    if not known:
        return {}
    mean = math.atan2(
        sum(math.sin(g) for g in known.values()), sum(math.cos(g) for g in known.values())
    )
    out = {}
    for s, g in known.items():
        given = _num(statuses[s].body.get("phase_error_rad"))
        out[s] = given if given is not None else _wrap(g - mean)
    return out


def _truth_targets(truth: TruthMessage | None) -> dict[int, list[float]]:
    if truth is None:
        return {}
    return {
        int(tid): [float(x) for x in truth.target_position_ned_m[j]]
        for j, tid in enumerate(truth.target_ids)
    }


def _truth_separation(truth: TruthMessage | None) -> float | None:
    if truth is None or truth.vehicle_position_ned_m.shape[0] < 2:
        return None
    p = truth.vehicle_position_ned_m
    best = math.inf
    for i in range(p.shape[0]):
        for j in range(i + 1, p.shape[0]):
            best = min(best, math.dist(p[i], p[j]))
    return best


def snapshot(
    views: Sequence[VehicleView],
    statuses: Mapping[int, _Status],
    truth: TruthMessage | None,
    *,
    now_s: float,
    source: str,
    fleet: str | None,
    invalid: int = 0,
    links: Sequence[LinkStatus] = (),
    counters: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """The monitor's state as a JSON-able dict (what ``--json`` prints and the table shows).

    ``now_s`` is the same monotonic clock as the views' and statuses' times; ``links`` the
    client's inputs and outputs (``links`` in the dict); ``counters`` what the client dropped or
    flagged (``bad_data``, ``unknown_id``, …; ``mavlink_counters`` in the dict).
    """
    phase = _phase_errors(statuses)
    truth_pos = _truth_targets(truth)
    vehicles = []
    for v in views:
        status = statuses.get(v.sysid)
        vehicles.append(
            {
                "sysid": v.sysid,
                "autopilot": autopilot_name(v.autopilot),
                "vehicle_type": v.vehicle_type,
                "mode": v.mode,
                "armed": v.armed,
                "lat_deg": v.lat_deg,
                "lon_deg": v.lon_deg,
                "height_m": v.height_m,
                "local_ned_m": list(v.local_ned_m) if v.local_ned_m is not None else None,
                "ground_speed_mps": v.ground_speed_mps,
                "link_age_s": max(now_s - v.last_seen_s, 0.0),
                "heartbeats": v.heartbeats,
                "packets_received": v.received,
                "packets_lost": v.lost,
                "loss_fraction": v.loss_fraction,
                "last_text": v.last_text,
                "companion": None
                if status is None
                else _companion(status, now_s, phase.get(v.sysid)),
            }
        )
    # Companions heard on Zenoh whose vehicle is not on this MAVLink link still get a row.
    mav_ids = {v.sysid for v in views}
    extra = [s for s in sorted(statuses) if s not in mav_ids]
    targets = []
    errors = []
    for sysid in sorted(statuses):
        estimates = statuses[sysid].body.get("estimates")
        if not isinstance(estimates, list):
            continue
        for est in estimates:
            if not isinstance(est, Mapping) or not isinstance(est.get("id"), int):
                continue
            pos = _vec3(est.get("position_ned_m"))
            tid = int(est["id"])
            err = math.dist(pos, truth_pos[tid]) if pos is not None and tid in truth_pos else None
            if err is not None:
                errors.append(err)
            targets.append(
                {
                    "sysid": sysid,
                    "id": tid,
                    "estimate_ned_m": pos,
                    "sigma_position_m": _num(est.get("sigma_position_m")),
                    "error_m": err,
                }
            )
    separations = [
        s
        for s in (_num(st.body.get("min_separation_m")) for st in statuses.values())
        if s is not None
    ]
    truth_sep = _truth_separation(truth)
    modes: dict[str, int] = {}
    for v in views:
        modes[v.mode] = modes.get(v.mode, 0) + 1
    summary = {
        "vehicles": len(views),
        "armed": sum(1 for v in views if v.armed),
        "modes": modes,
        "max_loss_fraction": max((v.loss_fraction for v in views), default=None),
        "max_link_age_s": max((now_s - v.last_seen_s for v in views), default=None),
        "companions": len(statuses),
        "companions_without_mavlink": extra,
        "truth": truth is not None,
        "truth_t_s": truth.t_s if truth is not None else None,
        "mean_error_m": sum(errors) / len(errors) if errors else None,
        "min_separation_m": truth_sep
        if truth_sep is not None
        else (min(separations) if separations else None),
        "invalid_zenoh_messages": invalid,
    }
    return {
        "type": "hullwatch.monitor",
        "source": source,
        "fleet": fleet,
        "links": [
            {
                "url": link.url,
                "role": link.role,
                "connected": link.connected,
                "connects": link.connects,
                "frames": link.frames,
            }
            for link in links
        ],
        "mavlink_counters": dict(counters or {}),
        "vehicles": vehicles,
        "targets": targets,
        "summary": summary,
    }


# --------------------------------------------------------------------------- pure: render


def _f(value: Any, spec: str, suffix: str = "") -> str:
    return "—" if value is None else f"{format(value, spec)}{suffix}"


def _deg(value: Any) -> str:
    return "—" if value is None else f"{math.degrees(value):.1f}"


def _position(v: Mapping[str, Any]) -> str:
    if v["lat_deg"] is not None:
        return f"{v['lat_deg']:.6f}, {v['lon_deg']:.6f}"
    if v["local_ned_m"] is not None:
        n, e, _ = v["local_ned_m"]
        return f"N {n:.1f} E {e:.1f}"
    return "—"


def render(snap: Mapping[str, Any]) -> RenderableType:
    """The table(s) and summary line of a :func:`snapshot` (headers escaped: ``[m]`` is text)."""
    has_zenoh = any(v["companion"] is not None for v in snap["vehicles"])
    title = escape(f"Hullwatch monitor — {snap['source']}") + (
        escape(f" — fleet {snap['fleet']}") if snap["fleet"] else ""
    )
    table = Table(title=title, expand=False)
    headers = [
        "sysid",
        "autopilot",
        "mode",
        "armed",
        "lat, lon [deg] / local [m]",
        "height [m]",
        "gs [m/s]",
        "age [s]",
        "loss [%]",
    ]
    if has_zenoh:
        headers += ["track", "radius [m]", "slot [deg]", "phase err [deg]", "sep [m]", "drops",
                    "clock [s]"]  # fmt: skip
    for h in headers:
        justify: Literal["left", "right"] = (
            "left" if h in ("autopilot", "mode", "track") else "right"
        )
        # Narrow terminals shrink the other columns first: the ids and modes stay readable.
        keep = {"sysid": 5, "mode": 9, "autopilot": 9}.get(h)
        table.add_column(escape(h), justify=justify, no_wrap=True, min_width=keep)
    for v in snap["vehicles"]:
        age = v["link_age_s"]
        age_text = Text(f"{age:.1f}", style="red" if age > 3.0 else "")
        row: list[RenderableType] = [
            str(v["sysid"]),
            escape(str(v["autopilot"])),
            escape(str(v["mode"])),
            Text("ARMED", style="bold red") if v["armed"] else Text("disarmed", style="green"),
            _position(v),
            _f(v["height_m"], ".1f"),
            _f(v["ground_speed_mps"], ".1f"),
            age_text,
            f"{100 * v['loss_fraction']:.1f}",
        ]
        if has_zenoh:
            c = v["companion"]
            if c is None:
                row += ["—"] * 7
            else:
                stale = c["age_s"] > _STATUS_STALE_S
                row += [
                    Text(escape(str(c["engagement"] or "?")), style="dim" if stale else ""),
                    _f(c["radius_m"], ".1f"),
                    _deg(c["slot_rad"]),
                    _deg(c["phase_error_rad"]),
                    _f(c["min_separation_m"], ".1f"),
                    _f(c["dropped_total"], "d"),
                    _clock_cell(c["clock_off_s"]),
                ]
        table.add_row(*row)
    parts: list[RenderableType] = [table]
    if snap["targets"]:
        targets = Table(title=escape("Target estimates (fleet NED)"), expand=False)
        for h in ("sysid", "target", "north [m]", "east [m]", "sigma [m]", "error [m]"):
            targets.add_column(escape(h), justify="right", no_wrap=True)
        for t in snap["targets"]:
            pos = t["estimate_ned_m"]
            targets.add_row(
                str(t["sysid"]),
                str(t["id"]),
                _f(pos[0] if pos else None, ".1f"),
                _f(pos[1] if pos else None, ".1f"),
                _f(t["sigma_position_m"], ".1f"),
                _f(t["error_m"], ".1f"),
            )
        parts.append(targets)
    parts.append(Text(summary_line(snap)))
    return Group(*parts)


def summary_line(snap: Mapping[str, Any]) -> str:
    """One line about the whole fleet."""
    s = snap["summary"]
    down = [link["url"] for link in snap.get("links", ()) if not link["connected"]]
    waiting = f"; waiting for {', '.join(down)}" if down else ""
    if not s["vehicles"] and not s["companions"]:
        return f"fleet: no vehicle heard yet on {snap['source']}{waiting}"
    modes = ", ".join(f"{n}×{m}" for m, n in sorted(s["modes"].items()))
    text = f"fleet: {s['vehicles']} vehicle(s), {s['armed']} armed"
    if modes:
        text += f", modes {modes}"
    if s["max_loss_fraction"] is not None:
        text += f", worst loss {100 * s['max_loss_fraction']:.1f}%"
    if s["max_link_age_s"] is not None:
        text += f", oldest link {s['max_link_age_s']:.1f} s"
    if snap["fleet"] is not None:
        text += f"; zenoh: {s['companions']} companion(s)"
        text += f", truth t = {s['truth_t_s']:.1f} s" if s["truth"] else ", no truth"
        if s["mean_error_m"] is not None:
            text += f", mean error {s['mean_error_m']:.1f} m"
        if s["min_separation_m"] is not None:
            text += f", min separation {s['min_separation_m']:.1f} m"
        if s["invalid_zenoh_messages"]:
            text += f", {s['invalid_zenoh_messages']} invalid message(s)"
    return text + waiting


# --------------------------------------------------------------------------- shell


class _Stop:
    def __init__(self) -> None:
        self.flag = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.flag = True


def _open_zenoh(args: argparse.Namespace) -> tuple[PeerBus | None, ZenohFeed | None]:
    if args.no_zenoh:
        return None, None
    feed = ZenohFeed(fleet=args.fleet)
    try:
        bus = PeerBus(build_zenoh_options(args))
        bus.subscribe(key_all(args.fleet, "status"), feed.on_status)
        bus.subscribe(key_truth(args.fleet), feed.on_truth)
    except (BusError, ValueError) as exc:
        print(f"{_PROG}: warning: Zenoh unavailable ({exc}); MAVLink only", file=sys.stderr)
        return None, None
    return bus, feed


def _collect(
    client: MavlinkClient, rate_hz: int, asked: set[tuple[int, int]], until_s: float
) -> None:
    """Read the links until ``until_s`` (monotonic), heartbeating and asking new vehicles for
    their streams (again after a link reconnected: a restarted autopilot forgot them)."""
    while True:
        client.send_heartbeat()
        client.poll()
        if rate_hz > 0:
            for sysid in client.vehicles:
                key = (sysid, client.connects)
                if key not in asked:
                    asked.add(key)
                    client.request_streams(sysid, rate_hz)
        now = time.monotonic()
        if now >= until_s:
            return
        client.wait_readable(min(0.05, until_s - now))


def _check_config(args: argparse.Namespace) -> int:
    """``--check-config``: the URL is parsed by argparse; build the zenoh config (reads its
    file). Host names are not looked up (in a container they resolve on the fleet's network)."""
    where = "off"
    if not args.no_zenoh:
        try:
            where = describe(build_zenoh_options(args))
        except (BusError, ValueError) as exc:
            print(f"{_PROG}: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    outs = f", out {', '.join(args.out)}" if args.out else ""
    print(f"{_PROG}: config ok: MAVLink {_source(args)}{outs}, fleet {args.fleet!r}, zenoh {where}")
    return EXIT_OK


def _source(args: argparse.Namespace) -> str:
    return ", ".join(args.mavlink)


def run(args: argparse.Namespace) -> int:
    """Run the monitor; returns the exit code."""
    error = resolve_fleet(args)
    if error is not None:
        print(f"{_PROG}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    args.mavlink = args.mavlink or [DEFAULT_MONITOR_URL]
    args.out = args.out or []
    urls = [*args.mavlink, *args.out]
    twice = next((u for i, u in enumerate(urls) if u in urls[:i]), None)
    if twice is not None:  # --check-config too (the client would refuse it as well)
        print(f"{_PROG}: error: MAVLink URL {twice!r} is given twice", file=sys.stderr)
        return EXIT_USAGE
    if args.check_config:
        return _check_config(args)
    try:
        client = MavlinkClient(
            args.mavlink, outputs=args.out, reconnect=True, signing_key=signing_key(args)
        )
    except (UrlError, ValueError, OSError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except LinkError as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    bus, feed = _open_zenoh(args)
    stop = _Stop()
    previous = signal.signal(signal.SIGTERM, stop)
    try:
        return _loop(args, client, feed, stop)
    except KeyboardInterrupt:
        return EXIT_OK
    finally:
        signal.signal(signal.SIGTERM, previous)
        client.close()
        if bus is not None:
            bus.close()


def _snap(
    args: argparse.Namespace, client: MavlinkClient, feed: ZenohFeed | None
) -> dict[str, Any]:
    statuses, truth, invalid = feed.read() if feed is not None else ({}, None, 0)
    return snapshot(
        client.views(),
        statuses,
        truth,
        now_s=time.monotonic(),
        source=_source(args),
        fleet=None if feed is None else feed.fleet,
        invalid=invalid,
        links=client.links(),
        counters=client.counters.values,
    )


def _map_update(maps: MapOutputs, client: MavlinkClient, feed: ZenohFeed | None) -> None:
    statuses, truth, _invalid = feed.read() if feed is not None else ({}, None, 0)
    maps.update(time.monotonic(), client, {s: st.body for s, st in statuses.items()}, truth)


def _loop(
    args: argparse.Namespace, client: MavlinkClient, feed: ZenohFeed | None, stop: _Stop
) -> int:
    asked: set[tuple[int, int]] = set()
    maps = MapOutputs(
        origin=args.origin, traffic_on=args.traffic and bool(args.out), plot=args.plot, prog=_PROG
    )
    start = time.monotonic()
    if args.once:
        _collect(client, args.request_streams, asked, start + args.window)
        _map_update(maps, client, feed)
        snap = _snap(args, client, feed)
        if not snap["vehicles"]:
            down = [
                lk["url"] for lk in snap["links"] if lk["role"] == "input" and not lk["connected"]
            ]
            why = f" ({', '.join(down)}: not connected)" if down else ""
            print(
                f"{_PROG}: error: no vehicle heard on {_source(args)} within {args.window:g} s"
                + why,
                file=sys.stderr,
            )
            return EXIT_NO_VEHICLE
        if args.json:
            print(json.dumps(snap, allow_nan=False), flush=True)
        else:
            # A pipe gets 80 columns by default: too narrow for the table.
            Console(width=max(Console().width, 160)).print(render(snap))
        return EXIT_OK
    clock = FleetDuration(args.duration, start)

    def going() -> bool:
        now = time.monotonic()
        clock.see(feed.fleet_time_s() if feed is not None else None, now)
        return not stop.flag and not clock.done(now)

    def next_refresh() -> float:
        now = time.monotonic()
        interval = float(args.interval)
        if args.duration is None or clock.first_fleet_s is not None:
            return now + interval
        return min(now + interval, start + float(args.duration))  # wall stands in for fleet time

    if args.json:
        while going():
            _collect(client, args.request_streams, asked, next_refresh())
            _map_update(maps, client, feed)
            print(json.dumps(_snap(args, client, feed), allow_nan=False), flush=True)
        return EXIT_OK
    console = Console()
    with Live(render(_snap(args, client, feed)), console=console, auto_refresh=False) as live:
        while going():
            _collect(client, args.request_streams, asked, next_refresh())
            _map_update(maps, client, feed)
            live.update(render(_snap(args, client, feed)), refresh=True)
    if not console.is_terminal:
        console.line()  # rich leaves a piped last frame unterminated: end it
    return EXIT_OK


def _standalone(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(prog="hullwatch-gcs")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    register(sub)
    args = parser.parse_args(argv)
    code: int = args.func(args)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_standalone())
