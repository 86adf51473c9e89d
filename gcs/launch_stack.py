"""``hullwatch-gcs up --autopilot arducopter|px4``: a fleet of real SITL autopilots in one command.

Starts, on loopback:

1. N autopilot instances (:mod:`gcs.autopilots`: ArduCopter ``-I i --sysid i+1`` on TCP
   5760+10i, or PX4 SIH instance i on UDP 14540+i), each in ``<run>/autopilot-<sysid>/``;
2. ``hullwatch-sim --targets-only``: the vessels and range sensors, following the companions'
   poses on the fleet clock;
3. one companion per vehicle on its autopilot's API link (``--autostart``, host fleet clock at
   ``--speedup``; profile and target model "auto": velocity setpoints, surface vessels);
4. the recorder (tlog of the vehicles' spare links, status JSONL) and the monitor.

The companions arm, take off and engage on their own; ``--duration`` counts fleet seconds of
tracking from the moment every companion streams setpoints. Progress goes to stderr every 10 s
of fleet time. At the end every process is stopped and the run folder gets ``metrics.json`` and
the figures aligned on that moment (``report --align engagement``).
"""

from __future__ import annotations

import argparse
import math
import signal
import socket
import sys
import time
from typing import Any

from estimator.core.scenario import Scenario, ScenarioError
from estimator.peer_bus import BusError, PeerBus, ZenohOptions
from estimator.wire import key_all, key_truth
from gcs import progress
from gcs.autopilots import AutopilotError, AutopilotFleet, plan_fleet, resolve_autopilot
from gcs.processes import Launcher, StopFlag, wait_ready
from gcs.records import RecordError
from gcs.report import RunSettings, summary, write_report

__all__ = ["recorder_urls", "run_stack"]

_PROG = "hullwatch-gcs up"
EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
_READY_WAIT_S = 30.0  # a companion must print "ready" within this (wall)
_ENGAGE_WAIT_S = 300.0  # wall: boot (~40 s of sim time), arming, takeoff of every vehicle
_ARDUCOPTER_SERIAL2_BASE = 5763
_PX4_PAYLOAD_REMOTE_BASE = 14030


def recorder_urls(stack: str, vehicles: int) -> list[str]:
    """The recorder's links: ArduCopter's SERIAL2 (TCP 5763+10i), PX4's payload link
    (UDP 14030+i); the monitor takes the GCS links."""
    if stack == "arducopter":
        return [f"tcp:127.0.0.1:{_ARDUCOPTER_SERIAL2_BASE + 10 * i}" for i in range(vehicles)]
    return [f"udpin:127.0.0.1:{_PX4_PAYLOAD_REMOTE_BASE + i}" for i in range(vehicles)]


def _zenoh_conflict(base: int, vehicles: int) -> str | None:
    for port, what in [(base, "simulator Zenoh")] + [
        (base + s, f"Zenoh of companion {s}") for s in range(1, vehicles + 1)
    ]:
        probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            return f"port {port}/tcp ({what}) {exc.strerror}; choose another with --zenoh-port BASE"
        finally:
            probe.close()
    return None


def _refuse_hullwatch_options(args: argparse.Namespace) -> str | None:
    if args.lockstep:
        return "--lockstep needs the Hullwatch simulator (real autopilots keep their own time)"
    for flag, value in (("--vehicle-model", args.vehicle_model), ("--start", args.start)):
        if value is not None:
            return f"{flag} is for the Hullwatch simulator; real autopilots start on the ground"
    if args.profile == "rates":
        return "--profile rates needs the Hullwatch simulator; use velocity (or auto)"
    return None


