"""``hullwatch-gcs up``: the whole demo with one command.

Starts, on loopback with Zenoh in peer mode and no router (docs/design.md §4–§5):

1. one companion per UAV (``python -m estimator --autostart``), each listening on Zenoh port
   ``zenoh_port + sysid`` and connecting to the simulator's ``zenoh_port``;
2. the recorder (``python -m gcs record``: the tlog from the simulator's command port, the
   companions' status as JSONL);
3. the live monitor (``python -m gcs monitor`` on the GCS port), unless ``--no-monitor``;
4. the simulator (``python -m vehicle_sim``), airborne by default, free running at
   ``--speedup`` or in ``--lockstep``, for ``--duration`` seconds of fleet time.

Every port is checked before anything starts; a taken one is named with the option that moves
it. The run ends when the simulator's duration is reached, on Ctrl-C or SIGTERM, or when a
process dies; every process started is then stopped (SIGTERM, a bounded wait, SIGKILL), and
``report`` turns the flat run folder into ``metrics.json`` and the figures. The folder
(``--record DIR``, default ``runs/<timestamp>/``) holds ``mavlink.tlog``, ``status.jsonl``,
``truth.jsonl``, ``companion-<sysid>.jsonl``, the processes' logs, ``run.json`` (what was run),
``metrics.json``, CSV and PNG.

Programs are started as ``sys.executable -m …``, so ``up`` works from a venv whose console
scripts are not on PATH.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import math
import shutil
import signal
import socket
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from estimator.core import cli_values
from estimator.core.frames import GeodeticOrigin
from estimator.core.link_ports import companion_link_port
from estimator.core.scenario import Scenario, ScenarioError, load_scenario, paper_scenario
from gcs import progress
from gcs.processes import Launcher as _Launcher
from gcs.processes import StopFlag as _Stop
from gcs.processes import wait_ready as _wait_ready
from gcs.records import RecordError
from gcs.report import MANIFEST_FILE, RunSettings, summary, write_report

__all__ = ["Ports", "port_conflict", "register", "run"]

_PROG = "hullwatch-gcs up"
EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
_STOP_WAIT_S = 10.0  # per shutdown: SIGTERM, then SIGKILL after this
_READY_WAIT_S = 30.0  # a companion must print "ready" within this (wall) …
_READY_WAIT_PER_VEHICLE_S = 1.5  # … plus this per vehicle: N start at once, each imports ~1 CPU s


@dataclass(frozen=True, slots=True, kw_only=True)
class Ports:
    """The loopback ports of one ``up`` (docs/design.md §4–§5 defaults)."""

    companion_base: int = 14540  # vehicle i's companion link: UDP base + i
    gcs: int = 14550  # the monitor's UDP port (the simulator's GCS target)
    command: int = 18570  # the simulator's GCS socket (commands, the recorder)
    zenoh: int = 7448  # simulator TCP; companion s listens on zenoh + s

    def __post_init__(self) -> None:
        for name in ("companion_base", "gcs", "command", "zenoh"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 65535:
                raise ValueError(f"{name} port must be in [1, 65535], got {value!r}")

    def companion_port(self, index: int) -> int:
        """Vehicle ``index``'s (0-based) companion link: BASE + index, skipping the GCS port."""
        return companion_link_port(self.companion_base, index, self.gcs)

    def wanted(self, vehicles: int, monitor: bool) -> list[tuple[int, int, str, str]]:
        """(port, socket type, what, option) of every port this run binds.

        The GCS port is listed even without the monitor: the simulator sends every vehicle's
        GCS stream there, so a companion link on it would read the whole fleet's telemetry.
        """
        return self._wanted(vehicles, monitor=True)

    def bound(self, vehicles: int, monitor: bool) -> list[tuple[int, int, str, str]]:
        """The ports of :meth:`wanted` this run binds (the GCS port only with the monitor)."""
        return self._wanted(vehicles, monitor=monitor)

    def _wanted(self, vehicles: int, *, monitor: bool) -> list[tuple[int, int, str, str]]:
        out: list[tuple[int, int, str, str]] = [
            (self.companion_port(i), socket.SOCK_DGRAM, f"companion link of vehicle {i + 1}",
             "--companion-port BASE")
            for i in range(vehicles)
        ]  # fmt: skip
        out.append((self.command, socket.SOCK_DGRAM, "simulator GCS/command port",
                    "--command-port PORT"))  # fmt: skip
        if monitor:
            out.append((self.gcs, socket.SOCK_DGRAM, "GCS port", "--gcs-port PORT"))
        out.append((self.zenoh, socket.SOCK_STREAM, "simulator Zenoh", "--zenoh-port BASE"))
        out += [
            (self.zenoh + s, socket.SOCK_STREAM, f"Zenoh of companion {s}", "--zenoh-port BASE")
            for s in range(1, vehicles + 1)
        ]
        return out


