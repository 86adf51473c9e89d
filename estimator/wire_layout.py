"""The wire layouts, read once from the protocol schema ``estimator/protocol.json``.

The schema (shipped as package data; ``docs/protocol.json`` is the same file for readers) states
every payload field in order with its type, shape, bounds and units. This module turns it, at
import, into frozen :class:`Layout` objects the single codec (:mod:`estimator.wire_codec`) walks:
the struct of the leading scalars, the array fields with their dtypes and shapes (dimensions are
counts read earlier, or arithmetic over them such as ``n*(n+1)/2``), and the checks each field
carries. It also exposes the limits and constants the schema fixes (magic, version, maxima).
Pure: no I/O beyond reading the packaged schema.
"""

from __future__ import annotations

import ast
import json
import operator
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import resources
from typing import Any, Final

import numpy as np

SCHEMA: Final[Mapping[str, Any]] = json.loads(
    resources.files("estimator").joinpath("protocol.json").read_text(encoding="utf-8")
)

MAGIC: Final = str(SCHEMA["magic"]).encode("ascii")
WIRE_VERSION: Final = int(SCHEMA["wire_version"])
_LIMITS: Final[Mapping[str, Any]] = SCHEMA["limits"]
MAX_TARGETS: Final = int(_LIMITS["max_targets"])
#: Largest range a RANGES message may carry [m] (10,000 km).
MAX_RANGE_M: Final = float(_LIMITS["max_range_m"])
MAX_VEHICLES: Final = int(_LIMITS["max_vehicles"])
MAX_STATUS_BYTES: Final = int(_LIMITS["max_status_bytes"])
MAX_REASON_BYTES: Final = int(_LIMITS["max_reason_bytes"])
SIMULATOR_SENDER: Final = int(_LIMITS["simulator_sender"])
#: Ω̃ is rejected unless λ_min > PD_RELATIVE_TOLERANCE · λ_max (a few hundred ε: numerically
#: singular information cannot be inverted by the receiver, so it is not positive definite).
PD_RELATIVE_TOLERANCE: Final = float(_LIMITS["pd_relative_tolerance"])
FLEET_NAME_PATTERN: Final = str(SCHEMA["fleet"]["name_pattern"])

_STRUCT_CODES: Final = {"u8": "B", "u16": "H", "u32": "I", "i64": "q", "f64": "d"}
_DTYPES: Final = {"u8": "<u1", "u16": "<u2", "u32": "<u4", "i64": "<i8", "f64": "<f8"}
_SHAPE_NODES: Final = (
    ast.Name,
    ast.BinOp,
    ast.Load,
    ast.Add,
    ast.Sub,
    ast.Mult,
    ast.Div,
    ast.FloorDiv,
)

Dimension = Callable[[Mapping[str, int]], int]


def _dimension(spec: int | str) -> Dimension:
    """A shape entry of the schema (``3``, ``"M"``, ``"n*(n+1)/2"``) as a function of counts.

    An expression may use count names, integer constants and + - * / (a whole-number division);
    anything else is refused here, at import. It is compiled once: shapes are computed for
    every payload decoded.
    """
    if isinstance(spec, int):
        return lambda counts: spec
    tree = ast.parse(spec, mode="eval")
    for node in ast.walk(tree.body):
        allowed = isinstance(node, _SHAPE_NODES) or (
            isinstance(node, ast.Constant) and type(node.value) is int
        )
        if not allowed:
            raise ValueError(f"protocol schema: unsupported shape expression {spec!r}")
    if isinstance(tree.body, ast.Name):
        return operator.itemgetter(tree.body.id)
    for node in ast.walk(tree.body):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            node.op = ast.FloorDiv()
    code = compile(tree, f"<shape {spec}>", "eval")
    no_builtins: dict[str, Any] = {"__builtins__": {}}
    return lambda counts: int(eval(code, no_builtins, counts))


def _names(tree: ast.expr) -> set[str]:
    return {node.id for node in ast.walk(tree) if isinstance(node, ast.Name)}


@dataclass(frozen=True, slots=True, kw_only=True)
class Field:
    """One field of a payload, as the schema states it.

    ``shape`` entries are the schema's (ints or count expressions); ``dims`` evaluates them.
    ``encoding`` is "json" (a UTF-8 JSON object), "text" (UTF-8) or None for numbers;
    ``triangle`` names the count n of a field that carries the upper triangles of n×n matrices.
    """

    name: str
    type: str
    shape: tuple[int | str, ...]
    dims: tuple[Dimension, ...]
    attribute: str | None
    count: bool
    minimum: float | None
    maximum: float | None
    enum: tuple[Any, ...] | None
    enum_names: bool
    unique: bool
    finite: bool
    triangle: str | None
    encoding: str | None
    value: Any
    dtype: np.dtype[Any]

    @property
    def key(self) -> str:
        """The message attribute this field carries (its own name if none)."""
        return self.attribute or self.name

    @property
    def scalar(self) -> bool:
        return self.shape == () and self.type != "bytes"


