"""A full disk: the simulator and companion 1 record into a 1 MiB tmpfs, companion 2 (the
control) onto the ordinary disk. Each process that fills the tmpfs says so in exactly one line
and keeps flying and tracking: its status keeps coming over Zenoh, its setpoints keep flowing,
and it exits cleanly; what it wrote parses up to the last whole line."""

from __future__ import annotations

from pathlib import Path

import pytest
from process_kit import (
    SIM_ARGS,
    Fleet,
    StatusWatcher,
    can_mount_tmpfs,
    record_count,
    records,
    setpoints,
    small_tmpfs,
    streaming,
    wait_for,
    wait_growth,
)

pytestmark = [
    pytest.mark.faults,
    pytest.mark.timeout(120),
    pytest.mark.skipif(not can_mount_tmpfs(), reason="mounting a tmpfs needs root on Linux"),
]

WALL_S = 40.0
FULL_LINE = "recording stopped"


def test_a_full_record_disk_is_one_line_and_nothing_stops(tmp_path: Path) -> None:
    fleet = Fleet.allocate(tmp_path / "logs", 2)  # logs and companion 2's records
    with small_tmpfs(tmp_path / "full", "1m") as full:
        watcher = StatusWatcher(fleet)
        try:
            fleet.start_companion(1, ["--autostart", "--record", str(full)])
            fleet.start_companion(2, ["--autostart"])
            wait_for(lambda: all("ready" in p.output() for p in fleet.companions.values()),
                     30, "ready")  # fmt: skip
            sim = fleet.start_sim([*SIM_ARGS, "--duration", "900", "--record", str(full)])
            wait_for(streaming(watcher, (1, 2)), WALL_S, "both companions streaming")
            procs = [sim, fleet.companions[1]]
            wait_for(lambda: all(FULL_LINE in p.output() for p in procs), WALL_S, "disk full")

            # Still flying and tracking: status, steps and setpoints keep coming from both
            # companions (and steps need the simulator's telemetry), while the control goes on
            # recording on a disk with room.
            reads = {
                1: lambda: setpoints(watcher, 1),
                2: lambda: setpoints(watcher, 2),
                3: record_count(fleet.directory / "companion-2.jsonl"),  # the control's records
            }
            wait_growth(reads, 40, WALL_S, "setpoints and the control's records")
            body = watcher.latest(1)
            assert body["engagement"] == "streaming", body
            assert body.get("estimates") and all(
                e["sigma_position_m"] < 1e3 for e in body["estimates"]
            ), body
            assert sim.alive() and fleet.companions[1].alive()

            for proc in procs:
                lines = [x for x in proc.output().splitlines() if FULL_LINE in x]
                assert len(lines) == 1, proc.output()
                assert "No space left on device" in lines[0], lines[0]
            for proc in [*fleet.companions.values(), sim]:
                assert proc.stop(10) == 0, fleet.logs()
            assert "Traceback" not in fleet.logs()
            written = {p.name: len(records(p)) for p in full.glob("*.jsonl")}
            assert set(written) == {"truth.jsonl", "companion-1.jsonl"} and all(
                n > 0 for n in written.values()
            ), written
        except BaseException:
            print(fleet.logs())
            raise
        finally:
            fleet.stop_all()
            watcher.close()
