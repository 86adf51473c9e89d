"""Fuzzed MAVLink datagrams, the counts a receiver must report for them, and paced sending.

A run is 100,000 datagrams drawn (seeded) from a pool of hostile datagrams: random bytes, a
MAVLink 2 magic byte followed by junk, valid frames with a flipped bit (bad CRC), truncated frames,
valid frames with absurd field values (NaN, ±Inf, 14,000 km positions, latitudes of 214°), frames
from or to other system ids, oversized frames (a length field raised over the bytes present, or
several frames and junk in one 2,000-byte datagram) and MAVLink 1 frames.

What a receiver must count is computed here with pymavlink itself (the parser every receiver
uses): :func:`parse_each` parses each datagram with a fresh ``ardupilotmega`` parser (the
simulator's, reset per datagram), :func:`parse_stream` feeds the whole sequence to one parser of
the dialect pymavlink connections use (a connection, UDP or TCP, keeps what a datagram left
unfinished).

UDP sending is paced by the receiving socket's queue as the kernel reports it
(``/proc/net/udp``): a datagram is sent only while fewer than ``queue_limit_bytes`` wait, so
nothing is dropped however slowly the receiver drains, and the kernel's own drop counter of that
socket proves it.
"""

from __future__ import annotations

import functools
import math
import os
import random
import socket
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

N_DATAGRAMS = 100_000
NAN, INF = math.nan, math.inf
FAR_M = 14_000_000.0  # 14,000 km
FAR_E7 = 2_140_000_000  # 214° in 1e-7 degrees


class _Null:
    def write(self, data: bytes) -> None:
        return None


def encoder(sysid: int, compid: int) -> mavlink2.MAVLink:
    return mavlink2.MAVLink(_Null(), srcSystem=sysid, srcComponent=compid)


def parser(module: Any = mavlink2) -> Any:
    """A robust parser of ``module``'s dialect (``mavutil.mavlink`` for a pymavlink connection:
    its default dialect, ``all``, knows more ids than ``ardupilotmega``)."""
    mav = module.MAVLink(_Null(), srcSystem=0, srcComponent=0)
    mav.robust_parsing = True
    return mav


