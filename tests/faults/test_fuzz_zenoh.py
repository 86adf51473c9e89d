"""Malformed payloads on every Zenoh key a companion subscribes to (dekf, gamma, pose, ranges,
clock; cmd queries): truncated, extended to absurd sizes, wrong version, another fleet, another
message type on the key, NaN/±Inf in every float slot, duplicate target ids, out-of-bounds ranges
and random bytes. Every one is rejected and counted (``dropped.invalid`` in the status), the
companion keeps running, and it still answers and publishes afterwards."""

from __future__ import annotations

import struct
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "property"))

from companion_testkit import Fleet, StatusWatcher, wait_for
from test_property_wire import HEADER_SIZE, float_slots, seed_messages

from estimator import wire
from estimator.wire import (
    ClockMessage,
    DekfMessage,
    GammaMessage,
    PoseMessage,
    RangesMessage,
    encode,
    key_clock,
    key_cmd,
    key_dekf,
    key_gamma,
    key_pose,
    key_ranges,
)

pytestmark = [pytest.mark.timeout(240)]

FLEET = "default"
N_PER_KEY = 50_000  # 100,000 per key took 95 s here: the 4-minute budget of tests/faults
BAD_FLOATS = (float("nan"), float("inf"), float("-inf"))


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
        elif choice == 5:  # NaN / ±Inf in a float slot (t_s included)
            data = bytearray(payload)
            slot = int(rng.choice(float_slots(seeds[i])))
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


def _invalid(watcher: StatusWatcher) -> int:
    return int(watcher.latest(1).get("dropped", {}).get("invalid", 0))


def test_companion_counts_every_malformed_zenoh_payload(tmp_path: Path) -> None:
    fleet = Fleet.allocate(tmp_path / "run", 1)
    watcher = StatusWatcher(fleet, hub=True)
    rng = np.random.default_rng(20261216)
    keys = [
        (key_dekf(FLEET, 2), DekfMessage),
        # On the key of the seed's sender (1), so a body is rejected for what is wrong in it.
        (key_gamma(FLEET, 1), GammaMessage),
        (key_pose(FLEET, 1), PoseMessage),
        (key_ranges(FLEET, 1), RangesMessage),
        (key_clock(FLEET), ClockMessage),
    ]
    pools = {key: _malformed(rng, kind) for key, kind in keys}
    figures: list[str] = []
    try:
        proc = fleet.start_companion(1, ["--mavlink", fleet.mavlink_url(1)])
        wait_for(lambda: bool(watcher.latest(1)), 30, "the companion's status")
        # Control: one malformed payload is counted (so a count that stays is not a lost link).
        pub0 = watcher.bus.publisher(keys[0][0], drop_if_congested=False)
        junk = [0]

        def first_counted() -> bool:
            if _invalid(watcher) >= 1:
                return True
            pub0.put(b"junk")
            junk[0] += 1
            return False

        wait_for(first_counted, 20, "the first count")
        sent = junk[0]
        wait_for(lambda: _invalid(watcher) == sent, 10, "the control payloads counted")
        for key, kind in keys:
            pool = pools[key]
            pub = watcher.bus.publisher(key, drop_if_congested=False)
            started = time.monotonic()
            for j in range(N_PER_KEY):
                pub.put(pool[j % len(pool)])
            sent += N_PER_KEY
            wait_for(
                lambda n=sent: _invalid(watcher) >= n or not proc.alive(), 120, f"{key} counted"
            )
            assert proc.alive(), proc.output()[-3000:]
            figures.append(f"{kind.__name__} {time.monotonic() - started:.1f} s")
        # cmd: malformed queries, each answered with a refusal and counted.
        cmd = key_cmd(FLEET, 1)
        n_cmd = 2000
        for j in range(n_cmd):
            bad = rng.bytes(int(rng.integers(0, 300))) if j % 2 else b"\x00\x01" + bytes(j % 7)
            replies = watcher.bus.query(cmd, bad, timeout_s=5.0)
            assert replies and not wire.decode_reply(replies[0]).accepted
        sent += n_cmd
        wait_for(lambda: _invalid(watcher) >= sent, 30, "the cmd queries counted")
        status = watcher.latest(1)
        assert status["dropped"]["invalid"] == sent, (status["dropped"], sent)
        # Still at work: it answers a valid command and keeps publishing its status.
        accepted, reason = watcher.command("track stop")
        assert isinstance(accepted, bool) and reason is not None
        count = len(watcher.history(1))
        wait_for(lambda: len(watcher.history(1)) >= count + 2, 10, "statuses after the flood")
        assert proc.alive()
        print(f"companion zenoh: {sent} payloads; {', '.join(figures)}; {status['dropped']}")
    finally:
        watcher.close()
        fleet.stop_all()
