"""The monitor's clock column: the worst disagreement a companion reports, red past one step."""

from __future__ import annotations

import pytest
from rich.text import Text

from gcs.monitor import _clock_cell, _clock_off_s


def test_worst_of_the_autopilot_lag_and_the_peer_offsets() -> None:
    clock = {"autopilot_lag_s": -0.04, "peer_step_offset": {"2": 0.6, "3": -3.0}}
    assert _clock_off_s(clock) == pytest.approx(0.3)
    assert _clock_off_s({"autopilot_lag_s": 0.25, "peer_step_offset": {}}) == pytest.approx(0.25)
    assert _clock_off_s({"autopilot_lag_s": None, "peer_step_offset": {}}) is None
    # Status bodies are not trusted: junk is ignored, never raised on.
    assert _clock_off_s({"autopilot_lag_s": "x", "peer_step_offset": {"2": float("nan")}}) is None
    assert _clock_off_s(None) is None and _clock_off_s([1, 2]) is None


def test_cell_is_red_past_one_step() -> None:
    late, fine = _clock_cell(0.3), _clock_cell(0.05)
    assert isinstance(late, Text) and late.style == "red" and late.plain == "0.30"
    assert isinstance(fine, Text) and fine.style == ""
    assert _clock_cell(None) == "—"
