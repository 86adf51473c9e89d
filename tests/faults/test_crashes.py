"""Crashes with real processes: SIGKILL and restart of a companion, of the simulator and of the
Zenoh router, and a companion frozen 5 s (SIGSTOP, SIGCONT).

What is asserted: the others never stop commanding (seen from outside: their status over Zenoh,
or their record files when Zenoh itself is down), every record file parses to its last line (a
torn last line after a SIGKILL is the only thing a reader may skip), a restarted process appends
to its records, and a restarted simulator is a reboot to the companions: engagement IDLE, no
setpoints until the operator's ``track start`` (docs/design.md §2, estimator/core/engagement.py).
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from process_kit import (
    SIM_ARGS,
    Fleet,
    RecordSnapshot,
    RouterFleet,
    StatusWatcher,
    frozen,
    kill,
    record_count,
    records,
    restart_companion,
    restart_sim,
    setpoints,
    streaming,
    wait_for,
    wait_growth,
)

pytestmark = [pytest.mark.faults, pytest.mark.timeout(150)]

SYSIDS = (1, 2, 3)
FREEZE_S = 5.0
#: Why a companion went IDLE when its simulated autopilot came back (engagement.Reconnected).
REBOOT = re.compile(r"autopilot (rebooted|back after a silence)")
WALL_S = 30.0  # deadline of each wait (a busy machine); the runs take a few seconds each


def _counter(watcher: StatusWatcher, sysid: int) -> Callable[[], int]:
    return lambda: setpoints(watcher, sysid)


def _all_records_parse(directory: Path) -> dict[str, int]:
    """Records per file; raises on any bad line but a torn last one."""
    return {path.name: len(records(path)) for path in sorted(directory.glob("*.jsonl"))}


def test_a_killed_or_frozen_companion_does_not_stop_the_others(tmp_path: Path) -> None:
    fleet = Fleet.allocate(tmp_path, 3)
    watcher = StatusWatcher(fleet)
    try:
        for s in SYSIDS:
            fleet.start_companion(s, ["--autostart"])
        wait_for(lambda: all("ready" in p.output() for p in fleet.companions.values()), 30, "ready")
        fleet.start_sim([*SIM_ARGS, "--duration", "900"])
        wait_for(streaming(watcher, SYSIDS), WALL_S, "every companion streaming")
        record = fleet.directory / "companion-2.jsonl"
        wait_for(lambda: record_count(record)() >= 30, WALL_S, "companion 2's first records")

        # SIGKILL companion 2: 1 and 3 keep commanding; 2's count stops (the control: it grew).
        kill(fleet.companions[2])
        before = RecordSnapshot.take(record)
        assert before.lines >= 30
        wait_growth({s: _counter(watcher, s) for s in (1, 3)}, 40, WALL_S, "1 and 3 commanding")
        dead = setpoints(watcher, 2)
        wait_growth({1: _counter(watcher, 1)}, 20, WALL_S, "more of 1's setpoints")
        assert setpoints(watcher, 2) == dead, "a killed companion's status kept coming"

        # Restarted into the same folder: engages again (autostart) and appends.
        restart_companion(fleet, 2, ["--autostart"])
        wait_for(lambda: setpoints(watcher, 2) < dead, WALL_S, "the new companion 2's status")
        wait_growth({s: _counter(watcher, s) for s in SYSIDS}, 30, WALL_S, "all three commanding")
        wait_for(lambda: record_count(record)() >= before.lines + 20, WALL_S, "2's new records")
        assert before.kept_by(record.read_bytes()), "the restart rewrote companion 2's records"
        later = records(record)
        assert len(later) > before.lines
        assert later[before.lines]["k"] > later[before.lines - 1]["k"], "steps went back"

        # SIGSTOP companion 3 for 5 s: 1 and 2 keep commanding meanwhile; 3 sends nothing (the
        # control: its counter grew up to the stop), then resumes after SIGCONT.
        with frozen(fleet.companions[3]):
            frozen_at = time.monotonic()
            wait_growth({s: _counter(watcher, s) for s in (1, 2)}, 20, WALL_S, "1 and 2")
            held = setpoints(watcher, 3)  # read after a status in flight at the stop came in
            grown = wait_growth({s: _counter(watcher, s) for s in (1, 2)}, 40, WALL_S, "1 and 2")
            wait_for(lambda: time.monotonic() - frozen_at >= FREEZE_S, FREEZE_S + 1, "5 s")
            assert setpoints(watcher, 3) == held, "a frozen companion's status kept coming"
            assert min(grown.values()) >= 40, grown
        wait_growth({3: _counter(watcher, 3)}, 20, WALL_S, "companion 3 commanding after SIGCONT")
        body = watcher.latest(3)
        assert body["engagement"] == "streaming", body

        for s in SYSIDS:
            assert fleet.companions[s].stop(10) == 0, fleet.logs()
        assert fleet.sim is not None and fleet.sim.stop(10) == 0, fleet.logs()
        counts = _all_records_parse(fleet.directory)
        assert set(counts) == {"truth.jsonl", *(f"companion-{s}.jsonl" for s in SYSIDS)}
        assert all(n > 0 for n in counts.values()), counts
    except BaseException:
        print(fleet.logs())
        raise
    finally:
        fleet.stop_all()
        watcher.close()


def test_a_restarted_simulator_is_a_reboot_engagement_idles_until_track_start(
    tmp_path: Path,
) -> None:
    fleet = Fleet.allocate(tmp_path, 2)
    watcher = StatusWatcher(fleet)
    sysids = (1, 2)
    try:
        for s in sysids:
            fleet.start_companion(s, ["--autostart"])
        wait_for(lambda: all("ready" in p.output() for p in fleet.companions.values()), 30, "ready")
        fleet.start_sim([*SIM_ARGS, "--duration", "900"])
        wait_for(streaming(watcher, sysids), WALL_S, "both companions streaming")
        truth = fleet.directory / "truth.jsonl"
        # Past the peers' step window (50 steps), so that the restart takes fleet time back.
        wait_for(lambda: record_count(truth)() >= 80, WALL_S, "the simulator's first records")

        assert fleet.sim is not None
        kill(fleet.sim)
        before = RecordSnapshot.take(truth)
        old = {s: RecordSnapshot.take(fleet.directory / f"companion-{s}.jsonl") for s in sysids}
        last_k = {s: records(old[s].path)[-1]["k"] for s in sysids}
        restart_sim(fleet, [*SIM_ARGS, "--duration", "900"])

        # The companions see their autopilots reboot: IDLE, and no setpoints, autostart or not.
        def idle() -> bool:
            return all(watcher.latest(s).get("engagement") == "idle" for s in sysids)

        wait_for(idle, WALL_S, "both companions idle after the reboot")
        for s in sysids:  # (a slow restart is seen as a silence first: the same reconnect)
            assert REBOOT.match(str(watcher.latest(s).get("reason"))), watcher.latest(s)
        wait_for(lambda: record_count(truth)() >= before.lines + 40, WALL_S, "the new truth")
        held = {s: setpoints(watcher, s) for s in sysids}
        assert idle() and {s: setpoints(watcher, s) for s in sysids} == held

        # The control: the operator's track start re-engages, and the setpoints flow again.
        for s in sysids:
            accepted, reason = watcher.command("track start", s)
            assert accepted, reason
        wait_for(streaming(watcher, sysids), WALL_S, "streaming after track start")
        wait_growth({s: _counter(watcher, s) for s in sysids}, 30, WALL_S, "setpoints again")

        assert before.kept_by(truth.read_bytes()), "the restart rewrote truth.jsonl"
        for s in sysids:  # the companions stepped on the new run's time, from its start
            assert old[s].kept_by(old[s].path.read_bytes()), s
            new = [r["k"] for r in records(old[s].path)[old[s].lines :]]
            assert new and min(new) < last_k[s] - 50, (s, last_k[s], new[:5])
        again = records(truth)
        assert len(again) > before.lines and again[before.lines]["t_s"] < again[0]["t_s"] + 5
        for s in sysids:
            assert fleet.companions[s].stop(10) == 0, fleet.logs()
            log = fleet.companions[s].output()
            assert len(re.findall(r"idle \(" + REBOOT.pattern, log)) == 1, log  # seen once
            assert log.count("fleet time went back") == 1, log
        assert fleet.sim.stop(10) == 0, fleet.logs()
        _all_records_parse(fleet.directory)
    except BaseException:
        print(fleet.logs())
        raise
    finally:
        fleet.stop_all()
        watcher.close()


def test_a_killed_router_does_not_stop_the_companions_and_they_meet_again(tmp_path: Path) -> None:
    rf = RouterFleet.allocate(tmp_path, 2)
    rf.fleet.zenoh_port = rf.router_port  # the watcher meets the others at the router
    sysids = (1, 2)
    files = {s: rf.fleet.directory / f"companion-{s}.jsonl" for s in sysids}
    rf.start_router()
    watcher = StatusWatcher(rf.fleet)
    try:
        for s in sysids:
            rf.start_companion(s, ["--autostart"])
        rf.start_sim([*SIM_ARGS, "--duration", "900"])
        wait_for(streaming(watcher, sysids), WALL_S, "both companions streaming via the router")

        def meet() -> bool:  # each one's newest record fused its own and the peer's message
            return all([len(r["fused"]) for r in records(f)[-1:]] == [2] for f in files.values())

        wait_for(meet, WALL_S, "the companions fusing each other through the router")

        assert rf.router is not None
        kill(rf.router)
        heard = len(watcher.history(1))
        # Zenoh is down, MAVLink is not: the companions keep stepping and commanding (their
        # records, seen from outside), alone; the watcher hears nothing (the control: it did).
        wait_growth({s: record_count(files[s]) for s in sysids}, 40, WALL_S, "steps, no router")
        alone = {s: records(files[s])[-1] for s in sysids}
        for s, last in alone.items():
            assert last["engagement"] == "streaming" and last["setpoint"], (s, last)
            assert len(last["fused"]) == 1, (s, last["fused"])  # no peer without the router
        assert len(watcher.history(1)) <= heard + 1  # (a status already in flight)

        rf.start_router()
        wait_for(lambda: len(watcher.history(1)) > heard + 5, WALL_S, "status through the router")
        wait_for(meet, WALL_S, "the companions fusing each other again")
        for s in sysids:
            assert rf.fleet.companions[s].stop(10) == 0, rf.logs()
            for r in records(files[s]):
                assert all(e["k"] == r["k"] for e in r["fused"]), r["k"]  # never a wrong k
        assert rf.fleet.sim is not None and rf.fleet.sim.stop(10) == 0, rf.logs()
        assert rf.router.stop(10) == 0, rf.logs()
        _all_records_parse(rf.fleet.directory)
    except BaseException:
        print(rf.logs())
        raise
    finally:
        rf.stop_all()
        watcher.close()
