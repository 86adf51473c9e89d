"""The one encoder and the one decoder of every payload body, driven by the schema's layouts.

:func:`encode_body` writes the fields of a :class:`~estimator.wire_layout.Layout` from a message
object (counts from the shapes of the arrays they size), :func:`decode_body` reads and checks
them back. The decoder checks what the schema states, in this order: each count (and any scalar
before it) as it is read; the exact payload length; the remaining scalars; then over the arrays,
uniqueness, finiteness, bounds, and Ω̃ positive definite for an upper-triangle field. Every
failure is a :class:`~estimator.wire_checks.WireError`. The common header is packed and peeked
here too. Pure: struct and numpy.
"""

from __future__ import annotations

import math
import operator
from typing import Any, Final, TypeVar

import numpy as np

from estimator.wire_checks import (
    WireError,
    check_information_matrix,
    frozen,
    parse_json_object,
    triu,
    unique_ids,
)
from estimator.wire_keys import fleet_id
from estimator.wire_layout import (
    HEADER_STRUCT,
    MAGIC,
    SHORT_HEADER_STRUCT,
    WIRE_VERSION,
    Field,
    Layout,
)
from estimator.wire_messages import Header, Message, MessageType
from estimator.wire_plan import (
    CLASS_OF_TYPE,
    PLAN_OF_CLASS,
    PLAN_OF_TYPE,
    PLANS,
    Geometry,
    Plan,
    cached_geometry,
)

_M = TypeVar("_M")


def _assembled(cls: type[_M], **fields: object) -> _M:
    """An instance of a frozen message class from fields the decoder has already validated.

    The decoder checks what its wire layout cannot guarantee (finite values, unique ids, bounds,
    Ω̃ positive definite) and skips ``__post_init__``, which re-checks types and ranges the
    layout fixes (u16 sender, u32 ids …). ``tests/property`` checks that every decoded message
    passes the constructor's checks too.
    """
    obj = object.__new__(cls)
    for name, value in fields.items():
        object.__setattr__(obj, name, value)
    return obj


# ----------------------------------------------------------------------------------------------
# encoding


def _plan_of(message: object) -> Plan:
    plan = PLAN_OF_CLASS.get(type(message))
    if plan is None:
        raise TypeError(f"cannot encode {type(message).__name__}")
    return plan


_HEADER_ATTRIBUTES: Final = operator.attrgetter("sender", "k", "t_s")


def encode_message(message: Message, fleet: str) -> bytes:
    """A whole common-header payload: the header, then :func:`encode_body`.

    TypeError for an object that is no :data:`Message`; ValueError for an invalid fleet name
    (checked after the body, whose errors come first).
    """
    plan = _plan_of(message)
    code = plan.layout.type_code
    if plan.whole_struct is not None and plan.head_getter is not None:
        return plan.whole_struct.pack(
            MAGIC,
            WIRE_VERSION,
            code,
            fleet_id(fleet),
            *_HEADER_ATTRIBUTES(message),
            *plan.head_getter(message),
        )
    body = _encode(plan, message)
    header = HEADER_STRUCT.pack(
        MAGIC, WIRE_VERSION, code, fleet_id(fleet), *_HEADER_ATTRIBUTES(message)
    )
    return header + body


def pack_short_header(message_type: MessageType) -> bytes:
    """The 4-byte header of the command pair."""
    return SHORT_HEADER_STRUCT.pack(MAGIC, WIRE_VERSION, message_type)


def encode_body(layout: Layout, source: object) -> bytes:
    """The body of ``layout`` with the values of ``source``'s attributes (field names for
    fields without one); each count is the size of the first array (or text) it shapes."""
    return _encode(PLANS[layout.name], source)


