"""A Zenoh partition with real sockets: every Zenoh link of companion 3 (to the simulator and to
both peers) goes through a TCP relay process that blackholes them for 30 s of fleet time
(connections kept, nothing forwarded), then heals. The other two see it gone and re-slot to
π/2 apart within 2 s of fleet time and keep tracking; after the heal it is back in their
formation within 3 s, and its estimate error is within 1.2× of theirs within 20 s."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from faultkit import PartitionRun, read_jsonl, run_partition, scenario

pytestmark = [pytest.mark.timeout(300)]

SEED = 3
# How far behind the fleet the records read at the partition may be: their flush is 10 lines,
# and steps go on while the harness reads (the re-slot measured from them was 21 steps once).
RECORD_LAG_STEPS = 30


@pytest.fixture(scope="module")
def partition(tmp_path_factory: pytest.TempPathFactory) -> PartitionRun:
    return run_partition(tmp_path_factory.mktemp("partition"), seed=SEED)


def _records(run: PartitionRun, sysid: int) -> dict[int, dict]:  # type: ignore[type-arg]
    path = run.result.directory / f"companion-{sysid}.jsonl"
    return {int(r["k"]): r for r in read_jsonl(path)}


def _errors_m(run: PartitionRun) -> dict[int, dict[int, float]]:
    """sysid → k → RMS over the vessels of ‖estimate − truth‖ (3-D), from the records."""
    truth = {round(r["t_s"] / scenario().dt_s): r for r in read_jsonl(run.result.directory
                                                                      / "truth.jsonl")}  # fmt: skip
    out: dict[int, dict[int, float]] = {}
    for s in (1, 2, 3):
        out[s] = {}
        for k, r in _records(run, s).items():
            if k not in truth:
                continue
            true = np.array([t["position_ned_m"] for t in truth[k]["targets"]])
            est = np.array([e["position_ned_m"] for e in r["estimates"]])
            out[s][k] = float(np.sqrt(np.mean(np.sum((est - true) ** 2, axis=-1))))
    return out


def test_no_process_crashed(partition: PartitionRun) -> None:
    result = partition.result
    assert not result.crashes, (result.crashes, result.sim_output[-2000:])
    counts = result.relay_counts["relay-zenoh-tcp"]
    assert counts["partitions"] == 1 and counts["heals"] == 1
    # The blackhole did swallow traffic, and the heal made the links anew.
    assert counts["total"]["dropped"] > 0 and counts["closed_by_partition"] > 0, counts


def test_the_others_reslot_within_2_s_and_keep_tracking(partition: PartitionRun) -> None:
    run = partition
    one, two, three = _records(run, 1), _records(run, 2), _records(run, 3)
    # The cut in fleet time is the isolated one's last step before the heal (no STEP reached
    # it after): run.partition_k is read from records that lag by their flush, so it is only a
    # lower bound.
    cut_k = max(k for k in three if k <= run.heal_k)
    assert run.partition_k <= cut_k <= run.partition_k + RECORD_LAG_STEPS, (run.partition_k, cut_k)
    after = [k for k in sorted(one) if k > cut_k and one[k]["live"] == [1, 2]]
    assert after, "companion 1 never saw companion 3 gone"
    reslot_k = after[0]
    assert reslot_k - cut_k <= 20, (cut_k, reslot_k)
    window = [k for k in range(reslot_k + 5, run.heal_k) if k in one and k in two]
    assert len(window) >= 200, len(window)
    for k in window:
        a, b = one[k], two[k]
        assert a["live"] == [1, 2] and b["live"] == [1, 2], (k, a["live"], b["live"])
        assert a["slot_rad"] == 0.0 and b["slot_rad"] == pytest.approx(-math.pi / 2)
    truth = {round(r["t_s"] / scenario().dt_s): r
             for r in read_jsonl(run.result.directory / "truth.jsonl")}  # fmt: skip
    inside = []
    for rec in (one, two):
        for k in window:
            targets = np.array([t["position_ned_m"] for t in truth[k]["targets"]])
            d = np.hypot(*(targets[:, :2] - np.asarray(rec[k]["centre_ned_m"])[:2]).T)
            inside.append(bool(np.all(d <= rec[k]["radius_m"])))
    assert np.mean(inside) >= 0.95
    errors = _errors_m(run)
    assert max(errors[1][k] for k in window) < 20.0


def test_it_rejoins_within_3_s_and_its_error_recovers(partition: PartitionRun) -> None:
    run = partition
    # Rejoining is Zenoh reconnecting: wall-clock work. In lockstep fleet time runs several
    # times faster than wall time, so the 3 s are wall seconds (what real time would take).
    assert run.rejoin_seen_wall_s is not None, "never back in the others' records"
    assert run.rejoin_seen_wall_s - run.heal_wall_s <= 3.0, run.rejoin_seen_wall_s - run.heal_wall_s
    one, three = _records(run, 1), _records(run, 3)
    back = [k for k in sorted(one) if k > run.heal_k and one[k]["live"] == [1, 2, 3]]
    assert back
    rejoin_k = back[0]
    # The partitioned one stepped nothing while cut off (no STEP reached it); once healed it
    # may step before the others count it live again (k = 955 against 957, under load)...
    cut_off = [k for k in three if run.partition_k + RECORD_LAG_STEPS < k <= run.heal_k]
    assert not cut_off, (run.partition_k, run.heal_k, cut_off[:5])
    assert [k for k in three if k > run.heal_k], "it never stepped after the heal"
    # ...and is in the three-slot formation again.
    last = max(three)
    assert three[last]["live"] == [1, 2, 3] and one[last]["slot_rad"] == 0.0
    errors = _errors_m(run)
    recovered = [
        k for k in range(rejoin_k + 200, rejoin_k + 250) if all(k in errors[s] for s in (1, 2, 3))
    ]
    assert len(recovered) >= 40
    own = np.mean([errors[3][k] for k in recovered])
    others = np.mean([(errors[1][k] + errors[2][k]) / 2 for k in recovered])
    assert own <= 1.2 * others, (own, others)
