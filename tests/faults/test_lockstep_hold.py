"""Lockstep with every companion gone: the simulator holds its step instead of running the
world on alone, and takes up the same step again when a companion is back.

The companions and the simulator are Zenoh clients of one router; killing the router takes
every companion's liveliness token away at once (as a crash of all of them would). Before the
fix the simulator, with no one left to wait for, stepped on unpaced while nobody flew the
vehicles (RMSE 41 m and a 4.9 m separation in the fault benchmark's router case).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from process_kit import RouterFleet, kill, records, wait_for

pytestmark = [pytest.mark.faults, pytest.mark.timeout(150)]

WALL_S = 40.0


def _truth_k(path: Path) -> int:
    """The last complete step the simulator recorded (-1 before the first)."""
    last = -1
    for line in path.read_bytes().splitlines():
        try:
            last = int(json.loads(line)["k"])
        except (ValueError, KeyError):
            continue  # a torn last line
    return last


def test_lockstep_holds_while_no_companion_is_live_and_resumes_the_same_step(
    tmp_path: Path,
) -> None:
    rf = RouterFleet.allocate(tmp_path, 2)
    truth = tmp_path / "truth.jsonl"
    rf.start_router()
    try:
        for s in (1, 2):
            rf.start_companion(s, ["--lockstep", "--autostart"])
        rf.start_sim(["--lockstep", "--start", "airborne", "--lockstep-timeout", "3"])
        # Control: with companions live, lockstep runs (the record grows step after step).
        wait_for(lambda: truth.exists() and _truth_k(truth) >= 100, WALL_S, "100 lockstep steps")
        assert rf.router is not None
        kill(rf.router)
        sim = rf.fleet.sim
        assert sim is not None
        wait_for(lambda: "holding at step" in sim.output(), WALL_S, "the simulator holding")
        held = _truth_k(truth)
        # Alone for three step timeouts (3 s each): not one step more, where stepping on alone
        # would run tens of steps a second.
        until = time.monotonic() + 3 * 3.0
        while time.monotonic() < until:
            assert _truth_k(truth) <= held + 1, (held, _truth_k(truth))
            time.sleep(0.2)
        rf.start_router()
        wait_for(lambda: "are back" in sim.output(), WALL_S, "the companions back")
        wait_for(lambda: _truth_k(truth) >= held + 50, WALL_S, "lockstep going on")
        assert sim.output().count("holding at step") == 1, sim.output()
        for s in (1, 2):
            recs = records(tmp_path / f"companion-{s}.jsonl")
            ks = [r["k"] for r in recs]
            assert ks == sorted(ks) and len(set(ks)) == len(ks), s  # no step twice, none back
            assert max(ks) >= held + 40, (s, max(ks), held)
        assert sim.alive(), rf.logs()
    except BaseException:
        print(rf.logs())
        raise
    finally:
        rf.stop_all()