@dataclass(frozen=True, slots=True, kw_only=True)
class Layout:
    """One message type: its header, the struct of its leading scalars, then its array fields.

    ``head`` are the scalar fields before the first array (counts first, as the schema orders
    them) and ``head_struct`` packs them; ``checked_at_read`` is how many of them are checked
    as soon as they are read (up to the last count, which the exact length depends on).
    ``count_sources`` says where the encoder finds each count: (field index in ``tail``, axis),
    axis None for the byte length of a ``bytes`` field.
    """

    name: str
    type_code: int
    header: str
    class_name: str | None
    head: tuple[Field, ...]
    head_struct: struct.Struct
    checked_at_read: int
    tail: tuple[Field, ...]
    count_sources: Mapping[str, tuple[int, int | None]]
    length_counts: frozenset[str]


def _field(spec: Mapping[str, Any]) -> Field:
    bounds = spec.get("bounds", {})
    encoding = spec.get("encoding")
    if encoding is not None:
        encoding = "json" if "JSON" in encoding else "text"
    shape = tuple(spec["shape"])
    return Field(
        name=spec["name"],
        type=spec["type"],
        shape=shape,
        dims=tuple(_dimension(dim) for dim in shape),
        attribute=spec.get("attribute"),
        count=bool(spec.get("count", False)),
        minimum=bounds.get("min"),
        maximum=bounds.get("max"),
        enum=tuple(spec["enum"]) if "enum" in spec else None,
        enum_names="enum_names" in spec,
        unique=bool(spec.get("unique", False)),
        finite=bool(spec.get("finite", False)),
        triangle=_side(shape) if spec.get("packing") == "upper_triangle_row_major" else None,
        encoding=encoding,
        value=spec.get("value"),
        dtype=np.dtype(_DTYPES.get(spec["type"], "u1")),
    )


def _side(shape: tuple[int | str, ...]) -> str:
    """The count naming n in an upper triangle's last dimension ``n*(n+1)/2``."""
    last = shape[-1]
    names = _names(ast.parse(last, mode="eval").body) if isinstance(last, str) else set()
    if len(names) != 1:
        raise ValueError(f"protocol schema: triangle shape {shape} must name one count")
    return names.pop()


def _struct_of(fields: tuple[Field, ...]) -> struct.Struct:
    codes = "".join(
        f"{f.shape[0]}s" if f.type == "bytes" else _STRUCT_CODES[f.type] for f in fields
    )
    return struct.Struct("<" + codes)


def _layout(spec: Mapping[str, Any]) -> Layout:
    fields = tuple(_field(f) for f in spec["fields"])
    first_array = next((i for i, f in enumerate(fields) if not f.scalar), len(fields))
    head, tail = fields[:first_array], fields[first_array:]
    counts = [i for i, f in enumerate(head) if f.count]
    sources: dict[str, tuple[int, int | None]] = {}
    length_counts: set[str] = set()
    for index, field in enumerate(tail):
        for axis, dim in enumerate(field.shape):
            if isinstance(dim, str) and dim.isidentifier() and dim not in sources:
                is_bytes = field.type == "bytes"
                sources[dim] = (index, None if is_bytes else axis)
                if is_bytes:
                    length_counts.add(dim)
    missing = {f.name for f in head if f.count} - set(sources)
    if missing:
        raise ValueError(f"protocol schema: {spec['name']} counts {missing} size no field")
    return Layout(
        name=spec["name"],
        type_code=int(spec["type"]),
        header=spec["header"],
        class_name=spec["class"],
        head=head,
        head_struct=_struct_of(head),
        checked_at_read=counts[-1] + 1 if counts else 0,
        tail=tail,
        count_sources=sources,
        length_counts=frozenset(length_counts),
    )


HEADER_FIELDS: Final[Mapping[str, tuple[Field, ...]]] = {
    name: tuple(_field(f) for f in header["fields"]) for name, header in SCHEMA["headers"].items()
}
#: The common header (``<2sBBIHqd``) and the short one of the command pair (``<2sBB``).
HEADER_STRUCT: Final = _struct_of(HEADER_FIELDS["common"])
SHORT_HEADER_STRUCT: Final = _struct_of(HEADER_FIELDS["short"])
LAYOUTS: Final[Mapping[str, Layout]] = {m["name"]: _layout(m) for m in SCHEMA["messages"]}
