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
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final, TypeVar

import numpy as np

from estimator.wire_checks import (
    WireError,
    check_information_matrix,
    dump_json_object,
    frozen,
    parse_json_object,
    triu,
    unique_ids,
)
from estimator.wire_layout import (
    HEADER_STRUCT,
    LAYOUTS,
    MAGIC,
    SHORT_HEADER_STRUCT,
    WIRE_VERSION,
    Field,
    Layout,
)
from estimator.wire_messages import (
    TYPE_OF,
    WIRE_ENUMS,
    Header,
    Message,
    MessageType,
)

_M = TypeVar("_M")
_CLASS_OF_TYPE: Final[Mapping[MessageType, type]] = {code: cls for cls, code in TYPE_OF.items()}
#: The converters of enum-coded fields, by (layout, field): ClockMessage.kind → ClockKind.
_ENUM_OF: Final[Mapping[tuple[str, str], Callable[[Any], Any]]] = {
    (layout.name, field.name): WIRE_ENUMS[f"{layout.class_name}.{field.attribute}"]
    for layout in LAYOUTS.values()
    for field in (*layout.head, *layout.tail)
    if field.enum_names
}


@dataclass(frozen=True, slots=True)
class _Plan:
    """What the codec precomputes from a layout so that a call does no schema lookups.

    Indices are into ``layout.head`` (``at_read``/``after_length``: non-count scalars with a
    check, before and after the length check; ``head_out``: non-count scalars with their
    attribute and enum converter) or ``layout.tail`` (``unique``, ``finite``, ``bounded``).
    ``fixed_sizes`` and ``fixed_length`` are set when the layout has no counts.
    """

    layout: Layout
    counts: tuple[int, ...]
    at_read: tuple[int, ...]
    after_length: tuple[int, ...]
    head_out: tuple[tuple[int, str, Callable[[Any], Any] | None], ...]
    head_getter: Callable[[object], Any] | None
    tail_getter: Callable[[object], Any] | None
    unique: tuple[int, ...]
    finite: tuple[int, ...]
    bounded: tuple[int, ...]
    fixed_sizes: tuple[int, ...] | None
    fixed_length: int


def _checked(field: Field) -> bool:
    bounded = field.minimum is not None or field.maximum is not None
    return field.enum is not None or field.finite or bounded


def _getter(keys: list[str]) -> Callable[[object], Any] | None:
    """A getter of these attributes as a tuple (None for no attributes)."""
    if not keys:
        return None
    if len(keys) == 1:
        one = operator.attrgetter(keys[0])
        return lambda source: (one(source),)
    return operator.attrgetter(*keys)


def _plan(layout: Layout) -> _Plan:
    head, tail = layout.head, layout.tail
    counts = tuple(i for i, f in enumerate(head) if f.count)
    checked = [i for i, f in enumerate(head) if not f.count and _checked(f)]
    fixed = None if counts else tuple(f.size({}) for f in tail)
    fixed_length = sum(n * f.dtype.itemsize for n, f in zip(fixed or (), tail, strict=False))
    return _Plan(
        layout=layout,
        counts=counts,
        at_read=tuple(i for i in checked if i < layout.checked_at_read),
        after_length=tuple(i for i in checked if i >= layout.checked_at_read),
        head_out=tuple(
            (i, f.key, _ENUM_OF.get((layout.name, f.name)))
            for i, f in enumerate(head)
            if not f.count
        ),
        head_getter=None if counts else _getter([f.key for f in head]),
        tail_getter=_getter([f.key for f in tail]),
        unique=tuple(i for i, f in enumerate(tail) if f.unique),
        finite=tuple(i for i, f in enumerate(tail) if f.finite),
        bounded=tuple(
            i for i, f in enumerate(tail) if f.minimum is not None or f.maximum is not None
        ),
        fixed_sizes=fixed,
        fixed_length=fixed_length,
    )


_PLANS: Final[Mapping[str, _Plan]] = {name: _plan(layout) for name, layout in LAYOUTS.items()}
_PLAN_OF_CLASS: Final[Mapping[type, _Plan]] = {
    cls: _PLANS[code.name] for cls, code in TYPE_OF.items()
}
_PLAN_OF_TYPE: Final[Mapping[MessageType, _Plan]] = {
    code: _PLANS[code.name] for code in TYPE_OF.values()
}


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


def layout_of(message: object) -> Layout:
    """The layout of a message object; TypeError for anything :data:`Message` does not name."""
    plan = _PLAN_OF_CLASS.get(type(message))
    if plan is None:
        raise TypeError(f"cannot encode {type(message).__name__}")
    return plan.layout


def pack_header(message_type: int, fleet_code: int, sender: int, k: int, t_s: float) -> bytes:
    """The common 26-byte header."""
    return HEADER_STRUCT.pack(MAGIC, WIRE_VERSION, message_type, fleet_code, sender, k, t_s)


def pack_short_header(message_type: MessageType) -> bytes:
    """The 4-byte header of the command pair."""
    return SHORT_HEADER_STRUCT.pack(MAGIC, WIRE_VERSION, message_type)


def _tail_bytes(field: Field, value: Any) -> bytes:
    if field.encoding == "json":
        return dump_json_object(value)
    if field.encoding == "text":
        return str(value).encode("utf-8")
    if field.triangle is not None:
        rows, cols = triu(value.shape[-1])
        value = value[:, rows, cols]
    return np.ascontiguousarray(value, dtype=field.dtype).tobytes()