def port_conflict(ports: Ports, vehicles: int, *, monitor: bool) -> str | None:
    """One line naming the first port of this run already in use (None if all are free)."""
    seen: dict[tuple[int, int], str] = {}
    for port, kind, what, option in ports.wanted(vehicles, monitor):
        proto = "udp" if kind == socket.SOCK_DGRAM else "tcp"
        if not 1 <= port <= 65535:
            return f"port {port}/{proto} ({what}) is out of range; choose another with {option}"
        if (port, kind) in seen:
            return (
                f"port {port}/{proto} ({what}) is also the {seen[port, kind]}; "
                f"choose another with {option}"
            )
        seen[port, kind] = what
    for port, kind, what, option in ports.bound(vehicles, monitor):
        proto = "udp" if kind == socket.SOCK_DGRAM else "tcp"
        probe = socket.socket(socket.AF_INET, kind)
        try:
            if kind == socket.SOCK_STREAM:
                # TIME_WAIT leftovers of a previous run are no conflict; a listener is.
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            reason = "is already in use" if exc.errno == errno.EADDRINUSE else exc.strerror
            return f"port {port}/{proto} ({what}) {reason}; choose another with {option}"
        finally:
            probe.close()
    return None


_positive = cli_values.positive_float
_count = cli_values.integer_in(1, 250)
_port = cli_values.integer_in(1, 65535, what="port")
_seed = cli_values.integer_in(0, what="seed")


