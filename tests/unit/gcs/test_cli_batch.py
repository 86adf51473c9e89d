"""``hullwatch-gcs batch`` as a user runs it: outputs, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.cli import main

BAD_SCENARIOS = {
    "unknown top-level key": ("trackerz = 3\n", "trackerz"),
    "unknown key in a section": ("[sensor]\nsigma = 3.0\n", "sensor.sigma"),
    "wrong type": ('[sensor]\nsigma_m = "ten"\n', "sensor.sigma_m"),
    "sigma <= 0": ("[sensor]\nsigma_m = 0.0\n", "sensor.sigma_m"),
    "N < 1": ("trackers = 0\n", "trackers"),
    "dt <= 0": ("dt_s = -0.1\n", "dt_s"),
    "interval below dt": ("[sensor]\ninterval_s = 0.05\n", "sensor.interval_s"),
    "float trackers": ("trackers = 2.5\n", "trackers"),
    "invalid toml": ("trackers = = 3\n", "invalid TOML"),
    "outlier probability 1": (
        "[sensor]\noutlier_probability = 1.0\n",
        "sensor.outlier_probability",
    ),
    "outlier sizes reversed": ("[sensor]\noutlier_min_m = 90.0\noutlier_max_m = 60.0\n", "outlier"),
    "unknown robust method": ('[filter]\nrobust = "median"\n', "filter.robust"),
    "gate <= 0": ("[filter]\ngate_nis = 0.0\n", "filter.gate_nis"),
    "negative margin gain": ("[control]\nmargin_sigma_gain = -1.0\n", "control.margin_sigma_gain"),
    "feasible_omega not bool": ("[control]\nfeasible_omega = 1\n", "control.feasible_omega"),
    "unknown prior": ('[filter]\nprior = "guess"\n', "filter.prior"),
    "search radius above 500 m": (
        '[filter]\nprior = "none"\nsearch_radius_m = 800\n',
        "filter.search_radius_m",
    ),
    "search radius 0": ("[filter]\nsearch_radius_m = 0\n", "filter.search_radius_m"),
    "search centre of 3 numbers": (
        "[filter]\nsearch_centre_ne_m = [0, 0, 0]\n",
        "filter.search_centre_ne_m",
    ),
    "init window too short": (
        '[filter]\nprior = "none"\ninit_window_s = 4\n',
        "filter.init_window_s",
    ),
}


@pytest.mark.parametrize("name", sorted(BAD_SCENARIOS))
def test_bad_scenario_exits_2_with_one_line_naming_the_key(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text, key = BAD_SCENARIOS[name]
    path = tmp_path / "bad.toml"
    path.write_text('case = "spread"\n' + text)
    code = main(["batch", "--scenario", str(path), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1, err
    assert key in err[0]
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["--seeds", "0"],
        ["--trackers", "-1"],
        ["--graph", "1-x"],
        ["--duration", "nan"],
        ["--case", "wobble"],
        ["--target-model", "spherical"],
        ["--search-centre", "1,x"],
        ["--search-centre", "1"],
        ["--prior", "maybe"],
    ],
)
def test_bad_flags_exit_2_with_one_line(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["batch", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0], err


def test_missing_scenario_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["batch", "--scenario", str(tmp_path / "nope.toml"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "not found" in err[0]


def test_batch_writes_metrics_figures_and_csv(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "gcs", "batch", "--case", "sync", "spread", "--trackers", "1", "2",
         "--seeds", "2", "--duration", "30", "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "metrics.json").read_text())
    assert len(doc["runs"]) == 4 and doc["wall_s"] > 0
    assert {(r["case"], r["trackers"]) for r in doc["runs"]} == {
        ("sync", 1),
        ("sync", 2),
        ("spread", 1),
        ("spread", 2),
    }
    for r in doc["runs"]:
        assert r["seeds"] == 2 and r["target_model"] == "paper"
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert "fig4_inputs_spread-n2.png" in pngs
    assert "fig5_rmse_sync.png" in pngs and "fig6_rmse_spread.png" in pngs
    assert any(p.startswith("top_view_sync") for p in pngs)
    csvs = list(out.glob("timeseries-*.csv"))
    assert len(csvs) == 4
    assert len(csvs[0].read_text().splitlines()) == 301 + 1  # 30 s at 0.1 s + header
    assert "RMSE" in proc.stdout  # the summary table


def test_scenario_file_runs_with_its_own_vessels(tmp_path: Path) -> None:
    path = tmp_path / "two_boats.toml"
    path.write_text(
        """
name = "two_boats"
trackers = 2
duration_s = 30.0
[filter]
target_model = "surface"
prior_mean_ned = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [30.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
[[vessels]]
id = 1
kind = "waypoints"
waypoints_ned_m = [[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]
speed_mps = 1.0
[[vessels]]
id = 2
kind = "constant_velocity"
offset_ned_m = [30.0, 10.0, 0.0]
velocity_ned_mps = [0.0, 0.5, 0.0]
process_noise_q_tilde = 0.0025
"""
    )
    out = tmp_path / "out"
    code = main(["batch", "--scenario", str(path), "--seeds", "2", "--out", str(out),
                 "--no-progress", "--no-figures"])  # fmt: skip
    assert code == 0
    doc = json.loads((out / "metrics.json").read_text())
    (run,) = doc["runs"]
    assert run["case"] == "two_boats" and run["target_model"] == "surface"


def test_estimation_flags_reach_the_scenario() -> None:
    from gcs.cli import _configs, build_parser

    flags = ["batch", "--margin-sigma-gain", "0.5", "--feasible-omega"]
    flags += ["--outlier-probability", "0.05", "--robust", "gate"]
    configs, _ = _configs(build_parser().parse_args(flags))
    sc = configs[0].scenario
    assert sc.control.margin_sigma_gain == 0.5 and sc.control.feasible_omega
    assert sc.sensor.outlier_probability == 0.05 and sc.filter.robust == "gate"
    # control: without the flags the paper's values
    (plain, *_), _ = _configs(build_parser().parse_args(["batch"]))
    assert plain.scenario.control.margin_sigma_gain == 0.0
    assert not plain.scenario.control.feasible_omega
    assert plain.scenario.sensor.outlier_probability == 0.0
    assert plain.scenario.filter.robust == "none"


def test_prior_flags_reach_the_scenario() -> None:
    from gcs.cli import _configs, build_parser

    flags = ["batch", "--prior", "none", "--search-centre", "120,-90", "--search-radius", "250"]
    (config, *_), _ = _configs(build_parser().parse_args(flags))
    f = config.scenario.filter
    assert f.prior == "none" and f.search_centre_ne_m == (120.0, -90.0)
    assert f.search_radius_m == 250.0
    (plain, *_), _ = _configs(build_parser().parse_args(["batch"]))
    assert plain.scenario.filter.prior == "given"


@pytest.mark.parametrize(
    ("flags", "key"),
    [(["--outlier-probability", "1.5"], "outlier_probability"),
     (["--margin-sigma-gain", "-2"], "margin_sigma_gain"),
     (["--prior", "none", "--search-radius", "900"], "search_radius_m")],
)  # fmt: skip
def test_bad_estimation_flag_is_one_line(
    flags: list[str], key: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["batch", *flags, "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and key in err[0], err
