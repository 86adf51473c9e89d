"""The protocol schema the codec loads: the packaged copy is the documented one, and it compiles.

``estimator/protocol.json`` (package data, read by :mod:`estimator.wire_layout`) and
``docs/protocol.json`` (what a reader or another language's codec reads) must be the same file.
"""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from estimator import wire, wire_layout

ROOT = Path(__file__).resolve().parents[3]


def test_docs_schema_is_the_packaged_schema() -> None:
    packaged = (ROOT / "estimator" / "protocol.json").read_bytes()
    assert (ROOT / "docs" / "protocol.json").read_bytes() == packaged, (
        "docs/protocol.json differs from estimator/protocol.json: copy the packaged file over it"
    )


def test_every_message_type_has_a_layout() -> None:
    assert set(wire_layout.LAYOUTS) == {t.name for t in wire.MessageType}
    for code in wire.MessageType:
        assert wire_layout.LAYOUTS[code.name].type_code == code.value


def test_fixed_layouts_compile_to_the_documented_structs() -> None:
    assert wire_layout.HEADER_STRUCT.format == "<2sBBIHqd"
    assert wire_layout.SHORT_HEADER_STRUCT.format == "<2sBB"
    heads = {name: layout.head_struct.format for name, layout in wire_layout.LAYOUTS.items()}
    assert heads["DEKF"] == "<HHB"
    assert heads["GAMMA"] == "<dddH"
    assert heads["CLOCK"] == "<BHd"
    assert heads["REPLY"] == "<BH"
    assert struct.calcsize(heads["TRUTH"]) == 4


def test_shape_expressions_are_arithmetic_over_counts_only() -> None:
    triangle = wire_layout._dimension("n*(n+1)/2")
    assert [triangle({"n": n}) for n in (4, 6)] == [10, 21]
    assert wire_layout._dimension("M")({"M": 5}) == 5
    assert wire_layout._dimension(3)({}) == 3
    for bad in ("__import__('os')", "n**2", "M if M else 1"):
        with pytest.raises(ValueError, match="unsupported shape expression"):
            wire_layout._dimension(bad)
