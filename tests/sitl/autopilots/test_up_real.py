"""``hullwatch-gcs up --autopilot arducopter|px4 --vehicles 3 --no-monitor``: one command flies a
real-stack fleet and leaves a complete run folder whose ``report`` and ``replay`` work.

The binaries come from the environment (``HULLWATCH_ARDUCOPTER`` / ``HULLWATCH_PX4``), set here
from the test kit's builds exactly as a user would set them.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import autopilot_kit as kit
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "integration"))
from sim_testkit import free_port_block, free_ports

from gcs.autopilots import ENV_VARS, AutopilotBuild

pytestmark = [pytest.mark.autopilot, pytest.mark.timeout(600)]

REPO = Path(__file__).resolve().parents[3]
DURATION_S = 30.0
SPEEDUPS = {"arducopter": 2.0, "px4": 1.0}  # see test_real_fleet.py


def _port_args() -> list[str]:
    """Ports from this worker's share: the two stacks' tests run at once on two workers, and
    ``up``'s defaults (Zenoh 7448…) would collide."""
    gcs, command = free_ports(2)
    return [
        "--gcs-port", str(gcs),
        "--command-port", str(command),
        "--zenoh-port", str(free_port_block(4, 1, socket.SOCK_STREAM)),
    ]  # fmt: skip


def _gcs(*args: str, env: dict[str, str] | None = None, timeout_s: float = 500) -> Any:
    return subprocess.run(
        [sys.executable, "-m", "gcs", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=env,
    )


@pytest.mark.parametrize("stack", kit.STACKS)
def test_up_flies_a_real_fleet_and_leaves_a_complete_run_folder(
    stack: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    build: AutopilotBuild = request.getfixturevalue(stack)
    binary = build.binary if stack == "arducopter" else build.binary.parent.parent
    env = dict(os.environ, **{ENV_VARS[stack]: str(binary)})
    directory = tmp_path / "run"
    up = _gcs("up", "--autopilot", stack, "--vehicles", "3", "--no-monitor",
              "--duration", repr(DURATION_S), "--speedup", repr(SPEEDUPS[stack]),
              "--record", str(directory), *_port_args(), env=env)  # fmt: skip
    assert up.returncode == 0, up.stdout + up.stderr[-4000:]
    assert "every companion tracks at t =" in up.stderr
    assert re.search(
        r"t \d+ s, tracking \d+ s; engaged 3/3 \(1:streaming 2:streaming 3:streaming\)", up.stderr
    ), up.stderr[-2000:]
    for name in ("run.json", "truth.jsonl", "status.jsonl", "mavlink.tlog", "metrics.json",
                 "sim.log", "record.log", "fig6_rmse_spread.png"):  # fmt: skip
        assert (directory / name).is_file(), name
    for sysid in (1, 2, 3):
        assert (directory / f"companion-{sysid}.jsonl").stat().st_size > 0
        assert (directory / f"autopilot-{sysid}.log").is_file()
        assert (directory / f"autopilot-{sysid}").is_dir()
    manifest = json.loads((directory / "run.json").read_text())
    assert manifest["autopilot"] == stack and manifest["align"] == "engagement"
    assert manifest["target_model"] == "surface" and manifest["engaged_at_t_s"] is not None
    assert all(code is not None for code in manifest["exit_codes"].values()), manifest
    metrics = json.loads((directory / "metrics.json").read_text())
    run = metrics["runs"][0]
    assert run["trackers"] == 3 and run["target_model"] == "surface"
    # 30 s of tracking (the accuracy over [50, 200] s is judged in test_real_fleet.py).
    assert run["position_rmse_m"]["t0_200"] < 20.0

    # The tlog holds every vehicle's frames (its recorder listened on their spare links).
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(directory / "mavlink.tlog"))
    heard: set[int] = set()
    while (msg := log.recv_match()) is not None:
        if msg.get_type() == "HEARTBEAT" and msg.autopilot != 8:
            heard.add(msg.get_srcSystem())
    assert heard == {1, 2, 3}

    report = _gcs("report", str(directory), "--no-figures", "--out", str(tmp_path / "again"))
    assert report.returncode == 0, report.stdout + report.stderr
    again = json.loads((tmp_path / "again" / "metrics.json").read_text())["runs"][0]
    assert again["position_rmse_m"] == run["position_rmse_m"]

    replay = _gcs("replay", str(directory))
    assert replay.returncode == 0, replay.stdout + replay.stderr
    lines = [x for x in replay.stdout.splitlines() if x.startswith("companion ")]
    assert len(lines) == 3, replay.stdout
    for line in lines:
        deviation = float(re.search(r"max estimate deviation (\S+)", line).group(1))  # type: ignore[union-attr]
        assert deviation <= 1e-9, line