def register(subparsers: Any) -> None:
    """Add the ``up`` subcommand."""
    p = subparsers.add_parser(
        "up",
        help="run the demo: simulator, one companion per UAV, recorder, live monitor",
        description="Start hullwatch-sim and one companion per UAV on loopback (Zenoh peer "
        "mode, no router), engage tracking, show the live monitor, and at the end stop "
        "everything and write the run folder with metrics.json and the figures.",
        epilog=cli_values.examples(
            "hullwatch-gcs up --lockstep --duration 200",
            "hullwatch-gcs up --autopilot arducopter --vehicles 2 --speedup 4 --duration 120",
        ),
    )
    p.add_argument("--vehicles", type=_count, default=None, metavar="N", help="UAVs (default 3)")
    p.add_argument(
        "--autopilot",
        choices=("hullwatch", "arducopter", "px4"),
        default="hullwatch",
        help="the vehicles: the Hullwatch simulator (default), or N ArduCopter SITL / PX4 SIH "
        "instances with `hullwatch-sim --targets-only` for the vessels",
    )
    p.add_argument(
        "--autopilot-binary",
        default=None,
        metavar="PATH",
        help="the SITL build (default: $HULLWATCH_ARDUCOPTER / $HULLWATCH_PX4, then "
        "arducopter / px4 on PATH); for PX4 its bin/px4 or the folder holding bin/ and etc/",
    )
    p.add_argument(
        "--autopilot-defaults",
        default=None,
        metavar="FILE",
        help="ArduCopter: its --defaults parameter file (default: copter.parm next to the "
        "binary); PX4: extra parameters, one NAME VALUE a line",
    )
    p.add_argument(
        "--origin",
        type=cli_values.origin,
        default=None,
        metavar="LAT,LON,ALT",
        help="fleet origin (decimal degrees, m AMSL; default: the scenario's); real autopilots "
        "get their homes on a line about it",
    )
    p.add_argument(
        "--target-model",
        choices=("auto", "paper", "surface"),
        default="auto",
        help="the companions' vessel model; auto (default): the scenario's on the Hullwatch "
        "simulator, surface on real autopilots",
    )
    world = p.add_mutually_exclusive_group()
    world.add_argument(
        "--case", choices=("sync", "spread"), default=None, help="paper case (default spread)"
    )
    world.add_argument(
        "--scenario",
        type=Path,
        default=None,
        metavar="FILE",
        help="scenario TOML file (default: the paper case)",
    )
    p.add_argument("--vehicle-model", choices=("unicycle", "multirotor"), default=None,
                   help="the Hullwatch simulator's vehicles (default unicycle)")  # fmt: skip
    p.add_argument("--profile", choices=("auto", "rates", "velocity"), default="auto",
                   help="companion setpoints; auto (default): rates on the unicycle, velocity "
                   "otherwise")  # fmt: skip
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speedup", type=_positive, default=None, metavar="X",
                      help="fleet time / wall time (default 1)")  # fmt: skip
    pace.add_argument(
        "--lockstep", action="store_true", help="simulator steps with companions (default: off)"
    )
    p.add_argument("--duration", type=_positive, default=None, metavar="S",
                   help="seconds of fleet time (real autopilots: of tracking, counted from "
                   "when every companion streams setpoints); default: until Ctrl-C")  # fmt: skip
    p.add_argument("--start", choices=("airborne", "ground"), default=None,
                   help="the Hullwatch simulator's vehicles start airborne at their start "
                   "height, as in the paper, or landed and disarmed, as a real autopilot "
                   "(default: airborne; real autopilots: ground)")  # fmt: skip
    p.add_argument("--seed", type=_seed, default=0, help="sensor noise seed (default 0)")
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="run folder (default runs/<timestamp>/)")  # fmt: skip
    p.add_argument("--no-monitor", action="store_true", help="no live table (scripts, CI)")
    p.add_argument("--no-figures", action="store_true", help="metrics.json and CSV only")
    ports = p.add_argument_group("ports (all on 127.0.0.1)")
    ports.add_argument("--companion-port", type=_port, default=14540, metavar="BASE",
                       help="UDP companion links BASE + i (default 14540)")  # fmt: skip
    ports.add_argument("--gcs-port", type=_port, default=14550, metavar="PORT",
                       help="UDP port of the monitor (default 14550)")  # fmt: skip
    ports.add_argument("--command-port", type=_port, default=18570, metavar="PORT",
                       help="UDP GCS/command port of the simulator (default 18570)")  # fmt: skip
    ports.add_argument("--zenoh-port", type=_port, default=7448, metavar="BASE",
                       help="TCP Zenoh: simulator BASE, companion s BASE+s (7448)")  # fmt: skip
    p.set_defaults(func=run)


def _default_folder() -> Path:
    base = Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")
    folder, n = base, 1
    while folder.exists():
        n += 1
        folder = base.with_name(f"{base.name}-{n}")
    return folder


def _scenario(args: argparse.Namespace, vehicles: int | None) -> Scenario:
    if args.scenario is not None:
        sc = load_scenario(args.scenario)
        if vehicles is not None:
            sc = dataclasses.replace(sc, trackers=vehicles)
    else:
        sc = paper_scenario(args.case or "spread", trackers=vehicles or 3)
    if args.origin is not None:
        sc = dataclasses.replace(sc, origin=args.origin)
    if args.target_model in ("paper", "surface"):
        sc = dataclasses.replace(
            sc, filter=dataclasses.replace(sc.filter, target_model=args.target_model)
        )
    return sc


def _world_args(args: argparse.Namespace, vehicles: int) -> list[str]:
    if args.scenario is not None:
        return ["--scenario", str(args.scenario.resolve())]
    return ["--case", args.case or "spread"]


