"""``--epoch auto`` with autopilots other than the simulator (docs/design.md §2 "Fleet time"): the
first companion announces its epoch on ``…/clock``, a later one adopts it, so both number their
filter steps alike and fuse each other's messages of the same k. Without the announcement the
second companion's epoch would be its own first Unix second, seconds later: its k would lag by
tens of steps and no message would ever fuse."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from autopilot_double import AutopilotDouble
from companion_testkit import Fleet, StatusWatcher, read_jsonl, wait_for

from estimator.wire import (
    ClockKind,
    ClockMessage,
    WireError,
    decode,
    key_all,
    key_clock,
)

pytestmark = pytest.mark.timeout(90)


def test_a_late_companion_adopts_the_fleet_epoch(tmp_path: Path) -> None:
    fleet = Fleet.allocate(tmp_path, 2)
    lock = threading.Lock()
    epochs: dict[int, set[float]] = {1: set(), 2: set()}
    watcher = StatusWatcher(fleet, hub=True)  # the rendezvous the companions dial

    def on_clock(key: str, payload: bytes) -> None:
        try:
            msg = decode(payload, fleet="default", expected_type=ClockMessage)
        except WireError:
            return
        if msg.kind is ClockKind.EPOCH:
            with lock:
                epochs[msg.sender].add(msg.epoch_unix_s)

    watcher.bus.subscribe(key_clock("default"), on_clock)
    watcher.bus.subscribe(key_all("default", "clock"), on_clock)  # companions' own clock keys

    def steps(sysid: int) -> list[tuple[float, int]]:
        return [(t, int(b["k"])) for t, b in watcher.history(sysid) if b.get("k") is not None]

    try:
        with AutopilotDouble(fleet.companion_base, 1):
            fleet.start_companion(1)
            wait_for(lambda: len(steps(1)) >= 2, 30, "companion 1 stepping")
            time.sleep(3.0)  # not a wait: companion 2's own first Unix second must be ≥ 3 s later
            with AutopilotDouble(fleet.companion_base + 1, 2):
                fleet.start_companion(2)
                wait_for(lambda: len(steps(2)) >= 2, 30, "companion 2 stepping")
                watcher.wait_steps(40, sysid=2)  # 4 s of fleet time with both stepping
                s1, s2 = steps(1), steps(2)
                fleet.stop_all()
    finally:
        fleet.stop_all()
        watcher.close()

    # Steps at the same wall instant: k1 − k2 from the status pairs nearest in time.
    offsets = []
    for t2, k2 in s2[-5:]:
        t1, k1 = min(s1, key=lambda tk: abs(tk[0] - t2))
        offsets.append(k1 - k2 - round((t1 - t2) / 0.1))
    assert max(abs(o) for o in offsets) <= 5, (offsets, fleet.logs())
    assert len(epochs[1]) == 1 and epochs[2] == epochs[1], epochs  # one epoch, announced by both
    # Same k → each fuses the other's messages (the point of a common epoch).
    # (Steps while both ran: after the status sample the companions stop one by one.)
    both_up = max(k for _t, k in s2)
    tail = [r for r in read_jsonl(tmp_path / "companion-2.jsonl") if r["k"] <= both_up][-20:]
    # On different epochs none would; free running on a busy machine a peer's message now and
    # then misses the fusion deadline (counted as partial), hence "most", not "all".
    assert sum(len(r["fused"]) == 2 for r in tail) >= 10, [len(r["fused"]) for r in tail]
