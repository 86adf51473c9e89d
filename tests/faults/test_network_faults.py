"""Network faults with real sockets (relay processes, ``relays.py``) on a 3-UAV lockstep fleet:
MAVLink loss on every simulator ↔ companion link (UDP 10 % and 30 %, TCP delays), and 30 %
loss of the companions' DEKF/γ messages (Zenoh ``udp/`` links). Each run's RMSE over
[50, 200] s is compared with the fault-free run of the same seed; every process must be alive
at the end with no Traceback in its log, and no step's record may be missing.

A lost packet must not stall lockstep: the simulator goes ahead on the held setpoint, a
companion on its last pose or without a peer's message, after a short wait (counted)."""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from faultkit import (
    DATA_MIN_BYTES,
    RunResult,
    companion_counters,
    run_fleet,
    sim_lockstep_counters,
)

pytestmark = [pytest.mark.timeout(600)]

SEED = 3


@pytest.fixture(scope="module")
def baseline(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    result = run_fleet(tmp_path_factory.mktemp("baseline"), seed=SEED)
    assert not result.crashes, result.crashes
    return result


def _check_healthy(result: RunResult) -> None:
    assert not result.crashes, (result.crashes, result.sim_output[-2000:])
    # A lost first telemetry datagram leaves a companion without any pose at step 0, which it
    # then misses (the simulator's step timeout); no later step may be missing.
    assert all(k < 3 for k in result.missing_ks), result.missing_ks
    counters = sim_lockstep_counters(result.sim_output)
    # The fault is absorbed step by step, never by the 5 s step timeout (a stall).
    assert counters.get("lockstep_timeouts", 0) <= 1, counters


MAVLINK_CASES = {
    "udp-10": ("udp", ("--drop", "0.1")),
    "udp-30": ("udp", ("--drop", "0.3")),
    "tcp-delay-10": ("tcp", ("--delay", "0.1", "--delay-max-ms", "200")),
}


@pytest.fixture(scope="module")
def mavlink_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], RunResult]:
    """One run per case, made by the first test that asks (each test's timeout covers one)."""
    runs: dict[str, RunResult] = {}

    def get(name: str) -> RunResult:
        if name not in runs:
            link, options = MAVLINK_CASES[name]
            runs[name] = run_fleet(tmp_path_factory.mktemp(name), seed=SEED, fault="mavlink",
                                   link=link, relay_options=options)  # fmt: skip
        return runs[name]

    return get


def test_the_fault_free_run_tracks(baseline: RunResult) -> None:
    _check_healthy(baseline)
    assert baseline.metrics["targets_inside_fraction"] >= 0.95
    assert baseline.lost() == 0


@pytest.mark.parametrize(("name", "factor"), [("udp-10", 1.1), ("udp-30", 1.3)])
def test_mavlink_udp_loss(
    baseline: RunResult, mavlink_run: Callable[[str], RunResult], name: str, factor: float
) -> None:
    run = mavlink_run(name)
    _check_healthy(run)
    # The relay did drop about the asked share of datagrams (both directions, every link).
    relay = run.relay_counts["relay-mavlink"]["total"]
    share = relay["dropped"] / (relay["dropped"] + relay["forwarded"])
    expected = float(name.split("-")[1]) / 100
    assert abs(share - expected) < 0.03, share
    # ...and the fleet saw it: steps on a previous pose, held setpoints.
    stale = sum(companion_counters(o).get("stale_pose_steps", 0)
                for o in run.companion_outputs.values())  # fmt: skip
    assert stale > 0.5 * expected * 3 * 2000, stale
    assert sim_lockstep_counters(run.sim_output).get("lockstep_setpoints_lost", 0) > 0
    assert run.rmse_m <= factor * baseline.rmse_m, (run.rmse_m, baseline.rmse_m)
    assert run.metrics["targets_inside_fraction"] >= 0.9


#: Cases of about two minutes each that CI leaves to ``benchmarks/bench_faults.py`` (whose table
#: docs/results/faults.md reports them); ``HULLWATCH_FAULTS_FULL=1`` runs them here too.
full_only = pytest.mark.skipif(
    not os.environ.get("HULLWATCH_FAULTS_FULL"),
    reason="a long fault case: HULLWATCH_FAULTS_FULL=1 runs it (benchmarks/bench_faults.py does)",
)


