"""``hullwatch-gcs sweep``: grid expansion, work units, axis names and values, the table."""

from __future__ import annotations

import csv
import itertools
import json
import math
from dataclasses import fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimator.core.scenario import Scenario
from gcs.batch import BatchConfig, run_batch
from gcs.cli import main
from gcs.metrics import compute_run_metrics
from gcs.sweep import (
    Axis,
    SweepError,
    check_axis_name,
    grid_points,
    load_sweep,
    parse_sweep,
    point_config,
    run_sweep,
    validate,
    work_units,
)

# 52 s (the metric window starts at 50 s) at dt 0.2 s: a unit is a fraction of a second.
SHORT = {"case": "spread", "duration_s": 52.0, "dt_s": 0.2}

axis_values = st.lists(st.integers(-50, 50), min_size=1, max_size=4, unique=True)


@given(st.lists(axis_values, min_size=1, max_size=4))
def test_grid_is_the_cartesian_product_first_axis_slowest(values: list[list[int]]) -> None:
    axes = [Axis(name=f"a{i}", values=tuple(v)) for i, v in enumerate(values)]
    grid = grid_points(axes)
    assert len(grid) == math.prod(len(v) for v in values)
    assert len(set(grid)) == len(grid)
    assert set(grid) == set(itertools.product(*values))
    # Row-major: point p's value on axis k is values[k][(p // stride_k) % len_k].
    for p, point in enumerate(grid):
        stride = 1
        for k in reversed(range(len(values))):
            assert point[k] == values[k][(p // stride) % len(values[k])]
            stride *= len(values[k])


@given(st.integers(1, 6), st.integers(1, 30), st.integers(1, 40))
def test_work_units_cover_every_point_and_seed_once(points: int, seeds: int, chunk: int) -> None:
    units = work_units(points, seeds, chunk)
    covered = [(u.point, s) for u in units for s in range(u.seed_start, u.seed_stop)]
    assert sorted(covered) == [(p, s) for p in range(points) for s in range(seeds)]
    assert all(0 < u.seed_stop - u.seed_start <= chunk for u in units)
    assert len(units) == points * -(-seeds // chunk)


def _known_names(base: Scenario) -> list[str]:
    names = ["vehicle_model", "case"]
    for f in fields(Scenario):
        value = getattr(base, f.name)
        if is_dataclass(value):
            names += [f"{f.name}.{g.name}" for g in fields(value)]
        elif f.name == "vessels":
            vf = [g.name for g in fields(value[0]) if g.name != "id"]
            names += [f"vessels.{n}" for n in vf]
            names += [f"vessels.{v.id}.{n}" for v in value for n in vf]
        elif f.name != "tracker_states":
            names.append(f.name)
    return names


def test_every_scenario_field_is_an_axis_name() -> None:
    base = Scenario()
    names = _known_names(base)
    wanted = {"sensor.sigma_m", "sensor.interval_s", "trackers", "graph.kind", "control.alpha_m"}
    wanted |= {"filter.target_model", "vessels.speed_mps", "vessels.2.speed_mps"}
    assert wanted <= set(names)
    for name in names:
        check_axis_name(name, base)


_KNOWN = set(_known_names(Scenario()))
names = st.lists(
    st.sampled_from(["sensor", "filter", "vessels", "graph", "sigma_m", "9", "x", "trackers"]),
    min_size=1,
    max_size=3,
).map(".".join) | st.text(min_size=1, max_size=20)


@given(names)
def test_unknown_axis_names_are_one_line_errors_naming_the_axis(name: str) -> None:
    if name in _KNOWN:
        check_axis_name(name, Scenario())
        return
    with pytest.raises(SweepError) as info:
        check_axis_name(name, Scenario())
    message = str(info.value)
    assert "\n" not in message and message.startswith("axis '")
    if name.isprintable():
        assert message.startswith(f"axis '{name}'")


BAD_AXES = {
    "unknown field": ({"sensor.sigma": [1.0]}, "axis 'sensor.sigma'"),
    "unknown section": ({"sensors.sigma_m": [1.0]}, "axis 'sensors.sigma_m'"),
    "sigma <= 0": ({"sensor.sigma_m": [5.0, -1.0]}, "axis 'sensor.sigma_m': value -1.0"),
    "trackers 0": ({"trackers": [2, 0]}, "axis 'trackers': value 0"),
    "float trackers": ({"trackers": [2.5]}, "axis 'trackers': value 2.5"),
    "bad graph": ({"graph.kind": ["star"]}, "axis 'graph.kind'"),
    "bad model": ({"filter.target_model": ["cv"]}, "axis 'filter.target_model'"),
    "bad vehicle": ({"vehicle_model": ["boat"]}, "axis 'vehicle_model'"),
    "no vessel 9": ({"vessels.9.speed_mps": [1.0]}, "axis 'vessels.9.speed_mps'"),
    "not a list": ({"trackers": 3}, "axis 'trackers'"),
    "empty": ({"trackers": []}, "axis 'trackers'"),
    "twice": ({"trackers": [2, 2]}, "axis 'trackers'"),
    # Each value is fine alone; dt 0.2 with an interval of 0.1 s is not.
    "huge grid": (
        {f"control.{k}": list(range(1, 60)) for k in ("k_c", "k_gamma", "alpha_m")},
        "axes:",
    ),
    "combination": ({"dt_s": [0.1, 0.2], "sensor.interval_s": [0.1, 2.0]}, "grid point dt_s=0.2"),
}


@pytest.mark.parametrize("case", sorted(BAD_AXES))
def test_bad_axes_are_one_line_errors_naming_the_axis(case: str) -> None:
    axes, expected = BAD_AXES[case]
    with pytest.raises(SweepError) as info:
        validate(parse_sweep({"scenario": {"case": "spread"}, "axes": axes}))
    assert str(info.value).startswith(expected), str(info.value)
    assert "\n" not in str(info.value)


def test_a_grid_point_sets_every_axis_on_the_base() -> None:
    spec = parse_sweep(
        {
            "sweep": {"seeds": 3},
            "scenario": {"case": "sync", "sensor": {"interval_s": 1.0}},
            "axes": {
                "sensor": {"sigma_m": [5.0]},  # nested table form
                "trackers": [2],
                "graph.kind": ["ring"],
                "vessels.speed_mps": [2.5],
                "vessels.3.process_noise_q_tilde": [0.01],
                "vehicle_model": ["multirotor"],
            },
        }
    )
    assert spec.axes[0].name == "sensor.sigma_m"
    config = point_config(spec, grid_points(spec.axes)[0])
    sc = config.scenario
    assert (sc.sensor.sigma_m, sc.sensor.interval_s, sc.trackers) == (5.0, 1.0, 2)
    assert sc.graph.kind == "ring" and sc.name == "sync"
    assert [v.speed_mps for v in sc.vessels] == [2.5, 2.5, 2.5]
    assert [v.process_noise_q_tilde for v in sc.vessels] == [0.0, 0.0, 0.01]
    assert config.vehicle_model == "multirotor" and config.seeds == 3
    # The vessels themselves are still the sync case's.
    assert [v.amplitude_ned_m for v in sc.vessels] == [(30.0, 0.0, 0.0)] * 3


def test_base_scenario_from_a_file_relative_to_the_sweep(tmp_path: Path) -> None:
    (tmp_path / "harbour.toml").write_text("trackers = 2\n[sensor]\nsigma_m = 7.0\n")
    sweep = tmp_path / "s.toml"
    sweep.write_text('[sweep]\nscenario = "harbour.toml"\n[axes]\n"control.alpha_m" = [5, 10]\n')
    configs = validate(load_sweep(sweep))
    assert [c.scenario.control.alpha_m for c in configs] == [5.0, 10.0]
    assert {(c.scenario.name, c.scenario.trackers, c.scenario.sensor.sigma_m) for c in configs} == {
        ("harbour", 2, 7.0)
    }


def test_table_does_not_depend_on_chunks_and_matches_batch() -> None:
    spec = parse_sweep(
        {
            "sweep": {"seeds": 3, "chunk_seeds": 3},
            "scenario": SHORT,
            "axes": {"graph.kind": ["complete", "path"]},
        }
    )
    whole, _ = run_sweep(spec, workers=1)
    chunked, _ = run_sweep(replace(spec, chunk_seeds=1), workers=1)
    assert chunked == whole  # bit for bit
    assert whole[0]["rmse_t50_200_mean_m"] != whole[1]["rmse_t50_200_mean_m"]
    # The same seeds through `batch`: equal definitions, so equal up to summation order.
    configs = [BatchConfig(scenario=c.scenario, seeds=3) for c in validate(spec)]
    runs, _ = run_batch(configs)
    for row, run in zip(whole, runs, strict=True):
        m = compute_run_metrics(run)
        assert row["rmse_t50_200_pooled_m"] == pytest.approx(m["position_rmse_m"]["t50_200"])
        assert row["rmse_t50_200_p05_m"] == pytest.approx(m["position_rmse_m"]["t50_200_p05"])
        assert row["rmse_t50_200_p95_m"] == pytest.approx(m["position_rmse_m"]["t50_200_p95"])
        assert row["diverged_runs"] == m["diverged_runs"]
        assert row["targets_inside_fraction"] == pytest.approx(m["targets_inside_fraction"])
        assert row["path_error_mean_m"] == pytest.approx(m["path_error_m"]["t50_200"])
        assert row["max_surge_mps"] == m["max_surge_mps"]
        assert row["min_separation_m"] == m["min_separation_m"]


def test_cli_writes_table_and_figures(tmp_path: Path) -> None:
    sweep = tmp_path / "s.toml"
    sweep.write_text(
        '[sweep]\nseeds = 2\n[scenario]\ncase = "spread"\nduration_s = 52.0\ndt_s = 0.2\n'
        '[axes]\n"sensor.sigma_m" = [5.0, 20.0]\ntrackers = [1, 2]\n'
    )
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    with (out / "sweep.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["sensor.sigma_m"], r["trackers"]) for r in rows] == [
        ("5.0", "1"), ("5.0", "2"), ("20.0", "1"), ("20.0", "2")
    ]  # fmt: skip
    assert rows[0]["phase_error_mean_deg"] == "" and rows[1]["phase_error_mean_deg"] != ""
    document: dict[str, Any] = json.loads((out / "sweep.json").read_text())
    assert [r["point"] for r in document["rows"]] == [0, 1, 2, 3]
    assert float(rows[0]["rmse_t50_200_mean_m"]) == document["rows"][0]["rmse_t50_200_mean_m"]
    assert (out / "sweep-rmse-vs-sensor_sigma_m.png").stat().st_size > 1000
    assert (out / "sweep-rmse-vs-trackers.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('[axes]\n"sensor.sigmaa" = [1.0]\n', "axis 'sensor.sigmaa'"),
        ('[axes]\n"sensor.sigma_m" = [0.0]\n', "axis 'sensor.sigma_m'"),
        ("[axes]\ntrackers = [1]\n[extra]\n", "unknown key 'extra'"),
        ("[sweep]\nseedz = 3\n[axes]\ntrackers = [1]\n", "sweep.seedz"),
        ("[axes\n", "invalid TOML"),
    ],
)
def test_cli_bad_sweep_exits_2_with_one_line(
    text: str, key: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sweep = tmp_path / "bad.toml"
    sweep.write_text(text)
    code = main(["sweep", str(sweep), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and key in err[0], err
    assert not (tmp_path / "out").exists()
