"""The batch runner against a stored run of itself: its own numbers, bit for bit.

tests/data/batch_reference.json holds both cases × N = 1, 2, 3 (2 seeds, 10 s) as today's
runner computes them with the numpy path: every metric and a sample of the series. The runner
must give the same numbers (one worker, as the reference was written) with the compiled
kernels off (numpy) and on (when numba is importable, which agrees with numpy to 1e-12 per
step). On the machine the reference was written on the numpy path is equal bit for bit; the
tolerance (1e-9 relative) leaves room for another BLAS or CPU rounding a product differently,
and for the compiled kernels. A change of the runner's arithmetic rewrites this file on purpose
(``python tests/data/batch_reference.py``); what must survive such a change is checked against
the older runner's statistics in test_batch_statistics.py.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2] / "data"
sys.path.insert(0, str(DATA))
from batch_reference import reference_document  # noqa: E402

REFERENCE = json.loads((DATA / "batch_reference.json").read_text())
HAVE_NUMBA = importlib.util.find_spec("numba") is not None


def _close(actual: Any, expected: Any, where: str) -> None:
    if isinstance(expected, dict):
        # Every stored number must be there and equal; metrics added since may be too.
        assert actual.keys() >= expected.keys(), where
        for key in expected:
            _close(actual[key], expected[key], f"{where}.{key}")
    elif isinstance(expected, list) and expected and isinstance(expected[0], list):
        np.testing.assert_allclose(
            np.asarray(actual, dtype=float), np.asarray(expected, dtype=float),
            rtol=1e-9, atol=1e-9, err_msg=where,
        )  # fmt: skip
    elif isinstance(expected, list) and expected and isinstance(expected[0], dict):
        assert len(actual) == len(expected), where
        for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
            _close(a, e, f"{where}[{i}]")
    elif isinstance(expected, float):
        assert math.isclose(actual, expected, rel_tol=1e-9, abs_tol=1e-9), where
    else:
        assert actual == expected, where


@pytest.mark.parametrize(
    ("workers", "compiled"),
    [
        (1, "0"),
        pytest.param(1, "1", marks=pytest.mark.skipif(not HAVE_NUMBA, reason="no numba")),
    ],
)
def test_runs_equal_the_stored_reference(
    workers: int, compiled: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HULLWATCH_COMPILED", compiled)
    document = reference_document(workers=workers)
    assert [r["label"] for r in document["runs"]] == [r["label"] for r in REFERENCE["runs"]]
    _close(document, REFERENCE, "reference")


def test_the_comparison_sees_a_changed_number() -> None:
    """Control: the same check fails on a reference with one sample moved by 1e-6 m."""
    changed = json.loads(json.dumps(REFERENCE))
    changed["runs"][3]["series"]["estimate_position_ned_m"][1][2][0][0][0] += 1e-6
    with pytest.raises(AssertionError):
        _close(changed, REFERENCE, "reference")