def run(args: argparse.Namespace) -> int:
    """The ``up`` subcommand; returns the exit code."""
    if args.autopilot != "hullwatch":
        from gcs.launch_stack import run_stack  # the SITL launcher (its own imports)

        return run_stack(args)
    args.vehicle_model = args.vehicle_model or "unicycle"
    args.start = args.start or "airborne"
    if args.profile == "auto":
        args.profile = "rates" if args.vehicle_model == "unicycle" else "velocity"
    monitor = not args.no_monitor
    try:
        scenario = _scenario(args, args.vehicles)
        ports = Ports(
            companion_base=args.companion_port,
            gcs=args.gcs_port,
            command=args.command_port,
            zenoh=args.zenoh_port,
        )
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    n = scenario.trackers
    conflict = port_conflict(ports, n, monitor=monitor)
    if conflict is not None:
        print(f"{_PROG}: error: {conflict}", file=sys.stderr)
        return EXIT_FAILURE
    folder = run_folder(args)
    if isinstance(folder, int):
        return folder
    directory = folder
    manifest: dict[str, Any] = {
        "program": "hullwatch-gcs up",
        "case": None if args.scenario is not None else (args.case or "spread"),
        "scenario_file": None,
        "trackers": n,
        "fleet": scenario.fleet,
        "vehicle_model": args.vehicle_model,
        "profile": args.profile,
        "start": args.start,
        "initial_state": "paper_safe" if args.start == "airborne" else "ground",
        "lockstep": bool(args.lockstep),
        "speedup": None if args.lockstep else (args.speedup or 1.0),
        "duration_s": args.duration,
        "seed": args.seed,
        "height_offset_m": 0.0,
        "ports": {
            "companion_base": ports.companion_base,
            "gcs": ports.gcs,
            "command": ports.command,
            "zenoh": ports.zenoh,
        },
        "wall_s": None,
    }
    if not save_manifest(args, directory, manifest):
        return EXIT_FAILURE

    stop = _Stop()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    launcher = _Launcher(directory)
    py = sys.executable
    hub = f"tcp/127.0.0.1:{ports.zenoh}"
    world = _world_args(args, n)
    code = EXIT_OK
    sim_wall_s: float | None = None
    feed: progress.FleetFeed | None = None
    bus: Any = None
    try:
        companions = []
        for sysid in range(1, n + 1):
            argv = [
                py, "-m", "estimator", "--sysid", str(sysid), *world, "--trackers", str(n),
                "--mavlink", f"udpin:127.0.0.1:{ports.companion_port(sysid - 1)}",
                "--zenoh-listen", f"tcp/127.0.0.1:{ports.zenoh + sysid}",
                "--zenoh-connect", hub, "--profile", args.profile, "--autostart",
                "--record", str(directory),
            ]  # fmt: skip
            if args.lockstep:
                argv.append("--lockstep")
            argv += _shared_world_options(args)
            companions.append(launcher.spawn(f"companion-{sysid}", argv))
        launcher.spawn(
            "record",
            [py, "-m", "gcs", "record", str(directory), "--mavlink",
             f"udpout:127.0.0.1:{ports.command}", "--fleet", scenario.fleet,
             "--zenoh-connect", hub],
        )  # fmt: skip
        feed, bus = _open_feed(scenario.fleet, hub)
        failed = _wait_ready(companions, stop, _READY_WAIT_S + _READY_WAIT_PER_VEHICLE_S * n)
        if failed is not None:
            why = failed.last_line() or "no output"
            state = "exited" if not failed.alive() else "not ready"
            print(f"{_PROG}: error: {failed.name} {state}: {why}", file=sys.stderr)
            return _finish(launcher, EXIT_FAILURE, directory)
        if stop.signal is not None:
            return _finish(launcher, 130, directory)
        if monitor:
            launcher.spawn(
                "monitor",
                [py, "-m", "gcs", "monitor", "--mavlink", f"udpin:127.0.0.1:{ports.gcs}",
                 "--fleet", scenario.fleet, "--zenoh-connect", hub,
                 f"--origin={origin_text(args.origin or scenario.origin)}",
                 "--plot", str(directory / "top_view.png")],
                to_terminal=True,
                essential=False,
            )  # fmt: skip
        sim_argv = [
            py, "-m", "vehicle_sim", "--vehicles", str(n), *world,
            "--vehicle-model", args.vehicle_model, "--start", args.start,
            "--seed", str(args.seed), "--record", str(directory),
            "--companion-port", str(ports.companion_base), "--companion-bind-port", "0",
            "--gcs-bind", f"127.0.0.1:{ports.command}",
            "--gcs-target", f"127.0.0.1:{ports.gcs}",
            "--zenoh-listen", hub,
        ]  # fmt: skip
        if args.origin is not None:
            sim_argv.append(f"--origin={origin_text(args.origin)}")
        if args.lockstep:
            sim_argv.append("--lockstep")
        else:
            sim_argv += ["--speedup", repr(args.speedup or 1.0)]
        if args.duration is not None:
            sim_argv += ["--duration", repr(args.duration)]
        sim_started = time.monotonic()
        sim = launcher.spawn("sim", sim_argv)
        print(
            f"{_PROG}: {n} UAVs, {len(scenario.vessels)} vessels, case {scenario.name}, "
            + ("lockstep" if args.lockstep else f"speedup {args.speedup or 1.0:g}")
            + (f", {args.duration:g} s" if args.duration else ", until Ctrl-C")
            + f" → {directory}",
            file=sys.stderr,
            flush=True,
        )
        rmse = progress.RmseAccumulator()
        next_progress_t = 0.0
        while stop.signal is None:
            if feed is not None:
                rmse.add(feed)
                status = feed.status()
                ks = [b["k"] for b in status.values() if isinstance(b.get("k"), int)]
                t_now = max(ks) * scenario.dt_s if ks else 0.0
                if not monitor and ks and t_now >= next_progress_t:
                    next_progress_t = (
                        math.floor(t_now / progress.PROGRESS_EVERY_S) + 1
                    ) * progress.PROGRESS_EVERY_S
                    line = progress.progress_line(_PROG, t_now, status, n, rmse.rmse_m)
                    print(line, file=sys.stderr, flush=True)
            if not sim.alive():
                sim_wall_s = time.monotonic() - sim_started
                if sim.popen.returncode != 0:
                    why = sim.last_line() or "no output"
                    print(f"{_PROG}: error: the simulator exited with code "
                          f"{sim.popen.returncode}: {why}", file=sys.stderr)  # fmt: skip
                    code = EXIT_FAILURE
                break
            dead = [c for c in launcher.children if c.essential and c is not sim and not c.alive()]
            if dead:
                c = dead[0]
                print(f"{_PROG}: error: {c.name} exited with code {c.popen.returncode}: "
                      f"{c.last_line() or 'no output'}", file=sys.stderr)  # fmt: skip
                code = EXIT_FAILURE
                break
            time.sleep(0.1)
        if sim_wall_s is None:
            sim_wall_s = time.monotonic() - sim_started
        if stop.signal is not None:
            print(f"{_PROG}: stopping ({signal.Signals(stop.signal).name})", file=sys.stderr)
    finally:
        steps = progress.companion_steps(feed.status()) if feed is not None else []
        codes = launcher.stop_all()
        steps = progress.final_steps(steps, progress.companion_logs(directory, scenario.trackers))
        if bus is not None:
            bus.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    killed = [name for name, c in codes.items() if c is None]
    if killed:
        print(f"{_PROG}: warning: killed after {_STOP_WAIT_S:g} s: {', '.join(killed)}",
              file=sys.stderr)  # fmt: skip
    manifest["wall_s"] = sim_wall_s
    manifest["exit_codes"] = codes
    _write_manifest(directory, manifest)
    settings = RunSettings(
        scenario=scenario,
        vehicle_model=args.vehicle_model,
        initial_state=manifest["initial_state"],
        profile=args.profile,
        wall_s=sim_wall_s,
    )
    try:
        document, _written = write_report(directory, settings, make_figures=not args.no_figures)
    except (RecordError, ValueError, OSError) as exc:
        print(f"{_PROG}: error: no report: {exc}", file=sys.stderr)
        return EXIT_FAILURE if code == EXIT_OK else code
    pace = "lockstep" if args.lockstep else f"speedup {args.speedup or 1.0:g}"
    warning = add_step_figures(directory, document, steps, pace)
    print(summary(document), flush=True)
    print(progress.steps_summary(steps), flush=True)
    if warning is not None:
        print(f"{_PROG}: {warning}", file=sys.stderr, flush=True)
    print(f"run folder: {directory}", flush=True)
    if stop.signal is not None and code == EXIT_OK:
        return EXIT_OK  # Ctrl-C is the normal end of an open-ended run
    return code


