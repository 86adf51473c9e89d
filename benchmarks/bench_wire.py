"""Benchmark: µs to encode and to decode one payload of each kind with :mod:`estimator.wire`.

The messages are the ones a fleet sends every step: DEKF (M = 3 targets, n = 6, the paper's
model; and M = 1, n = 4), GAMMA, POSE, RANGES (M = 3), CLOCK, a small STATUS, TRUTH (M = 3,
N = 4), and the command pair. Each figure is the median over ``--repeats`` batches of
``--number`` calls, in µs per call, on one core.

``--json PATH`` writes the figures; ``--baseline PATH`` (a file written by an earlier run, e.g.
of another version of the code) prints them side by side with the ratio now / baseline.

This is a benchmark, not a test: it prints figures and exits 0 unless it crashes.

Usage::

    python benchmarks/bench_wire.py [--number N] [--repeats R] [--json PATH] [--baseline PATH]
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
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


def measure(number: int, repeats: int) -> dict[str, dict[str, float]]:
    """{kind: {"encode_us": …, "decode_us": …}} medians."""
    figures: dict[str, dict[str, float]] = {}
    for name, message in messages().items():
        payload = wire.encode(message, FLEET)
        figures[name] = {
            "encode_us": _median_us(lambda m=message: wire.encode(m, FLEET), number, repeats),
            "decode_us": _median_us(lambda p=payload: wire.decode(p, fleet=FLEET), number, repeats),
        }
    command = wire.encode_command("track start")
    reply = wire.encode_reply(True, "tracking")
    figures["COMMAND"] = {
        "encode_us": _median_us(lambda: wire.encode_command("track start"), number, repeats),
        "decode_us": _median_us(lambda: wire.decode_command(command), number, repeats),
    }
    figures["REPLY"] = {
        "encode_us": _median_us(lambda: wire.encode_reply(True, "tracking"), number, repeats),
        "decode_us": _median_us(lambda: wire.decode_reply(reply), number, repeats),
    }
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=2000, help="calls per batch")
    parser.add_argument("--repeats", type=int, default=15, help="batches (the median is shown)")
    parser.add_argument("--json", type=Path, help="write the figures to this file")
    parser.add_argument("--baseline", type=Path, help="figures of an earlier run to compare")
    args = parser.parse_args()
    figures = measure(args.number, args.repeats)
    baseline: dict[str, dict[str, float]] = (
        json.loads(args.baseline.read_text()) if args.baseline else {}
    )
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