def command_frames(mav: mavlink2.MAVLink, target: int, *, v1: bool = False) -> list[bytes]:
    """Commands and setpoints to vehicle ``target`` with hostile values (as a GCS/companion)."""
    msgs = [
        mav.command_long_encode(target, 1, 400, 0, NAN, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(target, 1, 22, 0, 0, 0, 0, 0, 0, 0, INF),
        mav.command_long_encode(target, 1, 511, 0, NAN, NAN, 0, 0, 0, 0, 0),
        mav.command_long_encode(target, 1, 512, 0, INF, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(target, 1, 176, 0, NAN, 4, 0, 0, 0, 0, 0),
        mav.command_int_encode(target, 1, 0, 22, 0, 0, NAN, 0, 0, 0, FAR_E7, FAR_E7, NAN),
        mav.set_position_target_local_ned_encode(
            0, target, 1, 1, 3576, FAR_M, -FAR_M, NAN, 0, 0, 0, 0, 0, 0, 0, 0
        ),
        mav.set_position_target_local_ned_encode(
            0, target, 1, 1, 3527, 0, 0, 0, NAN, INF, -INF, 0, 0, 0, 0, 0
        ),
        mav.set_attitude_target_encode(0, target, 1, 128, [NAN, 0, 0, 0], INF, NAN, 0, NAN),
        mav.param_set_encode(target, 1, b"GUID_TIMEOUT", NAN, 9),
        mav.param_request_read_encode(target, 1, b"\xff\xfe\x00", 30000),
        mav.request_data_stream_encode(target, 1, 0, 65535, 1),
        mav.set_mode_encode(target, 1, 99),
        mav.file_transfer_protocol_encode(0, target, 1, [255] * 251),
        mav.heartbeat_encode(6, 8, 0, 0, 0),
    ]
    return _pack(mav, msgs, v1)


def telemetry_frames(mav: mavlink2.MAVLink, *, v1: bool = False) -> list[bytes]:
    """Autopilot telemetry with absurd values (as the autopilot would send to a companion/GCS)."""
    msgs = [
        mav.local_position_ned_encode(1000, NAN, 0, 0, 0, 0, 0),
        mav.local_position_ned_encode(1000, FAR_M, -FAR_M, FAR_M, 0, 0, 0),
        mav.local_position_ned_encode(1000, 0, 0, 0, INF, -INF, NAN),
        mav.global_position_int_encode(1000, FAR_E7, FAR_E7, 0, 0, 0, 0, 0, 0),
        mav.attitude_encode(1000, NAN, INF, -INF, 0, 0, 0),
        mav.gps_global_origin_encode(FAR_E7, -FAR_E7, 0),
        mav.gps_raw_int_encode(0, 3, FAR_E7, FAR_E7, 0, 0, 0, 0, 0, 10),
        mav.system_time_encode(2**64 - 1, 2**32 - 1),
        mav.heartbeat_encode(2, 3, 255, 2**32 - 1, 255),
        mav.sys_status_encode(0, 0, 0, 1000, 0, 0, -1, 0, 0, 0, 0, 0, 0),
        mav.command_ack_encode(400, 255, 255, 2**31 - 1, 77, 190),
        mav.statustext_encode(6, b"\xff" * 50),
    ]
    return _pack(mav, msgs, v1)


def _pack(mav: mavlink2.MAVLink, msgs: list[Any], v1: bool) -> list[bytes]:
    """MAVLink 2 frames, or MAVLink 1 frames of the ids below 256 (the others have none)."""
    if not v1:
        return [m.pack(mav) for m in msgs]
    return [m.pack(mav, force_mavlink1=True) for m in msgs if m.id < 256]


def mutate(rng: random.Random, frame: bytes) -> bytes:
    """A frame made hostile: bit flip (bad CRC), truncation, raised length, or a long datagram."""
    data = bytearray(frame)
    choice = rng.randrange(4)
    if choice == 0:  # a flipped bit past the magic byte: the CRC (or the length) is wrong
        i = rng.randrange(1, len(data))
        data[i] ^= 1 << rng.randrange(8)
        return bytes(data)
    if choice == 1:  # truncated
        return bytes(data[: rng.randrange(1, len(data))])
    if choice == 2:  # oversized: the length field says more than the frame carries, junk behind
        data[1] = rng.randrange(data[1] + 1, 256) if data[1] < 255 else 255
        return bytes(data) + rng.randbytes(rng.randrange(0, 40))
    # oversized datagram: frames and junk to ~2,000 bytes
    parts = [bytes(data)]
    while sum(map(len, parts)) < 2000:
        parts.append(frame if rng.random() < 0.5 else rng.randbytes(rng.randrange(1, 200)))
    return b"".join(parts)


@dataclass(frozen=True)
class Sender:
    """Who the valid frames come from and whom they address."""

    sysid: int
    compid: int
    target: int  # the vehicle the commands address (0: none)
    telemetry: bool  # send autopilot telemetry (to a companion / GCS) instead of commands


def pool(seed: int, sender: Sender, size: int = 4000) -> list[bytes]:
    """``size`` hostile datagrams (see the module docstring), seeded."""
    rng = random.Random(seed)
    own = encoder(sender.sysid, sender.compid)
    other = encoder((sender.sysid % 200) + 7, 42)
    if sender.telemetry:
        valid = telemetry_frames(own)
        foreign = telemetry_frames(other)
        v1 = telemetry_frames(own, v1=True)
    else:
        valid = command_frames(own, sender.target)
        foreign = command_frames(own, sender.target + 50) + command_frames(other, sender.target)
        v1 = command_frames(own, sender.target, v1=True)
    assert v1 and all(f[0] == 0xFE for f in v1)
    out: list[bytes] = []
    for _ in range(size):
        kind = rng.randrange(8)
        if kind == 0:
            out.append(rng.randbytes(rng.randrange(1, 300)))
        elif kind == 1:
            out.append(bytes([0xFD]) + rng.randbytes(rng.randrange(0, 280)))
        elif kind in (2, 3):
            out.append(mutate(rng, rng.choice(valid + v1)))
        elif kind == 4:
            out.append(rng.choice(valid))
        elif kind == 5:
            out.append(rng.choice(foreign))
        elif kind == 6:
            out.append(rng.choice(v1))
        else:
            out.append(mutate(rng, rng.choice(foreign)))
    return out


def sequence(seed: int, datagrams: Sequence[bytes], n: int = N_DATAGRAMS) -> list[int]:
    """Indices into ``datagrams``: the order of a run."""
    rng = random.Random(seed + 1)
    return [rng.randrange(len(datagrams)) for _ in range(n)]


@dataclass(frozen=True)
class Parsed:
    """One message pymavlink returns: its type, sender and target (BAD_DATA: reason)."""

    name: str
    src_system: int
    src_component: int
    target_system: int | None
    reason: str = ""
    size: int = 0  # bytes of the frame


def _parsed(msg: object) -> Parsed:
    name = msg.get_type()  # type: ignore[attr-defined]
    size = len(msg.get_msgbuf())  # type: ignore[attr-defined]
    if name == "BAD_DATA":
        return Parsed(name, -1, -1, None, str(getattr(msg, "reason", "")), size)
    return Parsed(
        name,
        int(msg.get_srcSystem()),  # type: ignore[attr-defined]
        int(msg.get_srcComponent()),  # type: ignore[attr-defined]
        getattr(msg, "target_system", None),
        size=size,
    )


def parse_each(datagrams: Sequence[bytes]) -> list[list[Parsed] | None]:
    """Each datagram parsed by a fresh parser (None: the parser raised)."""
    out: list[list[Parsed] | None] = []
    for data in datagrams:
        mav = parser()
        try:
            out.append([_parsed(m) for m in mav.parse_buffer(data) or []])
        except Exception:
            out.append(None)
    return out


def parse_stream(chunks: Sequence[bytes]) -> tuple[list[Parsed], int]:
    """The chunks parsed in order by one parser of a pymavlink connection's dialect:
    (messages, exceptions raised)."""
    mav = parser(mavutil.mavlink)
    out: list[Parsed] = []
    errors = 0
    for data in chunks:
        try:
            out.extend(_parsed(m) for m in mav.parse_buffer(data) or [])
        except Exception:
            errors += 1
            mav = parser(mavutil.mavlink)
    return out, errors


@dataclass(frozen=True)
class StreamRun:
    """A run of autopilot telemetry fuzz and what a stream parser makes of it."""

    chunks: tuple[bytes, ...]
    messages: tuple[Parsed, ...]
    leftover: bytes  # what the parser holds unfinished after the last chunk
    # chunk count → (messages parsed by then, what the parser held unfinished), every 10,000
    checkpoints: dict[int, tuple[int, bytes]]

    def prefix(self, n: int) -> StreamRun:
        """The run's first ``n`` chunks (a multiple of 10,000) and what the parser made of them."""
        count, leftover = self.checkpoints[n]
        marks = {k: v for k, v in self.checkpoints.items() if k <= n}
        return StreamRun(self.chunks[:n], self.messages[:count], leftover, marks)

    def then(self, tail: Sequence[bytes]) -> list[Parsed]:
        """The messages of ``tail`` sent after the run (completing what it left unfinished)."""
        messages, errors = parse_stream([self.leftover, *tail])
        assert errors == 0
        return messages


@functools.cache
def telemetry_run(seed: int = 21, n: int = N_DATAGRAMS, sysid: int = 1) -> StreamRun:
    """``n`` fuzzed datagrams of autopilot ``sysid``'s telemetry, parsed as one stream (once per
    session: every receiver that keeps a stream — the companion's UDP and TCP links, the monitor,
    the recorder — gets the same run, so the parse that predicts their counts is paid once)."""
    datagrams = pool(seed, Sender(sysid, 1, 0, telemetry=True))
    chunks = tuple(datagrams[j] for j in sequence(seed, datagrams, n))
    mav = parser(mavutil.mavlink)
    out: list[Parsed] = []
    checkpoints: dict[int, tuple[int, bytes]] = {}
    for i, data in enumerate(chunks, 1):  # a parser error would reset the parser: none here
        out.extend(_parsed(m) for m in mav.parse_buffer(data) or [])
        if i % 10_000 == 0:
            checkpoints[i] = (len(out), bytes(mav.buf[mav.buf_index :]))
    return StreamRun(chunks, tuple(out), bytes(mav.buf[mav.buf_index :]), checkpoints)


def tally(messages: Sequence[Parsed], classify: Callable[[Parsed], str]) -> Counter[str]:
    return Counter(classify(m) for m in messages)


# ---------------------------------------------------------------------------- UDP pacing


def udp_socket_state(port: int) -> tuple[int, int] | None:
    """(receive-queue bytes, kernel drops) of the IPv4 UDP socket bound to ``port``."""
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            cols = line.split()
            local = cols[1]
            if int(local.split(":")[1], 16) == port:
                rx = int(cols[4].split(":")[1], 16)
                return rx, int(cols[12])
    return None


def send_paced(
    address: tuple[str, int],
    chunks: Sequence[bytes],
    *,
    alive: Callable[[], bool],
    wall_s: float,
    queue_limit_bytes: int = 60_000,
    sock: socket.socket | None = None,
) -> int:
    """Send ``chunks`` to ``address`` while the receiver's queue stays under the limit.

    Returns the kernel drops of the receiving socket counted during the run (0 expected).
    Fails if the receiver dies or ``wall_s`` passes.
    """
    port = address[1]
    state = udp_socket_state(port)
    assert state is not None, f"nothing bound to UDP {port}"
    drops0 = state[1]
    own = sock is None
    s = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    deadline = time.monotonic() + wall_s
    try:
        i = 0
        while i < len(chunks):
            rx, _ = udp_socket_state(port) or (0, 0)
            if rx > queue_limit_bytes:
                assert time.monotonic() < deadline, f"receiver on {port} stopped draining"
                assert alive(), "receiver died while fuzzed"
                time.sleep(0.0005)
                continue
            for _ in range(64):  # a burst well under the limit between two queue readings
                if i >= len(chunks):
                    break
                s.sendto(chunks[i], address)
                i += 1
        wait_drained(port, alive=alive, wall_s=max(deadline - time.monotonic(), 1.0))
    finally:
        if own:
            s.close()
    end = udp_socket_state(port)
    assert end is not None
    return end[1] - drops0


def send_stream(sock: socket.socket, chunks: Sequence[bytes], block_bytes: int = 1 << 18) -> None:
    """Send ``chunks`` on a connected stream socket in blocks of about ``block_bytes`` (the
    kernel's flow control paces it: ``sendall`` blocks while the receiver's window is full)."""
    block: list[bytes] = []
    size = 0
    for chunk in chunks:
        block.append(chunk)
        size += len(chunk)
        if size >= block_bytes:
            sock.sendall(b"".join(block))
            block, size = [], 0
    if block:
        sock.sendall(b"".join(block))


def wait_drained(port: int, *, alive: Callable[[], bool], wall_s: float) -> None:
    """Until the receiver has read everything waiting on ``port``."""
    deadline = time.monotonic() + wall_s
    while (udp_socket_state(port) or (0, 0))[0] > 0:
        assert time.monotonic() < deadline, f"receiver on {port} did not drain"
        assert alive(), "receiver died while fuzzed"
        time.sleep(0.005)
