"""``sweep --workers 2``: the local process pool gives the in-process table bit for bit."""

from __future__ import annotations

import pytest

from gcs.sweep import parse_sweep, run_sweep

pytestmark = pytest.mark.integration


def test_pool_of_two_processes_equals_in_process_run() -> None:
    spec = parse_sweep(
        {
            "sweep": {"seeds": 2, "chunk_seeds": 1},
            "scenario": {"case": "spread", "duration_s": 52.0, "dt_s": 0.2},
            "axes": {"trackers": [1, 2]},
        }
    )
    done: list[tuple[int, int]] = []
    pooled, _ = run_sweep(spec, workers=2, progress=lambda d, t: done.append((d, t)))
    alone, _ = run_sweep(spec, workers=1)
    assert pooled == alone  # floats compared with ==: bit for bit
    assert [r["trackers"] for r in pooled] == [1, 2] and all(r["seeds"] == 2 for r in pooled)
    assert done == [(1, 4), (2, 4), (3, 4), (4, 4)]