def _encode(plan: Plan, source: object) -> bytes:
    values = () if plan.tail_getter is None else plan.tail_getter(source)
    chunks = [
        write(value) if dtype is None else np.ascontiguousarray(value, dtype=dtype).tobytes()
        for write, dtype, value in zip(plan.tail_writers, plan.tail_dtypes, values, strict=True)
    ]
    if plan.head_getter is not None:
        head = plan.head_getter(source)
    else:
        head = [
            getattr(source, key)
            if index is None
            else (len(chunks[index]) if axis is None else values[index].shape[axis])
            for key, index, axis in plan.head_sources
        ]
    return plan.layout.head_struct.pack(*head) + b"".join(chunks)


# ----------------------------------------------------------------------------------------------
# decoding


def expect_length(payload: bytes, expected: int) -> None:
    """Raise "length" unless the payload is exactly ``expected`` bytes."""
    if len(payload) != expected:
        raise WireError("length", f"payload is {len(payload)} bytes, expected {expected}")


def need(payload: bytes, minimum: int) -> None:
    """Raise "length" if the payload is shorter than ``minimum`` bytes."""
    if len(payload) < minimum:
        raise WireError("length", f"payload is {len(payload)} bytes, needs at least {minimum}")


def peek_header(payload: bytes | bytearray | memoryview) -> Header:
    """Read and check the common header (magic, version, type); raise :class:`WireError`."""
    data = bytes(payload)
    need(data, HEADER_STRUCT.size)
    magic, version, type_code, fleet_code, sender, k, t_s = HEADER_STRUCT.unpack_from(data, 0)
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


def check_short_header(data: bytes, message_type: MessageType) -> None:
    """Check the magic, version and type of a command or reply."""
    need(data, SHORT_HEADER_STRUCT.size)
    magic, version, type_code = SHORT_HEADER_STRUCT.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError("magic", "not a Hullwatch payload")
    if version != WIRE_VERSION:
        raise WireError("version", f"wire version {version}, this build speaks {WIRE_VERSION}")
    if type_code != message_type:
        raise WireError("type", f"message type {type_code}, expected {message_type.name}")


def _check_count(layout: Layout, field: Field, value: int) -> None:
    too_many = field.maximum is not None and value > field.maximum
    if too_many or (field.enum is not None and value not in field.enum):
        detail = f"{layout.name} with {field.name}={value}"
        if field.name in layout.length_counts:  # it sizes a text: too long
            raise WireError("length", detail)
        raise WireError("shape", detail)


def _check_scalar(field: Field, value: Any) -> None:
    if field.enum is not None and value not in field.enum:
        raise WireError("value", f"{field.name}={value!r} is not one of {list(field.enum)}")
    if field.finite and not math.isfinite(value):
        raise WireError("nonfinite", f"{field.name} is NaN or Inf")
    if (field.minimum is not None and value < field.minimum) or (
        field.maximum is not None and value > field.maximum
    ):
        raise WireError("value", f"{field.name}={value} outside [{field.minimum}, {field.maximum}]")


def _read_text(field: Field, raw: bytes) -> Any:
    if field.encoding == "json":
        return parse_json_object(raw)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise WireError("value", f"{field.name} is not UTF-8") from exc
    if field.enum is not None and text not in field.enum:
        raise WireError("value", f"unknown {field.name} {text[:40]!r}")
    return text


def _check_arrays(plan: Plan, arrays: list[Any], blocks: list[Any]) -> None:
    """Uniqueness, then finiteness, then bounds, each over the array fields in order."""
    tail = plan.layout.tail
    for index in plan.unique:
        unique_ids(tail[index].name, arrays[index])
    for run, block in zip(plan.runs, blocks, strict=True):
        if run.finite and np.isfinite(block).all():
            continue  # one check for the whole block: the usual case
        for index in run.fields:
            if tail[index].finite and not np.isfinite(arrays[index]).all():
                raise WireError("nonfinite", f"{tail[index].name} contains NaN or Inf")
    for index in plan.bounded:
        field, array = tail[index], arrays[index]
        below = field.minimum is not None and np.any(array < field.minimum)
        if below or (field.maximum is not None and np.any(array > field.maximum)):
            raise WireError("value", f"{field.name} must be in [{field.minimum}, {field.maximum}]")


