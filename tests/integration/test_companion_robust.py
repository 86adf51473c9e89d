"""A companion with `[filter] robust = "gate"` against a simulator drawing multipath outliers
(`[sensor] outlier_probability`): the gated ranges are counted in its status and marked in its
records (NIS and weight per range), while the ordinary ranges are used."""

from __future__ import annotations

from pathlib import Path

import pytest
from companion_testkit import Fleet, StatusWatcher, read_jsonl, wait_for

from gcs.metrics import compute_run_metrics
from gcs.records import load_run_records, run_data_from_records

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

SCENARIO = """
case = "spread"
trackers = 1
[sensor]
outlier_probability = 0.3
[filter]
robust = "gate"
"""


def test_gated_ranges_are_counted_and_recorded(tmp_path: Path) -> None:
    scenario = tmp_path / "outliers.toml"
    scenario.write_text(SCENARIO)
    fleet = Fleet.allocate(tmp_path / "run", 1)
    watcher = None
    try:
        fleet.start_sim(["--scenario", str(scenario), "--start", "airborne", "--speedup", "4"])
        fleet.start_companion(1, ["--scenario", str(scenario)])
        watcher = StatusWatcher(fleet)
        w = watcher

        def gated() -> int:
            return int(w.latest().get("counters", {}).get("ranges_gated", 0))

        def enough() -> bool:  # 30 s of fleet time: about 45 ranges, 13 of them outliers
            return gated() >= 3 and int(w.latest().get("k") or 0) >= 300

        wait_for(enough, 60, f"gated ranges in status\n{fleet.logs()}")
    finally:
        if watcher is not None:
            watcher.close()
        fleet.stop_all()
    records = read_jsonl(fleet.directory / "companion-1.jsonl")
    ranges = [r for rec in records for r in rec["ranges"] if "weight" in r]
    dropped = [r for r in ranges if r["weight"] == 0.0]
    used = [r for r in ranges if r["weight"] == 1.0]
    assert dropped and all(r["nis"] > 9.0 for r in dropped), dropped
    # control: the gate keeps the ordinary ranges
    assert len(used) > len(dropped) and all(r["nis"] <= 9.0 for r in used)
    # the records give the same counts to the metrics (hullwatch-gcs report)
    run = run_data_from_records(
        load_run_records(fleet.directory),
        dt_s=0.1,
        u_min=(0.0, -1.0, -1.0, -1.0),
        u_max=(10.0, 1.0, 1.0, 1.0),
        case="spread",
    )
    counted = compute_run_metrics(run)["ranges"]
    # (the steps the truth file shares with the records: all, or all but the last few)
    assert 0 < counted["gated"] <= len(dropped), counted
    assert 0.8 * len(ranges) <= counted["measured"] <= len(ranges), counted
