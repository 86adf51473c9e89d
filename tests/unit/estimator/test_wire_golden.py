"""Wire bytes frozen: a seeded corpus of every payload kind against recorded golden bytes.

``tests/data/wire_golden.json`` holds the bytes the encoder wrote for :func:`corpus` when it was
recorded. The encoder must still write exactly those bytes, and the decoder must read them back to
messages equal field by field (arrays bit for bit). ``tests/data/wire_golden_reasons.json`` holds,
for seeded corruptions of those payloads (:func:`mutations`: flipped bytes, truncations, extra
bytes, NaN/Inf written over floats, counts set to their maximum), what the decoder answered when
it was recorded: the :class:`~estimator.wire.WireError` reason, or "ok". Re-record only for a new
wire version::

    PYTHONPATH=. python tests/unit/estimator/test_wire_golden.py
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from estimator import wire

GOLDEN = Path(__file__).resolve().parents[2] / "data" / "wire_golden.json"
REASONS = GOLDEN.with_name("wire_golden_reasons.json")
MUTATIONS_PER_PAYLOAD = 60
FLEETS = ("default", "demo", "f-2_x")
SEED = 20261216


def _spd(rng: np.random.Generator, m: int, n: int) -> np.ndarray:
    a = rng.normal(size=(m, n, n)) * rng.uniform(0.1, 100.0)
    return a @ np.swapaxes(a, -1, -2) + n * np.eye(n)


def _ids(rng: np.random.Generator, m: int, hi: int) -> np.ndarray:
    return rng.choice(hi + 1, size=m, replace=False)


def corpus() -> list[tuple[str, Any]]:
    """(label, message) pairs: every message type, empty and full, with varied values."""
    rng = np.random.default_rng(SEED)
    items: list[tuple[str, Any]] = []

    def common(sender: int | None = None) -> dict[str, Any]:
        return {
            "sender": int(rng.integers(1, 65536)) if sender is None else sender,
            "k": int(rng.integers(-(2**63), 2**63 - 1, dtype=np.int64)),
            "t_s": float(rng.normal() * 10.0 ** rng.integers(-3, 9)),
        }

    for n in (4, 6):
        for m in (0, 1, 3, 64):
            items.append(
                (
                    f"DEKF n={n} M={m}",
                    wire.DekfMessage(
                        **common(),
                        degree=int(rng.integers(0, 65536)),
                        target_ids=_ids(rng, m, 2**32 - 1),
                        information_vector=rng.normal(size=(m, n)) * 1e3,
                        information_matrix=_spd(rng, m, n),
                    ),
                )
            )
    for i in range(4):
        items.append(
            (
                f"GAMMA {i}",
                wire.GammaMessage(
                    **common(),
                    gamma_rad=float(rng.normal() * 100.0),
                    gamma_rate_rad_s=float(rng.normal()),
                    slot_rad=float(rng.uniform(-np.pi, np.pi)),
                ),
            )
        )
    for i in range(4):
        items.append(
            (
                f"POSE {i}",
                wire.PoseMessage(
                    **common(),
                    position_ned_m=rng.normal(size=3) * 1e4,
                    velocity_ned_mps=rng.normal(size=3) * 20.0,
                    attitude_rad=rng.uniform(-np.pi, np.pi, size=3),
                ),
            )
        )
    for m in (0, 1, 2, 7, 64):
        items.append(
            (
                f"RANGES M={m}",
                wire.RangesMessage(
                    **common(),
                    target_ids=_ids(rng, m, 2**32 - 1),
                    range_m=rng.uniform(0.0, wire.MAX_RANGE_M, size=m),
                ),
            )
        )
    for m, nv in ((0, 0), (1, 3), (5, 2), (64, 40)):
        items.append(
            (
                f"TRUTH M={m} N={nv}",
                wire.TruthMessage(
                    **common(0),
                    target_ids=_ids(rng, m, 2**32 - 1),
                    target_position_ned_m=rng.normal(size=(m, 3)) * 1e3,
                    target_velocity_ned_mps=rng.normal(size=(m, 3)),
                    vehicle_sysids=_ids(rng, nv, 2**16 - 1),
                    vehicle_position_ned_m=rng.normal(size=(nv, 3)) * 1e3,
                    vehicle_attitude_rad=rng.normal(size=(nv, 3)),
                ),
            )
        )
    for kind in wire.ClockKind:
        for sender in (0, int(rng.integers(1, 65536))):
            items.append(
                (
                    f"CLOCK {kind.name} sender={sender}",
                    wire.ClockMessage(
                        **common(sender),
                        kind=kind,
                        setpoint_sequence=int(rng.integers(0, 65536)),
                        epoch_unix_s=float(rng.uniform(0.0, 2e9)),
                    ),
                )
            )
    bodies: list[dict[str, Any]] = [
        {},
        {"mode": "GUIDED", "armed": True, "rmse_m": 1.25, "peers": [2, 3], "none": None},
        {"ünïcode ✓": "värde", "nested": {"a": [1.5, -2e-300, {"b": []}], "z": 0}},
        {"big": list(range(200)), "text": "x" * 500},
    ]
    for i, body in enumerate(bodies):
        items.append((f"STATUS {i}", wire.StatusMessage(**common(), body=body)))
    for command in wire.COMMANDS:
        items.append((f"COMMAND {command}", command))
    for accepted, reason in ((True, ""), (False, "no unix time"), (True, "ok ✓ " * 50)):
        items.append(
            (f"REPLY {accepted} {len(reason)}", wire.CommandReply(accepted=accepted, reason=reason))
        )
    return items


def encode_item(label: str, message: Any, fleet: str) -> bytes:
    if label.startswith("COMMAND"):
        return wire.encode_command(message)
    if label.startswith("REPLY"):
        return wire.encode_reply(message.accepted, message.reason)
    return wire.encode(message, fleet)


def decode_item(label: str, payload: bytes, fleet: str) -> Any:
    if label.startswith("COMMAND"):
        return wire.decode_command(payload)
    if label.startswith("REPLY"):
        return wire.decode_reply(payload)
    return wire.decode(payload, fleet=fleet)


def assert_same(a: Any, b: Any) -> None:
    assert type(a) is type(b)
    if isinstance(a, str):
        assert a == b
        return
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray), name
            assert x.shape == y.shape and x.tobytes() == y.tobytes(), name
        else:
            assert type(x) is type(y) and x == y, name


def record() -> list[dict[str, str]]:
    return [
        {"label": label, "fleet": fleet, "hex": encode_item(label, message, fleet).hex()}
        for label, message in corpus()
        for fleet in FLEETS
    ]


def test_golden_corpus_covers_every_message_type() -> None:
    kinds = {entry["label"].split()[0] for entry in json.loads(GOLDEN.read_text())}
    assert kinds == {t.name for t in wire.MessageType}


@pytest.mark.parametrize("fleet", FLEETS)
def test_encoder_writes_the_golden_bytes_and_decodes_them_back(fleet: str) -> None:
    golden = {
        entry["label"]: bytes.fromhex(entry["hex"])
        for entry in json.loads(GOLDEN.read_text())
        if entry["fleet"] == fleet
    }
    items = corpus()
    assert len(golden) == len(items)
    for label, message in items:
        assert encode_item(label, message, fleet) == golden[label], label
        assert_same(decode_item(label, golden[label], fleet), message)


def mutations(payload: bytes, rng: np.random.Generator) -> list[bytes]:
    """Seeded corruptions of one payload, each a near miss of a valid one."""
    out: list[bytes] = []
    special = (float("nan"), float("inf"), -float("inf"), -1.0, 1e300, 0.0)
    for _ in range(MUTATIONS_PER_PAYLOAD):
        data = bytearray(payload)
        kind = int(rng.integers(0, 6))
        if kind == 0 and data:  # one byte set to a random value
            data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
        elif kind == 1:  # truncated
            del data[int(rng.integers(0, max(len(data), 1))) :]
        elif kind == 2:  # extra bytes
            data += bytes(rng.integers(0, 256, size=int(rng.integers(1, 9)), dtype=np.uint8))
        elif kind == 3 and len(data) >= 8:  # a float64 written over any 8 bytes
            at = int(rng.integers(0, len(data) - 7))
            value = special[int(rng.integers(0, len(special)))]
            data[at : at + 8] = np.float64(value).tobytes()
        elif kind == 4 and len(data) >= 2:  # a u16 (a count?) set to its maximum or zero
            at = int(rng.integers(0, len(data) - 1))
            data[at : at + 2] = (b"\xff\xff", b"\x00\x00", b"\x41\x00")[int(rng.integers(0, 3))]
        elif len(data) >= 2:  # two bytes swapped
            i, j = (int(x) for x in rng.integers(0, len(data), size=2))
            data[i], data[j] = data[j], data[i]
        out.append(bytes(data))
    return out


def _answer(label: str, payload: bytes) -> str:
    try:
        decode_item(label, payload, "demo")
    except wire.WireError as exc:
        return exc.reason
    return "ok"


def record_reasons() -> list[dict[str, Any]]:
    rng = np.random.default_rng(SEED + 1)
    rows = []
    for entry in json.loads(GOLDEN.read_text()):
        if entry["fleet"] != "demo":
            continue
        payloads = mutations(bytes.fromhex(entry["hex"]), rng)
        rows.append(
            {"label": entry["label"], "reasons": [_answer(entry["label"], p) for p in payloads]}
        )
    return rows


def test_corrupted_payloads_get_the_recorded_answers() -> None:
    recorded = json.loads(REASONS.read_text())
    now = record_reasons()
    assert [r["label"] for r in now] == [r["label"] for r in recorded]
    answers = [a for r in recorded for a in r["reasons"]]
    assert len(set(answers)) >= 8, "the corpus should reach many reasons"
    assert "ok" in answers  # a mutation can be harmless: the check could pass
    for row, expected in zip(now, recorded, strict=True):
        assert row["reasons"] == expected["reasons"], row["label"]


if __name__ == "__main__":
    GOLDEN.write_text(json.dumps(record(), indent=0) + "\n")
    REASONS.write_text(json.dumps(record_reasons(), indent=0) + "\n")
    print(f"wrote {GOLDEN} and {REASONS}")
