"""Process faults as benchmark cases: crashes, time and disk, one row each for bench_faults.py.

``CASES[name](seed, workdir)`` flies the 3 × 3 spreading case in lockstep (3 companions, 3
vessels, 200 s of fleet time, the simulator's ``--seed``), injects the fault with real processes
and signals at fleet time 60 s, and returns one row:

- ``fault``: the case's name; ``rmse_m``: position RMSE over [50, 200] s, ``targets_inside``:
  share of vessels inside the circles, ``phase_error_rad``, ``min_separation_m`` — from the
  records, as ``tests/integration/companion_testkit.py`` and ``gcs.metrics`` compute them (None
  where the case has no truth to compare with);
- ``mavlink_lost``: the companions' MAVLink receive/send errors and bad packets; ``zenoh_lost``:
  steps fused without every live neighbour's message; ``dropped``: messages the companions
  dropped (stale and invalid), ``rejected``: the invalid ones — all from the companions' last
  status (a restarted companion counts from its restart);
- ``crashes``: processes that died unasked, exited non-zero or printed a traceback;
  ``records_lost``: steps of the run missing from the companions' records.

The time case flies the ArduPilot-like double (no simulator, no truth: no tracking metrics); the
disk-full case (root only) puts companion 1's records on a 1 MiB tmpfs and computes the
tracking metrics from companions 2 and 3.

    python benchmarks/fault_cases_process.py [--seed 0] [--case NAME ...]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "integration"))
sys.path.insert(0, str(REPO / "tests" / "faults"))
sys.path.insert(0, str(REPO))

from autopilot_double import AutopilotDouble  # noqa: E402
from companion_testkit import Fleet, Proc, StatusWatcher, run_data_from_records  # noqa: E402
from process_kit import (  # noqa: E402
    RouterFleet,
    can_mount_tmpfs,
    frozen,
    kill,
    records,
    restart_companion,
    restart_sim,
    small_tmpfs,
    wait_for,
)

from estimator.core.scenario import paper_scenario  # noqa: E402
from gcs.metrics import compute_run_metrics  # noqa: E402

__all__ = ["CASES"]

SYSIDS = (1, 2, 3)
DURATION_S = 200.0
FAULT_AT_S = 60.0
FREEZE_S = 5.0
WALL_S = 900.0  # a whole lockstep run on a busy machine
SCENARIO = paper_scenario("spread", 3, initial_state="paper_safe")
COMPANION = ("--lockstep", "--autostart")


def _sim_args(seed: int) -> list[str]:
    return ["--lockstep", "--start", "airborne", "--case", "spread", "--duration",
            f"{DURATION_S:g}", "--seed", str(seed), "--lockstep-timeout", "5"]  # fmt: skip


def _fleet_t(watcher: StatusWatcher) -> float:
    """The furthest step any companion reports, in fleet seconds."""
    ks = [watcher.latest(s).get("k") for s in SYSIDS]
    return max((float(k) for k in ks if isinstance(k, int)), default=0.0) * SCENARIO.dt_s


def _wait_t(watcher: StatusWatcher, t_s: float) -> None:
    wait_for(lambda: _fleet_t(watcher) >= t_s, WALL_S, f"fleet time {t_s:g} s")


def _start(fleet: Fleet, seed: int, companion_extra: dict[int, list[str]] | None = None) -> None:
    for s in SYSIDS:
        fleet.start_companion(s, [*COMPANION, *(companion_extra or {}).get(s, [])])
    fleet.start_sim(_sim_args(seed))


def _row(
    fault: str,
    fleet: Fleet,
    watcher: StatusWatcher,
    *,
    extra_procs: Sequence[Proc] = (),
    metric_sysids: Sequence[int] = SYSIDS,
    truth: bool = True,
    expected_steps: int | None = None,
    record_dirs: dict[int, Path] | None = None,
) -> dict[str, object]:
    """Wait for the run's end, stop everything, and count."""
    if truth:
        wait_for(fleet.sim_done, WALL_S, "the run to finish")
    statuses = {s: watcher.latest(s) for s in SYSIDS}
    crashes = [p.name for p in [*fleet.companions.values(), *extra_procs] if not p.alive()]
    if fleet.sim is not None and fleet.sim.stop(10) not in (0, None):
        crashes.append("sim")
    for proc in [*fleet.companions.values(), *extra_procs]:
        if proc.stop(10) != 0 and proc.name not in crashes:
            crashes.append(proc.name)
    everyone = [*fleet.companions.values(), *fleet.stopped, *extra_procs]
    if fleet.sim is not None:
        everyone.append(fleet.sim)
    crashes += [f"{p.name}: traceback" for p in everyone if "Traceback" in p.output()]

    row: dict[str, object] = {"fault": fault, "rmse_m": None, "targets_inside": None,
                              "phase_error_rad": None, "min_separation_m": None}  # fmt: skip
    if truth:
        m = compute_run_metrics(run_data_from_records(fleet.directory, SCENARIO, metric_sysids))
        phase = m["phase_error_deg"]["t50_200"]
        row.update(
            rmse_m=m["position_rmse_m"]["t50_200"],
            targets_inside=m["targets_inside_fraction"],
            phase_error_rad=None if phase is None else math.radians(phase),
            min_separation_m=m["min_separation_m"],
        )
    records_lost = 0
    for s in SYSIDS:
        path = (record_dirs or {}).get(s, fleet.directory) / f"companion-{s}.jsonl"
        ks = {int(r["k"]) for r in records(path)} if path.exists() else set()
        if expected_steps is not None:
            records_lost += sum(1 for k in range(expected_steps) if k not in ks)
        elif ks:
            records_lost += sum(1 for k in range(min(ks), max(ks) + 1) if k not in ks)
    dropped = rejected = mavlink = zenoh = 0
    for body in statuses.values():
        drops = body.get("dropped") or {}
        dropped += sum(int(v) for v in drops.values())
        rejected += int(drops.get("invalid", 0))
        link = body.get("link_counters") or {}
        mavlink += sum(int(link.get(k, 0)) for k in ("recv_error", "send_error", "bad_data"))
        zenoh += int((body.get("counters") or {}).get("fused_partial", 0))
    row.update(mavlink_lost=mavlink, zenoh_lost=zenoh, dropped=dropped, rejected=rejected,
               crashes=len(crashes), records_lost=records_lost)  # fmt: skip
    if crashes:
        row["crashed"] = crashes
    return row


