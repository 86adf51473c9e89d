"""Unit tests of estimator.wire: layouts checked by hand, round trips, every rejection reason."""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Callable

import numpy as np
import pytest

from estimator import wire
from estimator.wire import (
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

FLEET = "demo"
HEADER = struct.Struct("<2sBBIHqd")


def spd(n: int, m: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(m, n, n))
    return a @ np.swapaxes(a, -1, -2) + n * np.eye(n)


def dekf(n: int = 6, m: int = 3, **overrides: object) -> DekfMessage:
    fields: dict[str, object] = {
        "sender": 2,
        "k": 123,
        "t_s": 12.3,
        "degree": 2,
        "target_ids": np.arange(1, m + 1),
        "information_vector": np.random.default_rng(1).normal(size=(m, n)),
        "information_matrix": spd(n, m),
    }
    fields.update(overrides)
    return DekfMessage(**fields)  # type: ignore[arg-type]


def gamma() -> GammaMessage:
    return GammaMessage(
        sender=3, k=-4, t_s=-0.4, gamma_rad=123.456, gamma_rate_rad_s=-0.1, slot_rad=2.0,
        live_sysids=np.array([1, 3, 700]),
    )  # fmt: skip


def pose() -> PoseMessage:
    return PoseMessage(
        sender=1,
        k=7,
        t_s=0.7,
        position_ned_m=np.array([1.0, -2.0, -30.0]),
        velocity_ned_mps=np.array([0.1, 0.2, -0.0]),
        attitude_rad=np.array([np.pi, -np.pi / 2, 1e-300]),
    )


def ranges(m: int = 2) -> RangesMessage:
    return RangesMessage(
        sender=1, k=20, t_s=2.0, target_ids=np.arange(10, 10 + m), range_m=np.linspace(0, 99, m)
    )


def truth() -> TruthMessage:
    rng = np.random.default_rng(5)
    return TruthMessage(
        k=1,
        t_s=0.1,
        target_ids=np.array([1, 2, 3]),
        target_position_ned_m=rng.normal(size=(3, 3)),
        target_velocity_ned_mps=rng.normal(size=(3, 3)),
        vehicle_sysids=np.array([1, 2]),
        vehicle_position_ned_m=rng.normal(size=(2, 3)),
        vehicle_attitude_rad=rng.normal(size=(2, 3)),
    )


def clock(kind: ClockKind = ClockKind.ACK) -> ClockMessage:
    return ClockMessage(
        kind=kind, sender=2, k=9, t_s=0.9, setpoint_sequence=65535, epoch_unix_s=1.7e9
    )


def status() -> StatusMessage:
    return StatusMessage(
        sender=2,
        k=3,
        t_s=0.3,
        body={"mode": "GUIDED", "armed": True, "estimates": [{"id": 1, "sigma_m": 3.5}]},
    )


ALL_MESSAGES = [dekf(6), dekf(4), gamma(), pose(), ranges(), truth(), clock(), status()]


def reason_of(payload: bytes, **kwargs: object) -> str:
    kwargs.setdefault("fleet", FLEET)
    with pytest.raises(WireError) as info:
        wire.decode(payload, **kwargs)  # type: ignore[call-overload]
    return info.value.reason


# ---------------------------------------------------------------------------------- layout


def test_header_layout_by_hand() -> None:
    payload = wire.encode(gamma(), FLEET)
    assert len(payload) == 26 + 24 + 2 + 3 * 2
    assert payload[:2] == b"HW"
    assert payload[2] == 2  # version
    assert payload[3] == 2  # GAMMA
    assert payload[4:8] == zlib.crc32(b"demo").to_bytes(4, "little")
    assert payload[8:10] == (3).to_bytes(2, "little")
    assert payload[10:18] == (-4).to_bytes(8, "little", signed=True)
    assert struct.unpack("<d", payload[18:26]) == (-0.4,)
    assert struct.unpack("<3d", payload[26:50]) == (123.456, -0.1, 2.0)
    assert struct.unpack("<H3H", payload[50:]) == (3, 1, 3, 700)  # N, then the live sysids


def test_dekf_layout_upper_triangle_by_hand() -> None:
    omega = np.array(
        [
            [10.0, 1.0, 2.0, 3.0],
            [1.0, 11.0, 4.0, 5.0],
            [2.0, 4.0, 12.0, 6.0],
            [3.0, 5.0, 6.0, 13.0],
        ]
    )
    message = dekf(
        n=4,
        m=1,
        target_ids=np.array([7]),
        information_vector=np.array([[0.5, 1.5, 2.5, 3.5]]),
        information_matrix=omega[None],
    )
    payload = wire.encode(message, FLEET)
    # 26 header + (u16 degree, u16 M, u8 n) + 1 id + 4 z + 10 upper-triangle values
    assert len(payload) == 26 + 5 + 4 + 4 * 8 + 10 * 8
    assert struct.unpack_from("<HHB", payload, 26) == (2, 1, 4)
    assert struct.unpack_from("<I", payload, 31) == (7,)
    assert struct.unpack_from("<4d", payload, 35) == (0.5, 1.5, 2.5, 3.5)
    upper = struct.unpack_from("<10d", payload, 67)
    assert upper == (10.0, 1.0, 2.0, 3.0, 11.0, 4.0, 5.0, 12.0, 6.0, 13.0)


def test_dekf_size_for_paper_case() -> None:
    # 3 targets, n = 6: 26 + 5 + 3·(4 + 48 + 21·8) bytes
    assert len(wire.encode(dekf(6, 3), FLEET)) == 26 + 5 + 3 * (4 + 48 + 168)


# ---------------------------------------------------------------------------------- round trips


def assert_same(a: object, b: object) -> None:
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:  # type: ignore[attr-defined]
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape
            assert x.tobytes() == y.tobytes(), name  # bit-exact, -0.0 included
        else:
            assert x == y, name


@pytest.mark.parametrize("message", ALL_MESSAGES, ids=lambda m: type(m).__name__)
def test_round_trip(message: wire.Message) -> None:
    payload = wire.encode(message, FLEET)
    decoded = wire.decode(payload, fleet=FLEET, expected_sender=message.sender)
    assert_same(message, decoded)
    assert wire.encode(decoded, FLEET) == payload


@pytest.mark.parametrize("n", [4, 6])
def test_dekf_round_trip_float64_exact(n: int) -> None:
    vector = np.full((2, n), 0.1)
    vector[0, 0] = 1.0 / 3.0
    vector[1, -1] = -0.0
    vector[1, 0] = 5e-324  # smallest subnormal survives
    matrix = spd(n, 2) * (1.0 + 2.0**-52)
    message = dekf(n=n, m=2, information_vector=vector, information_matrix=matrix)
    decoded = wire.decode(wire.encode_dekf(message, FLEET), fleet=FLEET, expected_type=DekfMessage)
    assert decoded.state_size == n
    assert decoded.information_vector.tobytes() == vector.tobytes()
    assert decoded.information_matrix.tobytes() == matrix.tobytes()
    assert np.signbit(decoded.information_vector[1, -1])


def test_named_encoders_match_generic() -> None:
    pairs: list[tuple[Callable[..., bytes], wire.Message]] = [
        (wire.encode_dekf, dekf()),
        (wire.encode_gamma, gamma()),
        (wire.encode_pose, pose()),
        (wire.encode_ranges, ranges()),
        (wire.encode_truth, truth()),
        (wire.encode_clock, clock()),
        (wire.encode_status, status()),
    ]
    for encoder, message in pairs:
        assert encoder(message, FLEET) == wire.encode(message, FLEET)


def test_empty_collections_round_trip() -> None:
    empty_ranges = RangesMessage(sender=1, k=0, t_s=0.0, target_ids=[], range_m=[])  # type: ignore[arg-type]
    decoded = wire.decode(wire.encode(empty_ranges, FLEET), fleet=FLEET)
    assert isinstance(decoded, RangesMessage) and decoded.target_ids.shape == (0,)
    empty_dekf = dekf(
        n=4, m=0, information_vector=np.zeros((0, 4)), information_matrix=np.zeros((0, 4, 4))
    )
    decoded_dekf = wire.decode(wire.encode(empty_dekf, FLEET), fleet=FLEET)
    assert isinstance(decoded_dekf, DekfMessage) and decoded_dekf.state_size == 4


def test_clock_kinds_round_trip() -> None:
    for kind in ClockKind:
        message = clock(kind)
        decoded = wire.decode(wire.encode(message, FLEET), fleet=FLEET, expected_type=ClockMessage)
        assert decoded.kind is kind
        assert decoded.setpoint_sequence == 65535 and decoded.epoch_unix_s == 1.7e9


def test_only_the_simulator_sender_paces_the_fleet() -> None:
    step = ClockMessage(kind=ClockKind.STEP, sender=wire.SIMULATOR_SENDER, k=1, t_s=0.1)
    assert wire.SIMULATOR_SENDER == 0 and step.from_simulator
    payload = bytearray(wire.encode(step, FLEET))
    struct.pack_into("<H", payload, 8, 3)  # the header's sender: companion 3
    decoded = wire.decode(bytes(payload), fleet=FLEET, expected_type=ClockMessage)
    assert decoded.kind is ClockKind.STEP and decoded.sender == 3 and not decoded.from_simulator


def test_status_accepts_numpy_values() -> None:
    message = StatusMessage(
        sender=1, k=0, t_s=0.0, body={"x": np.float64(0.25), "v": np.arange(3), "n": np.int32(4)}
    )
    decoded = wire.decode(wire.encode(message, FLEET), fleet=FLEET, expected_type=StatusMessage)
    assert decoded.body == {"x": 0.25, "v": [0, 1, 2], "n": 4}


def test_arrays_are_read_only_copies() -> None:
    source = np.array([1.0, 2.0, 3.0])
    message = PoseMessage(
        sender=1, k=0, t_s=0.0, position_ned_m=source, velocity_ned_mps=source, attitude_rad=source
    )
    source[0] = 99.0
    assert message.position_ned_m[0] == 1.0
    with pytest.raises(ValueError):
        message.position_ned_m[0] = 5.0


def test_slightly_asymmetric_matrix_is_mirrored_from_upper_triangle() -> None:
    matrix = spd(4, 1)
    matrix[0, 1, 0] += 1e-13 * matrix[0, 1, 0]
    message = dekf(n=4, m=1, information_matrix=matrix)
    assert np.array_equal(message.information_matrix, np.swapaxes(message.information_matrix, 1, 2))
    assert message.information_matrix[0, 1, 0] == matrix[0, 0, 1]


def test_pd_relative_tolerance() -> None:
    eigenvectors = np.linalg.qr(np.random.default_rng(3).normal(size=(4, 4)))[0]
    well = eigenvectors @ np.diag([1.0, 1e-3, 1e-6, 1e-10]) @ eigenvectors.T
    dekf(n=4, m=1, information_matrix=well[None])  # condition 1e10: accepted
    singular = eigenvectors @ np.diag([1.0, 1.0, 1.0, 1e-16]) @ eigenvectors.T
    with pytest.raises(WireError) as info:
        dekf(n=4, m=1, information_matrix=singular[None])
    assert info.value.reason == "not_pd"


# ---------------------------------------------------------------------------------- rejections


def test_magic_version_type() -> None:
    payload = bytearray(wire.encode(gamma(), FLEET))
    assert reason_of(b"XX" + bytes(payload[2:])) == "magic"
    other = bytes([wire.WIRE_VERSION + 1])
    assert reason_of(bytes(payload[:2]) + other + bytes(payload[3:])) == "version"
    assert reason_of(bytes(payload[:3]) + b"\x63" + bytes(payload[4:])) == "type"
    assert reason_of(bytes(payload), expected_type=PoseMessage) == "type"
    command = wire.encode_command("track stop")
    assert reason_of(command) == "length"  # a command is not a header message


def test_fleet_and_sender() -> None:
    payload = wire.encode(gamma(), "other-fleet")
    assert reason_of(payload) == "fleet"
    assert reason_of(wire.encode(gamma(), FLEET), expected_sender=4) == "sender"
    assert wire.decode(wire.encode(gamma(), FLEET), fleet=FLEET, expected_sender=3).sender == 3


def test_decode_sample_checks_key() -> None:
    payload = wire.encode(gamma(), FLEET)
    decoded = wire.decode_sample(wire.key_gamma(FLEET, 3), payload, fleet=FLEET)
    assert isinstance(decoded, GammaMessage)
    with pytest.raises(WireError) as info:
        wire.decode_sample(wire.key_gamma(FLEET, 4), payload, fleet=FLEET)
    assert info.value.reason == "sender"
    with pytest.raises(WireError) as info:
        wire.decode_sample(wire.key_gamma("else", 3), payload, fleet=FLEET)
    assert info.value.reason == "fleet"
    with pytest.raises(WireError) as info:
        wire.decode_sample(
            wire.key_gamma(FLEET, 3), payload, fleet=FLEET, expected_type=PoseMessage
        )
    assert info.value.reason == "type"
    truth_payload = wire.encode(truth(), FLEET)
    assert isinstance(
        wire.decode_sample(wire.key_truth(FLEET), truth_payload, fleet=FLEET), TruthMessage
    )


@pytest.mark.parametrize("message", ALL_MESSAGES, ids=lambda m: type(m).__name__)
def test_truncation_and_extension(message: wire.Message) -> None:
    payload = wire.encode(message, FLEET)
    assert reason_of(payload[:-1]) == "length"
    assert reason_of(payload + b"\x00") == "length"
    assert reason_of(payload[:10]) == "length"
    assert reason_of(b"") == "length"


def test_dekf_shape() -> None:
    payload = bytearray(wire.encode(dekf(n=4, m=1), FLEET))
    payload[30] = 5  # n
    assert reason_of(bytes(payload)) == "shape"
    payload[30] = 4
    struct.pack_into("<H", payload, 28, 65)  # M > 64
    assert reason_of(bytes(payload)) == "shape"
    with pytest.raises(WireError) as info:
        dekf(n=5, m=1, information_vector=np.zeros((1, 5)), information_matrix=np.eye(5)[None])
    assert info.value.reason == "shape"
    with pytest.raises(WireError) as info:
        dekf(n=4, m=65, information_vector=np.zeros((65, 4)), information_matrix=spd(4, 65))
    assert info.value.reason == "shape"
    with pytest.raises(WireError) as info:
        dekf(n=4, m=2, information_vector=np.zeros((2, 4)), information_matrix=spd(4, 3))
    assert info.value.reason == "shape"


def test_nonfinite() -> None:
    payload = bytearray(wire.encode(gamma(), FLEET))
    struct.pack_into("<d", payload, 18, float("nan"))  # t_s
    assert reason_of(bytes(payload)) == "nonfinite"
    payload = bytearray(wire.encode(gamma(), FLEET))
    struct.pack_into("<d", payload, 34, float("inf"))  # gamma rate
    assert reason_of(bytes(payload)) == "nonfinite"
    payload = bytearray(wire.encode(dekf(n=4, m=1), FLEET))
    struct.pack_into("<d", payload, 35 + 16, float("-inf"))  # information vector entry
    assert reason_of(bytes(payload)) == "nonfinite"
    payload = bytearray(wire.encode(dekf(n=4, m=1), FLEET))
    struct.pack_into("<d", payload, 67 + 8, float("nan"))  # Ω upper entry
    assert reason_of(bytes(payload)) == "nonfinite"
    with pytest.raises(WireError) as info:
        PoseMessage(
            sender=1,
            k=0,
            t_s=0.0,
            position_ned_m=np.array([0.0, np.nan, 0.0]),
            velocity_ned_mps=np.zeros(3),
            attitude_rad=np.zeros(3),
        )
    assert info.value.reason == "nonfinite" and "position_ned_m" in str(info.value)


def test_not_pd_on_the_wire() -> None:
    payload = bytearray(wire.encode(dekf(n=4, m=1, information_matrix=np.eye(4)[None]), FLEET))
    # Ω = I with Ω₀₁ = 2: eigenvalues 3, −1, 1, 1
    struct.pack_into("<d", payload, 67 + 8, 2.0)
    assert reason_of(bytes(payload)) == "not_pd"
    struct.pack_into("<10d", payload, 67, *([0.0] * 10))
    assert reason_of(bytes(payload)) == "not_pd"
    negative = -np.eye(6)[None]
    with pytest.raises(WireError) as info:
        dekf(n=6, m=1, information_matrix=negative)
    assert info.value.reason == "not_pd"


def test_not_symmetric_on_construction() -> None:
    matrix = spd(4, 1)
    matrix[0, 0, 3] += 1.0
    with pytest.raises(WireError) as info:
        dekf(n=4, m=1, information_matrix=matrix)
    assert info.value.reason == "not_symmetric"


def test_duplicate_ids() -> None:
    with pytest.raises(WireError) as info:
        dekf(n=4, m=2, target_ids=np.array([1, 1]))
    assert info.value.reason == "duplicate"
    payload = bytearray(wire.encode(ranges(2), FLEET))
    struct.pack_into("<I", payload, 28 + 4, 10)  # second id = first id
    assert reason_of(bytes(payload)) == "duplicate"
    with pytest.raises(WireError) as info:
        TruthMessage(
            k=0,
            t_s=0.0,
            target_ids=np.array([1]),
            target_position_ned_m=np.zeros((1, 3)),
            target_velocity_ned_mps=np.zeros((1, 3)),
            vehicle_sysids=np.array([2, 2]),
            vehicle_position_ned_m=np.zeros((2, 3)),
            vehicle_attitude_rad=np.zeros((2, 3)),
        )
    assert info.value.reason == "duplicate"


def test_decoders_reject_duplicate_ids() -> None:
    """Each decoder with an id list rejects a repeated id ("duplicate"), the original passes."""
    m = 3
    encoded = wire.encode(dekf(n=4, m=m), FLEET)
    assert wire.decode(encoded, fleet=FLEET).target_ids.tolist() == [1, 2, 3]  # type: ignore[union-attr]
    ids_at = 26 + 5  # header, u16 degree, u16 M, u8 n
    for index in (1, 2):
        payload = bytearray(encoded)
        struct.pack_into("<I", payload, ids_at + 4 * index, 1)  # target id 1 again
        assert reason_of(bytes(payload)) == "duplicate", index
    payload = bytearray(encoded)
    struct.pack_into("<I", payload, ids_at + 8, 2)  # ids 1, 2, 2
    assert reason_of(bytes(payload)) == "duplicate"

    encoded = wire.encode(truth(), FLEET)  # 3 targets (ids 1, 2, 3), 2 vehicles (1, 2)
    assert wire.decode(encoded, fleet=FLEET).vehicle_sysids.tolist() == [1, 2]  # type: ignore[union-attr]
    targets_at = 26 + 4  # header, u16 M, u16 N
    payload = bytearray(encoded)
    struct.pack_into("<I", payload, targets_at + 4 * 2, 1)  # target ids 1, 2, 1
    assert reason_of(bytes(payload)) == "duplicate"
    sysids_at = targets_at + 3 * 4 + 2 * 3 * 3 * 8  # after ids and target positions, velocities
    payload = bytearray(encoded)
    struct.pack_into("<H", payload, sysids_at + 2, 1)  # vehicle sysids 1, 1
    assert reason_of(bytes(payload)) == "duplicate"


def test_value() -> None:
    payload = bytearray(wire.encode(ranges(2), FLEET))
    struct.pack_into("<d", payload, 28 + 8, -1.0)  # a negative range
    assert reason_of(bytes(payload)) == "value"
    payload = bytearray(wire.encode(clock(), FLEET))
    payload[26] = 9  # unknown clock kind
    assert reason_of(bytes(payload)) == "value"
    payload = bytearray(wire.encode(clock(ClockKind.EPOCH), FLEET))
    struct.pack_into("<d", payload, 29, -1.0)  # negative epoch
    assert reason_of(bytes(payload)) == "value"
    for bad in (
        {"sender": 70000},
        {"sender": True},
        {"k": 2**63},
        {"t_s": "1"},
        {"degree": -1},
        {"target_ids": np.array([-1, 2, 3])},
        {"target_ids": np.array([2**32, 2, 3])},
    ):
        with pytest.raises(WireError) as info:
            dekf(**bad)
        assert info.value.reason == "value", bad


def test_status_json() -> None:
    def status_payload(body: bytes) -> bytes:
        header = HEADER.pack(b"HW", wire.WIRE_VERSION, 7, zlib.crc32(b"demo"), 2, 0, 0.0)
        return header + struct.pack("<I", len(body)) + body

    assert wire.decode(status_payload(b'{"a": 1}'), fleet=FLEET).body == {"a": 1}  # type: ignore[union-attr]
    assert reason_of(status_payload(b"[1, 2]")) == "json"
    assert reason_of(status_payload(b'{"a": NaN}')) == "json"
    for constant in (b"Infinity", b"-Infinity"):
        assert reason_of(status_payload(b'{"a": ' + constant + b"}")) == "json"
    assert reason_of(status_payload(b"\xff\xfe")) == "json"
    assert reason_of(status_payload(b"[" * 100_00)) == "json"
    assert reason_of(status_payload(b"{" * 50_000)) == "json"
    with pytest.raises(WireError) as info:
        wire.encode(StatusMessage(sender=1, k=0, t_s=0.0, body={"x": float("nan")}), FLEET)
    assert info.value.reason == "json"
    with pytest.raises(WireError) as info:
        wire.encode(StatusMessage(sender=1, k=0, t_s=0.0, body={"x": object()}), FLEET)
    assert info.value.reason == "json"
    with pytest.raises(WireError) as info:
        StatusMessage(sender=1, k=0, t_s=0.0, body=[1])  # type: ignore[arg-type]
    assert info.value.reason == "json"
    big = StatusMessage(sender=1, k=0, t_s=0.0, body={"x": "a" * 70_000})
    with pytest.raises(WireError) as info:
        wire.encode(big, FLEET)
    assert info.value.reason == "length"


def test_step_window() -> None:
    wire.check_step_window(10, 12, 2)
    wire.check_step_window(14, 12, 2)
    with pytest.raises(WireError) as info:
        wire.check_step_window(15, 12, 2)
    assert info.value.reason == "window"
    with pytest.raises(WireError):
        wire.check_step_window(9, 12, 2)
    with pytest.raises(ValueError):
        wire.check_step_window(9, 12, -1)


def test_reasons_are_declared() -> None:
    assert set(wire.WIRE_REASONS) >= {
        "magic", "version", "type", "fleet", "sender", "length", "nonfinite", "not_pd", "window"
    }  # fmt: skip
    error = WireError("not_pd", "x")
    assert isinstance(error, ValueError) and error.reason == "not_pd" and str(error) == "not_pd: x"


def test_decode_rejects_bad_fleet_argument_and_non_bytes() -> None:
    with pytest.raises(ValueError):
        wire.decode(b"", fleet="bad fleet")
    with pytest.raises(WireError):
        wire.decode(12345, fleet=FLEET)  # type: ignore[call-overload]


# ---------------------------------------------------------------------------------- commands


def test_commands_round_trip() -> None:
    for command in wire.COMMANDS:
        payload = wire.encode_command(command)
        assert payload[:4] == b"HW" + bytes([wire.WIRE_VERSION, 8])
        assert wire.decode_command(payload) == command
    reply = wire.decode_reply(wire.encode_reply(False, "no Unix time from the autopilot"))
    assert reply == wire.CommandReply(accepted=False, reason="no Unix time from the autopilot")
    assert wire.decode_reply(wire.encode_reply(True, "")).accepted is True


def test_command_rejections() -> None:
    with pytest.raises(WireError):
        wire.encode_command("self destruct")
    forged = b"HW" + bytes([wire.WIRE_VERSION, 8]) + bytes([len(b"track fly")]) + b"track fly"
    with pytest.raises(WireError) as info:
        wire.decode_command(forged)
    assert info.value.reason == "value"
    payload = wire.encode_command("track start")
    with pytest.raises(WireError) as info:
        wire.decode_command(payload + b"x")
    assert info.value.reason == "length"
    with pytest.raises(WireError) as info:
        wire.decode_command(wire.encode_reply(True, "ok"))
    assert info.value.reason == "type"
    with pytest.raises(WireError) as info:
        wire.decode_reply(b"HW" + bytes([wire.WIRE_VERSION]) + b"\x09\x02\x00\x00")
    assert info.value.reason == "value"
    with pytest.raises(WireError) as info:
        wire.decode_reply(b"HW" + bytes([wire.WIRE_VERSION + 1]) + b"\x09\x01\x00\x00")
    assert info.value.reason == "version"
    with pytest.raises(WireError) as info:
        wire.decode_reply(b"HW" + bytes([wire.WIRE_VERSION]) + b"\x09\x01\x02\x00\xff\xff")
    assert info.value.reason == "value"
    with pytest.raises(WireError):
        wire.encode_reply(True, "x" * 2000)


# ---------------------------------------------------------------------------------- keys


def test_keys() -> None:
    assert wire.key_dekf("demo", 1) == "hullwatch/demo/uav/1/dekf"
    assert wire.key_gamma("demo", 2) == "hullwatch/demo/uav/2/gamma"
    assert wire.key_pose("demo", 3) == "hullwatch/demo/uav/3/pose"
    assert wire.key_status("demo", 4) == "hullwatch/demo/uav/4/status"
    assert wire.key_ranges("demo", 5) == "hullwatch/demo/uav/5/ranges"
    assert wire.key_cmd("demo", 6) == "hullwatch/demo/uav/6/cmd"
    assert wire.key_truth("demo") == "hullwatch/demo/truth"
    assert wire.key_clock("demo") == "hullwatch/demo/clock"
    assert wire.key_alive("demo", 7) == "hullwatch/demo/alive/uav/7"
    assert wire.key_all("demo", "dekf") == "hullwatch/demo/uav/*/dekf"
    assert wire.key_alive_all("demo") == "hullwatch/demo/alive/uav/*"


def test_sysid_from_key() -> None:
    for kind in wire.KEY_KINDS:
        assert wire.sysid_from_key(f"hullwatch/f-1/uav/42/{kind}") == 42
    assert wire.sysid_from_key(wire.key_alive("f_1", 255)) == 255
    for key in (
        "hullwatch/demo/truth",
        "hullwatch/demo/uav/01/dekf",
        "hullwatch/demo/uav/+1/dekf",
        "hullwatch/demo/uav/0/dekf",
        "hullwatch/demo/uav/x/dekf",
        "hullwatch/demo/uav/1/other",
        "hullwatch/demo/uav/1/dekf/extra",
        "hullwatch/bad fleet/uav/1/dekf",
        "other/demo/uav/1/dekf",
        "hullwatch/demo/uav/٣/dekf",
        "",
    ):
        assert wire.sysid_from_key(key) is None, key
    info = wire.parse_key("hullwatch/demo/clock")
    assert info == wire.KeyInfo(fleet="demo", kind="clock", sysid=None)


@pytest.mark.parametrize("fleet", ["", "a" * 33, "a b", "dé", "a/b", "*"])
def test_fleet_names_validated(fleet: str) -> None:
    with pytest.raises(ValueError, match="fleet"):
        wire.key_dekf(fleet, 1)
    with pytest.raises(ValueError, match="fleet"):
        wire.encode(gamma(), fleet)


def test_key_arguments_validated() -> None:
    assert wire.validate_fleet("A-z_09" + "x" * 26) == "A-z_09" + "x" * 26
    for sysid in (0, -1, 70000, True):
        with pytest.raises(ValueError):
            wire.key_pose("demo", sysid)
    with pytest.raises(ValueError):
        wire.key_all("demo", "truth")  # type: ignore[arg-type]


def test_fleet_id_is_crc32() -> None:
    assert wire.fleet_id("demo") == zlib.crc32(b"demo")
    assert wire.peek_header(wire.encode(gamma(), FLEET)).fleet_id == zlib.crc32(b"demo")


def test_status_numbers_must_be_finite_float64() -> None:
    """``json.loads`` turns ``1e999`` into inf; the decoder rejects it ("nonfinite")."""

    def status_payload(body: bytes) -> bytes:
        header = HEADER.pack(b"HW", wire.WIRE_VERSION, 7, zlib.crc32(b"demo"), 2, 0, 0.0)
        return header + struct.pack("<I", len(body)) + body

    huge_int = b"1" + b"0" * 400  # finite as an integer, but float() of it overflows
    for number in (b"1e999", b"-1e999", b"1E309", b"-0.5e400", huge_int, b"-" + huge_int):
        for body in (b'{"a": %s}', b'{"a": [1, {"b": %s}]}'):
            assert reason_of(status_payload(body % number)) == "nonfinite", body % number
    largest = b"1.7976931348623157e308"  # the largest float64 and its neighbours pass
    for number in (largest, b"-" + largest, b"1e-999", b"4.9e-324", b"1" + b"0" * 308):
        decoded = wire.decode(status_payload(b'{"a": %s}' % number), fleet=FLEET)
        assert isinstance(decoded, StatusMessage)
        value = decoded.body["a"]
        assert float(value) == float(number.decode()), number


def test_status_body_is_compact_json() -> None:
    payload = wire.encode(status(), FLEET)
    (size,) = struct.unpack_from("<I", payload, 26)
    assert json.loads(payload[30:]) == status().body and size == len(payload) - 30


def test_absurd_ranges_are_rejected_at_the_boundary() -> None:
    """A finite but absurd range (1e300 m) would overflow the filter: the wire refuses it."""
    from estimator.wire import MAX_RANGE_M, RangesMessage, WireError

    with pytest.raises(WireError) as exc:
        RangesMessage(sender=1, k=0, t_s=0.0, target_ids=np.array([1]), range_m=np.array([1e300]))
    assert exc.value.reason == "value"
    ok = RangesMessage(
        sender=1, k=0, t_s=0.0, target_ids=np.array([1]), range_m=np.array([MAX_RANGE_M])
    )
    assert ok.range_m[0] == MAX_RANGE_M