def encode_body(layout: Layout, source: object) -> bytes:
    """The body of ``layout`` with the values of ``source``'s attributes (field names for
    fields without one); each count is the size of the first array (or text) it shapes."""
    plan = _PLANS[layout.name]
    values = () if plan.tail_getter is None else plan.tail_getter(source)
    chunks = [_tail_bytes(field, value) for field, value in zip(layout.tail, values, strict=True)]
    if plan.head_getter is not None:
        head = plan.head_getter(source)
    else:
        head = []
        for field in layout.head:
            if field.count:
                index, axis = layout.count_sources[field.name]
                head.append(len(chunks[index]) if axis is None else values[index].shape[axis])
            else:
                head.append(getattr(source, field.key))
    return layout.head_struct.pack(*head) + b"".join(chunks)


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


def _check_arrays(plan: _Plan, arrays: list[Any]) -> None:
    """Uniqueness, then finiteness, then bounds, each over the array fields in order."""
    tail = plan.layout.tail
    for index in plan.unique:
        unique_ids(tail[index].name, arrays[index])
    for index in plan.finite:
        if not np.isfinite(arrays[index]).all():
            raise WireError("nonfinite", f"{tail[index].name} contains NaN or Inf")
    for index in plan.bounded:
        field, array = tail[index], arrays[index]
        below = field.minimum is not None and np.any(array < field.minimum)
        if below or (field.maximum is not None and np.any(array > field.maximum)):
            raise WireError("value", f"{field.name} must be in [{field.minimum}, {field.maximum}]")


def _value(field: Field, array: Any, counts: Mapping[str, int]) -> Any:
    """The attribute value of a read array field: read-only, int64 for integers."""
    if field.encoding is not None:
        return array  # str or dict
    if field.dtype.kind != "f":
        return frozen(array)  # already an int64 copy
    shape = tuple(dim(counts) for dim in field.dims)
    if field.triangle is None:
        return frozen(array.reshape(shape).copy())
    n = counts[field.triangle]
    matrix = np.empty((shape[0], n, n))
    rows, cols = triu(n)
    packed = array.reshape(shape)
    matrix[:, rows, cols] = packed
    matrix[:, cols, rows] = packed
    return check_information_matrix(matrix, symmetric=True)


def _sizes(
    plan: _Plan, scalars: tuple[Any, ...], offset: int, data: bytes
) -> tuple[tuple[int, ...], dict[str, int]]:
    """Check counts (and scalars before them) as read, then the exact length; the item counts
    of the tail fields and the counts by name."""
    layout = plan.layout
    if plan.fixed_sizes is not None:
        for index in plan.at_read:
            _check_scalar(layout.head[index], scalars[index])
        expect_length(data, offset + plan.fixed_length)
        return plan.fixed_sizes, {}
    counts: dict[str, int] = {}
    for index in range(layout.checked_at_read):
        field = layout.head[index]
        if field.count:
            _check_count(layout, field, scalars[index])
            counts[field.name] = scalars[index]
        else:
            _check_scalar(field, scalars[index])
    sizes = tuple(field.size(counts) for field in layout.tail)
    expected = offset + sum(
        size * field.dtype.itemsize for field, size in zip(layout.tail, sizes, strict=True)
    )
    expect_length(data, expected)
    return sizes, counts


def decode_body(layout: Layout, data: bytes, offset: int) -> dict[str, Any]:
    """Read and check the body of ``layout`` at ``offset`` (the whole rest of ``data``).

    Returns the values by attribute name (field name for a field without one): Python ints and
    floats for scalars, read-only arrays (int64 for integer arrays), str or dict for text.
    """
    plan = _PLANS[layout.name]
    head = layout.head
    need(data, offset + layout.head_struct.size)
    scalars = layout.head_struct.unpack_from(data, offset)
    offset += layout.head_struct.size
    sizes, counts = _sizes(plan, scalars, offset, data)
    for index in plan.after_length:
        _check_scalar(head[index], scalars[index])
    arrays: list[Any] = []
    for field, size in zip(layout.tail, sizes, strict=True):
        if field.encoding is not None:
            arrays.append(_read_text(field, data[offset : offset + size]))
        else:
            array = np.frombuffer(data, dtype=field.dtype, count=size, offset=offset)
            arrays.append(array.astype(np.int64) if field.dtype.kind == "u" else array)
        offset += size * field.dtype.itemsize
    _check_arrays(plan, arrays)
    values = {
        key: scalars[index] if convert is None else convert(scalars[index])
        for index, key, convert in plan.head_out
    }
    for field, array in zip(layout.tail, arrays, strict=True):
        values[field.key] = _value(field, array, counts)
    return values


def decode_message(data: bytes, header: Header) -> Message:
    """The message of a payload whose header :func:`peek_header` has read."""
    layout = _PLAN_OF_TYPE[header.message_type].layout
    values = decode_body(layout, data, HEADER_STRUCT.size)
    cls: Any = _CLASS_OF_TYPE[header.message_type]
    message: Message = _assembled(cls, sender=header.sender, k=header.k, t_s=header.t_s, **values)
    return message
