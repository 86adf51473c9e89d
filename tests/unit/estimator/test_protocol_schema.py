"""docs/protocol.json against estimator/wire.py: the schema a C or Rust driver reads is the code.

A small schema-driven codec (below) reads and writes payloads from docs/protocol.json alone. Every
message the encoder of ``estimator.wire`` produces must parse with it field by field (size, order,
version, values), re-encode to the same bytes, and every bound, enum and finiteness rule the schema
states must make ``estimator.wire``'s decoder refuse the payload — with the in-bounds edge values
accepted, so a refusal could not come from a broken payload. Every message type and key function
of ``estimator.wire`` is in the schema and every schema entry is in ``estimator.wire``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, get_args

import numpy as np
import pytest

from estimator import wire

ROOT = Path(__file__).resolve().parents[3]
SCHEMA: dict[str, Any] = json.loads((ROOT / "docs" / "protocol.json").read_text())
FLEET = "demo"
DTYPES = {"u8": "<u1", "u16": "<u2", "u32": "<u4", "i64": "<i8", "f64": "<f8"}
MESSAGES: dict[str, dict[str, Any]] = {m["name"]: m for m in SCHEMA["messages"]}
Values = dict[str, Any]


# ----------------------------------------------------------------------------------------------
# a codec that knows only the schema


def _shape(field: dict[str, Any], counts: dict[str, int]) -> tuple[int, ...]:
    dims = []
    for dim in field["shape"]:
        if isinstance(dim, int):
            dims.append(dim)
        else:  # "M", "n*(n+1)/2": arithmetic over the counts read so far
            dims.append(int(eval(dim, {"__builtins__": {}}, dict(counts))))
    return tuple(dims)


def _fields(message: dict[str, Any]) -> list[dict[str, Any]]:
    return list(SCHEMA["headers"][message["header"]]["fields"]) + list(message["fields"])


def schema_decode(message: dict[str, Any], payload: bytes) -> Values:
    """Read ``payload`` as ``message`` of the schema; the whole payload must be consumed."""
    values: Values = {}
    counts: dict[str, int] = {}
    offset = 0
    for field in _fields(message):
        shape = _shape(field, counts)
        size = math.prod(shape)
        if field["type"] == "bytes":
            values[field["name"]] = payload[offset : offset + size]
            offset += size
            continue
        dtype = np.dtype(DTYPES[field["type"]])
        array = np.frombuffer(payload, dtype=dtype, count=size, offset=offset).reshape(shape)
        offset += size * dtype.itemsize
        value = array.item() if shape == () else array.copy()
        values[field["name"]] = value
        if field.get("count"):
            counts[field["name"]] = int(value)
    assert offset == len(payload), f"{message['name']}: {len(payload) - offset} bytes left over"
    return values


def schema_encode(message: dict[str, Any], values: Values) -> bytes:
    """Write ``values`` as ``message`` of the schema (no checks: it must also write bad ones)."""
    out = []
    for field in _fields(message):
        value = values[field["name"]]
        if field["type"] == "bytes":
            out.append(bytes(value))
        else:
            out.append(np.asarray(value, dtype=np.dtype(DTYPES[field["type"]])).tobytes())
    return b"".join(out)


# ----------------------------------------------------------------------------------------------
# messages from estimator.wire's constructors


def _spd(n: int, m: int) -> np.ndarray:
    a = np.random.default_rng(n + m).normal(size=(m, n, n))
    return a @ np.swapaxes(a, -1, -2) + n * np.eye(n)


def _dekf(n: int, m: int) -> wire.DekfMessage:
    return wire.DekfMessage(
        sender=2,
        k=123,
        t_s=12.3,
        degree=2,
        target_ids=np.arange(1, m + 1) * 7,
        information_vector=np.random.default_rng(1).normal(size=(m, n)),
        information_matrix=_spd(n, m),
    )


SAMPLES: dict[str, Callable[[], Any]] = {
    "DEKF-6": lambda: _dekf(6, 3),
    "DEKF-4": lambda: _dekf(4, 2),
    "GAMMA": lambda: wire.GammaMessage(
        sender=3, k=-4, t_s=-0.4, gamma_rad=123.456, gamma_rate_rad_s=-0.1, slot_rad=2.0
    ),
    "POSE": lambda: wire.PoseMessage(
        sender=1,
        k=7,
        t_s=0.7,
        position_ned_m=np.array([1.0, -2.0, -20.0]),
        velocity_ned_mps=np.array([3.0, 0.5, 0.0]),
        attitude_rad=np.array([0.1, -0.2, 3.0]),
    ),
    "RANGES": lambda: wire.RangesMessage(
        sender=4, k=20, t_s=2.0, target_ids=np.array([1, 2, 9]), range_m=np.array([84.2, 0, 61.7])
    ),
    "TRUTH": lambda: wire.TruthMessage(
        k=5,
        t_s=0.5,
        target_ids=np.array([1, 2]),
        target_position_ned_m=np.arange(6.0).reshape(2, 3),
        target_velocity_ned_mps=-np.arange(6.0).reshape(2, 3),
        vehicle_sysids=np.array([1, 2, 3]),
        vehicle_position_ned_m=np.arange(9.0).reshape(3, 3) + 0.5,
        vehicle_attitude_rad=np.arange(9.0).reshape(3, 3) * 0.1,
    ),
    "CLOCK": lambda: wire.ClockMessage(
        kind=wire.ClockKind.ACK, sender=2, k=99, t_s=9.9, setpoint_sequence=513, epoch_unix_s=1.7e9
    ),
    "STATUS": lambda: wire.StatusMessage(
        sender=1, k=3, t_s=0.3, body={"mode": "GUIDED", "rmse_m": 4.5, "peers": [2, 3]}
    ),
    "COMMAND": lambda: "track start",
    "REPLY": lambda: wire.CommandReply(accepted=True, reason="tracking"),
}


def _schema_of(sample: str) -> dict[str, Any]:
    return MESSAGES[sample.split("-")[0]]


def _encode(sample: str, message: Any) -> bytes:
    name = sample.split("-")[0]
    if name == "COMMAND":
        return wire.encode_command(message)
    if name == "REPLY":
        return wire.encode_reply(message.accepted, message.reason)
    return wire.encode(message, FLEET)


def _decode(name: str, payload: bytes) -> Any:
    if name == "COMMAND":
        return wire.decode_command(payload)
    if name == "REPLY":
        return wire.decode_reply(payload)
    return wire.decode(payload, fleet=FLEET)


def _attribute_value(field: dict[str, Any], message: Any) -> Any:
    """The value the field should carry, read from the message object."""
    value = getattr(message, field["attribute"])
    if field.get("packing") == "upper_triangle_row_major":
        rows, cols = np.triu_indices(value.shape[-1])
        return value[:, rows, cols]
    return value


def _same(field: dict[str, Any], wire_value: Any, expected: Any) -> bool:
    if field["type"] == "bytes":
        text = bytes(wire_value).decode("utf-8")
        return (
            bool(json.loads(text) == dict(expected))
            if field["name"] == "body"
            else text == expected
        )
    if isinstance(expected, np.ndarray):
        return bool(np.array_equal(np.asarray(wire_value), expected))
    return bool(wire_value == expected)


# ----------------------------------------------------------------------------------------------
# the schema is the code


def test_constants_match_the_code() -> None:
    assert SCHEMA["wire_version"] == wire.WIRE_VERSION
    assert SCHEMA["magic"].encode("ascii") == wire.MAGIC
    assert SCHEMA["byte_order"] == "little-endian"
    limits = SCHEMA["limits"]
    assert limits["max_targets"] == wire.MAX_TARGETS
    assert limits["max_vehicles"] == wire.MAX_VEHICLES
    assert limits["max_range_m"] == wire.MAX_RANGE_M
    assert limits["max_status_bytes"] == wire.MAX_STATUS_BYTES
    assert limits["max_reason_bytes"] == wire.MAX_REASON_BYTES
    assert limits["pd_relative_tolerance"] == wire.PD_RELATIVE_TOLERANCE
    assert limits["simulator_sender"] == wire.SIMULATOR_SENDER
    assert tuple(SCHEMA["drop_reasons"]) == wire.WIRE_REASONS
    example = SCHEMA["fleet"]["example"]
    assert wire.fleet_id(example["name"]) == example["id"] == zlib.crc32(b"default")
    for header in SCHEMA["headers"].values():
        size = sum(
            SCHEMA["types"][f["type"]]["size_bytes"] * math.prod(f["shape"])
            for f in header["fields"]
        )
        assert size == header["size_bytes"]
    assert SCHEMA["headers"]["common"]["size_bytes"] == wire._HEADER.size
    assert SCHEMA["headers"]["short"]["size_bytes"] == wire._SHORT_HEADER.size


def test_every_message_type_is_in_the_schema_and_back() -> None:
    assert {m.name: m.value for m in wire.MessageType} == {
        m["name"]: m["type"] for m in SCHEMA["messages"]
    }
    classes = {m["class"] for m in SCHEMA["messages"] if m["header"] == "common"}
    assert classes == {cls.__name__ for cls in get_args(wire.Message)}
    assert classes == {cls.__name__ for cls in wire._TYPE_OF}
    for cls, code in wire._TYPE_OF.items():
        assert MESSAGES[code.name]["class"] == cls.__name__


@pytest.mark.parametrize("name", list(MESSAGES))
def test_every_field_of_a_message_class_is_in_the_schema(name: str) -> None:
    message = MESSAGES[name]
    if message["class"] is None:
        assert name == "COMMAND"
        assert tuple(_fields(message)[-1]["enum"]) == wire.COMMANDS
        return
    cls = getattr(wire, message["class"])
    attributes = {f["attribute"] for f in _fields(message) if "attribute" in f}
    assert attributes == {f.name for f in dataclasses.fields(cls)}
    assert len({f["name"] for f in _fields(message)}) == len(_fields(message))


def test_every_key_is_in_the_schema_and_back() -> None:
    in_code = {n for n in wire.__all__ if n.startswith("key_")} | {"key_all"}
    in_schema = {k["wire_function"] for k in SCHEMA["keys"] + SCHEMA["wildcards"]}
    assert in_code == in_schema
    for key in SCHEMA["keys"]:
        function = getattr(wire, key["wire_function"])
        concrete = key["expression"].format(fleet=FLEET, sysid=7)
        args = (FLEET, 7) if "{sysid}" in key["expression"] else (FLEET,)
        assert function(*args) == concrete
        info = wire.parse_key(concrete)
        assert info is not None and info.kind == key["name"]
        assert info.sysid == (7 if "{sysid}" in key["expression"] else None)
        assert key["message"] is None or key["message"] in MESSAGES
    (per_uav,) = [w for w in SCHEMA["wildcards"] if w["wire_function"] == "key_all"]
    assert tuple(per_uav["kinds"]) == wire.KEY_KINDS
    for kind in per_uav["kinds"]:
        assert wire.key_all(FLEET, kind) == per_uav["expression"].format(fleet=FLEET, kind=kind)
    (alive,) = [w for w in SCHEMA["wildcards"] if w["wire_function"] == "key_alive_all"]
    assert wire.key_alive_all(FLEET) == alive["expression"].format(fleet=FLEET)


@pytest.mark.parametrize("sample", list(SAMPLES))
def test_encoder_output_is_the_schema_layout(sample: str) -> None:
    schema = _schema_of(sample)
    message = SAMPLES[sample]()
    payload = _encode(sample, message)
    values = schema_decode(schema, payload)  # size: every byte accounted for
    assert values["magic"] == SCHEMA["magic"].encode("ascii")
    assert values["version"] == SCHEMA["wire_version"]
    assert values["type"] == schema["type"]
    if schema["header"] == "common":
        assert values["fleet"] == zlib.crc32(FLEET.encode("ascii"))
    for field in _fields(schema):
        if schema["class"] is None and field["name"] == "command":
            assert values["command"].decode("utf-8") == message
        elif "attribute" in field:
            expected = _attribute_value(field, message)
            assert _same(field, values[field["name"]], expected), field["name"]
    counts = {f["name"]: values[f["name"]] for f in schema["fields"] if f.get("count")}
    assert len(payload) == eval(schema["size_bytes"], {"__builtins__": {}}, counts)
    # and the other way: what the schema writes is what the encoder wrote, and it decodes
    assert schema_encode(schema, values) == payload
    _decode(schema["name"], schema_encode(schema, values))


def _resized(schema: dict[str, Any], values: Values, count: str, size: int) -> Values:
    """``values`` with count field ``count`` set to ``size`` and every array it sizes resized."""
    out = dict(values)
    out[count] = size
    for field in schema["fields"]:
        if count not in [d for d in field["shape"] if isinstance(d, str)]:
            continue
        value = values[field["name"]]
        if field["type"] == "bytes":
            json_object = b"{}" if "JSON" in field.get("encoding", "") else b""
            out[field["name"]] = json_object.ljust(size, b" ")
        elif field.get("unique"):
            out[field["name"]] = np.arange(1, size + 1)
        else:
            out[field["name"]] = np.resize(value, (size, *np.shape(value)[1:]))
    return out


def _with_first(values: Values, name: str, value: Any) -> Values:
    out = dict(values)
    array = np.array(values[name], dtype=np.float64)
    array.reshape(-1)[0] = value
    out[name] = array
    return out


def _violations(sample: str) -> list[tuple[str, Values, Values | None]]:
    """(what, payload values the decoder must refuse, the in-bounds edge it must accept)."""
    schema = _schema_of(sample)
    values = schema_decode(schema, _encode(sample, SAMPLES[sample]()))
    cases: list[tuple[str, Values, Values | None]] = []
    for field in _fields(schema):
        name = field["name"]
        if "value" in field:
            wrong = dict(values)
            good = values[name]
            wrong[name] = b"XX" if isinstance(good, bytes) else int(good) + 1
            cases.append((f"{name} != {field['value']}", wrong, None))
        if "enum" in field and field["type"] == "bytes":
            wrong = dict(values)
            wrong[name] = b"track sideways"
            wrong["L"] = len(wrong[name])
            cases.append((f"{name} outside enum", wrong, None))
        elif "enum" in field:
            bad = sorted(set(range(max(field["enum"]) + 2)) - set(field["enum"]))
            for value in bad:
                wrong = dict(values)
                wrong[name] = value
                cases.append((f"{name}={value}", wrong, None))
        bounds = field.get("bounds", {})
        if field.get("count") and "max" in bounds:
            top = bounds["max"]
            edge = _resized(schema, values, name, top)
            cases.append((f"{name}={top + 1}", _resized(schema, values, name, top + 1), edge))
        elif field["type"] == "f64":
            for side, direction in (("min", -math.inf), ("max", math.inf)):
                if side in bounds:
                    limit = float(bounds[side])
                    beyond = float(np.nextafter(limit, direction))
                    cases.append(
                        (
                            f"{name} {side} {limit}",
                            _with_first(values, name, beyond),
                            _with_first(values, name, limit),
                        )
                    )
        if field.get("finite"):
            for bad_float in (math.nan, math.inf, -math.inf):
                cases.append((f"{name}={bad_float}", _with_first(values, name, bad_float), None))
        if field.get("unique") and len(values[name]) >= 2:
            wrong = dict(values)
            ids = np.array(values[name])
            ids[1] = ids[0]
            wrong[name] = ids
            cases.append((f"{name} duplicated", wrong, None))
        if "constraint" in field:  # symmetric positive definite
            cases.append((f"{name} not PD", _with_first(values, name, -1e6), None))
    return cases


@pytest.mark.parametrize("sample", list(SAMPLES))
def test_decoder_refuses_what_the_schema_forbids(sample: str) -> None:
    name = _schema_of(sample)["name"]
    schema = _schema_of(sample)
    cases = _violations(sample)
    stated = [f for f in _fields(schema) if {"value", "enum", "bounds", "finite"} & set(f)]
    assert cases or not stated
    for what, wrong, edge in cases:
        if edge is not None:  # control: the edge itself is accepted
            _decode(name, schema_encode(schema, edge))
        with pytest.raises(wire.WireError):
            _decode(name, schema_encode(schema, wrong))
            pytest.fail(f"{sample}: {what} was accepted")


def test_the_schema_states_the_bounds_the_code_enforces() -> None:
    """A guard against a schema that simply states nothing: the known limits are all there."""
    stated = {
        (m["name"], f["name"]): f.get("bounds", {}).get("max", f.get("enum"))
        for m in SCHEMA["messages"]
        for f in m["fields"]
        if "bounds" in f or "enum" in f
    }
    assert stated[("DEKF", "M")] == wire.MAX_TARGETS
    assert stated[("DEKF", "n")] == [4, 6]
    assert stated[("RANGES", "range_m")] == wire.MAX_RANGE_M
    assert stated[("TRUTH", "N")] == wire.MAX_VEHICLES
    assert stated[("CLOCK", "kind")] == [k.value for k in wire.ClockKind]
    assert stated[("STATUS", "L")] == wire.MAX_STATUS_BYTES
    assert stated[("REPLY", "L")] == wire.MAX_REASON_BYTES


@pytest.mark.parametrize("sample", list(SAMPLES))
def test_decoder_accepts_every_value_the_schema_allows(sample: str) -> None:
    """The other side of the refusals: each enum value of a scalar field is accepted."""
    schema = _schema_of(sample)
    values = schema_decode(schema, _encode(sample, SAMPLES[sample]()))
    for field in schema["fields"]:
        if "enum" not in field or field.get("count") or field["type"] == "bytes":
            continue
        for value in field["enum"]:
            decoded = _decode(
                schema["name"], schema_encode(schema, {**values, field["name"]: value})
            )
            assert int(getattr(decoded, field["attribute"])) == value
    for field in schema["fields"]:
        if field["type"] == "bytes" and "enum" in field:
            for text in field["enum"]:
                raw = text.encode("utf-8")
                assert (
                    _decode(
                        schema["name"],
                        schema_encode(schema, {**values, "L": len(raw), field["name"]: raw}),
                    )
                    == text
                )


def test_the_worked_example_in_protocol_md_is_what_the_encoder_writes() -> None:
    text = (ROOT / "docs" / "protocol.md").read_text()
    block = text.split("Those 52 bytes, in hex", 1)[1].split("```text", 1)[1].split("```", 1)[0]
    documented = bytes.fromhex(block)
    message = wire.RangesMessage(
        sender=1, k=120, t_s=12.0, target_ids=np.array([1, 2]), range_m=np.array([84.2, 61.7])
    )
    assert documented == wire.encode_ranges(message, "default")
    assert len(documented) == eval(MESSAGES["RANGES"]["size_bytes"], {"__builtins__": {}}, {"M": 2})
