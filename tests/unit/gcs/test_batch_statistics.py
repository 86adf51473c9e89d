"""The batch runner against statistics of the runner as it was before its arithmetic changed.

The runner's rounding may change (closed forms for the small matrices, fused compiled
kernels), and the closed loop amplifies any change of rounding seed by seed; what must not
change is what the reproduction reports. tests/data/batch_statistics.json holds, per
``--paper`` configuration, the 50-seed mean RMSE over a 10 s run, the RMSE at its end and the
trackers' mean final distance from their reference points, as the older runner computed them;
today's runner must give each within 0.2 % (numpy, and numba when it is importable). The bit
for bit reference of today's runner is test_batch_reference.py.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[2] / "data"
sys.path.insert(0, str(DATA))
from batch_statistics import statistics_document  # noqa: E402

STORED = json.loads((DATA / "batch_statistics.json").read_text())
HAVE_NUMBA = importlib.util.find_spec("numba") is not None
#: Relative tolerance on each statistic (the rounding changes move them by about 1e-6).
REL_TOL = 2e-3


def _mismatches(actual: dict[str, object], expected: dict[str, object]) -> list[str]:
    out = []
    for a, e in zip(actual["runs"], expected["runs"], strict=True):  # type: ignore[call-overload]
        assert a["label"] == e["label"]
        for key, value in e.items():
            if key != "label" and not math.isclose(a[key], value, rel_tol=REL_TOL):
                out.append(f"{e['label']}.{key}: {a[key]} vs stored {value}")
    return out


@pytest.mark.parametrize(
    "compiled",
    ["0", pytest.param("1", marks=pytest.mark.skipif(not HAVE_NUMBA, reason="no numba"))],
)
def test_statistics_stay_within_tolerance_of_the_older_runner(
    compiled: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HULLWATCH_COMPILED", compiled)
    document = statistics_document()
    assert (document["seeds"], document["duration_s"]) == (STORED["seeds"], STORED["duration_s"])
    assert _mismatches(document, STORED) == []


def test_the_comparison_sees_a_one_percent_change() -> None:
    """Control: a stored statistic moved by 1 % is caught."""
    changed = json.loads(json.dumps(STORED))
    changed["runs"][4]["mean_rmse_m"] *= 1.01
    assert len(_mismatches(changed, STORED)) == 1
