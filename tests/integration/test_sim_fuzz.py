"""Fuzzing: ≥ 10,000 random and mutated datagrams at a running simulator (GCS and companion
sockets; with signing on, unsigned and wrongly signed commands too). It keeps running and
streaming, counts what it dropped, and a valid command afterwards still works."""

from __future__ import annotations

import math
import os
import random
import re
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from sim_testkit import Client, SimProcess, running_sim

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

M = mavlink2
NAN, INF = math.nan, math.inf


class _Buf:
    def write(self, data: bytes) -> None:
        return None


def encoder(sysid: int = 255, key: bytes | None = None, link_id: int = 7) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(_Buf(), srcSystem=sysid, srcComponent=190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = int((time.time() - 1_420_070_400) * 100_000)
    return mav


def valid_frames(mav: mavlink2.MAVLink, target: int) -> list[bytes]:
    """Valid frames, many with hostile values (NaN/Inf fields, other sysids)."""
    msgs = [
        mav.command_long_encode(target, 1, 400, 0, NAN, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(target, 1, 22, 0, 0, 0, 0, 0, 0, 0, INF),
        mav.command_long_encode(target, 1, 511, 0, NAN, NAN, 0, 0, 0, 0, 0),
        mav.command_long_encode(target, 1, 512, 0, INF, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(target, 1, 176, 0, NAN, 4, 0, 0, 0, 0, 0),
        mav.command_long_encode(target, 1, 510, 0, -INF, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(77, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),  # other sysid
        mav.command_long_encode(target, 42, 400, 0, 1, 0, 0, 0, 0, 0, 0),  # other component
        mav.command_int_encode(target, 1, 0, 22, 0, 0, NAN, 0, 0, 0, 0, 0, NAN),
        mav.set_position_target_local_ned_encode(
            0, target, 1, 1, 3527, 0, 0, 0, NAN, INF, 0, 0, 0, 0, 0, 0
        ),
        mav.set_attitude_target_encode(0, target, 1, 128, [NAN, 0, 0, 0], INF, NAN, 0, NAN),
        mav.param_set_encode(target, 1, b"GUID_TIMEOUT", NAN, 9),
        mav.param_set_encode(target, 1, b"\xff\xfe\x00garbage", 1.0, 9),
        mav.param_request_read_encode(target, 1, b"NOPE", -1),
        mav.param_request_read_encode(target, 1, b"", 30000),
        mav.request_data_stream_encode(target, 1, 0, 65535, 1),
        mav.set_mode_encode(target, 0, 4),
        mav.set_mode_encode(target, 1, 99),
        mav.mission_request_list_encode(target, 1, 255),
        mav.file_transfer_protocol_encode(0, target, 1, [255] * 251),
        mav.heartbeat_encode(6, 8, 0, 0, 0),
    ]
    return [m.pack(mav) for m in msgs]


def mutate(rng: random.Random, frame: bytes) -> bytes:
    data = bytearray(frame)
    choice = rng.randrange(6)
    if choice == 0:  # truncated frame
        return bytes(data[: rng.randrange(1, len(data))])
    if choice == 1:  # bad CRC
        i = rng.randrange(10, len(data))
        data[i] ^= 1 << rng.randrange(8)
        return bytes(data)
    if choice == 2:  # wrong length field
        data[1] = rng.randrange(256)
        return bytes(data)
    if choice == 3:  # unknown message id (CRC then fails or the id is unknown)
        data[7:10] = rng.randrange(1 << 24).to_bytes(3, "little")
        return bytes(data)
    if choice == 4:  # several frames, one corrupted, in one datagram
        return bytes(data) + frame[: len(frame) // 2] + frame
    return bytes(data)  # unchanged valid (hostile-valued) frame


def fuzz(sim: SimProcess, addresses: list[tuple[str, int]], frames: list[bytes], n: int) -> int:
    rng = random.Random(12345)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    try:
        for j in range(n):
            kind = rng.randrange(4)
            if kind == 0:
                payload = os.urandom(rng.randrange(1, 300))  # garbage
            elif kind == 1:
                payload = bytes([253]) + os.urandom(rng.randrange(0, 280))  # v2 magic + junk
            else:
                payload = mutate(rng, rng.choice(frames))
            sock.sendto(payload, addresses[j % len(addresses)])
            sent += 1
            if j % 500 == 499:
                time.sleep(0.01)  # keep within the socket buffer
                assert sim.proc.poll() is None, "simulator died while fuzzed"
    finally:
        sock.close()
    return sent


def companion_address(sim: SimProcess) -> tuple[socket.socket, tuple[str, int]]:
    """Listen where vehicle 1 sends its companion link; learn its source address."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", sim.companion_base))
    s.settimeout(5.0)
    _, address = s.recvfrom(4096)
    return s, address


def drop_counts(output: str) -> dict[str, int]:
    stops = [line for line in output.splitlines() if "stopped at" in line]
    assert stops, output[-2000:]
    match = re.search(r"dropped (\{.*\})", stops[-1])
    assert match, stops[-1]
    return {k: int(v) for k, v in re.findall(r"'(\w+)': (\d+)", match.group(1))}


@pytest.mark.parametrize("signed", [False, True], ids=["plain", "signed"])
def test_fuzzed_simulator_keeps_working(tmp_path: Path, signed: bool) -> None:
    key = os.urandom(32) if signed else None
    extra: list[str] = []
    if key is not None:
        (tmp_path / "key").write_bytes(key)
        extra = ["--signing-key", str(tmp_path / "key")]
    with running_sim(vehicles=2, speedup=5.0, extra=extra) as sim:
        comp_sock, comp_addr = companion_address(sim)
        gcs_addr = ("127.0.0.1", sim.gcs_bind)
        frames = valid_frames(encoder(), 1) + valid_frames(encoder(), 2)
        if key is not None:
            wrong = encoder(key=os.urandom(32))
            frames += valid_frames(wrong, 1)  # wrongly signed
            right = encoder(key=key)
            frames += valid_frames(right, 2)  # signed, hostile values
        sent = fuzz(sim, [gcs_addr, comp_addr], frames, 12_000)
        comp_sock.close()
        assert sent >= 10_000
        assert sim.proc.poll() is None
        gcs = Client(f"udpin:127.0.0.1:{sim.gcs_target}", source_system=255, source_component=190)
        if key is not None:
            gcs.conn.setup_signing(key, sign_outgoing=True)
        try:
            # Still streaming, and a valid command still works.
            msgs = gcs.collect(sysid=2, sim_s=6.0, wall_s=15)
            assert sum(m.get_type() == "HEARTBEAT" for m in msgs) >= 3
            texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
            ack = gcs.command(2, 512, 148)
            assert ack.result == 0
            gcs.wait_type("AUTOPILOT_VERSION", sysid=2)
            if not any(t.startswith("Dropped") for t in texts):  # reported every 5 s sim
                gcs.wait_type(
                    "STATUSTEXT", sysid=2, cond=lambda m: m.text.startswith("Dropped"), sim_s=12
                )
        finally:
            gcs.close()
    counts = drop_counts(sim.stop())
    assert counts.get("dropped_bad_crc", 0) > 100
    assert counts.get("dropped_garbage", 0) > 100
    assert sum(counts.values()) > 3000
    if signed:
        # Replayed signed frames fail the timestamp check, so most hostile frames end here.
        assert counts.get("dropped_bad_signature", 0) > 100
    else:
        assert counts.get("dropped_other_sysid", 0) > 10