@full_only
def test_mavlink_tcp_delays(baseline: RunResult, mavlink_run: Callable[[str], RunResult]) -> None:
    run = mavlink_run("tcp-delay-10")
    _check_healthy(run)
    relay = run.relay_counts["relay-mavlink"]["total"]
    assert relay["delayed"] > 0 and relay["dropped"] == 0, relay
    assert sim_lockstep_counters(run.sim_output).get("lockstep_setpoints_lost", 0) > 0
    assert run.metrics["targets_inside_fraction"] >= 0.9
    # A chunk held up to 200 ms holds the ones behind it (TCP keeps order), over several
    # lockstep steps: the simulator goes ahead on held setpoints, the companions on their last
    # pose (both counted), and the estimate keeps up as with 10 % UDP loss (measured 0.998x).
    assert run.rmse_m <= 1.1 * baseline.rmse_m, (run.rmse_m, baseline.rmse_m)


def test_links_that_are_not_transitive(
    baseline: RunResult, tmp_path_factory: pytest.TempPathFactory
) -> None:
    run = run_fleet(tmp_path_factory.mktemp("not-transitive"), seed=SEED, fault="not-transitive")
    _check_healthy(run)
    steps: dict[int, dict[int, dict[str, object]]] = {}
    for sysid in (1, 2, 3):
        for line in (run.directory / f"companion-{sysid}.jsonl").read_text().splitlines():
            record = json.loads(line)
            if "slot_rad" in record:
                steps.setdefault(int(record["k"]), {})[sysid] = record
    assert len(steps) >= 1990, len(steps)
    # Control: 2 and 3 never heard each other (without the live sets carried in γ they took
    # the same slot and flew into each other: 0.03 m), while 1 heard both.
    for k, records in steps.items():
        assert 3 not in records[2]["live"] and 2 not in records[3]["live"], k  # type: ignore[operator]
    assert all(records[1]["live"] == [1, 2, 3] for k, records in steps.items() if k >= 20)
    # Each counts the three through companion 1 and takes its own slot.
    late = [records for k, records in steps.items() if k >= 20]
    assert all(r[s]["members"] == [1, 2, 3] for r in late for s in (1, 2, 3))
    assert all(len({round(float(r[s]["slot_rad"]), 6) for s in (1, 2, 3)}) == 3 for r in late)  # type: ignore[arg-type]
    # 2 and 3 fuse and agree on γ only through 1, so while they converge onto the circle they
    # can pass close (measured 2.0 and 4.9 m at about 8 s, against 12–16 m with every link;
    # nothing in the law avoids a UAV one cannot hear). Once on the circle, ≥ 5 m.
    settled = [records for k, records in steps.items() if k >= 100]
    closest = min(
        math.dist(r[a]["position_ned_m"], r[b]["position_ned_m"])  # type: ignore[arg-type]
        for r in settled for a, b in ((1, 2), (1, 3), (2, 3))
    )  # fmt: skip
    assert closest >= 5.0, closest
    assert run.rmse_m <= 1.3 * baseline.rmse_m, (run.rmse_m, baseline.rmse_m)
    assert run.metrics["targets_inside_fraction"] >= 0.9


def test_zenoh_peer_message_loss(
    baseline: RunResult, tmp_path_factory: pytest.TempPathFactory
) -> None:
    options = ("--drop", "0.3", "--drop-min-bytes", str(DATA_MIN_BYTES))
    run = run_fleet(tmp_path_factory.mktemp("zenoh-loss"), seed=SEED, fault="zenoh-loss",
                    relay_options=options)  # fmt: skip
    _check_healthy(run)
    relay = run.relay_counts["relay-zenoh-udp"]["total"]
    assert relay["dropped"] > 0, relay
    # The companions fused without the lost messages: the peer traffic went through the relay.
    partial = [companion_counters(o).get("fused_partial", 0)
               for o in run.companion_outputs.values()]  # fmt: skip
    assert min(partial) > 0.1 * 2000, partial
    # A lost liveliness declaration once left two companions on the same slot (15x, 0.0 m):
    # membership now also counts the peers whose messages arrive (docs/design.md §5).
    assert run.rmse_m <= 1.3 * baseline.rmse_m, (run.rmse_m, baseline.rmse_m)
    assert run.metrics["min_separation_m"] >= 5.0, run.metrics["min_separation_m"]
    assert run.metrics["targets_inside_fraction"] >= 0.9