def _open_feed(fleet: str, hub: str) -> tuple[progress.FleetFeed | None, Any]:
    """A Zenoh session on the fleet's hub for the companions' status and the truth (progress
    lines and step figures); (None, None) after one warning line if it cannot be opened."""
    from estimator.peer_bus import BusError, PeerBus, ZenohOptions
    from estimator.wire import key_all, key_truth

    feed = progress.FleetFeed(fleet)
    try:
        bus = PeerBus(ZenohOptions(listen=(), connect=(hub,)))
        bus.subscribe(key_all(fleet, "status"), feed.on_status)
        bus.subscribe(key_truth(fleet), feed.on_truth)
    except (BusError, ValueError) as exc:
        print(f"{_PROG}: warning: no progress or step figures (zenoh: {exc})", file=sys.stderr)
        return None, None
    return feed, bus


def add_step_figures(
    directory: Path,
    document: dict[str, Any],
    steps: list[progress.CompanionSteps],
    pace: str,
) -> str | None:
    """Put each companion's step figures (and the pace warning, if any) into ``document`` and
    the run's metrics.json; return the warning."""
    warning = progress.speed_warning(steps, pace)
    document["companion_steps"] = {str(c.sysid): c.as_json() for c in steps}
    document["pace"] = pace
    document["pace_warning"] = warning
    path = directory / "metrics.json"
    path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    return warning


