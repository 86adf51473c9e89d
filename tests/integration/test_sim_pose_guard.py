"""hullwatch-sim never dies on a pose or a range: implausible poses (14,000 km away, 5 km/s) are
dropped and counted in ``--targets-only`` while the sane vehicle keeps its ranges, and the full
simulator drops (and counts) ranges the wire cannot carry instead of crashing."""

from __future__ import annotations

import ast
import dataclasses
import queue
import re
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from sim_testkit import SimProcess, free_ports, start_sim

from estimator.core.frames import DEFAULT_ORIGIN, geodetic_to_ned
from estimator.core.scenario import paper_scenario
from estimator.peer_bus import PeerBus, ZenohOptions
from estimator.wire import (
    PoseMessage,
    RangesMessage,
    TruthMessage,
    decode,
    encode,
    key_pose,
    key_ranges,
    key_truth,
)
from vehicle_sim.core.range_sensor import draw_sensor_epoch, sensor_rngs
from vehicle_sim.runtime import SimOptions, TargetsOnly

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]


def zenoh_port() -> int:
    return free_ports(1, socket.SOCK_STREAM)[0]


def bus_to(port: int) -> PeerBus:
    return PeerBus(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",)))


def wait_for(
    condition: Callable[[], bool], *, timeout_s: float, what: str, sim: SimProcess
) -> None:
    """Poll ``condition`` until it holds; fail (with the simulator's output) at the deadline or
    if the simulator exits."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return
        if sim.proc.poll() is not None:
            raise AssertionError(f"simulator exited while waiting for {what}:\n{output(sim)}")
        time.sleep(0.02)
    raise AssertionError(f"no {what} within {timeout_s} s:\n{output(sim)}")


def output(sim: SimProcess) -> str:
    return "".join(list(sim.output))


def exit_counters(out: str) -> dict[str, int]:
    match = re.search(r"stopped at t = [0-9.]+ s; dropped (\{.*\})", out)
    assert match, out
    counts = ast.literal_eval(match.group(1))
    assert isinstance(counts, dict)
    return counts


def test_targets_only_drops_absurd_poses_and_keeps_serving_the_sane_vehicle() -> None:
    port = zenoh_port()
    fleet = "zpg1"
    sim = start_sim(
        vehicles=3,
        zenoh=True,
        extra=[
            "--targets-only", "--fleet", fleet, "--case", "sync",
            "--zenoh-listen", f"tcp/127.0.0.1:{port}",
        ],
    )  # fmt: skip
    ranges: dict[int, list[RangesMessage]] = {1: [], 2: [], 3: []}
    lock = threading.Lock()
    stop = threading.Event()
    bus = bus_to(port)
    # The observed bug: a PX4 home truncated to 0°, 0° (14,100 km from the fleet origin).
    far = geodetic_to_ned(0.0, 0.0, 0.0, DEFAULT_ORIGIN)

    def on_ranges(sysid: int, payload: bytes) -> None:
        message = decode(payload, fleet=fleet, expected_type=RangesMessage)
        with lock:
            ranges[sysid].append(message)

    def count(sysid: int) -> int:
        with lock:
            return len(ranges[sysid])

    def publish() -> None:
        """Poses at fleet time 0.05 + 0.1 j, one set every 5 ms wall, until stopped."""
        pubs = {s: bus.publisher(key_pose(fleet, s)) for s in (1, 2, 3)}
        j = 0
        while not stop.is_set():
            t = 0.05 + 0.1 * j
            still = np.zeros(3)
            poses = {
                1: (np.array([10.0 + 1.5 * t, -20.0, -20.0]), np.array([1.5, 0.0, 0.0])),
                2: (far, still),
                3: (np.array([30.0, 5.0, -20.0]), np.array([5000.0, 0.0, 0.0])),
            }
            for sysid, (p, v) in poses.items():
                pose = PoseMessage(
                    sender=sysid,
                    k=round(t / 0.1),
                    t_s=t,
                    position_ned_m=p,
                    velocity_ned_mps=v,
                    attitude_rad=np.zeros(3),
                )
                pubs[sysid].put(encode(pose, fleet))
            j += 1
            stop.wait(0.005)

    publisher = threading.Thread(target=publish, daemon=True)
    try:
        for sysid in (1, 2, 3):
            bus.subscribe(key_ranges(fleet, sysid), lambda key, p, s=sysid: on_ranges(s, p))
        publisher.start()
        warned_far = "sysid 2: pose dropped:"
        warned_speed = "sysid 3: pose dropped: speed 5000 m/s"
        wait_for(
            lambda: warned_far in output(sim) and warned_speed in output(sim),
            timeout_s=20,
            what="warnings about sysids 2 and 3",
            sim=sim,
        )
        wait_for(lambda: count(1) >= 2, timeout_s=20, what="ranges for sysid 1", sim=sim)
        # The sane vehicle keeps getting its ranges while the others' poses keep being dropped.
        seen = count(1)
        wait_for(lambda: count(1) >= seen + 3, timeout_s=20, what="more ranges", sim=sim)
        assert sim.proc.poll() is None, output(sim)
    finally:
        stop.set()
        publisher.join(timeout=5)
        bus.close()
        out = sim.stop()
    assert "Traceback" not in out, out
    assert count(2) == 0 and count(3) == 0, out
    with lock:
        ks = [m.k for m in ranges[1]]
    assert all(k % 20 == 0 for k in ks) and ks == sorted(ks), ks
    # One warning per sysid and reason, however many poses were dropped.
    assert out.count(warned_far) == 1 and out.count(warned_speed) == 1, out
    line = next(x for x in out.splitlines() if warned_far in x)
    assert "km from the fleet origin" in line and "dropped_pose_far" in line, line
    counts = exit_counters(out)
    assert counts.get("dropped_pose_far", 0) > 10, counts
    assert counts.get("dropped_pose_speed", 0) > 10, counts
    assert "dropped_range_bound" not in counts, counts


def test_full_simulator_far_from_the_origin_drops_ranges_and_keeps_running() -> None:
    """Vehicles at home 0°, 0° (14,100 km from the fleet origin): every range exceeds what the
    wire carries; they are dropped and counted, the simulator keeps stepping (truth goes on)."""
    port = zenoh_port()
    fleet = "zpg2"
    sim = start_sim(
        vehicles=2,
        speedup=20.0,
        zenoh=True,
        extra=["--fleet", fleet, "--home", "0,0,0", "--zenoh-listen", f"tcp/127.0.0.1:{port}"],
    )
    got: queue.SimpleQueue[RangesMessage] = queue.SimpleQueue()
    newest_truth_k = [-1]
    bus = bus_to(port)

    def on_truth(key: str, payload: bytes) -> None:
        message = decode(payload, fleet=fleet, expected_type=TruthMessage)
        newest_truth_k[0] = max(newest_truth_k[0], message.k)

    try:
        for sysid in (1, 2):
            bus.subscribe(
                key_ranges(fleet, sysid),
                lambda key, p: got.put(decode(p, fleet=fleet, expected_type=RangesMessage)),
            )
        bus.subscribe(key_truth(fleet), on_truth)
        wait_for(lambda: newest_truth_k[0] >= 0, timeout_s=20, what="truth", sim=sim)
        first = newest_truth_k[0]
        # Three more measurement epochs (every 20 steps) after our subscriptions were live.
        wait_for(lambda: newest_truth_k[0] >= first + 60, timeout_s=20, what="steps", sim=sim)
        wait_for(
            lambda: "dropped_range_bound" in output(sim) and "bad messages" in output(sim),
            timeout_s=20,
            what="range drop warnings",
            sim=sim,
        )
        assert sim.proc.poll() is None, output(sim)
    finally:
        bus.close()
        out = sim.stop()
    assert "Traceback" not in out, out
    assert got.empty(), "a range beyond the wire bound was published"
    for sysid in (1, 2):
        assert out.count(f"sysid {sysid}: 3 range(s) at k = ") == 1, out
    counts = exit_counters(out)
    assert counts.get("dropped_range_bound", 0) >= 2 * 3 * 3, counts


def _targets_only(fleet: str) -> TargetsOnly:
    scenario = dataclasses.replace(paper_scenario("sync", trackers=2), fleet=fleet)
    options = SimOptions(
        scenario=scenario,
        vehicles=2,
        zenoh=ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=()),
        seed=7,
    )
    return TargetsOnly(options)


def _feed(sim: TargetsOnly, sysid: int, t_s: float) -> None:
    """A pose through the simulator's own Zenoh callback (decode included)."""
    pose = PoseMessage(
        sender=sysid,
        k=0,
        t_s=t_s,
        position_ned_m=np.array([0.0, 5.0 * sysid, -20.0]),
        velocity_ned_mps=np.zeros(3),
        attitude_rad=np.zeros(3),
    )
    sim.zenoh._on_pose(
        key_pose(sim.options.scenario.fleet, sysid), encode(pose, sim.options.scenario.fleet)
    )


def test_targets_only_first_pose_late_in_fleet_time_replays_the_draws() -> None:
    """The epochs before a first pose at t = 123.45 s are drawn (k = 0, 20, …, 1220: 62 of
    them), so epoch e still uses the seed's e-th draws."""
    sim = _targets_only("zpg3")
    try:
        _feed(sim, 1, 123.45)
        _feed(sim, 2, 123.45)
        sim.poll()
        assert sim.next_k == 1235
        expected = sensor_rngs(7)
        for _ in range(62):
            draw_sensor_epoch(expected, 2, 3)
        for got, want in zip(sim._rngs, expected, strict=True):
            assert got.bit_generator.state == want.bit_generator.state
    finally:
        sim.close()


def test_targets_only_absurd_first_pose_time_does_not_stall() -> None:
    """A first pose 10¹² s after the fleet epoch cannot be replayed up to; the start is logged,
    not stalled on, and later poses far behind it are dropped as ``time``."""
    sim = _targets_only("zpg3")
    try:
        _feed(sim, 1, 1e12)
        started = time.monotonic()
        sim.poll()
        assert time.monotonic() - started < 5.0
        _feed(sim, 2, 100.0)
        sim.poll()
        assert sim.dropped().get("dropped_pose_time") == 1
    finally:
        sim.close()
