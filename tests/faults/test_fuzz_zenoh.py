"""Malformed payloads on every Zenoh key a process subscribes to: the companion (dekf, gamma,
pose, ranges, the fleet's and the peers' clocks; cmd queries), the simulator (``--targets-only``:
the clocks and the poses) and the monitor (status, truth). Truncated, extended to absurd sizes,
wrong version, another fleet, another message type on the key, NaN/±Inf in every float slot
(and in a status's JSON), duplicate target ids, out-of-bounds ranges and random bytes: 50,000
to 100,000 on each key in CI (see ``N_COMPANION``), 100,000 on every key and 100,000 cmd
queries with ``HULLWATCH_FAULTS_FULL=1`` (``fuzz_scale``). Every one is rejected and counted
(the companion's ``dropped.invalid``, the simulator's drop report, the monitor's
``invalid_zenoh_messages``), each process keeps running, and the companion still answers and
publishes afterwards. The companion is flooded while the simulator and then the monitor are
(each on its own Zenoh network): two receivers at a time."""

from __future__ import annotations

import ast
import json
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "property"))

import fuzz_scale as scale
from companion_testkit import Fleet, StatusWatcher, wait_for
from sim_testkit import REPO, free_ports, start_sim
from test_property_wire import HEADER_SIZE, float_slots, seed_messages

from estimator import wire
from estimator.peer_bus import PeerBus, ZenohOptions
from estimator.wire import (
    ClockMessage,
    DekfMessage,
    GammaMessage,
    PoseMessage,
    RangesMessage,
    StatusMessage,
    TruthMessage,
    encode,
    key_clock,
    key_clock_uav,
    key_cmd,
    key_dekf,
    key_gamma,
    key_pose,
    key_ranges,
    key_status,
    key_truth,
)

pytestmark = [pytest.mark.timeout(scale.timeout_s(480, 900))]

#: The zenoh config of the flooding and the flooded sessions: a 10 s lease instead of our 1 s,
#: and a put that a slow receiver blocks waits up to 120 s instead of closing the link after 5 s
#: (either closing loses what was queued, and a count stops short: see the file).
FLOODER = str(Path(__file__).with_name("flooder_zenoh.json5"))


def _flooder(listen: str, connect: tuple[str, ...] = ()) -> ZenohOptions:
    """The test's own session options: FLOODER's lease and congestion settings (no 1 s lease)."""
    return ZenohOptions(listen=(listen,), connect=connect, config_file=FLOODER, lease_ms=None)


FLEET = "default"
#: How long a flooded process has to exit on SIGTERM: 0.1–0.3 s measured beside two busy
#: processes, but once in a suite run under load the simulator had not printed its last line
#: within the 10 s it had then (killed, or its output not read: the exit code now says which).
STOP_S = 60.0
# Per key. 100,000 on every key (1.1 million payloads: the companion's 600,000 took 66 s on
# this loaded 2-core machine, the test 75 s) would make the fault stage slower: in CI the
# companion keeps 50,000 per key, as before, on six keys now; the simulator, which decodes them
# slowest, 50,000 on each of its three while the companion is flooded; the monitor 100,000 on
# its two. The full run (HULLWATCH_FAULTS_FULL=1): 100,000 on every key.
N_COMPANION = scale.count(50_000)
N_SIMULATOR = scale.count(50_000)
N_MONITOR = 100_000
# A query is a round trip (about 4,000/s with 8 in flight here): 5,000 of them in CI.
N_QUERIES = scale.count(5_000)
_QUERY_THREADS = 8  # queries in flight at once (each waits for its reply)
_QUERY_TIMEOUT_S = 5.0
_QUERY_TRIES = 3  # a query without a reply is asked again, at most this often in all
BAD_FLOATS = (float("nan"), float("inf"), float("-inf"))


def _float_slots(message: wire.Message) -> list[int]:
    """Byte offsets of every float64 of an encoded message (the truth's arrays included)."""
    if not isinstance(message, TruthMessage):
        return float_slots(message)
    m, n = message.target_ids.shape[0], message.vehicle_sysids.shape[0]
    targets = HEADER_SIZE + 4 + 4 * m
    vehicles = targets + 8 * 6 * m + 2 * n
    return [18, *range(targets, targets + 48 * m, 8), *range(vehicles, vehicles + 48 * n, 8)]


