"""Properties of estimator.wire: exact round trips, and decode raising WireError only.

The fuzz corpus is seeded (reproducible) and holds more than 10,000 payloads: bit flips,
truncations, extensions, random bytes (with and without a valid header), NaN/Inf injected into
every float slot, and non-positive-definite Ω̃ written over a valid one.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from estimator import wire
from estimator.wire import (
    MAX_RANGE_M,
    ClockKind,
    ClockMessage,
    DekfMessage,
    GammaMessage,
    PoseMessage,
    RangesMessage,
    StatusMessage,
    TruthMessage,
    WireError,
)

FLEET = "prop"
HEADER_SIZE = 26
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(allow_nan=False, allow_infinity=False)
sysid = st.integers(0, 65535)
step = st.integers(-(2**63), 2**63 - 1)


def finite_array(shape: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, shape, elements=finite)


def unique_ids(count: int, hi: int) -> st.SearchStrategy[np.ndarray]:
    return st.lists(st.integers(0, hi), min_size=count, max_size=count, unique=True).map(
        lambda ids: np.array(ids, dtype=np.int64)
    )


@st.composite
def dekf_messages(draw: st.DrawFn) -> DekfMessage:
    n = draw(st.sampled_from([4, 6]))
    m = draw(st.integers(0, 5))
    # Ω = A Aᵀ + c I with bounded A: symmetric positive definite, well conditioned.
    a = draw(hnp.arrays(np.float64, (m, n, n), elements=st.floats(-1e3, 1e3)))
    c = draw(st.floats(1e-2, 1e6))
    omega = a @ np.swapaxes(a, -1, -2) + c * np.eye(n)
    return DekfMessage(
        sender=draw(sysid),
        k=draw(step),
        t_s=draw(finite),
        degree=draw(st.integers(0, 65535)),
        target_ids=draw(unique_ids(m, 2**32 - 1)),
        information_vector=draw(finite_array((m, n))),
        information_matrix=omega,
    )


@st.composite
def ranges_messages(draw: st.DrawFn) -> RangesMessage:
    m = draw(st.integers(0, 8))
    return RangesMessage(
        sender=draw(sysid),
        k=draw(step),
        t_s=draw(finite),
        target_ids=draw(unique_ids(m, 2**32 - 1)),
        range_m=draw(hnp.arrays(np.float64, (m,), elements=st.floats(0.0, MAX_RANGE_M))),
    )


@st.composite
def truth_messages(draw: st.DrawFn) -> TruthMessage:
    m = draw(st.integers(0, 5))
    n = draw(st.integers(0, 5))
    return TruthMessage(
        sender=draw(sysid),
        k=draw(step),
        t_s=draw(finite),
        target_ids=draw(unique_ids(m, 2**32 - 1)),
        target_position_ned_m=draw(finite_array((m, 3))),
        target_velocity_ned_mps=draw(finite_array((m, 3))),
        vehicle_sysids=draw(unique_ids(n, 65535)),
        vehicle_position_ned_m=draw(finite_array((n, 3))),
        vehicle_attitude_rad=draw(finite_array((n, 3))),
    )


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**12), 10**12) | finite | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4)
    ),
    max_leaves=12,
)

messages = st.one_of(
    dekf_messages(),
    st.builds(
        GammaMessage,
        sender=sysid,
        k=step,
        t_s=finite,
        gamma_rad=finite,
        gamma_rate_rad_s=finite,
        slot_rad=finite,
    ),
    st.builds(
        PoseMessage,
        sender=sysid,
        k=step,
        t_s=finite,
        position_ned_m=finite_array((3,)),
        velocity_ned_mps=finite_array((3,)),
        attitude_rad=finite_array((3,)),
    ),
    ranges_messages(),
    truth_messages(),
    st.builds(
        ClockMessage,
        kind=st.sampled_from(list(ClockKind)),
        sender=sysid,
        k=step,
        t_s=finite,
        setpoint_sequence=st.integers(0, 65535),
        epoch_unix_s=st.floats(0.0, 1e12),
    ),
    st.builds(
        StatusMessage,
        sender=sysid,
        k=step,
        t_s=finite,
        body=st.dictionaries(st.text(max_size=8), json_values, max_size=5),
    ),
)


def fields_equal(a: object, b: object) -> bool:
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:  # type: ignore[attr-defined]
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif x != y:
            return False
    return True


@SETTINGS
@given(messages)
def test_round_trip_is_exact(message: wire.Message) -> None:
    payload = wire.encode(message, FLEET)
    decoded = wire.decode(payload, fleet=FLEET, expected_sender=message.sender)
    assert fields_equal(message, decoded)
    assert wire.encode(decoded, FLEET) == payload


def decode_or_wire_error(payload: bytes) -> wire.Message | None:
    """Decode; a WireError is a valid outcome, any other exception fails the test."""
    try:
        message = wire.decode(payload, fleet=FLEET)
    except WireError as error:
        assert error.reason in wire.WIRE_REASONS
        return None
    if isinstance(message, StatusMessage):
        assert_finite_json(message.body)
    else:
        # Every accepted binary payload is canonical: re-encoding gives the same bytes.
        assert wire.encode(message, FLEET) == payload
    # The decoder's own checks (it skips __post_init__) admit nothing the constructor rejects.
    rebuilt = type(message)(
        **{name: getattr(message, name) for name in message.__dataclass_fields__}  # type: ignore[union-attr]
    )
    assert fields_equal(rebuilt, message)
    return message


def assert_finite_json(value: Any) -> None:
    """Every number in a decoded status body is a finite float64 (ints: float() of it too)."""
    if isinstance(value, dict):
        for item in value.values():
            assert_finite_json(item)
    elif isinstance(value, list):
        for item in value:
            assert_finite_json(item)
    elif isinstance(value, int | float) and not isinstance(value, bool):
        assert math.isfinite(float(value)), value


# JSON number tokens, many beyond float64 (json.loads makes ``1e999`` inf): exponents to ±400,
# integers to 400 digits.
json_numbers = st.one_of(
    st.integers(-(10**400), 10**400).map(str),
    st.builds(
        "{}{}.{}e{}".format,
        st.sampled_from(["", "-"]),
        st.integers(0, 10**20),
        st.integers(0, 10**6),
        st.integers(-400, 400),
    ),
    st.sampled_from(["1e999", "-1e999", "1E309", "1.7976931348623157e308", "1.8e308", "0e9999"]),
)
json_leaves = st.one_of(
    json_numbers.map(lambda token: (token, [token])),
    st.sampled_from(["true", "false", "null"]).map(lambda token: (token, [])),
    st.text(max_size=6).map(lambda text: (json.dumps(text), [])),
)
JsonText = tuple[str, list[str]]  # (JSON text, its number tokens)


def json_containers(children: st.SearchStrategy[JsonText]) -> st.SearchStrategy[JsonText]:
    def array(items: list[JsonText]) -> JsonText:
        return "[" + ",".join(t for t, _ in items) + "]", [n for _, ns in items for n in ns]

    def obj(items: dict[str, JsonText]) -> JsonText:
        text = ",".join(f"{json.dumps(key)}:{t}" for key, (t, _) in items.items())
        return "{" + text + "}", [n for _, ns in items.values() for n in ns]

    return st.lists(children, max_size=4).map(array) | st.dictionaries(
        st.text(max_size=4), children, max_size=4
    ).map(obj)


json_texts = st.recursive(json_leaves, json_containers, max_leaves=10)


@SETTINGS
@given(st.dictionaries(st.text(max_size=4), json_texts, max_size=5), sysid, step, finite)
def test_decoded_status_bodies_hold_finite_numbers_only(
    members: dict[str, JsonText], sender: int, k: int, t_s: float
) -> None:
    text = "{" + ",".join(f"{json.dumps(key)}:{t}" for key, (t, _) in members.items()) + "}"
    tokens = [n for _, ns in members.values() for n in ns]
    body = text.encode("utf-8")
    header = struct.pack(
        "<2sBBIHqd", b"HW", wire.WIRE_VERSION, 7, wire.fleet_id(FLEET), sender, k, t_s
    )
    payload = header + struct.pack("<I", len(body)) + body
    beyond = [n for n in tokens if math.isinf(float(n))]  # float("1" + 400 zeros) is inf too
    try:
        message = wire.decode(payload, fleet=FLEET, expected_type=StatusMessage)
    except WireError as error:
        assert beyond and error.reason == "nonfinite", (error, tokens)
        return
    assert not beyond, beyond
    assert_finite_json(message.body)
    assert message.body == json.loads(text)


@SETTINGS
@given(st.binary(max_size=600))
def test_random_bytes_raise_wire_error_only(payload: bytes) -> None:
    decode_or_wire_error(payload)


@SETTINGS
@given(
    st.sampled_from(list(wire.MessageType)[:7]),
    st.binary(min_size=0, max_size=600),
)
def test_valid_header_random_body(message_type: wire.MessageType, body: bytes) -> None:
    header = struct.pack(
        "<2sBBIHqd", b"HW", wire.WIRE_VERSION, message_type, wire.fleet_id(FLEET), 1, 0, 0.0
    )
    decode_or_wire_error(header + body)


@SETTINGS
@given(messages, st.data())
def test_mutations_raise_wire_error_only(message: wire.Message, data: st.DataObject) -> None:
    original = wire.encode(message, FLEET)
    cut = data.draw(st.integers(0, len(original) - 1))
    with pytest.raises(WireError):  # a truncated message never decodes
        wire.decode(original[:cut], fleet=FLEET)
    payload = bytearray(original)
    flips = data.draw(st.lists(st.integers(0, 8 * len(payload) - 1), min_size=1, max_size=6))
    for bit in flips:
        payload[bit // 8] ^= 1 << (bit % 8)
    # The wire has no checksum (the transport's protects it): a flipped count can turn the bytes
    # into another well-formed message, e.g. 6 ranges into 4 of a payload cut at 76 bytes. What
    # decodes must then be exactly that message (canonical), never a misread one.
    decode_or_wire_error(bytes(payload))
    decode_or_wire_error(bytes(payload[:cut]))


@SETTINGS
@given(st.binary(max_size=300))
def test_command_decoders_raise_wire_error_only(payload: bytes) -> None:
    for decoder in (wire.decode_command, wire.decode_reply):
        with contextlib.suppress(WireError):
            decoder(payload)


# ---------------------------------------------------------------------------------- fuzz corpus


def seed_messages(rng: np.random.Generator) -> list[wire.Message]:
    result: list[wire.Message] = []
    for n in (4, 6):
        for m in (1, 3):
            a = rng.normal(size=(m, n, n))
            result.append(
                DekfMessage(
                    sender=2,
                    k=100,
                    t_s=10.0,
                    degree=2,
                    target_ids=np.arange(1, m + 1),
                    information_vector=rng.normal(size=(m, n)),
                    information_matrix=a @ np.swapaxes(a, -1, -2) + np.eye(n),
                )
            )
    result += [
        GammaMessage(sender=1, k=1, t_s=0.1, gamma_rad=7.0, gamma_rate_rad_s=0.2, slot_rad=2.1),
        PoseMessage(
            sender=1,
            k=1,
            t_s=0.1,
            position_ned_m=rng.normal(size=3),
            velocity_ned_mps=rng.normal(size=3),
            attitude_rad=rng.normal(size=3),
        ),
        RangesMessage(sender=3, k=20, t_s=2.0, target_ids=np.arange(3), range_m=rng.random(3)),
        TruthMessage(
            k=5,
            t_s=0.5,
            target_ids=np.arange(1, 4),
            target_position_ned_m=rng.normal(size=(3, 3)),
            target_velocity_ned_mps=rng.normal(size=(3, 3)),
            vehicle_sysids=np.arange(1, 4),
            vehicle_position_ned_m=rng.normal(size=(3, 3)),
            vehicle_attitude_rad=rng.normal(size=(3, 3)),
        ),
        ClockMessage(kind=ClockKind.STEP, sender=0, k=5, t_s=0.5),
        ClockMessage(kind=ClockKind.ACK, sender=2, k=5, t_s=0.5, setpoint_sequence=17),
        StatusMessage(sender=2, k=5, t_s=0.5, body={"mode": "GUIDED", "sigma_m": [1.0, 2.5]}),
    ]
    return result


def float_slots(message: wire.Message) -> list[int]:
    """Byte offsets of every float64 in the encoded message (t_s included)."""
    payload_size = len(wire.encode(message, FLEET))
    slots = [18]
    if isinstance(message, GammaMessage):
        slots += [HEADER_SIZE, HEADER_SIZE + 8, HEADER_SIZE + 16]  # then N and the live sysids
    elif isinstance(message, PoseMessage):
        slots += list(range(HEADER_SIZE, payload_size, 8))
    elif isinstance(message, DekfMessage):
        start = HEADER_SIZE + 5 + 4 * message.target_ids.shape[0]
        slots += list(range(start, payload_size, 8))
    elif isinstance(message, RangesMessage):
        start = HEADER_SIZE + 2 + 4 * message.target_ids.shape[0]
        slots += list(range(start, payload_size, 8))
    elif isinstance(message, ClockMessage):
        slots += [HEADER_SIZE + 3]
    return slots


def corpus(rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    """(kind, payload) pairs; kinds other than "flip"/"random" must all be rejected."""
    seeds = seed_messages(rng)
    encoded = [wire.encode(message, FLEET) for message in seeds]
    for _ in range(4000):
        flipped = bytearray(encoded[rng.integers(len(encoded))])
        for bit in rng.integers(0, 8 * len(flipped), size=rng.integers(1, 9)):
            flipped[bit // 8] ^= 1 << (bit % 8)
        yield "flip", bytes(flipped)
    for _ in range(1500):
        payload = encoded[rng.integers(len(encoded))]
        yield "truncate", payload[: rng.integers(0, len(payload))]
    for _ in range(1500):
        payload = encoded[rng.integers(len(encoded))]
        yield "extend", payload + rng.bytes(int(rng.integers(1, 64)))
    for _ in range(1500):
        yield "random", rng.bytes(int(rng.integers(0, 400)))
    for _ in range(1000):  # a valid header in front of garbage
        payload = encoded[rng.integers(len(encoded))]
        yield "random", payload[:HEADER_SIZE] + rng.bytes(int(rng.integers(0, 400)))
    bad_floats = [float("nan"), float("inf"), float("-inf")]
    for _ in range(1500):
        index = int(rng.integers(len(seeds)))
        slots = float_slots(seeds[index])
        poisoned = bytearray(encoded[index])
        struct.pack_into("<d", poisoned, int(rng.choice(slots)), bad_floats[rng.integers(3)])
        yield "nan", bytes(poisoned)
    dekf_seeds = [(m, p) for m, p in zip(seeds, encoded, strict=True) if isinstance(m, DekfMessage)]
    for _ in range(1000):
        message, original = dekf_seeds[rng.integers(len(dekf_seeds))]
        assert isinstance(message, DekfMessage)
        m, n = message.information_vector.shape
        target = int(rng.integers(m))
        # Symmetric with at least one negative eigenvalue: Ω = Q diag(λ) Qᵀ, λ₀ < 0.
        q = np.linalg.qr(rng.normal(size=(n, n)))[0]
        eigenvalues = np.asarray(rng.uniform(0.5, 10.0, size=n))
        eigenvalues[0] = -rng.uniform(0.1, 10.0) if rng.random() < 0.8 else 0.0
        omega = q @ np.diag(eigenvalues) @ q.T
        rows, cols = np.triu_indices(n)
        indefinite = bytearray(original)
        upper = n * (n + 1) // 2
        start = HEADER_SIZE + 5 + 4 * m + 8 * m * n + 8 * upper * target
        indefinite[start : start + 8 * upper] = omega[rows, cols].astype("<f8").tobytes()
        yield "not_pd", bytes(indefinite)


EXPECTED_REASON = {"truncate": "length", "extend": "length", "nan": "nonfinite", "not_pd": "not_pd"}


def test_fuzz_corpus_gives_wire_error_only() -> None:
    rng = np.random.default_rng(20240607)
    counts: dict[str, int] = {}
    accepted_flips = 0
    for kind, payload in corpus(rng):
        counts[kind] = counts.get(kind, 0) + 1
        message = decode_or_wire_error(payload)
        if kind in EXPECTED_REASON:
            assert message is None, kind
            with pytest.raises(WireError) as info:
                wire.decode(payload, fleet=FLEET)
            assert info.value.reason == EXPECTED_REASON[kind], (kind, info.value)
        elif message is not None:
            accepted_flips += 1
    assert sum(counts.values()) >= 10_000
    assert counts["nan"] >= 1000 and counts["not_pd"] >= 1000
    # Flipped mantissa bits give valid but different messages; header flips do not.
    assert 0 < accepted_flips < counts["flip"]