def run_stack(args: argparse.Namespace) -> int:
    """``up --autopilot arducopter|px4``; returns the exit code."""
    from gcs.launch import (
        _scenario,
        _world_args,
        _write_manifest,
        add_step_figures,
        origin_text,
        run_folder,
        save_manifest,
    )

    refused = _refuse_hullwatch_options(args)
    if refused:
        print(f"{_PROG}: error: {refused}", file=sys.stderr)
        return EXIT_USAGE
    try:
        scenario: Scenario = _scenario(args, args.vehicles)
        if args.target_model == "auto":
            import dataclasses

            scenario = dataclasses.replace(
                scenario, filter=dataclasses.replace(scenario.filter, target_model="surface")
            )
        build = resolve_autopilot(args.autopilot, args.autopilot_binary, args.autopilot_defaults)
    except (ScenarioError, ValueError, OSError, AutopilotError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    n = scenario.trackers
    speedup = float(args.speedup or 1.0)
    conflict = _zenoh_conflict(args.zenoh_port, n)
    if conflict is not None:
        print(f"{_PROG}: error: {conflict}", file=sys.stderr)
        return EXIT_FAILURE
    folder = run_folder(args)
    if isinstance(folder, int):
        return folder
    directory = folder
    try:
        plan = plan_fleet(build, n, directory, scenario.origin, speedup=speedup)
    except AutopilotError as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    model = scenario.filter.target_model
    manifest: dict[str, Any] = {
        "program": "hullwatch-gcs up",
        "autopilot": args.autopilot,
        "case": None if args.scenario is not None else (args.case or "spread"),
        "scenario_file": None,
        "trackers": n,
        "fleet": scenario.fleet,
        "vehicle_model": "multirotor",
        "profile": "velocity",
        "target_model": model,
        "start": "ground",
        "initial_state": "ground",
        "align": "engagement",
        "lockstep": False,
        "speedup": speedup,
        "duration_s": args.duration,
        "seed": args.seed,
        "height_offset_m": 0.0,
        "origin": [scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m],
        "autopilots": plan.manifest(),
        "ports": {"zenoh": args.zenoh_port},
        "engaged_at_t_s": None,
        "wall_s": None,
    }
    if not save_manifest(args, directory, manifest):
        return EXIT_FAILURE

    stop = StopFlag()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    launcher = Launcher(directory)
    fleet = AutopilotFleet(plan)
    py = sys.executable
    hub = f"tcp/127.0.0.1:{args.zenoh_port}"
    world = _world_args(args, n)
    origin = [f"--origin={origin_text(scenario.origin)}"]  # "=": a latitude may be negative
    code = EXIT_OK
    bus: PeerBus | None = None
    feed: progress.FleetFeed | None = None
    started = time.monotonic()
    engaged_wall_s: float | None = None
    try:
        print(f"{_PROG}: {plan.summary()}; {len(scenario.vessels)} vessels, case "
              f"{scenario.name} → {directory}", file=sys.stderr, flush=True)  # fmt: skip
        fleet.start()
        sim_argv = [
            py, "-m", "vehicle_sim", "--targets-only", "--vehicles", str(n), *world, *origin,
            "--seed", str(args.seed), "--record", str(directory), "--zenoh-listen", hub,
        ]  # fmt: skip
        sim = launcher.spawn("sim", sim_argv)
        companions = []
        for sysid, url in enumerate(plan.companion_urls, start=1):
            argv = [
                py, "-m", "estimator", "--sysid", str(sysid), *world, "--trackers", str(n),
                *origin, "--mavlink", url, "--target-model", model,
                "--zenoh-listen", f"tcp/127.0.0.1:{args.zenoh_port + sysid}",
                "--zenoh-connect", hub, "--profile", "velocity", "--autostart",
                "--speedup", repr(speedup), "--record", str(directory),
            ]  # fmt: skip
            companions.append(launcher.spawn(f"companion-{sysid}", argv))
        record_argv = [py, "-m", "gcs", "record", str(directory), "--fleet", scenario.fleet,
                       "--zenoh-connect", hub]  # fmt: skip
        for url in recorder_urls(args.autopilot, n):
            record_argv += ["--mavlink", url]
        launcher.spawn("record", record_argv)
        failed = wait_ready(companions, stop, _READY_WAIT_S)
        if failed is not None:
            why = failed.last_line() or "no output"
            state = "exited" if not failed.alive() else "not ready"
            print(f"{_PROG}: error: {failed.name} {state}: {why}", file=sys.stderr)
            code = EXIT_FAILURE
            return code
        if not args.no_monitor:
            monitor_argv = [py, "-m", "gcs", "monitor", "--fleet", scenario.fleet,
                            "--zenoh-connect", hub, *origin,
                            "--plot", str(folder / "top_view.png")]  # fmt: skip
            for url in plan.gcs_urls:
                monitor_argv += ["--mavlink", url]
            launcher.spawn("monitor", monitor_argv, to_terminal=True, essential=False)
        feed = progress.FleetFeed(scenario.fleet)
        try:
            bus = PeerBus(ZenohOptions(connect=(hub,)))
            bus.subscribe(key_all(scenario.fleet, "status"), feed.on_status)
            bus.subscribe(key_truth(scenario.fleet), feed.on_truth)
        except BusError as exc:
            print(f"{_PROG}: error: zenoh: {exc}", file=sys.stderr)
            code = EXIT_FAILURE
            return code
        dt = scenario.dt_s
        engaged_k: int | None = None
        next_progress_t = 0.0
        rmse = progress.RmseAccumulator()
        while stop.signal is None:
            dead = [c for c in launcher.children if c.essential and not c.alive()]
            if dead:
                c = dead[0]
                print(f"{_PROG}: error: {c.name} exited with code {c.popen.returncode}: "
                      f"{c.last_line() or 'no output'}", file=sys.stderr)  # fmt: skip
                code = EXIT_FAILURE
                break
            gone = [i for i in range(n) if not fleet.alive(i)]
            if gone:
                i = gone[0]
                print(f"{_PROG}: error: autopilot {i + 1} exited: "
                      f"{fleet.last_line(i) or 'no output'}", file=sys.stderr)  # fmt: skip
                code = EXIT_FAILURE
                break
            rmse.add(feed)
            status = feed.status()
            ks: list[int] = [b["k"] for b in status.values() if isinstance(b.get("k"), int)]
            t_now = max(ks) * dt if ks else 0.0
            streaming = sorted(s for s, b in status.items() if b.get("engagement") == "streaming")
            if engaged_k is None and len(streaming) == n and ks:
                engaged_k = min(ks)
                engaged_wall_s = time.monotonic()
                manifest["engaged_at_t_s"] = engaged_k * dt
                print(f"{_PROG}: every companion tracks at t = {engaged_k * dt:.1f} s "
                      f"({engaged_wall_s - started:.0f} s after start)",
                      file=sys.stderr, flush=True)  # fmt: skip
            if t_now >= next_progress_t and ks:
                every = progress.PROGRESS_EVERY_S
                next_progress_t = (math.floor(t_now / every) + 1) * every
                _progress(t_now, status, n, engaged_k, dt, rmse.rmse_m)
            if engaged_k is None and time.monotonic() - started > _ENGAGE_WAIT_S:
                waiting = [
                    f"{s}: {status.get(s, {}).get('reason') or 'no status'}"
                    for s in range(1, n + 1)
                    if s not in streaming
                ]
                print(f"{_PROG}: error: not every companion engaged within "
                      f"{_ENGAGE_WAIT_S:g} s ({'; '.join(waiting)})", file=sys.stderr)  # fmt: skip
                code = EXIT_FAILURE
                break
            if (
                engaged_k is not None
                and args.duration is not None
                and ks
                and min(ks) * dt >= engaged_k * dt + float(args.duration)
            ):
                break
            if not sim.alive():
                break
            time.sleep(0.1)
        if stop.signal is not None:
            print(f"{_PROG}: stopping ({signal.Signals(stop.signal).name})", file=sys.stderr)
    except AutopilotError as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        code = EXIT_FAILURE
    finally:
        steps = progress.companion_steps(feed.status()) if feed is not None else []
        if bus is not None:
            try:
                bus.close()
            except Exception as exc:  # closing must not mask why we stop
                print(f"{_PROG}: warning: zenoh close: {exc}", file=sys.stderr)
        codes = launcher.stop_all()
        fleet.stop_all()
        steps = progress.final_steps(steps, progress.companion_logs(directory, n))
        for s, handler in previous.items():
            signal.signal(s, handler)
        manifest["wall_s"] = (time.monotonic() - engaged_wall_s) if engaged_wall_s else None
        manifest["exit_codes"] = codes
        _write_manifest(directory, manifest)
    if code != EXIT_OK:
        print(f"{_PROG}: logs in {directory}", file=sys.stderr)
        return code
    settings = RunSettings(
        scenario=scenario,
        vehicle_model="multirotor",
        initial_state="ground",
        profile="velocity",
        wall_s=manifest["wall_s"],
        align="engagement",
    )
    try:
        document, _written = write_report(directory, settings, make_figures=not args.no_figures)
    except (RecordError, ValueError, OSError) as exc:
        print(f"{_PROG}: error: no report: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    warning = add_step_figures(directory, document, steps, f"speedup {speedup:g}")
    print(summary(document), flush=True)
    print(progress.steps_summary(steps), flush=True)
    if warning is not None:
        print(f"{_PROG}: {warning}", file=sys.stderr, flush=True)
    print(f"run folder: {directory}", flush=True)
    return EXIT_OK


def _progress(
    t_s: float,
    status: dict[int, dict[str, Any]],
    n: int,
    engaged_k: int | None,
    dt: float,
    rmse_m: float | None,
) -> None:
    """One progress line: fleet time, engagement per vehicle, RMSE so far, the clocks' worst
    figures."""
    lags = [
        abs(c["autopilot_lag_s"])
        for b in status.values()
        if isinstance(c := b.get("clock"), dict) and isinstance(c.get("autopilot_lag_s"), float)
    ]
    line = progress.progress_line(
        _PROG,
        t_s,
        status,
        n,
        rmse_m,
        since_engaged_s=None if engaged_k is None else t_s - engaged_k * dt,
        lag_s=max(lags) if lags else None,
    )
    print(line, file=sys.stderr, flush=True)