def run_folder(args: argparse.Namespace) -> Path | int:
    """The run folder (``--record DIR`` or a new ``runs/<timestamp>/``), created; or the exit
    code after one line: it already holds a run, or it cannot be created."""
    directory: Path = args.record or _default_folder()
    if directory.is_dir() and any(
        (directory / name).exists() for name in ("truth.jsonl", "mavlink.tlog", MANIFEST_FILE)
    ):
        print(f"{_PROG}: error: {directory} already holds a run; choose another --record DIR",
              file=sys.stderr)  # fmt: skip
        return EXIT_USAGE
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"{_PROG}: error: cannot create {directory}: {exc.strerror}", file=sys.stderr)
        return EXIT_FAILURE
    return directory


def save_manifest(args: argparse.Namespace, directory: Path, manifest: dict[str, Any]) -> bool:
    """Copy ``--scenario`` into the folder (``scenario.toml``) and write ``run.json``; False
    after one line if the copy failed."""
    if args.scenario is not None:
        try:
            shutil.copyfile(args.scenario, directory / "scenario.toml")
        except OSError as exc:
            print(f"{_PROG}: error: cannot copy {args.scenario}: {exc.strerror}", file=sys.stderr)
            return False
        manifest["scenario_file"] = "scenario.toml"
    _write_manifest(directory, manifest)
    return True


def origin_text(origin: GeodeticOrigin) -> str:
    """``LAT,LON,ALT`` for a child's ``--origin=`` (exact floats)."""
    return f"{origin.lat_deg!r},{origin.lon_deg!r},{origin.alt_m!r}"


def _shared_world_options(args: argparse.Namespace) -> list[str]:
    """The companions' --origin and --target-model, as given to ``up``."""
    out: list[str] = []
    if args.origin is not None:
        out.append(f"--origin={origin_text(args.origin)}")
    if args.target_model != "auto":
        out += ["--target-model", args.target_model]
    return out


def _finish(launcher: _Launcher, code: int, directory: Path) -> int:
    launcher.stop_all()
    print(f"{_PROG}: logs in {directory}", file=sys.stderr)
    return code


def _write_manifest(directory: Path, manifest: dict[str, Any]) -> None:
    (directory / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2) + "\n")
