"""Hullwatch wire formats: every Zenoh payload of the fleet (docs/design.md §5).

This module is the protocol a sensor driver, a simulator, a companion or a ground station speaks.
It is pure (struct + numpy + json, no sockets, no zenoh), so ``vehicle_sim`` and ``gcs`` may
import it and it can be fuzzed in-process.

Layout
------
All integers and floats are little-endian. Every message except the small command/reply pair
starts with the common 26-byte header::

    magic  b"HW"   2 bytes
    version u8     WIRE_VERSION
    type    u8     MessageType
    fleet   u32    zlib.crc32(fleet name, ASCII)
    sender  u16    sysid of the sender (0 = the simulator / a non-vehicle process)
    k       i64    filter step, k = round(t / Δt)
    t_s     f64    fleet time [s]

followed by a type-specific body (counts first, then arrays; lengths must match exactly):

========  =========================================================================================
DEKF      u16 degree, u16 M, u8 n, M×u32 target ids, M×n f64 information vector z̃,
          M×n(n+1)/2 f64 upper triangle of Ω̃ (row-major, ``np.triu_indices(n)`` order)
GAMMA     f64 γ (unwrapped) [rad], f64 γ̇ [rad/s], f64 slot γ₀ [rad]
POSE      3×f64 position NED [m], 3×f64 velocity NED [m/s], 3×f64 attitude (φ, θ, ψ) [rad]
RANGES    u16 M, M×u32 target ids, M×f64 range [m] (k, t_s = sensing step/time)
TRUTH     u16 M, u16 N, M×u32 target ids, M×3 f64 target position NED, M×3 f64 target velocity
          NED, N×u16 vehicle sysids, N×3 f64 vehicle position NED, N×3 f64 vehicle attitude
CLOCK     u8 kind (1 STEP, 2 ACK, 3 EPOCH), u16 setpoint sequence, f64 epoch_unix_s
STATUS    u32 L, L bytes of UTF-8 JSON (an object, free-form; every number a finite float64)
========  =========================================================================================

Commands on the ``…/cmd`` queryable use a 4-byte header (magic, version, type) and a
length-prefixed UTF-8 text; replies carry ``accepted`` (u8) and a reason.

Validation
----------
Every failure — of :func:`decode` on received bytes, or of a message constructor — raises
:class:`WireError`, whose ``reason`` (one of :data:`WIRE_REASONS`) is meant as a drop-counter key.
:func:`decode` raises nothing else for any byte string.

Modules
-------
The layouts are described once, in the protocol schema (``estimator/protocol.json``, the same
file as ``docs/protocol.json``), read by :mod:`estimator.wire_layout`; one encoder and one
decoder (:mod:`estimator.wire_codec`) walk them, with what :mod:`estimator.wire_plan`
precomputes per layout. The messages are in
:mod:`estimator.wire_messages`, the field checks and :class:`WireError` in
:mod:`estimator.wire_checks`, the key expressions in :mod:`estimator.wire_keys`; this module is
the public face of all of them.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace
from typing import Any, overload

from estimator.wire_checks import SYMMETRY_RELATIVE_TOLERANCE as SYMMETRY_RELATIVE_TOLERANCE
from estimator.wire_checks import (
    WIRE_REASONS,
    WireError,
)
from estimator.wire_checks import WireReason as WireReason
from estimator.wire_codec import (
    check_short_header,
    decode_body,
    decode_message,
    encode_body,
    encode_message,
    pack_short_header,
    peek_header,
)
from estimator.wire_keys import (
    KEY_KINDS,
    KeyInfo,
    fleet_id,
    key_alive,
    key_alive_all,
    key_all,
    key_clock,
    key_clock_uav,
    key_cmd,
    key_dekf,
    key_gamma,
    key_pose,
    key_ranges,
    key_status,
    key_truth,
    parse_key,
    sysid_from_key,
    validate_fleet,
)
from estimator.wire_keys import KEY_PREFIX as KEY_PREFIX
from estimator.wire_keys import KeyKind as KeyKind
from estimator.wire_layout import (
    HEADER_STRUCT,
    LAYOUTS,
    MAGIC,
    MAX_RANGE_M,
    MAX_STATUS_BYTES,
    MAX_TARGETS,
    MAX_VEHICLES,
    PD_RELATIVE_TOLERANCE,
    SHORT_HEADER_STRUCT,
    SIMULATOR_SENDER,
    WIRE_VERSION,
)
from estimator.wire_layout import MAX_REASON_BYTES as MAX_REASON_BYTES
from estimator.wire_messages import (
    COMMANDS,
    TYPE_OF,
    ClockKind,
    ClockMessage,
    CommandReply,
    DekfMessage,
    GammaMessage,
    Header,
    Message,
    MessageT,
    MessageType,
    PoseMessage,
    RangesMessage,
    StatusMessage,
    TruthMessage,
)

__all__ = [
    "COMMANDS",
    "KEY_KINDS",
    "MAGIC",
    "MAX_RANGE_M",
    "MAX_STATUS_BYTES",
    "MAX_TARGETS",
    "MAX_VEHICLES",
    "PD_RELATIVE_TOLERANCE",
    "SIMULATOR_SENDER",
    "WIRE_REASONS",
    "WIRE_VERSION",
    "ClockKind",
    "ClockMessage",
    "CommandReply",
    "DekfMessage",
    "GammaMessage",
    "Header",
    "KeyInfo",
    "Message",
    "MessageType",
    "PoseMessage",
    "RangesMessage",
    "StatusMessage",
    "TruthMessage",
    "WireError",
    "check_step_window",
    "decode",
    "decode_command",
    "decode_reply",
    "decode_sample",
    "encode",
    "encode_clock",
    "encode_command",
    "encode_dekf",
    "encode_gamma",
    "encode_pose",
    "encode_ranges",
    "encode_reply",
    "encode_status",
    "encode_truth",
    "fleet_id",
    "key_alive",
    "key_alive_all",
    "key_all",
    "key_clock",
    "key_clock_uav",
    "key_cmd",
    "key_dekf",
    "key_gamma",
    "key_pose",
    "key_ranges",
    "key_status",
    "key_truth",
    "parse_key",
    "peek_header",
    "sysid_from_key",
    "validate_fleet",
]

# Names importers and tests have used since the codec lived in this one module.
_HEADER = HEADER_STRUCT
_SHORT_HEADER = SHORT_HEADER_STRUCT
_TYPE_OF = TYPE_OF


# ----------------------------------------------------------------------------------------------
# encoding


def encode(message: Message, fleet: str) -> bytes:
    """Encode any message of :data:`Message` for ``fleet``.

    Raises
    ------
    ValueError
        If ``fleet`` is not a valid fleet name; :class:`WireError` ("json") for a status body
        that is not JSON-serialisable or too large.
    """
    return encode_message(message, fleet)


def encode_dekf(message: DekfMessage, fleet: str) -> bytes:
    """Encode a :class:`DekfMessage` (see :func:`encode`)."""
    return encode(message, fleet)


def encode_gamma(message: GammaMessage, fleet: str) -> bytes:
    """Encode a :class:`GammaMessage` (see :func:`encode`)."""
    return encode(message, fleet)


def encode_pose(message: PoseMessage, fleet: str) -> bytes:
    """Encode a :class:`PoseMessage` (see :func:`encode`)."""
    return encode(message, fleet)


def encode_ranges(message: RangesMessage, fleet: str) -> bytes:
    """Encode a :class:`RangesMessage` (see :func:`encode`)."""
    return encode(message, fleet)


def encode_truth(message: TruthMessage, fleet: str) -> bytes:
    """Encode a :class:`TruthMessage` (see :func:`encode`)."""
    return encode(message, fleet)


def encode_clock(message: ClockMessage, fleet: str) -> bytes:
    """Encode a :class:`ClockMessage` (see :func:`encode`)."""
    return encode(message, fleet)


def encode_status(message: StatusMessage, fleet: str) -> bytes:
    """Encode a :class:`StatusMessage` (see :func:`encode`)."""
    return encode(message, fleet)


@overload
def decode(
    payload: bytes | bytearray | memoryview,
    *,
    fleet: str,
    expected_sender: int | None = None,
    expected_type: type[MessageT],
) -> MessageT: ...
@overload
def decode(
    payload: bytes | bytearray | memoryview,
    *,
    fleet: str,
    expected_sender: int | None = None,
    expected_type: None = None,
) -> Message: ...
def decode(
    payload: bytes | bytearray | memoryview,
    *,
    fleet: str,
    expected_sender: int | None = None,
    expected_type: type[Any] | None = None,
) -> Message:
    """Decode and validate one payload.

    Parameters
    ----------
    payload : bytes
        The received bytes.
    fleet : str
        This process's fleet; another fleet's payload is rejected ("fleet").
    expected_sender : int, optional
        The sysid named by the key the payload arrived on ("sender" if it differs).
    expected_type : type, optional
        The message class the key carries ("type" if it differs); also narrows the return type.

    Raises
    ------
    WireError
        For every invalid payload, and nothing else for any byte string. ValueError (not
        WireError) for an invalid ``fleet`` argument, a programming error.
    """
    expected_fleet = fleet_id(fleet)
    try:
        data = bytes(payload)
    except TypeError as exc:
        raise WireError("type", "payload is not bytes") from exc
    header = peek_header(data)
    if header.fleet_id != expected_fleet:
        raise WireError("fleet", "payload belongs to another fleet")
    if expected_type is not None and _TYPE_OF.get(expected_type) is not header.message_type:
        raise WireError(
            "type", f"got {header.message_type.name}, expected {expected_type.__name__}"
        )
    if expected_sender is not None and header.sender != expected_sender:
        raise WireError(
            "sender", f"sender {header.sender} does not match key sysid {expected_sender}"
        )
    try:
        return decode_message(data, header)
    except WireError:
        raise
    except (ValueError, TypeError, OverflowError, IndexError, struct.error) as exc:
        # Belt and braces: a decoder bug must still be a dropped message, not a crash.
        raise WireError("value", f"undecodable payload ({type(exc).__name__})") from exc


@overload
def decode_sample(
    key: str, payload: bytes | bytearray | memoryview, *, fleet: str, expected_type: type[MessageT]
) -> MessageT: ...
@overload
def decode_sample(
    key: str,
    payload: bytes | bytearray | memoryview,
    *,
    fleet: str,
    expected_type: None = None,
) -> Message: ...
def decode_sample(
    key: str,
    payload: bytes | bytearray | memoryview,
    *,
    fleet: str,
    expected_type: type[Any] | None = None,
) -> Message:
    """Decode a payload received on ``key``: the key's fleet and sysid must match the payload.

    Raises :class:`WireError` ("fleet" if the key is not under ``fleet``, "sender" if the key
    names a vehicle other than the payload's sender, and every reason of :func:`decode`).
    """
    info = parse_key(key)
    if info is None or info.fleet != validate_fleet(fleet):
        raise WireError("fleet", f"key {key!r} is not under fleet {fleet!r}")
    return decode(payload, fleet=fleet, expected_sender=info.sysid, expected_type=expected_type)


def check_step_window(msg_k: int, current_k: int, window: int) -> None:
    """Raise :class:`WireError` ("window") unless ``|msg_k − current_k| <= window``."""
    if window < 0:
        raise ValueError(f"window={window} must be >= 0")
    if abs(msg_k - current_k) > window:
        raise WireError("window", f"step {msg_k} is outside {current_k} ± {window}")


# ----------------------------------------------------------------------------------------------
# commands on the …/cmd queryable


def _payload_bytes(payload: bytes | bytearray | memoryview) -> bytes:
    try:
        return bytes(payload)
    except TypeError as exc:
        raise WireError("type", "payload is not bytes") from exc


def encode_command(command: str) -> bytes:
    """Encode one of :data:`COMMANDS` (``"track start"``, ``"track stop"``)."""
    if command not in COMMANDS:
        raise WireError("value", f"unknown command {command!r}; known: {', '.join(COMMANDS)}")
    body = encode_body(LAYOUTS["COMMAND"], SimpleNamespace(command=command))
    return pack_short_header(MessageType.COMMAND) + body


def decode_command(payload: bytes | bytearray | memoryview) -> str:
    """Decode a command; raise :class:`WireError` (nothing else) unless it is a known one."""
    data = _payload_bytes(payload)
    check_short_header(data, MessageType.COMMAND)
    command: str = decode_body(LAYOUTS["COMMAND"], data, SHORT_HEADER_STRUCT.size)["command"]
    return command


def encode_reply(accepted: bool, reason: str) -> bytes:
    """Encode the reply to a command (``reason`` says why, e.g. "no unix time")."""
    reply = CommandReply(accepted=accepted, reason=reason)
    return pack_short_header(MessageType.REPLY) + encode_body(LAYOUTS["REPLY"], reply)


def decode_reply(payload: bytes | bytearray | memoryview) -> CommandReply:
    """Decode a command reply; raise :class:`WireError` (nothing else) if invalid."""
    data = _payload_bytes(payload)
    check_short_header(data, MessageType.REPLY)
    values = decode_body(LAYOUTS["REPLY"], data, SHORT_HEADER_STRUCT.size)
    return CommandReply(accepted=bool(values["accepted"]), reason=values["reason"])
