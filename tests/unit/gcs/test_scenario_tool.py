"""``hullwatch-gcs scenario --defaults`` prints TOML that reads back to the default scenario;
``--check FILE`` prints one line per error (exit 1) or ok (exit 0). And wherever a scenario is
given, ``--fleet`` defaults to the scenario's fleet (monitor, record, track, sim, companion)."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from estimator import cli as companion_cli
from estimator.core.scenario import Scenario, load_scenario, paper_scenario, scenario_from_mapping
from estimator.core.scenario_toml import check_scenario_text, scenario_toml
from gcs import cli
from gcs.commands import resolve_fleet
from vehicle_sim import cli as sim_cli


def _names(obj: object, prefix: str = "") -> set[str]:
    out = set()
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out |= _names(value, f"{f.name}.")
        elif f.name not in ("vessels", "tracker_states"):
            out.add(prefix + f.name)
    return out


def test_defaults_read_back_to_the_default_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["scenario", "--defaults"]) == 0
    text = capsys.readouterr().out
    data = tomllib.loads(text)
    assert scenario_from_mapping(data) == Scenario()
    written = {k for k, v in data.items() if not isinstance(v, dict | list)} | {
        f"{k}.{sub}" for k, v in data.items() if isinstance(v, dict) for sub in v
    }
    assert written == _names(Scenario())  # the full scenario, not only what differs
    assert len(data["vessels"]) == len(Scenario().vessels)
    assert text.count("#") > 30  # commented


@pytest.mark.parametrize("case", ["sync", "spread"])
def test_any_scenario_round_trips(case: str) -> None:
    sc = dataclasses.replace(paper_scenario(case, trackers=2), fleet="harbour", duration_s=90.0)
    assert scenario_from_mapping(tomllib.loads(scenario_toml(sc))) == sc


def test_check_ok(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.toml"
    good.write_text(scenario_toml())
    assert cli.main(["scenario", "--check", str(good)]) == 0
    out = capsys.readouterr()
    assert out.out.startswith("ok") and out.err == ""


def test_check_reports_every_error_one_line_each(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'trackers = 0\nfleet = "a b"\n[sensor]\nsigma_m = -1\nbogus = 1\n[nope]\nx = 1\n'
    )
    assert cli.main(["scenario", "--check", str(bad)]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 5, lines
    assert all(line.startswith(f"{bad}: error: ") for line in lines)
    for needle in ("trackers", "fleet", "sensor.sigma_m", "sensor.bogus", "'nope'"):
        assert any(needle in line for line in lines), (needle, lines)


def test_check_of_keys_valid_only_together_is_ok() -> None:
    """tracker_states for 2 trackers is wrong alone (3 by default), right with trackers = 2."""
    text = (
        "trackers = 2\n[[tracker_states]]\nposition_ned_m = [0.0, 0.0, -50.0]\n"
        "[[tracker_states]]\nposition_ned_m = [10.0, 0.0, -50.0]\n"
    )
    scenario, errors = check_scenario_text(text)
    assert errors == [] and scenario is not None and scenario.trackers == 2


def test_check_of_bad_toml_and_missing_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("trackers = = 3\n")
    assert cli.main(["scenario", "--check", str(broken)]) == 1
    assert cli.main(["scenario", "--check", str(tmp_path / "none.toml")]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and "invalid TOML" in lines[0] and "cannot read" in lines[1]


# --------------------------------------------------------------------------- --fleet


@pytest.fixture
def harbour(tmp_path: Path) -> Path:
    path = tmp_path / "harbour.toml"
    path.write_text('fleet = "harbour"\n')
    assert load_scenario(path).fleet == "harbour"
    return path


@pytest.mark.parametrize(
    "argv", [["monitor"], ["record", "runs/x"], ["track", "start", "--all"]], ids=lambda a: a[0]
)
def test_gcs_fleet_follows_the_scenario(argv: list[str], harbour: Path) -> None:
    parser = cli.build_parser(argv[0])

    def fleet(*extra: str) -> str:
        args = parser.parse_args([*argv, *extra])
        assert resolve_fleet(args) is None
        return str(args.fleet)

    assert fleet("--scenario", str(harbour)) == "harbour"
    assert fleet() == "default"  # control: no scenario, the default fleet
    assert fleet("--scenario", str(harbour), "--fleet", "other") == "other"  # --fleet wins


def test_gcs_fleet_of_a_bad_scenario_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("fleet = 3\n")
    args = cli.build_parser("monitor").parse_args(["monitor", "--scenario", str(bad)])
    error = resolve_fleet(args)
    assert error is not None and "\n" not in error and "fleet" in error


def test_monitor_check_config_shows_the_scenario_fleet(
    harbour: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["monitor", "--scenario", str(harbour), "--no-zenoh", "--check-config"]) == 0
    assert "fleet 'harbour'" in capsys.readouterr().out


@pytest.mark.parametrize("main", [sim_cli.main, companion_cli.main], ids=["sim", "companion"])
def test_sim_and_companion_fleet_follows_the_scenario(
    main: object, harbour: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--scenario", str(harbour), "--check-config"]) == 0  # type: ignore[operator]
    assert "fleet 'harbour'" in capsys.readouterr().out
