"""hullwatch-sim's Zenoh side: ranges equal eq. (4) with the seed's draws on the true positions,
truth on Zenoh and in truth.jsonl (flushed on SIGTERM), and lockstep with real companions
(liveliness tokens, STEP/ACK on …/clock, MAVLink setpoints) reproducing eq. (1) exactly."""

from __future__ import annotations

import contextlib
import json
import queue
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from sim_testkit import companion_client, free_ports, start_sim

from estimator.core.rotation import euler_to_rotation
from estimator.peer_bus import PeerBus, ZenohOptions
from estimator.wire import (
    ClockKind,
    ClockMessage,
    RangesMessage,
    TruthMessage,
    decode,
    encode,
    key_alive,
    key_clock,
    key_ranges,
    key_truth,
)
from vehicle_sim.core.kinematics import UnicycleLimits, unicycle_step
from vehicle_sim.core.range_sensor import sensor_rngs

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


def zenoh_port() -> int:
    return free_ports(1, socket.SOCK_STREAM)[0]


def bus_to(port: int) -> PeerBus:
    return PeerBus(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",)))


def test_ranges_truth_and_record(tmp_path: Path) -> None:
    port = zenoh_port()
    fleet = "zt1"
    sim = start_sim(
        vehicles=2,
        speedup=20.0,
        zenoh=True,
        extra=[
            "--start", "airborne", "--seed", "3", "--fleet", fleet,
            "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--record", str(tmp_path),
        ],
    )  # fmt: skip
    ranges: queue.SimpleQueue[tuple[int, RangesMessage]] = queue.SimpleQueue()
    truths: dict[int, TruthMessage] = {}
    bus = bus_to(port)
    try:
        for sysid in (1, 2):
            bus.subscribe(
                key_ranges(fleet, sysid),
                lambda key, p, s=sysid: ranges.put(
                    (s, decode(p, fleet=fleet, expected_type=RangesMessage))
                ),
            )

        def on_truth(key: str, payload: bytes) -> None:
            m = decode(payload, fleet=fleet, expected_type=TruthMessage)
            truths[m.k] = m

        bus.subscribe(key_truth(fleet), on_truth)
        got: list[tuple[int, RangesMessage]] = []
        deadline = time.monotonic() + 20
        # Wait for ranges whose step's truth also arrived (subscriptions take a moment).
        while sum(m.k in truths for _, m in got) < 8 and time.monotonic() < deadline:
            with contextlib.suppress(queue.Empty):
                got.append(ranges.get(timeout=0.5))
        assert sum(m.k in truths for _, m in got) >= 8, "ranges/truth did not arrive"
        # ≥ 10 s of sim time recorded (the truth record follows the published truth).
        deadline = time.monotonic() + 30
        while max(truths, default=0) < 110 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        bus.close()
        out = sim.stop()
    assert "stopped at" in out
    noise_rng, _ = sensor_rngs(3)
    # The epoch draws in order: epoch e is at k = 20 e (2 s at Δt = 0.1 s).
    last_k = max(m.k for _, m in got)
    noises = {e * 20: noise_rng.standard_normal((2, 3)) for e in range(last_k // 20 + 1)}
    checked = 0
    for sysid, m in got:
        assert m.k % 20 == 0 and m.t_s == pytest.approx(m.k * 0.1)
        assert m.target_ids.tolist() == [1, 2, 3]
        truth = truths.get(m.k)
        if truth is None:
            continue
        p = truth.vehicle_position_ned_m[sysid - 1]
        true_range = np.linalg.norm(truth.target_position_ned_m - p, axis=1)
        expected = true_range + 10.0 * noises[m.k][sysid - 1]
        np.testing.assert_allclose(m.range_m, np.maximum(expected, 0.0), rtol=0, atol=1e-9)
        checked += 1
    assert checked >= 8
    lines = (tmp_path / "truth.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]  # every line complete after SIGTERM
    assert len(records) >= 100
    t = np.array([r["t_s"] for r in records])
    np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-9)  # one line per 0.1 s
    assert [v["sysid"] for v in records[0]["vehicles"]] == [1, 2]
    assert [x["id"] for x in records[0]["targets"]] == [1, 2, 3]
    assert records[0]["vehicles"][0]["position_ned_m"] == [55.0, -60.0, -25.0]


def test_lockstep_waits_for_companions_and_reproduces_eq1() -> None:
    port = zenoh_port()
    fleet = "zt2"
    n = 2
    sim = start_sim(
        vehicles=n,
        zenoh=True,
        extra=[
            "--lockstep", "--start", "airborne", "--fleet", fleet, "--lockstep-wait", "20",
            "--lockstep-timeout", "3", "--zenoh-listen", f"tcp/127.0.0.1:{port}",
        ],
    )  # fmt: skip
    steps: queue.SimpleQueue[ClockMessage] = queue.SimpleQueue()
    truths: dict[int, TruthMessage] = {}
    bus = bus_to(port)
    comps = [companion_client(sim, i) for i in range(n)]
    try:

        def on_clock(key: str, payload: bytes) -> None:
            m = decode(payload, fleet=fleet, expected_type=ClockMessage)
            if m.kind is ClockKind.STEP:
                steps.put(m)

        def on_truth(key: str, payload: bytes) -> None:
            m = decode(payload, fleet=fleet, expected_type=TruthMessage)
            truths[m.k] = m

        bus.subscribe(key_clock(fleet), on_clock)
        bus.subscribe(key_truth(fleet), on_truth)
        # Nothing steps before the companions are live (control: below, with their liveliness
        # tokens declared, it steps at once).
        time.sleep(1.0)
        assert steps.empty() and not truths
        tokens = [bus.declare_token(key_alive(fleet, s)) for s in (1, 2)]
        assert tokens
        clock = bus.publisher(key_clock(fleet), drop_if_congested=False)

        def u_of(k: int, i: int) -> tuple[float, float, float, float]:
            return (0.3 + 0.05 * i, 0.1 * np.sin(0.1 * k), 0.05, 0.2 - 0.1 * i)

        sent: dict[int, list[tuple[float, float, float, float]]] = {}
        k_seen = -1
        deadline = time.monotonic() + 30
        while k_seen < 40 and time.monotonic() < deadline:
            try:
                step = steps.get(timeout=0.5)
            except queue.Empty:
                continue
            k_seen = step.k
            for i, c in enumerate(comps):
                if step.k == 0:  # udpin learns the simulator's address from its telemetry
                    c.wait(lambda m: True, sysid=i + 1, wall_s=5)
                while c.recv(0.0) is not None:
                    pass
                u = u_of(step.k, i)
                thrust = u[0] / 10.0  # v = thrust · (10 − 0)
                seq = c.mav.seq
                c.mav.set_attitude_target_send(
                    0, i + 1, 1, 128, [1, 0, 0, 0], u[1], u[2], u[3], thrust
                )
                # What the wire carries: float32 rates and thrust.
                f32 = [float(np.float32(x)) for x in (thrust, u[1], u[2], u[3])]
                sent.setdefault(step.k, []).append((f32[0] * 10.0, f32[1], f32[2], f32[3]))
                ack = ClockMessage(
                    kind=ClockKind.ACK, sender=i + 1, k=step.k, t_s=step.t_s, setpoint_sequence=seq
                )
                clock.put(encode(ack, fleet))
        assert k_seen >= 40
        # Nobody acknowledges step k_seen + 1: the simulator publishes it, then holds until
        # its step timeout (3 s). Above, every acknowledged step was followed by the next one.
        deadline = time.monotonic() + 10
        while max(truths) < k_seen + 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert max(truths) == k_seen + 1
        time.sleep(1.5)  # well inside the 3 s timeout: no further step
        assert max(truths) == k_seen + 1
    finally:
        for c in comps:
            c.close()
        bus.close()
        sim.stop()
    # Replay eq. (1) in-process with the same u held over each step: equal number for number.
    p = np.array(truths[0].vehicle_position_ned_m)
    R = euler_to_rotation(np.array(truths[0].vehicle_attitude_rad))
    for k in range(0, 40):
        u = np.array(sent[k])
        p, R = unicycle_step(p, R, u, 0.1, UnicycleLimits())
        np.testing.assert_allclose(truths[k + 1].vehicle_position_ned_m, p, rtol=0, atol=1e-12)


def test_targets_only_measures_from_interpolated_poses(tmp_path: Path) -> None:
    """Poses at t = 0.05 + 0.1 j (between filter steps) of vehicles moving linearly; ranges at
    k = 20 e equal eq. (4) on the interpolated positions with the seed's draws."""
    from estimator.wire import PoseMessage, key_pose

    port = zenoh_port()
    fleet = "zt3"
    sim = start_sim(
        vehicles=2,
        zenoh=True,
        extra=[
            "--targets-only", "--seed", "5", "--fleet", fleet, "--case", "sync",
            "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--record", str(tmp_path),
        ],
    )  # fmt: skip
    got: queue.SimpleQueue[tuple[int, RangesMessage]] = queue.SimpleQueue()
    bus = bus_to(port)

    def position(sysid: int, t: float) -> np.ndarray:
        return np.array([10.0 * sysid + 1.5 * t, -20.0 + 0.5 * t, -20.0])

    try:
        for sysid in (1, 2):
            bus.subscribe(
                key_ranges(fleet, sysid),
                lambda key, p, s=sysid: got.put(
                    (s, decode(p, fleet=fleet, expected_type=RangesMessage))
                ),
            )
        pubs = {s: bus.publisher(key_pose(fleet, s)) for s in (1, 2)}
        time.sleep(0.5)  # let the simulator's subscription reach us
        for j in range(0, 430):
            t = 0.05 + 0.1 * j
            for s in (1, 2):
                pose = PoseMessage(
                    sender=s,
                    k=round(t / 0.1),
                    t_s=t,
                    position_ned_m=position(s, t),
                    velocity_ned_mps=np.array([1.5, 0.5, 0.0]),
                    attitude_rad=np.zeros(3),
                )
                pubs[s].put(encode(pose, fleet))
            time.sleep(0.004)
        time.sleep(0.5)
    finally:
        bus.close()
        out = sim.stop()
    assert "stopped at" in out, out
    messages: list[tuple[int, RangesMessage]] = []
    while not got.empty():
        messages.append(got.get())
    assert {m.k for _, m in messages} >= {20, 40}
    noise_rng, _ = sensor_rngs(5)
    # Epoch e is at k = 20 e; k = 0 (before the first pose at 0.05 s) is drawn and skipped.
    draws = {20 * e: noise_rng.standard_normal((2, 3)) for e in range(25)}
    from vehicle_sim.core.vessel import paper_case_vessels, vessel_state_at

    for sysid, m in messages:
        t = m.k * 0.1
        q, _ = vessel_state_at(paper_case_vessels("sync"), t)
        expected = np.linalg.norm(q - position(sysid, t), axis=1) + 10.0 * draws[m.k][sysid - 1]
        np.testing.assert_allclose(m.range_m, expected, rtol=0, atol=1e-9)
    records = [json.loads(x) for x in (tmp_path / "truth.jsonl").read_text().splitlines()]
    assert records[0]["k"] == 1 and len(records[5]["vehicles"]) == 2
