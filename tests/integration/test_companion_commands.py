"""A companion process against the simulator (free running, loopback, Zenoh peer mode): the
command line's errors, ``track start`` / ``track stop`` on its queryable, status at ≥ 2 Hz, and
≥ 10,000 malformed Zenoh payloads dropped and counted while it keeps flying."""

from __future__ import annotations

import random
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from companion_testkit import REPO, Fleet, StatusWatcher, read_jsonl, wait_for
from pymavlink import mavutil

from estimator.peer_bus import PeerBus, ZenohOptions
from estimator.wire import (
    DekfMessage,
    GammaMessage,
    RangesMessage,
    encode,
    key_clock,
    key_dekf,
    key_gamma,
    key_pose,
    key_ranges,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

FLEET = "default"


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "estimator", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--sysid", "0"], "sysid"),
        (["--mavlink", "bogus"], "udpin"),
        (["--mavlink", "udpin:127.0.0.1:notaport"], "not a number"),
        (["--profile", "attitude"], "profile"),
        (["--zenoh-listen", "tcp/127.0.0.1"], "endpoint"),
        (["--scenario", "/nonexistent/scenario.toml"], "scenario"),
        (["--fleet", "bad fleet"], "fleet"),
    ],
)
def test_bad_flags_exit_2_with_one_line(args: list[str], needle: str) -> None:
    result = _cli(*args)
    assert result.returncode == 2, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("hullwatch-companion: error:")
    assert needle.lower() in lines[0].lower()


@pytest.fixture(scope="module")
def running(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Fleet, StatusWatcher]]:
    fleet = Fleet.allocate(tmp_path_factory.mktemp("commands"), 1)
    watcher = None
    try:
        fleet.start_sim(["--start", "airborne", "--speedup", "4"])
        fleet.start_companion(1, ["--trackers", "1"])
        watcher = StatusWatcher(fleet)
        wait_for(lambda: watcher.latest().get("stack") == "hullwatch", 20, "identification")
        yield fleet, watcher
    finally:
        if watcher is not None:
            watcher.close()
        fleet.stop_all()


def test_status_streams_idle_until_track_start(running: tuple[Fleet, StatusWatcher]) -> None:
    fleet, watcher = running
    watcher.wait_statuses(3, wall_s=20)  # a periodic status (every 0.4 s of the loop)
    status = watcher.latest()
    assert status["engagement"] == "idle"
    assert status["live"] == [1]
    records = read_jsonl(fleet.directory / "companion-1.jsonl")
    assert records and all("mavlink_seq" not in r["setpoint"] for r in records)


def test_track_start_streams_and_track_stop_holds(running: tuple[Fleet, StatusWatcher]) -> None:
    _fleet, watcher = running
    accepted, reason = watcher.command("track start")
    assert accepted, reason
    wait_for(lambda: watcher.latest().get("engagement") == "streaming", 10, "streaming")
    wait_for(lambda: watcher.latest().get("setpoint", {}).get("hold") is False, 10, "setpoints")
    accepted, reason = watcher.command("track stop")
    assert accepted, reason
    wait_for(lambda: watcher.latest().get("engagement") == "hold", 10, "hold")
    wait_for(lambda: watcher.latest().get("setpoint", {}).get("hold") is True, 10, "hold sp")
    assert watcher.latest()["setpoint"]["thrust"] == 0.0
    accepted, _ = watcher.command("track start")
    assert accepted
    wait_for(lambda: watcher.latest().get("engagement") == "streaming", 10, "re-engaged")


def _valid_payloads() -> list[bytes]:
    z = np.zeros((3, 6)) + 0.1
    omega = np.broadcast_to(np.eye(6), (3, 6, 6)).copy()
    return [
        encode(
            DekfMessage(
                sender=2,
                k=5,
                t_s=0.5,
                degree=1,
                target_ids=np.array([1, 2, 3]),
                information_vector=z,
                information_matrix=omega,
            ),
            FLEET,
        ),
        encode(
            GammaMessage(sender=2, k=5, t_s=0.5, gamma_rad=1.0, gamma_rate_rad_s=0.1, slot_rad=0.0),
            FLEET,
        ),
        encode(
            RangesMessage(
                sender=1, k=5, t_s=0.5, target_ids=np.array([1]), range_m=np.array([50.0])
            ),
            FLEET,
        ),
    ]


