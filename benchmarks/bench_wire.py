"""Benchmark: µs to encode and to decode one payload of each kind with :mod:`estimator.wire`.

The messages are the ones a fleet sends every step: DEKF (M = 3 targets, n = 6, the paper's
model; and M = 1, n = 4), GAMMA, POSE, RANGES (M = 3), CLOCK, a small STATUS, TRUTH (M = 3,
N = 4), and the command pair. Each figure is the median over ``--repeats`` batches of
``--number`` calls, in µs per call, on one core.

``--json PATH`` writes the figures; ``--baseline PATH`` (a file written by an earlier run, e.g.
of another version of the code) prints them side by side with the ratio now / baseline.
``--against FILE`` loads another version of ``estimator/wire.py`` (e.g. ``git show
REV:estimator/wire.py > /tmp/old_wire.py``; it must import with this tree's ``estimator``
package) and times it in the same process, batches alternating with this one's, so that a busy
machine slows both alike; its figures are the baseline.

This is a benchmark, not a test: it prints figures and exits 0 unless it crashes.

Usage::

    python benchmarks/bench_wire.py [--number N] [--repeats R] [--json PATH] [--baseline PATH]
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from estimator import wire

FLEET = "default"


def _spd(rng: np.random.Generator, m: int, n: int) -> np.ndarray:
    a = rng.normal(size=(m, n, n))
    return a @ np.swapaxes(a, -1, -2) + n * np.eye(n)


def messages() -> dict[str, Any]:
    """One message of each benchmarked kind (seeded)."""
    rng = np.random.default_rng(7)
    common = {"sender": 2, "k": 1234, "t_s": 123.4}
    return {
        "DEKF M=3 n=6": wire.DekfMessage(
            **common,
            degree=2,
            target_ids=np.arange(1, 4),
            information_vector=rng.normal(size=(3, 6)),
            information_matrix=_spd(rng, 3, 6),
        ),
        "DEKF M=1 n=4": wire.DekfMessage(
            **common,
            degree=2,
            target_ids=np.arange(1, 2),
            information_vector=rng.normal(size=(1, 4)),
            information_matrix=_spd(rng, 1, 4),
        ),
        "GAMMA": wire.GammaMessage(**common, gamma_rad=1.0, gamma_rate_rad_s=0.1, slot_rad=2.0),
        "POSE": wire.PoseMessage(
            **common,
            position_ned_m=rng.normal(size=3),
            velocity_ned_mps=rng.normal(size=3),
            attitude_rad=rng.normal(size=3),
        ),
        "RANGES M=3": wire.RangesMessage(
            **common, target_ids=np.arange(1, 4), range_m=rng.uniform(10.0, 500.0, size=3)
        ),
        "CLOCK": wire.ClockMessage(
            **common, kind=wire.ClockKind.ACK, setpoint_sequence=17, epoch_unix_s=0.0
        ),
        "STATUS": wire.StatusMessage(
            **common, body={"mode": "GUIDED", "armed": True, "rmse_m": 1.5, "peers": [1, 3]}
        ),
        "TRUTH M=3 N=4": wire.TruthMessage(
            k=1234,
            t_s=123.4,
            target_ids=np.arange(1, 4),
            target_position_ned_m=rng.normal(size=(3, 3)),
            target_velocity_ned_mps=rng.normal(size=(3, 3)),
            vehicle_sysids=np.arange(1, 5),
            vehicle_position_ned_m=rng.normal(size=(4, 3)),
            vehicle_attitude_rad=rng.normal(size=(4, 3)),
        ),
    }


def _median_us(call: Callable[[], object], number: int, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        gc.disable()
        start = time.perf_counter()
        for _ in range(number):
            call()
        samples.append((time.perf_counter() - start) / number * 1e6)
        gc.enable()
    return statistics.median(samples)


def _calls(codec: ModuleType) -> dict[str, dict[str, Callable[[], object]]]:
    """Per payload kind, the encode and decode calls of ``codec`` (a version of the module)."""
    calls: dict[str, dict[str, Callable[[], object]]] = {}
    for name, message in messages().items():
        message = codec.decode(wire.encode(message, FLEET), fleet=FLEET)  # codec's own classes
        payload = codec.encode(message, FLEET)
        calls[name] = {
            "encode_us": lambda m=message: codec.encode(m, FLEET),
            "decode_us": lambda p=payload: codec.decode(p, fleet=FLEET),
        }
    command = codec.encode_command("track start")
    reply = codec.encode_reply(True, "tracking")
    calls["COMMAND"] = {
        "encode_us": lambda: codec.encode_command("track start"),
        "decode_us": lambda: codec.decode_command(command),
    }
    calls["REPLY"] = {
        "encode_us": lambda: codec.encode_reply(True, "tracking"),
        "decode_us": lambda: codec.decode_reply(reply),
    }
    return calls


def measure(
    number: int, repeats: int, against: ModuleType | None = None
) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]]]:
    """{kind: {"encode_us": …, "decode_us": …}} medians, for this module and ``against``."""
    mine, theirs = _calls(wire), _calls(against) if against is not None else {}
    figures: dict[str, dict[str, float]] = {name: {} for name in mine}
    baseline: dict[str, dict[str, float]] = {name: {} for name in theirs}
    for name, row in mine.items():
        for what, call in row.items():
            samples: list[float] = []
            other: list[float] = []
            for _ in range(repeats):
                samples.append(_median_us(call, number, 1))
                if theirs:
                    other.append(_median_us(theirs[name][what], number, 1))
            figures[name][what] = statistics.median(samples)
            if theirs:
                baseline[name][what] = statistics.median(other)
    return figures, baseline


def _load(path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_wire_baseline", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=2000, help="calls per batch")
    parser.add_argument("--repeats", type=int, default=15, help="batches (the median is shown)")
    parser.add_argument("--json", type=Path, help="write the figures to this file")
    parser.add_argument("--baseline", type=Path, help="figures of an earlier run to compare")
    parser.add_argument("--against", type=Path, help="another wire.py, timed alternately")
    args = parser.parse_args()
    against = _load(args.against) if args.against else None
    figures, baseline = measure(args.number, args.repeats, against)
    if args.baseline:
        baseline = json.loads(args.baseline.read_text())
    print(f"{'payload':<16}{'encode µs':>11}{'decode µs':>11}", end="")
    print(f"{'base enc':>10}{'base dec':>10}{'enc ×':>7}{'dec ×':>7}" if baseline else "")
    for name, row in figures.items():
        print(f"{name:<16}{row['encode_us']:>11.2f}{row['decode_us']:>11.2f}", end="")
        base = baseline.get(name)
        if base:
            enc, dec = base["encode_us"], base["decode_us"]
            ratio_enc, ratio_dec = row["encode_us"] / enc, row["decode_us"] / dec
            print(f"{enc:>10.2f}{dec:>10.2f}{ratio_enc:>7.2f}{ratio_dec:>7.2f}")
        else:
            print()
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1) + "\n")


if __name__ == "__main__":
    main()