def _malformed(rng: np.random.Generator, kind: type, pool_size: int = 3000) -> list[bytes]:
    """Payloads of type ``kind`` that a companion must reject, and others on its key."""
    seeds = [m for m in seed_messages(rng) if isinstance(m, kind)]
    others = [m for m in seed_messages(rng) if not isinstance(m, kind)]
    encoded = [encode(m, FLEET) for m in seeds]
    foreign = [encode(m, FLEET) for m in others]
    out: list[bytes] = []
    while len(out) < pool_size:
        i = int(rng.integers(len(seeds)))
        payload = encoded[i]
        choice = int(rng.integers(9))
        if choice == 0:  # truncated
            out.append(payload[: int(rng.integers(0, len(payload)))])
        elif choice == 1:  # extended: a few bytes, or an absurd size
            extra = int(rng.integers(1, 64)) if rng.random() < 0.98 else 65_536
            out.append(payload + rng.bytes(extra))
        elif choice == 2:  # wrong version
            data = bytearray(payload)
            data[2] = (data[2] + int(rng.integers(1, 256))) % 256
            out.append(bytes(data))
        elif choice == 3:  # another fleet
            data = bytearray(payload)
            data[4] ^= 0xFF
            out.append(bytes(data))
        elif choice == 4:  # another message type on this key
            out.append(foreign[int(rng.integers(len(foreign)))])
        elif choice == 5 and kind is StatusMessage:  # NaN / ±Inf in the JSON body
            bad = (b"NaN", b"Infinity", b"-Infinity")[int(rng.integers(3))]
            body = b'{"mode": "GUIDED", "sigma_m": [' + bad + b", 2.5]}"
            out.append(payload[:HEADER_SIZE] + struct.pack("<I", len(body)) + body)
        elif choice == 5:  # NaN / ±Inf in a float slot (t_s included)
            data = bytearray(payload)
            slot = int(rng.choice(_float_slots(seeds[i])))
            struct.pack_into("<d", data, slot, BAD_FLOATS[int(rng.integers(3))])
            out.append(bytes(data))
        elif choice == 6:  # random bytes, or a valid header in front of random bytes
            body = rng.bytes(int(rng.integers(0, 400)))
            out.append(body if rng.random() < 0.5 else payload[:HEADER_SIZE] + body)
        elif choice == 7 and kind is DekfMessage and seeds[i].target_ids.shape[0] > 1:
            data = bytearray(payload)  # duplicate target ids
            data[HEADER_SIZE + 5 + 4 : HEADER_SIZE + 9 + 4] = data[
                HEADER_SIZE + 5 : HEADER_SIZE + 9
            ]
            out.append(bytes(data))
        elif choice == 8 and kind is RangesMessage:  # finite, decodable, out of bounds
            data = bytearray(payload)
            start = HEADER_SIZE + 2 + 4 * seeds[i].target_ids.shape[0]
            struct.pack_into("<d", data, start, wire.MAX_RANGE_M * 10)
            out.append(bytes(data))
        else:  # a valid header with its body cut or padded
            out.append(payload[:HEADER_SIZE] + payload[HEADER_SIZE:][::-1][:-1])
    for payload in out:  # the corpus itself: all rejected by the decoder alone
        with pytest.raises(wire.WireError):
            wire.decode(payload, fleet=FLEET, expected_type=kind)
    return out


def _label(key: str) -> str:
    """A key without the fleet's prefix (``uav/2/dekf``)."""
    return key.removeprefix(f"hullwatch/{FLEET}/")


def _invalid(watcher: StatusWatcher) -> int:
    return int(watcher.latest(1).get("dropped", {}).get("invalid", 0))


def _flood(bus: PeerBus, key: str, pool: list[bytes], n: int) -> None:
    """``n`` payloads of ``pool`` on ``key``, back to back (a blocking publisher: Zenoh's
    congestion control paces the loop by the subscriber; with ``FLOODER`` a slow subscriber
    slows the loop down, and nothing is dropped on the way)."""
    pub = bus.publisher(key, drop_if_congested=False)
    wait_for(pub.matched, 30, f"a subscriber of {key}")
    put = pub.put
    for j in range(n):
        put(pool[j % len(pool)])


def _control(bus: PeerBus, key: str, count: Callable[[], int], what: str) -> int:
    """Once a subscriber matches ``key``, one malformed payload, counted (so a count that stays
    is not a lost route); the count it leaves."""
    pub = bus.publisher(key, drop_if_congested=False)
    wait_for(pub.matched, 30, f"the {what}'s subscriber")
    pub.put(b"junk")
    wait_for(lambda: count() >= 1, 30, f"the first {what} count")
    return 1


def _concurrently(*bodies: Callable[[], str]) -> None:
    """Run the bodies (each flooding its own process on its own Zenoh network) in threads;
    print their lines, raise the first failure."""
    with ThreadPoolExecutor(len(bodies)) as pool:
        futures = [pool.submit(body) for body in bodies]
        lines = [f.result() for f in futures]
    print("\n".join(lines))


