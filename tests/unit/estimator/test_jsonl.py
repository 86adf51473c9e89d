"""Record files: append-only JSON Lines, numpy written exactly, NaN as null."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from estimator.jsonl import JsonlWriter, dumps


def test_floats_and_arrays_round_trip_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    values = rng.standard_normal((3, 21)) * 10.0 ** rng.integers(-300, 300, (3, 21))
    view = values[:, ::2]  # not C-contiguous: written through the fallback
    line = dumps({"a": values, "b": view, "c": np.float64(0.1), "d": np.int64(7), "e": (1, 2)})
    back = json.loads(line)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert np.array_equal(np.array(back["a"]), values)
    assert np.array_equal(np.array(back["b"]), view)
    assert back["c"] == 0.1 and back["d"] == 7 and back["e"] == [1, 2]


def test_nan_is_written_as_null_not_as_a_non_json_token() -> None:
    assert json.loads(dumps({"x": float("nan"), "y": np.array([np.inf, 1.0])})) == {
        "x": None,
        "y": [None, 1.0],
    }


def test_unserialisable_values_raise_type_error() -> None:
    with pytest.raises(TypeError, match="not JSON serialisable"):
        dumps({"x": object()})


def test_a_restarted_writer_appends(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "companion-1.jsonl"
    first = JsonlWriter(path, flush_every=3)
    for k in range(5):
        first.write({"k": k})
    assert len(path.read_text().splitlines()) == 3  # flushed every 3 lines
    first.close()
    first.close()  # idempotent
    first.write({"k": 99})  # ignored once closed
    second = JsonlWriter(path)
    second.write({"k": 5})
    second.close()
    assert [json.loads(x)["k"] for x in path.read_text().splitlines()] == [0, 1, 2, 3, 4, 5]
    with pytest.raises(ValueError):
        JsonlWriter(path, flush_every=0)


def test_a_torn_last_line_is_cut_before_appending(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_bytes(b'{"k":1}\n{"k":2}\n{"k":')  # a write cut short by a kill
    writer = JsonlWriter(path)
    writer.write({"k": 3})
    writer.close()
    assert [json.loads(x)["k"] for x in path.read_text().splitlines()] == [1, 2, 3]


def test_a_full_disk_stops_the_recording_with_one_warning(caplog: pytest.LogCaptureFixture) -> None:
    writer = JsonlWriter(Path("/dev/full"), flush_every=1)  # every write: ENOSPC
    with caplog.at_level("WARNING", logger="estimator.jsonl"):
        for k in range(5):
            writer.write({"k": k})
        writer.close()
    assert writer.failed is not None and "space" in writer.failed.lower()
    assert len(caplog.records) == 1, caplog.records
    assert "recording stopped" in caplog.records[0].getMessage()
