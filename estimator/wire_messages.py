"""The wire messages: one frozen dataclass per payload kind, validated when constructed.

:class:`DekfMessage`, :class:`GammaMessage`, :class:`PoseMessage`, :class:`RangesMessage`,
:class:`TruthMessage`, :class:`ClockMessage`, :class:`StatusMessage` (the common-header
payloads) and :class:`CommandReply`; the :class:`MessageType` codes and :class:`ClockKind`.
A constructor raises :class:`~estimator.wire_checks.WireError` for any invalid field. Their byte
layouts are in the protocol schema (:mod:`estimator.wire_layout`), the codec in
:mod:`estimator.wire_codec`.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, TypeVar

import numpy as np

from estimator.core.types import FloatArray, IntArray
from estimator.wire_checks import (
    I64_MAX,
    I64_MIN,
    STATE_SIZES,
    U16_MAX,
    U32_MAX,
    WireError,
    check_information_matrix,
    float_array,
    float_field,
    id_array,
    int_field,
)
from estimator.wire_layout import (
    MAX_RANGE_M,
    MAX_REASON_BYTES,
    MAX_TARGETS,
    MAX_VEHICLES,
    SIMULATOR_SENDER,
)

COMMANDS: Final = ("track start", "track stop")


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
    object.__setattr__(self, "sender", int_field("sender", sender, 0, U16_MAX))
    object.__setattr__(self, "k", int_field("k", k, I64_MIN, I64_MAX))
    object.__setattr__(self, "t_s", float_field("t_s", t_s))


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
        object.__setattr__(self, "degree", int_field("degree", self.degree, 0, U16_MAX))
        ids = id_array("target_ids", self.target_ids, U32_MAX, max_count=MAX_TARGETS)
        m = ids.shape[0]
        vector = float_array("information_vector", self.information_vector, (m, None))
        n = vector.shape[1]
        if n not in STATE_SIZES:
            raise WireError("shape", f"state size n={n} must be 4 or 6")
        matrix = float_array("information_matrix", self.information_matrix, (m, n, n))
        object.__setattr__(self, "target_ids", ids)
        object.__setattr__(self, "information_vector", vector)
        object.__setattr__(self, "information_matrix", check_information_matrix(matrix))

    @property
    def state_size(self) -> int:
        """n, the per-target state dimension (4 or 6)."""
        return int(self.information_vector.shape[1])


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class GammaMessage:
    """A tracker's path parameter for the consensus law (eq. 11–14), and whom it hears.

    ``live_sysids``: the companions the sender hears itself (its own sysid included). A
    receiver counts the union of its own and its peers' sets for its phase slot, so that two
    companions that cannot hear each other but share a neighbour still take different slots.
    """

    sender: int
    k: int
    t_s: float
    gamma_rad: float
    gamma_rate_rad_s: float
    slot_rad: float
    live_sysids: IntArray = ()  # type: ignore[assignment]  # validated into an array

    def __post_init__(self) -> None:
        _common(self, self.sender, self.k, self.t_s)
        for name in ("gamma_rad", "gamma_rate_rad_s", "slot_rad"):
            object.__setattr__(self, name, float_field(name, getattr(self, name)))
        sysids = id_array("live_sysids", self.live_sysids, U16_MAX, max_count=MAX_VEHICLES)
        object.__setattr__(self, "live_sysids", sysids)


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
            object.__setattr__(self, name, float_array(name, getattr(self, name), (3,)))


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
        ids = id_array("target_ids", self.target_ids, U32_MAX, max_count=MAX_TARGETS)
        ranges = float_array("range_m", self.range_m, (ids.shape[0],))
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
        ids = id_array("target_ids", self.target_ids, U32_MAX, max_count=MAX_TARGETS)
        m = ids.shape[0]
        sysids = id_array("vehicle_sysids", self.vehicle_sysids, U16_MAX, max_count=MAX_VEHICLES)
        n = sysids.shape[0]
        object.__setattr__(self, "target_ids", ids)
        object.__setattr__(self, "vehicle_sysids", sysids)
        for name, rows in (
            ("target_position_ned_m", m),
            ("target_velocity_ned_mps", m),
            ("vehicle_position_ned_m", n),
            ("vehicle_attitude_rad", n),
        ):
            object.__setattr__(self, name, float_array(name, getattr(self, name), (rows, 3)))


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
        kind = int_field("kind", self.kind, 0, 255)
        if kind not in ClockKind._value2member_map_:
            raise WireError("value", f"clock kind {kind} unknown")
        object.__setattr__(self, "kind", ClockKind(kind))
        object.__setattr__(
            self,
            "setpoint_sequence",
            int_field("setpoint_sequence", self.setpoint_sequence, 0, U16_MAX),
        )
        epoch = float_field("epoch_unix_s", self.epoch_unix_s)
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

TYPE_OF: Final[dict[type, MessageType]] = {
    DekfMessage: MessageType.DEKF,
    GammaMessage: MessageType.GAMMA,
    PoseMessage: MessageType.POSE,
    RangesMessage: MessageType.RANGES,
    TruthMessage: MessageType.TRUTH,
    ClockMessage: MessageType.CLOCK,
    StatusMessage: MessageType.STATUS,
}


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


#: Integer fields whose codes the schema names (``enum_names``), by "<class>.<attribute>".
WIRE_ENUMS: Final[Mapping[str, type[enum.IntEnum]]] = {"ClockMessage.kind": ClockKind}