def test_every_subscriber_counts_every_malformed_zenoh_payload(tmp_path: Path) -> None:
    """The companion, the simulator (``--targets-only``: clock and pose) and the monitor
    (status, truth), flooded at once with malformed payloads on each of their keys."""
    rng = np.random.default_rng(20261216)
    kinds = (DekfMessage, GammaMessage, PoseMessage, RangesMessage, ClockMessage, StatusMessage,
             TruthMessage)  # fmt: skip
    pools = {kind: _malformed(rng, kind) for kind in kinds}
    _concurrently(
        lambda: _companion(tmp_path, pools, np.random.default_rng(7)),
        lambda: f"{_simulator(pools)}\n{_monitor(pools)}",
    )


def _companion(tmp_path: Path, pools: dict[type, list[bytes]], rng: np.random.Generator) -> str:
    fleet = Fleet.allocate(tmp_path / "run", 1)
    watcher = StatusWatcher(fleet, options=_flooder(fleet.hub()))
    keys = [
        (key_dekf(FLEET, 2), DekfMessage),
        # On the key of the seed's sender (1), so a body is rejected for what is wrong in it.
        (key_gamma(FLEET, 1), GammaMessage),
        (key_pose(FLEET, 1), PoseMessage),
        (key_ranges(FLEET, 1), RangesMessage),
        (key_clock(FLEET), ClockMessage),
        (key_clock_uav(FLEET, 2), ClockMessage),  # a peer's epochs
    ]
    seconds: list[tuple[str, int, float]] = []  # (key, payloads, wall s) per key
    try:
        proc = fleet.start_companion(
            1, ["--mavlink", fleet.mavlink_url(1), "--zenoh-config", FLOODER]
        )
        wait_for(lambda: bool(watcher.latest(1)), 30, "the companion's status")

        def counted() -> int:
            assert proc.alive(), proc.output()[-3000:]
            return _invalid(watcher)

        sent = _control(watcher.bus, keys[0][0], counted, "companion")
        for key, kind in keys:
            started = time.monotonic()
            _flood(watcher.bus, key, pools[kind], N_COMPANION)
            sent += N_COMPANION
            scale.wait_counted(counted, sent, key)
            seconds.append((f"`{_label(key)}`", N_COMPANION, time.monotonic() - started))
        # cmd: malformed queries, each answered with a refusal and counted.
        started = time.monotonic()
        cmd = key_cmd(FLEET, 1)
        bad = [
            rng.bytes(int(rng.integers(0, 300))) if j % 2 else b"\x00\x01" + bytes(j % 7)
            for j in range(200)
        ]

        again: list[int] = []  # queries asked again (list.append: safe across the threads)

        def ask(j: int) -> str:
            """A malformed query's outcome. One without a reply is asked again: on a loaded
            machine some get an empty answer at once, not after the timeout, and the companion
            has not counted them (measured: 20 of 100,000 at load 14, 3,254 at load 31, none in
            two runs at load 21). The count then allows for the repeats."""
            for _ in range(_QUERY_TRIES):
                replies = watcher.bus.query(cmd, bad[j % len(bad)], timeout_s=_QUERY_TIMEOUT_S)
                if replies:
                    return "accepted" if wire.decode_reply(replies[0]).accepted else "refused"
                again.append(j)
            return "no reply"

        with ThreadPoolExecutor(_QUERY_THREADS) as pool:
            outcomes = Counter(pool.map(ask, range(N_QUERIES), chunksize=64))
        assert outcomes == {"refused": N_QUERIES}, (outcomes, proc.output()[-2000:])
        sent += N_QUERIES
        scale.wait_counted(counted, sent, "the cmd queries counted")
        cmd_s = time.monotonic() - started
        status = watcher.latest(1)
        # Exact unless a query was asked again (its first try may have been counted late).
        counted = status["dropped"]["invalid"]
        assert sent <= counted <= sent + len(again), (status["dropped"], sent, len(again))
        # Still at work: it answers a valid command and keeps publishing its status.
        accepted, reason = watcher.command("track stop")
        assert isinstance(accepted, bool) and reason is not None
        count = len(watcher.history(1))
        wait_for(lambda: len(watcher.history(1)) >= count + 2, 10, "statuses after the flood")
        assert proc.alive()
        lines = [scale.report("companion", where, n, wall, "each counted in `dropped.invalid`",
                              "malformed payloads") for where, n, wall in seconds]  # fmt: skip
        lines.append(scale.report("companion", f"`{_label(cmd)}` queries", N_QUERIES, cmd_s,
                                  f"each refused and counted ({len(again)} without a reply "
                                  "asked again)", "queries"))  # fmt: skip
        return f"{'; '.join(lines)}; {sent} in all; {status['dropped']}"
    finally:
        watcher.close()
        fleet.stop_all()


def _sim_report(output: str) -> tuple[int, dict[str, int]]:
    """The last drop report of a ``--targets-only`` simulator: (total, counts by reason)."""
    reports = re.findall(r"dropped \d+ bad messages \(total (\d+)\): (\{.*\})", output)
    if not reports:
        return 0, {}
    total, counts = reports[-1]
    return int(total), ast.literal_eval(counts)


