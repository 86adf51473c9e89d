"""Estimation presets in scenario files: ``preset = NAME`` sets the option set, the file's own
keys override it, a bad name is one line, and the written-out TOML reads back the same."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from estimator.core.presets import PRESETS, preset_names
from estimator.core.scenario import (
    ScenarioError,
    apply_preset,
    load_scenario,
    paper_scenario,
    scenario_from_mapping,
    tracker_params,
)
from estimator.core.scenario_toml import check_scenario_text, scenario_toml


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_sets_its_values(name: str) -> None:
    sc = scenario_from_mapping({"case": "sync", "preset": name, "trackers": 3})
    for table, values in PRESETS[name].items():
        for key, value in values.items():
            assert getattr(getattr(sc, table), key) == value, (table, key)
    assert sc.name == "sync" and sc.trackers == 3


def test_best_preset_from_a_toml_file_and_in_the_tracker(tmp_path: Path) -> None:
    path = tmp_path / "harbour.toml"
    path.write_text('case = "spread"\npreset = "best"\ntrackers = 2\n')
    sc = load_scenario(path)
    assert sc.filter.fusion == "hybrid" and sc.filter.target_model == "surface"
    params = tracker_params(sc)  # what a companion builds from the same file
    assert params.measurement_scale == 2.0
    assert params.model.name == "surface"
    assert params.alpha_m == PRESETS["best"]["control"]["alpha_m"]


def test_keys_in_the_file_override_the_preset() -> None:
    sc = scenario_from_mapping(
        tomllib.loads('preset = "best"\n[filter]\nq_tilde = 0.01\n[control]\nalpha_m = 12.0\n')
    )
    assert sc.filter.q_tilde == 0.01 and sc.control.alpha_m == 12.0
    assert sc.filter.fusion == "hybrid"  # the rest of the preset stays


def test_paper_preset_restores_the_paper_values() -> None:
    best = apply_preset(paper_scenario("sync"), "best")
    back = apply_preset(best, "paper")
    assert back == paper_scenario("sync")


@pytest.mark.parametrize("value", ['"fastest"', "3"])
def test_bad_preset_is_one_line_naming_the_key(value: str) -> None:
    with pytest.raises(ScenarioError, match="preset") as info:
        scenario_from_mapping(tomllib.loads(f"preset = {value}\n"))
    assert "\n" not in str(info.value)
    _, errors = check_scenario_text(f"preset = {value}\ntrackers = 2\n")
    assert len(errors) == 1 and "preset" in errors[0]


def test_written_out_best_scenario_reads_back_the_same() -> None:
    sc = apply_preset(paper_scenario("spread", trackers=2), "best")
    assert scenario_from_mapping(tomllib.loads(scenario_toml(sc))) == sc