def _information_matrix(packed: Any, n: int) -> Any:
    """Ω̃ per target from its upper triangles (M, n(n+1)/2); checked positive definite."""
    matrix = np.empty((packed.shape[0], n, n))
    rows, cols = triu(n)
    matrix[:, rows, cols] = packed
    matrix[:, cols, rows] = packed
    return check_information_matrix(matrix, symmetric=True)


def _count_values(plan: Plan, scalars: tuple[Any, ...]) -> tuple[int, ...]:
    """Check the counts, and the scalars before the last of them, in field order."""
    layout = plan.layout
    for index in range(layout.checked_at_read):
        field = layout.head[index]
        if field.count:
            _check_count(layout, field, scalars[index])
        elif index in plan.at_read:
            _check_scalar(field, scalars[index])
    return tuple(scalars[i] for i in plan.counts)


def decode_body(layout: Layout, data: bytes, offset: int) -> dict[str, Any]:
    """Read and check the body of ``layout`` at ``offset`` (the whole rest of ``data``).

    Returns the values by attribute name (field name for a field without one): Python ints and
    floats for scalars, read-only arrays (int64 for integer arrays), str or dict for text.
    """
    return _decode(PLANS[layout.name], data, offset)


def _decode(plan: Plan, data: bytes, offset: int) -> dict[str, Any]:
    layout = plan.layout
    head = layout.head
    need(data, offset + layout.head_struct.size)
    scalars = layout.head_struct.unpack_from(data, offset)
    offset += layout.head_struct.size
    if plan.geometry is None:
        count_values = _count_values(plan, scalars)
        geometry = cached_geometry(layout.name, count_values)
    else:  # no counts: nothing is checked before the length
        count_values, geometry = (), plan.geometry
    expect_length(data, offset + geometry.length)
    for index in plan.after_length:
        _check_scalar(head[index], scalars[index])
    values = {
        key: scalars[index] if convert is None else convert(scalars[index])
        for index, key, convert in plan.head_out
    }
    if plan.runs:
        _decode_tail(plan, data, offset, geometry, count_values, values)
    return values


def _decode_tail(
    plan: Plan,
    data: bytes,
    offset: int,
    geometry: Geometry,
    count_values: tuple[int, ...],
    values: dict[str, Any],
) -> None:
    """Read the array and text fields into ``values``, checked."""
    tail = plan.layout.tail
    arrays: list[Any] = [None] * len(tail)
    blocks: list[Any] = []
    for run, items in zip(plan.runs, geometry.run_items, strict=True):
        if run.text:
            (index,) = run.fields
            arrays[index] = block = _read_text(tail[index], data[offset : offset + items])
            offset += items
        else:
            block = np.frombuffer(data, dtype=run.dtype, count=items, offset=offset)
            offset += items * run.dtype.itemsize
            block = block.astype(np.int64) if run.integer else block.copy()
            for index in run.fields:
                start, stop = geometry.slices[index]
                arrays[index] = block[start:stop].reshape(geometry.shapes[index])
        blocks.append(block)
    _check_arrays(plan, arrays, blocks)
    for index, (field, array) in enumerate(zip(tail, arrays, strict=True)):
        if index in plan.triangle_count:
            n = count_values[plan.triangle_count[index]]
            values[field.key] = _information_matrix(array, n)
        else:
            values[field.key] = array if field.encoding is not None else frozen(array)


def decode_message(data: bytes, header: Header) -> Message:
    """The message of a payload whose header :func:`peek_header` has read."""
    plan = PLAN_OF_TYPE[header.message_type]
    values = _decode(plan, data, HEADER_STRUCT.size)
    cls: Any = CLASS_OF_TYPE[header.message_type]
    message: Message = _assembled(cls, sender=header.sender, k=header.k, t_s=header.t_s, **values)
    return message