def _simulator(pools: dict[type, list[bytes]]) -> str:
    """``--targets-only`` subscribes to the fleet's clock, the companions' clocks (ACKs) and
    their poses; it reports its drops every few seconds (a warning) and when it stops."""
    port = free_ports(1, socket.SOCK_STREAM)[0]
    sim = start_sim(vehicles=2, zenoh=True, extra=["--targets-only", "--fleet", FLEET,
                    "--zenoh-config", FLOODER,
                    "--zenoh-listen", f"tcp/127.0.0.1:{port}"])  # fmt: skip
    bus = PeerBus(_flooder("tcp/127.0.0.1:0", (f"tcp/127.0.0.1:{port}",)))
    keys = [
        (key_clock(FLEET), ClockMessage),
        (key_clock_uav(FLEET, 2), ClockMessage),
        (key_pose(FLEET, 1), PoseMessage),
    ]
    try:

        def total() -> int:
            assert sim.proc.poll() is None, "".join(sim.output)[-3000:]
            return _sim_report("".join(sim.output))[0]

        sent = _control(bus, keys[0][0], total, "simulator")
        started = time.monotonic()
        for key, kind in keys:
            _flood(bus, key, pools[kind], N_SIMULATOR)
        sent += len(keys) * N_SIMULATOR
        try:
            scale.wait_counted(total, sent, "the simulator's drop report")
        except AssertionError as exc:
            raise AssertionError(f"{exc}: {_sim_report(''.join(sim.output))}") from None
        flood_s = time.monotonic() - started
    finally:
        bus.close()
        out = sim.stop(timeout_s=STOP_S)
    assert sim.proc.returncode == 0, (f"exit {sim.proc.returncode} (SIGKILL after {STOP_S:g} "
                                      f"s: it did not exit on SIGTERM)", out[-3000:])  # fmt: skip
    match = re.search(r"stopped at t = [0-9.]+ s; dropped (\{.*\})", out)
    assert match, out[-3000:]
    counts: dict[str, int] = ast.literal_eval(match.group(1))
    clock = sum(v for k, v in counts.items() if k.startswith("clock_invalid_"))
    assert clock == 2 * N_SIMULATOR + (sent - len(keys) * N_SIMULATOR), counts
    assert counts.get("pose_invalid", 0) == N_SIMULATOR, counts
    assert sum(counts.values()) == sent, (counts, sent)
    assert "Traceback" not in out, out[-3000:]
    where = ", ".join(f"`{_label(k)}`" for k, _ in keys)
    line = scale.report("simulator `--targets-only`", where, N_SIMULATOR, flood_s,
                        "`clock_invalid_*`, `pose_invalid` exact", "each")  # fmt: skip
    return f"{line}; {counts}"


def _monitor(pools: dict[type, list[bytes]]) -> str:
    """The monitor subscribes to every status and the truth; its JSON snapshot counts what it
    rejected (``invalid_zenoh_messages``)."""
    hub = f"tcp/127.0.0.1:{free_ports(1, socket.SOCK_STREAM)[0]}"
    bus = PeerBus(_flooder(hub))
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs", "monitor", "--json", "--interval", "0.2",
         "--request-streams", "0", "--mavlink", f"udpin:127.0.0.1:{free_ports(1)[0]}",
         "--fleet", FLEET, "--zenoh-connect", hub, "--zenoh-config", FLOODER],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    latest: list[int] = [0]

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            latest[0] = int(json.loads(line)["summary"]["invalid_zenoh_messages"])

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    keys = [(key_status(FLEET, 2), StatusMessage), (key_truth(FLEET), TruthMessage)]
    try:

        def invalid() -> int:
            assert proc.poll() is None, "the monitor exited"
            return latest[0]

        sent = _control(bus, keys[0][0], invalid, "monitor")
        started = time.monotonic()
        for key, kind in keys:
            _flood(bus, key, pools[kind], N_MONITOR)
        sent += len(keys) * N_MONITOR
        scale.wait_counted(invalid, sent, "the monitor's count")
        flood_s = time.monotonic() - started
        assert invalid() == sent, (latest[0], sent)
    finally:
        bus.close()
        proc.terminate()
        try:
            _, err = proc.communicate(timeout=STOP_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        reader.join(timeout=5)
    assert proc.returncode == 0, (f"exit {proc.returncode} (SIGKILL after {STOP_S:g} s: it did "
                                  "not exit on SIGTERM)", err[-3000:])  # fmt: skip
    assert "Traceback" not in err, err
    line = scale.report("monitor", ", ".join(f"`{_label(k)}`" for k, _ in keys), N_MONITOR,
                        flood_s, "`invalid_zenoh_messages` exact", "each")  # fmt: skip
    return f"{line}; {sent} in all"
