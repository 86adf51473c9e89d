"""Per-layout plans: what the codec precomputes from the schema's layouts at import.

A :class:`Plan` holds, for one message type, everything a call of the encoder or the decoder
would otherwise look up in its :class:`~estimator.wire_layout.Layout`: attribute getters, the
writer of each array or text field, which fields carry which check, the runs of consecutive
same-dtype fields the decoder reads as one block, and (cached per count values) the shapes and
byte length of the body. It also maps message classes and type codes to plans. Pure.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import operator
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from estimator.wire_checks import dump_json_object, triu
from estimator.wire_layout import HEADER_STRUCT, LAYOUTS, Field, Layout
from estimator.wire_messages import TYPE_OF, WIRE_ENUMS, MessageType

CLASS_OF_TYPE: Final[Mapping[MessageType, type]] = {code: cls for cls, code in TYPE_OF.items()}
#: The converters of enum-coded fields, by (layout, field): ClockMessage.kind → ClockKind.
ENUM_OF: Final[Mapping[tuple[str, str], Callable[[Any], Any]]] = {
    (layout.name, field.name): WIRE_ENUMS[f"{layout.class_name}.{field.attribute}"]
    for layout in LAYOUTS.values()
    for field in (*layout.head, *layout.tail)
    if field.enum_names
}


@dataclass(frozen=True, slots=True)
class Run:
    """Consecutive tail fields of one dtype (or one text field), read as one block;
    ``finite`` if every one of them must be finite (then one check covers the block)."""

    fields: tuple[int, ...]
    dtype: np.dtype[Any]
    text: bool
    integer: bool
    finite: bool


def runs_of(tail: tuple[Field, ...]) -> tuple[Run, ...]:
    groups: list[list[int]] = []
    for index, field in enumerate(tail):
        previous = tail[groups[-1][-1]] if groups else None
        joins = (
            previous is not None
            and previous.encoding is None
            and field.encoding is None
            and previous.dtype == field.dtype
        )
        if joins:
            groups[-1].append(index)
        else:
            groups.append([index])
    return tuple(
        Run(
            fields=tuple(group),
            dtype=tail[group[0]].dtype,
            text=tail[group[0]].encoding is not None,
            integer=tail[group[0]].dtype.kind in "iu",
            finite=all(tail[i].finite for i in group),
        )
        for group in groups
    )


@dataclass(frozen=True, slots=True)
class Geometry:
    """Shapes of the tail fields for given counts: per field its shape and its slice of its
    run's block, per run its item count, and the body's length in bytes after the head."""

    shapes: tuple[tuple[int, ...], ...]
    slices: tuple[tuple[int, int], ...]
    run_items: tuple[int, ...]
    length: int


@functools.lru_cache(maxsize=4096)
def cached_geometry(name: str, count_values: tuple[int, ...]) -> Geometry:
    return geometry_of(PLANS[name], count_values)


def geometry_of(plan: Plan, count_values: tuple[int, ...]) -> Geometry:
    layout = plan.layout
    counts = {layout.head[i].name: v for i, v in zip(plan.counts, count_values, strict=True)}
    shapes = tuple(tuple(dim(counts) for dim in field.dims) for field in layout.tail)
    slices: list[tuple[int, int]] = [(0, 0)] * len(layout.tail)
    run_items: list[int] = []
    for run in plan.runs:
        start = 0
        for index in run.fields:
            stop = start + math.prod(shapes[index])
            slices[index] = (start, stop)
            start = stop
        run_items.append(start)
    length = sum(n * run.dtype.itemsize for n, run in zip(run_items, plan.runs, strict=True))
    return Geometry(shapes=shapes, slices=tuple(slices), run_items=tuple(run_items), length=length)


@dataclass(frozen=True, slots=True)
class Plan:
    """What the codec precomputes from a layout so that a call does no schema lookups.

    Indices are into ``layout.head`` (``at_read``/``after_length``: non-count scalars with a
    check, before and after the length check; ``head_out``: non-count scalars with their
    attribute and enum converter) or ``layout.tail`` (``unique``, ``bounded``).
    ``runs`` group the tail fields the decoder reads with one ``numpy.frombuffer``;
    ``triangle_count`` gives, per upper-triangle field, the position of its n among the counts.
    ``head_sources`` says where the encoder finds each head value: (attribute, None, None), or
    for a count (name, tail index, axis; axis None for a text's byte length).
    ``tail_writers`` write each tail field; ``tail_dtypes`` is the dtype of a plain array field
    (which the encoder writes inline), None for the others.
    ``geometry`` is set for a layout without counts; ``whole_struct`` (common header and head in
    one struct) for a layout that is all fixed scalars.
    """

    layout: Layout
    counts: tuple[int, ...]
    at_read: tuple[int, ...]
    after_length: tuple[int, ...]
    head_out: tuple[tuple[int, str, Callable[[Any], Any] | None], ...]
    head_getter: Callable[[object], Any] | None
    tail_getter: Callable[[object], Any] | None
    unique: tuple[int, ...]
    bounded: tuple[int, ...]
    runs: tuple[Run, ...]
    triangle_count: Mapping[int, int]
    geometry: Geometry | None
    head_sources: tuple[tuple[str, int | None, int | None], ...]
    tail_writers: tuple[Callable[[Any], bytes], ...]
    tail_dtypes: tuple[np.dtype[Any] | None, ...]
    whole_struct: struct.Struct | None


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


def _writer(field: Field) -> Callable[[Any], bytes]:
    """The function writing one tail field's value as bytes."""
    if field.encoding == "json":
        return dump_json_object
    if field.encoding == "text":
        return lambda value: str(value).encode("utf-8")
    dtype = field.dtype
    if field.triangle is not None:

        def upper_triangles(value: Any) -> bytes:
            rows, cols = triu(value.shape[-1])
            return np.ascontiguousarray(value[:, rows, cols], dtype=dtype).tobytes()

        return upper_triangles
    return lambda value: np.ascontiguousarray(value, dtype=dtype).tobytes()


def plan_of_layout(layout: Layout) -> Plan:
    head, tail = layout.head, layout.tail
    counts = tuple(i for i, f in enumerate(head) if f.count)
    checked = [i for i, f in enumerate(head) if not f.count and _checked(f)]
    plan = Plan(
        layout=layout,
        counts=counts,
        at_read=tuple(i for i in checked if i < layout.checked_at_read),
        after_length=tuple(i for i in checked if i >= layout.checked_at_read),
        head_out=tuple(
            (i, f.key, ENUM_OF.get((layout.name, f.name)))
            for i, f in enumerate(head)
            if not f.count
        ),
        head_getter=None if counts else _getter([f.key for f in head]),
        tail_getter=_getter([f.key for f in tail]),
        unique=tuple(i for i, f in enumerate(tail) if f.unique),
        bounded=tuple(
            i for i, f in enumerate(tail) if f.minimum is not None or f.maximum is not None
        ),
        runs=runs_of(tail),
        triangle_count={
            i: [head[c].name for c in counts].index(f.triangle)
            for i, f in enumerate(tail)
            if f.triangle is not None
        },
        geometry=None,
        head_sources=tuple(
            (f.key, *layout.count_sources[f.name]) if f.count else (f.key, None, None) for f in head
        ),
        tail_writers=tuple(_writer(f) for f in tail),
        tail_dtypes=tuple(
            f.dtype if f.encoding is None and f.triangle is None else None for f in tail
        ),
        whole_struct=(
            struct.Struct(HEADER_STRUCT.format + layout.head_struct.format[1:])
            if layout.header == "common" and not tail and not counts
            else None
        ),
    )
    return dataclasses.replace(plan, geometry=geometry_of(plan, ())) if not counts else plan


PLANS: Final[Mapping[str, Plan]] = {
    name: plan_of_layout(layout) for name, layout in LAYOUTS.items()
}
PLAN_OF_CLASS: Final[Mapping[type, Plan]] = {cls: PLANS[code.name] for cls, code in TYPE_OF.items()}
PLAN_OF_TYPE: Final[Mapping[MessageType, Plan]] = {
    code: PLANS[code.name] for code in TYPE_OF.values()
}
