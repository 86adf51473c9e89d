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
"""

from __future__ import annotations

import enum
import json
import math
import re
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, Literal, TypeVar, overload

import numpy as np
import numpy.typing as npt

from estimator.core.types import FloatArray, IntArray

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

MAGIC: Final = b"HW"
WIRE_VERSION: Final = 1
MAX_TARGETS: Final = 64
#: Largest range a RANGES message may carry [m] (10,000 km).
MAX_RANGE_M: Final = 1.0e7
MAX_VEHICLES: Final = 1024
MAX_STATUS_BYTES: Final = 60_000
MAX_REASON_BYTES: Final = 1024
SIMULATOR_SENDER: Final = 0
#: Ω̃ is rejected unless λ_min > PD_RELATIVE_TOLERANCE · λ_max (a few hundred ε: numerically
#: singular information cannot be inverted by the receiver, so it is not positive definite).
PD_RELATIVE_TOLERANCE: Final = 1e-13
#: Relative asymmetry tolerated in a constructed Ω̃ (the wire carries the upper triangle only).
SYMMETRY_RELATIVE_TOLERANCE: Final = 1e-9
COMMANDS: Final = ("track start", "track stop")

WireReason = Literal[
    "magic",
    "version",
    "type",
    "fleet",
    "sender",
    "length",
    "shape",
    "value",
    "nonfinite",
    "not_symmetric",
    "not_pd",
    "duplicate",
    "json",
    "window",
]
WIRE_REASONS: Final[tuple[WireReason, ...]] = (
    "magic",
    "version",
    "type",
    "fleet",
    "sender",
    "length",
    "shape",
    "value",
    "nonfinite",
    "not_symmetric",
    "not_pd",
    "duplicate",
    "json",
    "window",
)


class WireError(ValueError):
    """A payload or a message field is invalid; ``reason`` is a short counter key."""

    def __init__(self, reason: WireReason, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason: WireReason = reason
        self.detail = detail


class MessageType(enum.IntEnum):
    """The ``type`` byte of the header."""

    DEKF = 1
    GAMMA = 2
    POSE = 3
    RANGES = 4
    TRUTH = 5
    CLOCK = 6
    STATUS = 7
    COMMAND = 8
    REPLY = 9


class ClockKind(enum.IntEnum):
    """Lockstep handshake kinds on ``…/clock`` (docs/design.md §2)."""

    STEP = 1  # simulator: step k starts at fleet time t
    ACK = 2  # companion <sender>: step k done, setpoint with MAVLink seq sent
    EPOCH = 3  # the fleet epoch (Unix seconds)


_HEADER: Final = struct.Struct("<2sBBIHqd")
_SHORT_HEADER: Final = struct.Struct("<2sBB")
_U8: Final = struct.Struct("<B")
_U16: Final = struct.Struct("<H")
_U32: Final = struct.Struct("<I")
_DEKF_COUNTS: Final = struct.Struct("<HHB")
_TRUTH_COUNTS: Final = struct.Struct("<HH")
_GAMMA_BODY: Final = struct.Struct("<3d")
_POSE_BODY: Final = struct.Struct("<9d")
_CLOCK_BODY: Final = struct.Struct("<BHd")
_REPLY_BODY: Final = struct.Struct("<BH")
_F8: Final = np.dtype("<f8")
_U4: Final = np.dtype("<u4")
_U2: Final = np.dtype("<u2")
_I64_MIN: Final = -(2**63)
_I64_MAX: Final = 2**63 - 1
_U16_MAX: Final = 2**16 - 1
_U32_MAX: Final = 2**32 - 1
_STATE_SIZES: Final = (4, 6)


# ----------------------------------------------------------------------------------------------
# field validation helpers (construction and decode share them)


def _int_field(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise WireError("value", f"{name} must be an integer")
    result = int(value)
    if not lo <= result <= hi:
        raise WireError("value", f"{name}={result} outside [{lo}, {hi}]")
    return result


def _float_field(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise WireError("value", f"{name} must be a real number")
    result = float(value)
    if not math.isfinite(result):
        raise WireError("nonfinite", f"{name} is NaN or Inf")
    return result


def _frozen(array: npt.NDArray[Any]) -> npt.NDArray[Any]:
    array.setflags(write=False)
    return array


def _frozen_index(array: npt.NDArray[Any]) -> IntArray:
    return _frozen(np.asarray(array, dtype=np.intp))


_TRIU: Final[dict[int, tuple[IntArray, IntArray]]] = {
    n: (_frozen_index(rows), _frozen_index(cols))
    for n, (rows, cols) in ((n, np.triu_indices(n)) for n in _STATE_SIZES)
}
_M = TypeVar("_M")


def _float_array(name: str, value: object, shape: tuple[int | None, ...]) -> FloatArray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError("value", f"{name} is not a float array") from exc
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
    ):
        raise WireError("shape", f"{name} has shape {array.shape}, expected {shape}")
    if not np.all(np.isfinite(array)):
        raise WireError("nonfinite", f"{name} contains NaN or Inf")
    return _frozen(array)


def _id_array(name: str, value: object, hi: int, *, max_count: int) -> IntArray:
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise WireError("shape", f"{name} must be a 1-D integer array") from exc
    if array.size == 0:
        array = array.astype(np.int64).reshape(array.shape)
    if array.dtype.kind not in "iu" or array.ndim != 1:
        raise WireError("shape", f"{name} must be a 1-D integer array")
    if array.shape[0] > max_count:
        raise WireError("shape", f"{name} has {array.shape[0]} entries, at most {max_count}")
    if array.size and (int(array.min()) < 0 or int(array.max()) > hi):
        raise WireError("value", f"{name} outside [0, {hi}]")
    return _frozen(_unique_ids(name, array.astype(np.int64)))  # a copy


def _triu(n: int) -> tuple[IntArray, IntArray]:
    """Row and column indices of the upper triangle (``np.triu_indices(n)`` order)."""
    return _TRIU[n]


def _check_information_matrix(
    information_matrix: FloatArray, *, symmetric: bool = False
) -> FloatArray:
    """Return Ω̃ made exactly symmetric from its upper triangle; raise unless PD.

    ``symmetric=True`` (the decoder, which built Ω̃ from the upper triangle) skips the symmetry
    check and the copy. The entries must already be finite and n in :data:`_STATE_SIZES`.
    """
    if information_matrix.shape[0] == 0:
        return information_matrix
    rows, cols = _triu(information_matrix.shape[-1])
    upper = information_matrix[:, rows, cols]
    # Scale each target's Ω̃ into [-1, 1]: no overflow, eigenvalue ratios unchanged.
    scale = np.abs(upper).max(axis=1)
    if not scale.all():
        raise WireError("not_pd", "information_matrix is zero for a target")
    if symmetric:
        matrix = information_matrix
    else:
        lower = information_matrix[:, cols, rows]
        if (np.abs(upper - lower) > SYMMETRY_RELATIVE_TOLERANCE * scale[:, None]).any():
            raise WireError("not_symmetric", "information_matrix is not symmetric")
        matrix = np.empty_like(information_matrix)
        matrix[:, rows, cols] = upper
        matrix[:, cols, rows] = upper
    scaled = matrix / scale[:, None, None]
    # Fast sufficient test: entries in [-1, 1] give λ_max ≤ n, so a Cholesky factor of
    # scaled − n·tol·I proves λ_min > tol·λ_max. Only if it fails are the eigenvalues needed.
    n = matrix.shape[-1]
    try:
        np.linalg.cholesky(scaled - (n * PD_RELATIVE_TOLERANCE) * np.eye(n))
    except np.linalg.LinAlgError:
        pass
    else:
        return _frozen(matrix)
    try:
        eigenvalues = np.linalg.eigvalsh(scaled)
    except np.linalg.LinAlgError as exc:
        raise WireError("not_pd", "information_matrix eigen decomposition failed") from exc
    if (
        not np.isfinite(eigenvalues).all()
        or (eigenvalues[:, 0] <= PD_RELATIVE_TOLERANCE * np.abs(eigenvalues[:, -1])).any()
    ):
        raise WireError("not_pd", "information_matrix is not positive definite")
    return _frozen(matrix)


def _unique_ids(name: str, ids: IntArray) -> IntArray:
    if len(set(ids.tolist())) != ids.shape[0]:
        raise WireError("duplicate", f"{name} has duplicate entries")
    return ids


def _assembled(cls: type[_M], **fields: object) -> _M:
    """An instance of a frozen message class from fields the decoder has already validated.

    The decoder checks what its wire layout cannot guarantee (finite values, unique ids, Ω̃
    positive definite) and skips ``__post_init__``, which re-checks types and ranges the layout
    fixes (u16 sender, u32 ids …). ``tests/property`` checks that every decoded message passes
    the constructor's checks too.
    """
    obj = object.__new__(cls)
    for name, value in fields.items():
        object.__setattr__(obj, name, value)
    return obj


_FLEET_RE: Final = re.compile(r"[A-Za-z0-9_-]{1,32}")


def validate_fleet(fleet: str) -> str:
    """Return ``fleet`` if it is 1–32 characters of ``[A-Za-z0-9_-]``, else raise ValueError."""
    if not isinstance(fleet, str) or _FLEET_RE.fullmatch(fleet) is None:
        raise ValueError(f"fleet name {fleet!r} must be 1-32 characters of [A-Za-z0-9_-]")
    return fleet


def fleet_id(fleet: str) -> int:
    """The u32 fleet id carried in every header: ``zlib.crc32`` of the ASCII fleet name."""
    return zlib.crc32(validate_fleet(fleet).encode("ascii"))


# ----------------------------------------------------------------------------------------------
# messages


@dataclass(frozen=True, slots=True, kw_only=True)
class Header:
    """The common header of a payload, as read by :func:`peek_header`."""

    version: int
    message_type: MessageType
    fleet_id: int
    sender: int
    k: int
    t_s: float


def _common(self: object, sender: object, k: object, t_s: object) -> None:
    object.__setattr__(self, "sender", _int_field("sender", sender, 0, _U16_MAX))
    object.__setattr__(self, "k", _int_field("k", k, _I64_MIN, _I64_MAX))
    object.__setattr__(self, "t_s", _float_field("t_s", t_s))


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class DekfMessage:
    """One tracker's DEKF contribution at step k (Algorithm 1, lines 9–12).

    Attributes
    ----------
    sender : int
        Sysid of the tracker.
    k, t_s : int, float
        Filter step and fleet time [s].
    degree : int
        Number of live neighbours of the sender (for the Metropolis weights).
    target_ids : (M,) int64
        Target ids, unique.
    information_vector : (M, n) float64
        z̃ per target, n = 4 (planar) or 6 (paper model).
    information_matrix : (M, n, n) float64
        Ω̃ per target, symmetric positive definite; only the upper triangle travels.
    """

    sender: int
    k: int
    t_s: float
    degree: int
    target_ids: IntArray
    information_vector: FloatArray
    information_matrix: FloatArray

    def __post_init__(self) -> None:
        _common(self, self.sender, self.k, self.t_s)
        object.__setattr__(self, "degree", _int_field("degree", self.degree, 0, _U16_MAX))
        ids = _id_array("target_ids", self.target_ids, _U32_MAX, max_count=MAX_TARGETS)
        m = ids.shape[0]
        vector = _float_array("information_vector", self.information_vector, (m, None))
        n = vector.shape[1]
        if n not in _STATE_SIZES:
            raise WireError("shape", f"state size n={n} must be 4 or 6")
        matrix = _float_array("information_matrix", self.information_matrix, (m, n, n))
        object.__setattr__(self, "target_ids", ids)
        object.__setattr__(self, "information_vector", vector)
        object.__setattr__(self, "information_matrix", _check_information_matrix(matrix))

    @property
    def state_size(self) -> int:
        """n, the per-target state dimension (4 or 6)."""
        return int(self.information_vector.shape[1])


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class GammaMessage:
    """A tracker's path parameter for the consensus law (eq. 11–14)."""

    sender: int
    k: int
    t_s: float
    gamma_rad: float
    gamma_rate_rad_s: float
    slot_rad: float

    def __post_init__(self) -> None:
        _common(self, self.sender, self.k, self.t_s)
        for name in ("gamma_rad", "gamma_rate_rad_s", "slot_rad"):
            object.__setattr__(self, name, _float_field(name, getattr(self, name)))


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class PoseMessage:
    """A vehicle's fleet-frame pose (NED, ZYX Euler angles)."""

    sender: int
    k: int
    t_s: float
    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    attitude_rad: FloatArray

    def __post_init__(self) -> None:
        _common(self, self.sender, self.k, self.t_s)
        for name in ("position_ned_m", "velocity_ned_mps", "attitude_rad"):
            object.__setattr__(self, name, _float_array(name, getattr(self, name), (3,)))


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class RangesMessage:
    """Range measurements (eq. 4) of the sensor on vehicle ``sender`` at sensing time ``t_s``.

    A missing measurement is simply absent; every range is finite, ≥ 0 and ≤ :data:`MAX_RANGE_M`
    (a larger value is no measurement of anything a UAV could see, and would overflow a filter).
    """

    sender: int
    k: int
    t_s: float
    target_ids: IntArray
    range_m: FloatArray

    def __post_init__(self) -> None:
        _common(self, self.sender, self.k, self.t_s)
        ids = _id_array("target_ids", self.target_ids, _U32_MAX, max_count=MAX_TARGETS)
        ranges = _float_array("range_m", self.range_m, (ids.shape[0],))
        if np.any(ranges < 0.0) or np.any(ranges > MAX_RANGE_M):
            raise WireError("value", f"range_m must be in [0, {MAX_RANGE_M:g}] m")
        object.__setattr__(self, "target_ids", ids)
        object.__setattr__(self, "range_m", ranges)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TruthMessage:
    """Simulator ground truth (metrics only; a companion never reads it)."""

    k: int
    t_s: float
    target_ids: IntArray
    target_position_ned_m: FloatArray
    target_velocity_ned_mps: FloatArray
    vehicle_sysids: IntArray
    vehicle_position_ned_m: FloatArray
    vehicle_attitude_rad: FloatArray
    sender: int = SIMULATOR_SENDER

    def __post_init__(self) -> None:
        _common(self, self.sender, self.k, self.t_s)
        ids = _id_array("target_ids", self.target_ids, _U32_MAX, max_count=MAX_TARGETS)
        m = ids.shape[0]
        sysids = _id_array("vehicle_sysids", self.vehicle_sysids, _U16_MAX, max_count=MAX_VEHICLES)
        n = sysids.shape[0]
        object.__setattr__(self, "target_ids", ids)
        object.__setattr__(self, "vehicle_sysids", sysids)
        for name, rows in (
            ("target_position_ned_m", m),
            ("target_velocity_ned_mps", m),
            ("vehicle_position_ned_m", n),
            ("vehicle_attitude_rad", n),
        ):
            object.__setattr__(self, name, _float_array(name, getattr(self, name), (rows, 3)))


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ClockMessage:
    """Lockstep handshake and fleet epoch on ``…/clock`` (docs/design.md §2).

    STEP: the simulator (sender 0) starts step k at fleet time t_s. ACK: companion ``sender``
    finished step k and sent its setpoint with MAVLink sequence ``setpoint_sequence``. EPOCH:
    the fleet epoch ``epoch_unix_s`` (fleet time = Unix time − epoch).
    """

    kind: ClockKind
    sender: int
    k: int
    t_s: float
    setpoint_sequence: int = 0
    epoch_unix_s: float = 0.0

    def __post_init__(self) -> None:
        _common(self, self.sender, self.k, self.t_s)
        kind = _int_field("kind", self.kind, 0, 255)
        if kind not in ClockKind._value2member_map_:
            raise WireError("value", f"clock kind {kind} unknown")
        object.__setattr__(self, "kind", ClockKind(kind))
        object.__setattr__(
            self,
            "setpoint_sequence",
            _int_field("setpoint_sequence", self.setpoint_sequence, 0, _U16_MAX),
        )
        epoch = _float_field("epoch_unix_s", self.epoch_unix_s)
        if epoch < 0.0:
            raise WireError("value", "epoch_unix_s must be >= 0")
        object.__setattr__(self, "epoch_unix_s", epoch)

    @property
    def from_simulator(self) -> bool:
        """Sent by the simulator (sender :data:`SIMULATOR_SENDER`): only its STEPs pace a fleet."""
        return self.sender == SIMULATOR_SENDER


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class StatusMessage:
    """Free-form companion status for the ground station; ``body`` is a JSON object.

    :func:`decode` admits only numbers that are finite float64s ("nonfinite" otherwise:
    ``1e999``, an integer beyond ±1.8e308); NaN/Infinity literals are no JSON ("json").
    """

    sender: int
    k: int
    t_s: float
    body: Mapping[str, Any]

    def __post_init__(self) -> None:
        _common(self, self.sender, self.k, self.t_s)
        if not isinstance(self.body, Mapping) or not all(isinstance(key, str) for key in self.body):
            raise WireError("json", "status body must be a mapping with string keys")


