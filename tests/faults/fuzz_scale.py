"""How much the fuzz tests send, and where they say what they checked.

CI sends fewer datagrams to the slowest receivers so the fault stage stays as long as it is;
``HULLWATCH_FAULTS_FULL=1`` (the switch of the long fault cases) raises every count to 100,000
and the tests' wall-time bounds with it. The checks are the same at both sizes.

``HULLWATCH_FUZZ_REPORT=<file>`` makes each fuzzed receiver append one JSON line (receiver,
input, count, wall seconds, what was checked, crashes) once its checks passed:
``benchmarks/bench_faults.py --fuzz`` writes the Fuzzing section of docs/results/faults.md
from them.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

FULL = bool(os.environ.get("HULLWATCH_FAULTS_FULL"))
N_FULL = 100_000
_REPORT = os.environ.get("HULLWATCH_FUZZ_REPORT")
_LOCK = threading.Lock()  # receivers are fuzzed from threads: one line at a time


def count(ci: int) -> int:
    """``ci`` in CI, 100,000 under the switch."""
    return N_FULL if FULL else ci


def wall_s(ci_s: float, ci_count: int) -> float:
    """A wall-time bound set for ``ci_count`` inputs, scaled to the count actually sent."""
    return ci_s * max(1.0, count(ci_count) / ci_count)


def timeout_s(ci_s: float, full_s: float) -> float:
    """A test's pytest timeout: raised only under the switch."""
    return full_s if FULL else ci_s


#: How long a receiver's count may stand still, short of what was sent, before the wait fails.
STALL_S = 30.0


def wait_counted(
    count: Callable[[], int], target: int, what: str, *, stall_s: float = STALL_S
) -> None:
    """Wait until ``count()`` reaches ``target``; fail once it has not moved for ``stall_s``.

    A deadline on progress, not on a rate: a receiver that a busy machine slows down still
    counts (the pytest timeout bounds the whole test), while one that lost inputs stops short
    and fails ``stall_s`` after its last count. ``count`` may raise (a dead process)."""
    last, moved = count(), time.monotonic()
    while last < target:
        time.sleep(0.05)
        now = count()
        if now != last:
            last, moved = now, time.monotonic()
        elif time.monotonic() - moved > stall_s:
            raise AssertionError(f"{what}: {last} of {target} counted, none for {stall_s:g} s")


def report(
    receiver: str, input_: str, n: int, seconds: float, checked: str, unit: str = "datagrams"
) -> str:
    """Append a receiver's figures to the report file (if asked); its printed line. ``unit``
    says what ``n`` counts ("each": per input listed).

    Called after the receiver's assertions, so ``crashes`` is 0 by construction: every body
    asserts its processes alive (and, where it reads their output, free of a Traceback) first."""
    record = {"receiver": receiver, "input": input_, "count": n, "unit": unit,
              "wall_s": round(seconds, 1), "checked": checked, "crashes": 0}  # fmt: skip
    if _REPORT:
        with _LOCK, Path(_REPORT).open("a") as f:
            f.write(json.dumps(record) + "\n")
    return f"{receiver} ({input_}): {n:,} {unit} in {seconds:.1f} s"