def _lockstep_steps() -> int:
    return round(DURATION_S / SCENARIO.dt_s)


def companion_kill_restart(seed: int, workdir: Path) -> dict[str, object]:
    """SIGKILL companion 2 at 60 s; restart it 10 fleet seconds later."""
    fleet = Fleet.allocate(workdir, len(SYSIDS))
    watcher = StatusWatcher(fleet)
    try:
        _start(fleet, seed)
        _wait_t(watcher, FAULT_AT_S)
        kill(fleet.companions[2])
        _wait_t(watcher, FAULT_AT_S + 10.0)
        restart_companion(fleet, 2, COMPANION)
        return _row("companion_kill_restart", fleet, watcher, expected_steps=_lockstep_steps())
    finally:
        fleet.stop_all()
        watcher.close()


def simulator_kill_restart(seed: int, workdir: Path) -> dict[str, object]:
    """SIGKILL the simulator at 60 s and start it again: a reboot to the companions (IDLE),
    which the operator re-engages with ``track start``; the metrics are the second run's."""
    fleet = Fleet.allocate(workdir, len(SYSIDS))
    watcher = StatusWatcher(fleet)
    try:
        _start(fleet, seed)
        _wait_t(watcher, FAULT_AT_S)
        assert fleet.sim is not None
        kill(fleet.sim)
        restart_sim(fleet, _sim_args(seed))
        wait_for(lambda: all(watcher.latest(s).get("engagement") == "idle" for s in SYSIDS),
                 60, "the companions idle after the reboot")  # fmt: skip
        # All three at once: in lockstep the fleet runs many times faster than the wall, so
        # commands sent one after another would engage the vehicles many fleet seconds apart.
        asked = time.monotonic()
        with ThreadPoolExecutor(len(SYSIDS)) as pool:
            list(pool.map(lambda s: watcher.command("track start", s), SYSIDS))
        wait_for(lambda: all(watcher.latest(s).get("engagement") == "streaming" for s in SYSIDS),
                 60, "the companions streaming again")  # fmt: skip
        # each companion's step in its first status that streams again
        ks = [
            next(int(body.get("k") or 0) for t, body in watcher.history(s)
                 if t >= asked and body.get("engagement") == "streaming")
            for s in SYSIDS
        ]  # fmt: skip
        row = _row("simulator_kill_restart", fleet, watcher, expected_steps=_lockstep_steps())
        row["engaged_within_steps"] = max(ks) - min(ks)  # how far apart the vehicles engaged
        return row
    finally:
        fleet.stop_all()
        watcher.close()


