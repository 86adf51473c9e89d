"""``--zenoh-config FILE`` is respected: only options given on the command line override it.

The file sets mode, listen endpoints, multicast scouting, the lease and the connect retry; each
program family (companion, simulator, ground station monitor, router) builds its zenoh config
(the object its session is opened with) and prints it with ``--check-config``. Without the file
the programs' own defaults apply (peer, no multicast scouting, 1 s lease); with it, the file's
values stand unless a flag names them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from estimator import cli as companion_cli
from estimator.peer_bus import (
    ZenohOptions,
    add_zenoh_arguments,
    config_value,
    to_zenoh_config,
    zenoh_options_from_args,
)
from gcs import cli as gcs_cli
from gcs.router import resolve
from vehicle_sim import cli as sim_cli

pytestmark = [pytest.mark.integration]

FILE_LISTEN = "tcp/127.0.0.1:17991"
FLAG_LISTEN = "tcp/127.0.0.1:17992"


@pytest.fixture
def config_file(tmp_path: Path) -> Path:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        """{
  // a site's settings: client of a router, scouting on, a 3 s lease
  mode: "client",
  listen: { endpoints: ["FILE_LISTEN"] },
  scouting: { multicast: { enabled: true } },
  transport: { link: { tx: { lease: 3000 } } },
  connect: { retry: { period_init_ms: 2000, period_max_ms: 8000, period_increase_factor: 2 } },
}
""".replace("FILE_LISTEN", FILE_LISTEN)
    )
    return path


def _options(argv: list[str]) -> ZenohOptions:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, listen_help="", connect_help="")
    return zenoh_options_from_args(parser.parse_args(argv), ZenohOptions(listen=(FLAG_LISTEN,)))


def _values(options: ZenohOptions) -> dict[str, object]:
    config = to_zenoh_config(options)
    keys = ("mode", "listen/endpoints", "scouting/multicast/enabled", "transport/link/tx/lease")
    out: dict[str, object] = {k: json.loads(config.get_json(k)) for k in keys}
    out["retry"] = json.loads(config.get_json("connect/retry"))["period_init_ms"]
    return out


def test_the_file_stands_where_no_flag_names_it(config_file: Path) -> None:
    # No file: the program's defaults.
    assert _values(_options([])) == {
        "mode": "peer",
        "listen/endpoints": [FLAG_LISTEN],
        "scouting/multicast/enabled": False,
        "transport/link/tx/lease": 1000,
        "retry": 500,
    }
    # The file and no flags: every value is the file's.
    assert _values(_options(["--zenoh-config", str(config_file)])) == {
        "mode": "client",
        "listen/endpoints": [FILE_LISTEN],
        "scouting/multicast/enabled": True,
        "transport/link/tx/lease": 3000,
        "retry": 2000,
    }
    # Flags override what they name, nothing else.
    given = _options(
        ["--zenoh-config", str(config_file), "--zenoh-mode", "peer", "--zenoh-listen", FLAG_LISTEN]
    )
    assert _values(given) == {
        "mode": "peer",
        "listen/endpoints": [FLAG_LISTEN],
        "scouting/multicast/enabled": True,
        "transport/link/tx/lease": 3000,
        "retry": 2000,
    }


def test_a_file_silent_on_a_setting_gets_the_program_default(tmp_path: Path) -> None:
    path = tmp_path / "tls-only.json5"
    path.write_text("{ transport: { link: { tls: { enable_mtls: false } } } }")
    values = _values(_options(["--zenoh-config", str(path)]))
    assert values["mode"] == "peer" and values["transport/link/tx/lease"] == 1000
    assert values["scouting/multicast/enabled"] is False
    # A file that writes zenoh's own 10 s lease keeps it (the value equals zenoh's default).
    path.write_text("{ transport: { link: { tx: { lease: 10000 } } } }")
    assert _values(_options(["--zenoh-config", str(path)]))["transport/link/tx/lease"] == 10000


def test_companion_check_config(config_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        companion_cli.main(["--sysid", "1", "--zenoh-config", str(config_file), "--check-config"])
        == 0
    )
    out = capsys.readouterr().out
    assert f"zenoh client, listen {FILE_LISTEN}," in out, out
    assert "multicast scouting on, lease 3000 ms" in out, out
    argv = ["--sysid", "1", "--zenoh-config", str(config_file), "--zenoh-mode", "peer"]
    assert companion_cli.main([*argv, "--check-config"]) == 0
    out = capsys.readouterr().out
    assert "zenoh peer, listen" in out and "lease 3000 ms" in out, out
    assert companion_cli.main(["--sysid", "1", "--check-config"]) == 0
    out = capsys.readouterr().out
    assert "zenoh peer," in out and "multicast scouting off, lease 1000 ms" in out, out


def test_simulator_check_config(config_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert sim_cli.main(["--zenoh-config", str(config_file), "--check-config"]) == 0
    out = capsys.readouterr().out
    assert f"zenoh: client, listen {FILE_LISTEN}," in out, out
    assert "multicast scouting on, lease 3000 ms" in out, out
    assert sim_cli.main(["--check-config"]) == 0
    out = capsys.readouterr().out
    assert "zenoh: peer, listen tcp/127.0.0.1:7448," in out, out
    assert "multicast scouting off, lease 1000 ms" in out, out


def test_gcs_monitor_check_config(config_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert gcs_cli.main(["monitor", "--zenoh-config", str(config_file), "--check-config"]) == 0
    out = capsys.readouterr().out
    assert f"zenoh client, listen {FILE_LISTEN}," in out, out
    assert "multicast scouting on, lease 3000 ms" in out, out
    argv = ["monitor", "--zenoh-config", str(config_file), "--zenoh-listen", FLAG_LISTEN]
    assert gcs_cli.main([*argv, "--check-config"]) == 0
    out = capsys.readouterr().out
    assert f"zenoh client, listen {FLAG_LISTEN}," in out, out


def test_router_keeps_the_files_settings_but_is_always_a_router(config_file: Path) -> None:
    plan = resolve(config_file=str(config_file))
    assert config_value(plan.options, "mode") == "router"
    assert plan.listen == (FILE_LISTEN,)
    assert config_value(plan.options, "scouting/multicast/enabled") is True
    assert config_value(plan.options, "transport/link/tx/lease") == 3000
    plan = resolve(listen=[FLAG_LISTEN], config_file=str(config_file))
    assert plan.listen == (FLAG_LISTEN,)
    # Without a file: the router's defaults (no multicast scouting, 1 s lease).
    plan = resolve(listen=[FLAG_LISTEN])
    assert config_value(plan.options, "scouting/multicast/enabled") is False
    assert config_value(plan.options, "transport/link/tx/lease") == 1000