def test_malformed_payloads_are_dropped_and_counted(running: tuple[Fleet, StatusWatcher]) -> None:
    fleet, watcher = running
    rng = random.Random(1234)
    keys = [key_dekf(FLEET, 2), key_gamma(FLEET, 2), key_ranges(FLEET, 1), key_clock(FLEET),
            key_pose(FLEET, 3), key_dekf(FLEET, 1)]  # fmt: skip
    valid = _valid_payloads()
    before = watcher.latest()["dropped"]["invalid"]
    k_before = watcher.latest()["k"]
    sent = 0
    for i in range(12_000):
        if i % 2:
            data = bytearray(rng.choice(valid))
            for _ in range(rng.randint(1, 6)):  # mutate: flip, truncate, or extend
                op = rng.random()
                if op < 0.6 and data:
                    data[rng.randrange(len(data))] = rng.randrange(256)
                elif op < 0.8 and data:
                    del data[rng.randrange(len(data)) :]
                else:
                    data += bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
            payload = bytes(data)
        else:
            payload = bytes(rng.randrange(256) for _ in range(rng.randint(0, 400)))
        watcher.bus.put(rng.choice(keys), payload, drop_if_congested=False)
        sent += 1
        if i % 2000 == 0:
            time.sleep(0.05)
    assert sent >= 10_000
    # Most are rejected on receipt; nothing crashes and the loop keeps stepping.
    try:
        wait_for(lambda: watcher.latest()["dropped"]["invalid"] - before >= 5_000, 20, "drops")
    except AssertionError:
        raise AssertionError(str(watcher.latest()["dropped"])) from None
    wait_for(lambda: (watcher.latest().get("k") or 0) > k_before + 10, 20, "steps go on")
    assert fleet.companions[1].alive(), fleet.companions[1].output()[-2000:]
    assert "Traceback" not in fleet.companions[1].output()


def test_a_pilot_taking_over_stops_the_companion(running: tuple[Fleet, StatusWatcher]) -> None:
    fleet, watcher = running
    wait_for(lambda: watcher.latest().get("engagement") == "streaming", 10, "streaming")
    streaming = watcher.latest()["counters"].get("setpoints", 0)
    watcher.wait_steps(5)  # control: while engaged the setpoint counter moves
    assert watcher.latest()["counters"].get("setpoints", 0) > streaming
    assert fleet.gcs_bind is not None
    gcs = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{fleet.gcs_bind}", source_system=255, source_component=190
    )
    try:
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)  # let the simulator learn our address
        gcs.mav.command_long_send(1, 1, 176, 0, 1, 5, 0, 0, 0, 0, 0)  # LOITER
        wait_for(lambda: watcher.latest().get("engagement") == "pilot", 10, "pilot")
    finally:
        gcs.close()
    assert "left GUIDED" in fleet.companions[1].output()
    watcher.wait_steps(10)  # a setpoint in flight at the takeover is counted by now
    sent = watcher.latest()["counters"].get("setpoints")
    watcher.wait_steps(10)  # 1 s of fleet time: no more setpoints
    assert watcher.latest()["counters"].get("setpoints") == sent
    accepted, _ = watcher.command("track start")  # the operator asks again: GUIDED, stream
    assert accepted
    wait_for(lambda: watcher.latest().get("engagement") == "streaming", 10, "re-engaged")


def test_track_start_is_denied_without_an_autopilot(tmp_path: Path) -> None:
    fleet = Fleet.allocate(tmp_path, 1)
    watcher = None
    try:
        # No simulator: a hub of its own so that the companion and the watcher meet.
        hub = PeerBus(ZenohOptions(listen=(fleet.hub(),)))
        try:
            fleet.start_companion(1)
            watcher = StatusWatcher(fleet)
            wait_for(lambda: bool(watcher.latest()), 20, "status")
            accepted, reason = watcher.command("track start")
            assert not accepted
            assert "not identified" in reason
        finally:
            if watcher is not None:
                watcher.close()
            hub.close()
    finally:
        fleet.stop_all()
