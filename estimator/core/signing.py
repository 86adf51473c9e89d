"""MAVLink 2 message signing: key derivation and the check of one received frame (pure).

A signed MAVLink 2 frame ends with a 13-byte signature block: ``link_id`` (1 byte), a 48-bit
timestamp in 10 µs units since 2015-01-01 00:00 UTC, and the first 6 bytes of
``SHA-256(key ‖ header ‖ payload ‖ CRC ‖ link_id ‖ timestamp)``. A receiver keeps the last
accepted timestamp per stream ``(link_id, system, component)`` and accepts a frame only if its
signature is right and its timestamp is newer than that; a stream it has not seen yet must be
at most one minute behind the receiver's own signing clock (the MAVLink 2 signing rules).

The adapters (``estimator.mavlink_link``, ``vehicle_sim.mavlink_endpoint``, ``gcs.mavlink_client``)
hand every signed frame to :func:`check_frame` and count what it rejects by reason, so an
unsigned, a wrongly signed and a replayed frame are told apart (pymavlink alone reports all
three as "Invalid signature"). Unlike pymavlink, a frame with a wrong signature never moves a
stream's timestamp: a forger cannot lock the real sender out by sending a future timestamp.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final, Literal

__all__ = [
    "NEW_STREAM_MAX_AGE_10US",
    "PASSPHRASE_ENV",
    "SIGNATURE_BLOCK_BYTES",
    "FrameCheck",
    "Verdict",
    "check_frame",
    "is_signed",
    "key_from_passphrase",
]

#: Environment variable the programs read a signing passphrase from (kept out of ``ps``).
PASSPHRASE_ENV: Final = "HULLWATCH_SIGNING_PASSPHRASE"
SIGNATURE_BLOCK_BYTES: Final = 13
_MAGIC_V2: Final = 0xFD
_IFLAG_SIGNED: Final = 0x01
#: A new stream's first timestamp may lag the receiver's clock by at most 60 s (10 µs units).
NEW_STREAM_MAX_AGE_10US: Final = 6_000_000

Verdict = Literal["ok", "bad_signature", "replayed"]
Stream = tuple[int, int, int]  # (link_id, system id, component id)


@dataclass(frozen=True, slots=True, kw_only=True)
class FrameCheck:
    """What :func:`check_frame` found.

    Attributes
    ----------
    verdict : {"ok", "bad_signature", "replayed"}
        ``bad_signature``: wrong key or altered frame; ``replayed``: right signature, but the
        timestamp is not newer than the stream's last one (or a new stream more than a minute
        old): a captured frame sent again.
    stream : tuple of int
        ``(link_id, system, component)``.
    timestamp_10us : int
        The frame's signing timestamp (10 µs units since 2015-01-01).
    """

    verdict: Verdict
    stream: Stream
    timestamp_10us: int


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte signing key of a passphrase: ``SHA-256(passphrase)``.

    The derivation of MAVProxy's ``signing setup PASSPHRASE`` and of QGroundControl's MAVLink 2
    signing key setting, so the same passphrase gives the same key in all of them. The text is
    UTF-8 encoded (MAVProxy accepts ASCII only; for ASCII the bytes are the same).
    """
    if not passphrase:
        raise ValueError("signing passphrase is empty")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def is_signed(frame: bytes | bytearray) -> bool:
    """Whether ``frame`` (one whole MAVLink frame) is MAVLink 2 with the signed flag."""
    return len(frame) >= 3 and frame[0] == _MAGIC_V2 and bool(frame[2] & _IFLAG_SIGNED)


def check_frame(
    frame: bytes | bytearray,
    key: bytes,
    last_timestamps: Mapping[Stream, int],
    local_timestamp_10us: int,
) -> FrameCheck:
    """Check the signature block of one signed MAVLink 2 frame.

    Parameters
    ----------
    frame : bytes
        The whole frame, signature block included.
    key : bytes
        The 32-byte secret key.
    last_timestamps : mapping
        Last accepted timestamp per stream (the caller stores the new one on "ok").
    local_timestamp_10us : int
        The receiver's signing clock (10 µs units since 2015-01-01).

    Returns
    -------
    FrameCheck
        The signature is checked first, so a forged frame is "bad_signature" whatever its
        timestamp; a right signature with a timestamp ``<=`` the stream's last is "replayed".
    """
    if len(key) != 32:
        raise ValueError("signing key must be 32 bytes")
    if len(frame) < 10 + 2 + SIGNATURE_BLOCK_BYTES:
        return FrameCheck(verdict="bad_signature", stream=(0, 0, 0), timestamp_10us=0)
    block = frame[-SIGNATURE_BLOCK_BYTES:]
    link_id = block[0]
    timestamp = int.from_bytes(block[1:7], "little")
    stream = (link_id, frame[5], frame[6])  # header: magic len iflags cflags seq sys comp …
    digest = hashlib.sha256(key + bytes(frame[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(block[7:13])):
        return FrameCheck(verdict="bad_signature", stream=stream, timestamp_10us=timestamp)
    last = last_timestamps.get(stream)
    if last is not None:
        stale = timestamp <= last
    else:
        stale = timestamp + NEW_STREAM_MAX_AGE_10US < local_timestamp_10us
    verdict: Verdict = "replayed" if stale else "ok"
    return FrameCheck(verdict=verdict, stream=stream, timestamp_10us=timestamp)