Message = (
    DekfMessage
    | GammaMessage
    | PoseMessage
    | RangesMessage
    | TruthMessage
    | ClockMessage
    | StatusMessage
)
MessageT = TypeVar(
    "MessageT",
    DekfMessage,
    GammaMessage,
    PoseMessage,
    RangesMessage,
    TruthMessage,
    ClockMessage,
    StatusMessage,
)

_TYPE_OF: Final[dict[type, MessageType]] = {
    DekfMessage: MessageType.DEKF,
    GammaMessage: MessageType.GAMMA,
    PoseMessage: MessageType.POSE,
    RangesMessage: MessageType.RANGES,
    TruthMessage: MessageType.TRUTH,
    ClockMessage: MessageType.CLOCK,
    StatusMessage: MessageType.STATUS,
}


# ----------------------------------------------------------------------------------------------
# encoding


def _header(message_type: MessageType, fleet: str, sender: int, k: int, t_s: float) -> bytes:
    return _HEADER.pack(MAGIC, WIRE_VERSION, message_type, fleet_id(fleet), sender, k, t_s)


def _f8(array: FloatArray) -> bytes:
    return np.ascontiguousarray(array, dtype=_F8).tobytes()


def _json_default(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def encode(message: Message, fleet: str) -> bytes:
    """Encode any message of :data:`Message` for ``fleet``.

    Raises
    ------
    ValueError
        If ``fleet`` is not a valid fleet name; :class:`WireError` ("json") for a status body
        that is not JSON-serialisable or too large.
    """
    if isinstance(message, DekfMessage):
        m, n = message.information_vector.shape
        rows, cols = _triu(n)
        body = b"".join(
            (
                _DEKF_COUNTS.pack(message.degree, m, n),
                np.ascontiguousarray(message.target_ids, dtype=_U4).tobytes(),
                _f8(message.information_vector),
                _f8(message.information_matrix[:, rows, cols]),
            )
        )
    elif isinstance(message, GammaMessage):
        body = _GAMMA_BODY.pack(message.gamma_rad, message.gamma_rate_rad_s, message.slot_rad)
    elif isinstance(message, PoseMessage):
        body = _f8(
            np.concatenate((message.position_ned_m, message.velocity_ned_mps, message.attitude_rad))
        )
    elif isinstance(message, RangesMessage):
        body = b"".join(
            (
                _U16.pack(message.target_ids.shape[0]),
                np.ascontiguousarray(message.target_ids, dtype=_U4).tobytes(),
                _f8(message.range_m),
            )
        )
    elif isinstance(message, TruthMessage):
        body = b"".join(
            (
                _TRUTH_COUNTS.pack(message.target_ids.shape[0], message.vehicle_sysids.shape[0]),
                np.ascontiguousarray(message.target_ids, dtype=_U4).tobytes(),
                _f8(message.target_position_ned_m),
                _f8(message.target_velocity_ned_mps),
                np.ascontiguousarray(message.vehicle_sysids, dtype=_U2).tobytes(),
                _f8(message.vehicle_position_ned_m),
                _f8(message.vehicle_attitude_rad),
            )
        )
    elif isinstance(message, ClockMessage):
        body = _CLOCK_BODY.pack(message.kind, message.setpoint_sequence, message.epoch_unix_s)
    elif isinstance(message, StatusMessage):
        try:
            text = json.dumps(
                dict(message.body),
                allow_nan=False,
                ensure_ascii=False,
                separators=(",", ":"),
                default=_json_default,
            ).encode("utf-8")
        except (TypeError, ValueError, RecursionError) as exc:
            raise WireError("json", f"status body is not JSON-serialisable: {exc}") from exc
        if len(text) > MAX_STATUS_BYTES:
            raise WireError("length", f"status body {len(text)} bytes > {MAX_STATUS_BYTES}")
        body = _U32.pack(len(text)) + text
    else:
        raise TypeError(f"cannot encode {type(message).__name__}")
    header = _header(_TYPE_OF[type(message)], fleet, message.sender, message.k, message.t_s)
    return header + body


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


# ----------------------------------------------------------------------------------------------
# decoding


class _Reader:
    """Sequential reader over a payload whose total length has been checked."""

    __slots__ = ("offset", "payload")

    def __init__(self, payload: bytes, offset: int) -> None:
        self.payload = payload
        self.offset = offset

    def unpack(self, layout: struct.Struct) -> tuple[Any, ...]:
        values = layout.unpack_from(self.payload, self.offset)
        self.offset += layout.size
        return values

    def array(self, dtype: np.dtype[Any], count: int) -> npt.NDArray[Any]:
        values = np.frombuffer(self.payload, dtype=dtype, count=count, offset=self.offset)
        self.offset += count * dtype.itemsize
        return values


def _expect_length(payload: bytes, expected: int) -> None:
    if len(payload) != expected:
        raise WireError("length", f"payload is {len(payload)} bytes, expected {expected}")


def _need(payload: bytes, minimum: int) -> None:
    if len(payload) < minimum:
        raise WireError("length", f"payload is {len(payload)} bytes, needs at least {minimum}")


def peek_header(payload: bytes | bytearray | memoryview) -> Header:
    """Read and check the common header (magic, version, type); raise :class:`WireError`."""
    data = bytes(payload)
    _need(data, _HEADER.size)
    magic, version, type_code, fleet_code, sender, k, t_s = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError("magic", "not a Hullwatch payload")
    if version != WIRE_VERSION:
        raise WireError("version", f"wire version {version}, this build speaks {WIRE_VERSION}")
    if type_code not in MessageType._value2member_map_ or type_code >= MessageType.COMMAND:
        raise WireError("type", f"message type {type_code} unknown")
    if not math.isfinite(t_s):
        raise WireError("nonfinite", "t_s is NaN or Inf")
    return Header(
        version=version,
        message_type=MessageType(type_code),
        fleet_id=fleet_code,
        sender=sender,
        k=k,
        t_s=t_s,
    )


def _decode_body(data: bytes, header: Header) -> Message:
    reader = _Reader(data, _HEADER.size)
    common: dict[str, Any] = {"sender": header.sender, "k": header.k, "t_s": header.t_s}
    kind = header.message_type
    if kind is MessageType.DEKF:
        _need(data, _HEADER.size + _DEKF_COUNTS.size)
        degree, m, n = reader.unpack(_DEKF_COUNTS)
        if n not in _STATE_SIZES or m > MAX_TARGETS:
            raise WireError("shape", f"DEKF with M={m}, n={n}")
        upper = n * (n + 1) // 2
        _expect_length(data, reader.offset + m * (4 + 8 * n + 8 * upper))
        ids = _unique_ids("target_ids", reader.array(_U4, m).astype(np.int64))
        floats = reader.array(_F8, m * (n + upper))
        if not np.isfinite(floats).all():
            raise WireError("nonfinite", "information vector or matrix contains NaN or Inf")
        vector = floats[: m * n].reshape(m, n).copy()
        packed = floats[m * n :].reshape(m, upper)
        matrix = np.empty((m, n, n))
        rows, cols = _triu(n)
        matrix[:, rows, cols] = packed
        matrix[:, cols, rows] = packed
        return _assembled(
            DekfMessage,
            **common,
            degree=degree,
            target_ids=_frozen(ids),
            information_vector=_frozen(vector),
            information_matrix=_check_information_matrix(matrix, symmetric=True),
        )
    if kind is MessageType.GAMMA:
        _expect_length(data, _HEADER.size + _GAMMA_BODY.size)
        gamma, rate, slot = reader.unpack(_GAMMA_BODY)
        if not (math.isfinite(gamma) and math.isfinite(rate) and math.isfinite(slot)):
            raise WireError("nonfinite", "gamma message contains NaN or Inf")
        return _assembled(
            GammaMessage, **common, gamma_rad=gamma, gamma_rate_rad_s=rate, slot_rad=slot
        )
    if kind is MessageType.POSE:
        _expect_length(data, _HEADER.size + _POSE_BODY.size)
        values = reader.array(_F8, 9)
        if not np.isfinite(values).all():
            raise WireError("nonfinite", "pose contains NaN or Inf")
        values = values.copy()
        return _assembled(
            PoseMessage,
            **common,
            position_ned_m=_frozen(values[0:3]),
            velocity_ned_mps=_frozen(values[3:6]),
            attitude_rad=_frozen(values[6:9]),
        )
    if kind is MessageType.RANGES:
        _need(data, _HEADER.size + _U16.size)
        (m,) = reader.unpack(_U16)
        if m > MAX_TARGETS:
            raise WireError("shape", f"{m} ranges > {MAX_TARGETS}")
        _expect_length(data, reader.offset + m * (4 + 8))
        return RangesMessage(
            **common, target_ids=reader.array(_U4, m), range_m=reader.array(_F8, m)
        )
    if kind is MessageType.TRUTH:
        _need(data, _HEADER.size + _TRUTH_COUNTS.size)
        m, n = reader.unpack(_TRUTH_COUNTS)
        if m > MAX_TARGETS or n > MAX_VEHICLES:
            raise WireError("shape", f"truth with {m} targets, {n} vehicles")
        _expect_length(data, reader.offset + m * (4 + 48) + n * (2 + 48))
        return TruthMessage(
            **common,
            target_ids=reader.array(_U4, m),
            target_position_ned_m=reader.array(_F8, 3 * m).reshape(m, 3),
            target_velocity_ned_mps=reader.array(_F8, 3 * m).reshape(m, 3),
            vehicle_sysids=reader.array(_U2, n),
            vehicle_position_ned_m=reader.array(_F8, 3 * n).reshape(n, 3),
            vehicle_attitude_rad=reader.array(_F8, 3 * n).reshape(n, 3),
        )
    if kind is MessageType.CLOCK:
        _expect_length(data, _HEADER.size + _CLOCK_BODY.size)
        clock_kind, sequence, epoch = reader.unpack(_CLOCK_BODY)
        return ClockMessage(
            **common, kind=clock_kind, setpoint_sequence=sequence, epoch_unix_s=epoch
        )
    # STATUS (peek_header admits no other type)
    _need(data, _HEADER.size + _U32.size)
    (size,) = reader.unpack(_U32)
    if size > MAX_STATUS_BYTES:
        raise WireError("length", f"status body {size} bytes > {MAX_STATUS_BYTES}")
    _expect_length(data, reader.offset + size)
    body = _parse_json_object(data[reader.offset :])
    return StatusMessage(**common, body=body)


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not allowed")


class _NonFiniteNumberError(ValueError):
    """A JSON number that is no finite float64 (``1e999``, a 400-digit integer)."""


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _NonFiniteNumberError(text[:40])
    return value


def _finite_int(text: str) -> int:
    value = int(text)
    try:
        float(value)  # a reader's float() of it must not overflow
    except OverflowError as exc:
        raise _NonFiniteNumberError(text[:40]) from exc
    return value


def _parse_json_object(text: bytes) -> dict[str, Any]:
    try:
        body = json.loads(
            text.decode("utf-8"),
            parse_constant=_reject_constant,
            parse_float=_finite_float,
            parse_int=_finite_int,
        )
    except _NonFiniteNumberError as exc:
        raise WireError("nonfinite", f"status body has a number beyond float64: {exc}") from exc
    except (ValueError, RecursionError) as exc:
        raise WireError("json", "status body is not valid JSON") from exc
    if not isinstance(body, dict):
        raise WireError("json", "status body is not a JSON object")
    return body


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
        return _decode_body(data, header)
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


@dataclass(frozen=True, slots=True, kw_only=True)
class CommandReply:
    """A companion's answer to a command."""

    accepted: bool
    reason: str

    def __post_init__(self) -> None:
        if not isinstance(self.accepted, bool):
            raise WireError("value", "accepted must be a bool")
        if not isinstance(self.reason, str) or len(self.reason.encode("utf-8")) > MAX_REASON_BYTES:
            raise WireError("value", f"reason must be a str of at most {MAX_REASON_BYTES} bytes")


def _short_header(message_type: MessageType) -> bytes:
    return _SHORT_HEADER.pack(MAGIC, WIRE_VERSION, message_type)


def _check_short_header(data: bytes, message_type: MessageType) -> None:
    _need(data, _SHORT_HEADER.size)
    magic, version, type_code = _SHORT_HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError("magic", "not a Hullwatch payload")
    if version != WIRE_VERSION:
        raise WireError("version", f"wire version {version}, this build speaks {WIRE_VERSION}")
    if type_code != message_type:
        raise WireError("type", f"message type {type_code}, expected {message_type.name}")


def encode_command(command: str) -> bytes:
    """Encode one of :data:`COMMANDS` (``"track start"``, ``"track stop"``)."""
    if command not in COMMANDS:
        raise WireError("value", f"unknown command {command!r}; known: {', '.join(COMMANDS)}")
    text = command.encode("utf-8")
    return _short_header(MessageType.COMMAND) + _U8.pack(len(text)) + text


def decode_command(payload: bytes | bytearray | memoryview) -> str:
    """Decode a command; raise :class:`WireError` (nothing else) unless it is a known one."""
    try:
        data = bytes(payload)
    except TypeError as exc:
        raise WireError("type", "payload is not bytes") from exc
    _check_short_header(data, MessageType.COMMAND)
    _need(data, _SHORT_HEADER.size + 1)
    size = data[_SHORT_HEADER.size]
    _expect_length(data, _SHORT_HEADER.size + 1 + size)
    try:
        command = data[_SHORT_HEADER.size + 1 :].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise WireError("value", "command is not UTF-8") from exc
    if command not in COMMANDS:
        raise WireError("value", f"unknown command {command[:40]!r}")
    return command


def encode_reply(accepted: bool, reason: str) -> bytes:
    """Encode the reply to a command (``reason`` says why, e.g. "no unix time")."""
    reply = CommandReply(accepted=accepted, reason=reason)
    text = reply.reason.encode("utf-8")
    return (
        _short_header(MessageType.REPLY) + _REPLY_BODY.pack(int(reply.accepted), len(text)) + text
    )


def decode_reply(payload: bytes | bytearray | memoryview) -> CommandReply:
    """Decode a command reply; raise :class:`WireError` (nothing else) if invalid."""
    try:
        data = bytes(payload)
    except TypeError as exc:
        raise WireError("type", "payload is not bytes") from exc
    _check_short_header(data, MessageType.REPLY)
    _need(data, _SHORT_HEADER.size + _REPLY_BODY.size)
    accepted, size = _REPLY_BODY.unpack_from(data, _SHORT_HEADER.size)
    if accepted not in (0, 1):
        raise WireError("value", f"accepted byte {accepted}")
    if size > MAX_REASON_BYTES:
        raise WireError("length", f"reason {size} bytes > {MAX_REASON_BYTES}")
    start = _SHORT_HEADER.size + _REPLY_BODY.size
    _expect_length(data, start + size)
    try:
        reason = data[start:].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise WireError("value", "reason is not UTF-8") from exc
    return CommandReply(accepted=bool(accepted), reason=reason)


# ----------------------------------------------------------------------------------------------
# key expressions (docs/design.md §5)

KEY_PREFIX: Final = "hullwatch"
KeyKind = Literal["dekf", "gamma", "pose", "status", "ranges", "cmd", "clock"]
KEY_KINDS: Final[tuple[KeyKind, ...]] = (
    "dekf", "gamma", "pose", "status", "ranges", "cmd", "clock"
)  # fmt: skip


def _sysid(sysid: int) -> int:
    if isinstance(sysid, bool) or not isinstance(sysid, int | np.integer):
        raise ValueError(f"sysid {sysid!r} must be an integer")
    if not 1 <= int(sysid) <= _U16_MAX:
        raise ValueError(f"sysid {sysid} must be in [1, {_U16_MAX}]")
    return int(sysid)


def _uav_key(fleet: str, sysid: int, kind: KeyKind) -> str:
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/uav/{_sysid(sysid)}/{kind}"


def key_dekf(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/dekf``."""
    return _uav_key(fleet, sysid, "dekf")


def key_gamma(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/gamma``."""
    return _uav_key(fleet, sysid, "gamma")


def key_pose(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/pose``."""
    return _uav_key(fleet, sysid, "pose")


def key_status(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/status``."""
    return _uav_key(fleet, sysid, "status")


def key_ranges(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/ranges``."""
    return _uav_key(fleet, sysid, "ranges")


def key_cmd(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/cmd`` (a queryable)."""
    return _uav_key(fleet, sysid, "cmd")


def key_truth(fleet: str) -> str:
    """``hullwatch/<fleet>/truth``."""
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/truth"


def key_clock(fleet: str) -> str:
    """``hullwatch/<fleet>/clock``."""
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/clock"


def key_clock_uav(fleet: str, sysid: int) -> str:
    """A companion's own clock key: its lockstep ACKs and the epochs it announces.

    Only the simulator (sender 0) publishes on :func:`key_clock`; with one key per sender an
    access-control policy can let companions speak on the clock without letting them STEP.
    """
    return _uav_key(fleet, sysid, "clock")


def key_alive(fleet: str, sysid: int) -> str:
    """Liveliness token ``hullwatch/<fleet>/alive/uav/<sysid>``."""
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/alive/uav/{_sysid(sysid)}"


def key_all(fleet: str, kind: KeyKind) -> str:
    """Wildcard over all vehicles, e.g. ``hullwatch/<fleet>/uav/*/dekf``."""
    if kind not in KEY_KINDS:
        raise ValueError(f"key kind {kind!r} must be one of {', '.join(KEY_KINDS)}")
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/uav/*/{kind}"


def key_alive_all(fleet: str) -> str:
    """Wildcard over all liveliness tokens, ``hullwatch/<fleet>/alive/uav/*``."""
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/alive/uav/*"


@dataclass(frozen=True, slots=True, kw_only=True)
class KeyInfo:
    """A parsed Hullwatch key: ``kind`` is a :data:`KEY_KINDS` entry, "alive", "truth" or
    "clock"; ``sysid`` is None for fleet-wide keys."""

    fleet: str
    kind: str
    sysid: int | None


def _parse_sysid(text: str) -> int | None:
    if not text.isascii() or not text.isdigit() or str(int(text)) != text:
        return None
    value = int(text)
    return value if 1 <= value <= _U16_MAX else None


def parse_key(key: str) -> KeyInfo | None:
    """Parse a concrete Hullwatch key; None for anything else (never raises)."""
    if not isinstance(key, str):
        return None
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != KEY_PREFIX or _FLEET_RE.fullmatch(parts[1]) is None:
        return None
    fleet = parts[1]
    if len(parts) == 3 and parts[2] in ("truth", "clock"):
        return KeyInfo(fleet=fleet, kind=parts[2], sysid=None)
    if len(parts) == 5 and parts[2] == "uav" and parts[4] in KEY_KINDS:
        sysid = _parse_sysid(parts[3])
        return None if sysid is None else KeyInfo(fleet=fleet, kind=parts[4], sysid=sysid)
    if len(parts) == 5 and parts[2] == "alive" and parts[3] == "uav":
        sysid = _parse_sysid(parts[4])
        return None if sysid is None else KeyInfo(fleet=fleet, kind="alive", sysid=sysid)
    return None


def sysid_from_key(key: str) -> int | None:
    """The vehicle sysid a key names (``…/uav/<sysid>/…`` or ``…/alive/uav/<sysid>``), else None."""
    info = parse_key(key)
    return None if info is None else info.sysid
