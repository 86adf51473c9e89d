"""``hullwatch-gcs batch --filter`` and ``--compare``: the preset reaches the configurations,
the comparison writes its table files, and bad combinations are one line with exit code 2."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from gcs.cli import _configs, build_parser, main
from gcs.compare import comparison_rows


def test_filter_flag_applies_the_preset_and_later_flags_override_it() -> None:
    args = build_parser("batch").parse_args(["batch", "--filter", "best", "--trackers", "2"])
    configs, _ = _configs(args)
    assert configs[0].scenario.filter.fusion == "hybrid"
    args = build_parser("batch").parse_args(
        ["batch", "--filter", "best", "--target-model", "paper"]
    )
    configs, _ = _configs(args)
    assert configs[0].scenario.filter.target_model == "paper"
    assert configs[0].scenario.filter.fusion == "hybrid"


@pytest.mark.parametrize(
    "argv",
    [
        ["--filter", "fastest"],
        ["--compare", "paper", "fastest"],
        ["--compare", "paper", "best", "--filter", "best"],
    ],
)
def test_bad_preset_use_exits_2_with_one_line(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = main(["batch", *argv, "--out", str(tmp_path / "out"), "--no-progress"])
    except SystemExit as exc:  # argparse's own usage errors
        code = int(str(exc.code))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1, err
    assert not (tmp_path / "out" / "compare.json").exists()


def test_compare_writes_table_json_csv_and_png(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cmp"
    argv = ["batch", "--compare", "paper", "best", "--case", "sync", "--trackers", "2"]
    argv += ["--seeds", "2", "--duration", "52", "--workers", "1", "--out", str(out)]
    argv += ["--no-progress"]
    assert main(argv) == 0
    document = json.loads((out / "compare.json").read_text())
    assert document["presets"] == ["paper", "best"]
    rows = document["rows"]
    assert [(r["preset"], r["trackers"], r["seeds"]) for r in rows] == [
        ("paper", 2, 2),
        ("best", 2, 2),
    ]
    assert rows[0]["ratio_to_first"] == 1.0
    assert rows[1]["ratio_to_first"] == pytest.approx(
        rows[1]["rmse_t50_200_m"] / rows[0]["rmse_t50_200_m"]
    )
    with (out / "compare.csv").open() as fh:
        assert [r["preset"] for r in csv.DictReader(fh)] == ["paper", "best"]
    assert (out / "compare.png").stat().st_size > 1000
    assert "ratio" in capsys.readouterr().out


def _metrics(case: str, n: int, rmse: float, nees: float) -> dict[str, Any]:
    return {
        "case": case,
        "trackers": n,
        "target_model": "surface",
        "seeds": 50,
        "position_rmse_m": {"t50_200": rmse},
        "diverged_runs": 0,
        "consistency": {
            "nees_position": {"mean": nees, "band": [1.48, 2.59]},
            "nees_state": {"mean": 2 * nees},
            "nis": {"mean": 1.0},
        },
    }


def test_comparison_rows_ratio_and_band() -> None:
    rows = comparison_rows(
        ["a", "b"],
        {
            "a": [_metrics("sync", 2, 8.0, 1.0), _metrics("sync", 3, 6.0, 0.8)],
            "b": [_metrics("sync", 2, 4.0, 2.0), _metrics("sync", 3, 3.0, 3.0)],
        },
    )
    assert [(r["preset"], r["ratio_to_first"], r["anees_inside_band"]) for r in rows] == [
        ("a", 1.0, False),
        ("b", 0.5, True),
        ("a", 1.0, False),
        ("b", 0.5, False),
    ]
    with pytest.raises(ValueError, match="same configurations"):
        comparison_rows(
            ["a", "b"], {"a": [_metrics("sync", 2, 8.0, 1.0)], "b": [_metrics("sync", 3, 4, 2)]}
        )