def router_kill_restart(seed: int, workdir: Path) -> dict[str, object]:
    """Everyone a Zenoh client of a router; SIGKILL the router at 60 s, restart it 5 wall s
    later on the same port."""
    rf = RouterFleet.allocate(workdir, len(SYSIDS))
    rf.fleet.zenoh_port = rf.router_port
    rf.start_router()
    watcher = StatusWatcher(rf.fleet)
    try:
        for s in SYSIDS:
            rf.start_companion(s, COMPANION)
        rf.start_sim(_sim_args(seed))
        _wait_t(watcher, FAULT_AT_S)
        assert rf.router is not None
        kill(rf.router)
        time.sleep(FREEZE_S)  # the fault's length: the router is down for 5 wall seconds
        rf.start_router()
        extra = [rf.router] if rf.router is not None else []
        return _row("router_kill_restart", rf.fleet, watcher, extra_procs=extra,
                    expected_steps=_lockstep_steps())  # fmt: skip
    finally:
        rf.stop_all()
        watcher.close()


def companion_sigstop(seed: int, workdir: Path) -> dict[str, object]:
    """SIGSTOP companion 3 at 60 s for 5 wall seconds, then SIGCONT."""
    fleet = Fleet.allocate(workdir, len(SYSIDS))
    watcher = StatusWatcher(fleet)
    try:
        _start(fleet, seed)
        _wait_t(watcher, FAULT_AT_S)
        with frozen(fleet.companions[3]):
            time.sleep(FREEZE_S)  # the fault's length
        return _row("companion_sigstop_5s", fleet, watcher, expected_steps=_lockstep_steps())
    finally:
        fleet.stop_all()
        watcher.close()


def system_time_jump(seed: int, workdir: Path) -> dict[str, object]:
    """Three companions on ArduPilot-like autopilots (host clock), autopilot 2's Unix clock
    300 ms ahead; autopilot 1's SYSTEM_TIME jumps +10 s after 5 wall seconds, 10 s more."""
    del seed  # no simulator: nothing random
    fleet = Fleet.allocate(workdir, len(SYSIDS))
    watcher = StatusWatcher(fleet, hub=True)
    try:
        with ExitStack() as stack:
            doubles = {
                s: stack.enter_context(
                    AutopilotDouble(
                        fleet.companion_base + s - 1,
                        s,
                        lat_deg=59.0 + 1e-4 * s,
                        unix_offset_s=0.3 if s == 2 else 0.0,
                    )
                )
                for s in SYSIDS
            }
            for s in SYSIDS:
                fleet.start_companion(s)
            wait_for(lambda: all(watcher.latest(s).get("k") for s in SYSIDS), 60, "steps")
            time.sleep(5.0)
            doubles[1].unix_offset_s = 10.0
            time.sleep(10.0)
            row = _row("system_time_jump", fleet, watcher, truth=False)
        jumps = [x for x in fleet.companions[1].output().splitlines() if "jumped" in x]
        row["jumps_logged"] = len(jumps)
        return row
    finally:
        fleet.stop_all()
        watcher.close()


def disk_full(seed: int, workdir: Path) -> dict[str, object]:
    """Companion 1 records into a 1 MiB tmpfs (full after ~15 s of fleet time)."""
    if not can_mount_tmpfs():
        return {"fault": "disk_full", "skipped": "mounting a tmpfs needs root on Linux"}
    fleet = Fleet.allocate(workdir, len(SYSIDS))
    with small_tmpfs(workdir / "full", "1m") as full:
        watcher = StatusWatcher(fleet)
        try:
            _start(fleet, seed, {1: ["--record", str(full)]})
            row = _row("disk_full", fleet, watcher, metric_sysids=(2, 3),
                       expected_steps=_lockstep_steps(), record_dirs={1: full})  # fmt: skip
            lines = [
                x for x in fleet.companions[1].output().splitlines() if "recording stopped" in x
            ]
            row["full_lines_logged"] = len(lines)
            full_records = full / "companion-1.jsonl"
            row["full_records_kept"] = len(records(full_records)) if full_records.exists() else 0
            return row
        finally:
            fleet.stop_all()
            watcher.close()


CASES: dict[str, Callable[[int, Path], dict[str, object]]] = {
    "companion_kill_restart": companion_kill_restart,
    "simulator_kill_restart": simulator_kill_restart,
    "router_kill_restart": router_kill_restart,
    "companion_sigstop_5s": companion_sigstop,
    "system_time_jump": system_time_jump,
    "disk_full": disk_full,
}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--case", action="append", choices=sorted(CASES), default=None)
    args = p.parse_args(argv)
    for name in args.case or list(CASES):
        started = time.monotonic()
        with tempfile.TemporaryDirectory(prefix=f"fault-{name}-") as tmp:
            try:
                row: dict[str, Any] = dict(CASES[name](args.seed, Path(tmp)))
            except Exception as exc:  # one case failing must not hide the others' rows
                row = {"fault": name, "error": f"{type(exc).__name__}: {exc}"}
        row["wall_s"] = round(time.monotonic() - started, 1)
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
