"""End to end: three multirotors on the ground, served over ``--link tcp`` as
ArduPilot SITL serves them, with a 40 s arming readiness delay; three companions with the
``velocity`` profile and ``--autostart`` take the path a real ArduCopter takes — GUIDED, arm
(refused until the autopilot is ready), NAV_TAKEOFF within 5 s, stream setpoints once within
1 m of the takeoff height — and then encircle the vessels."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from companion_testkit import Fleet, read_jsonl, wait_for

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(200)]

TAKEOFF_HEIGHT_M = {1: 25.0, 2: 15.0, 3: 15.0}  # paper_safe heights, ≥ 5 m above the floor


@pytest.fixture(scope="module")
def copter_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    fleet = Fleet.allocate(tmp_path_factory.mktemp("copters"), 3, tcp=True)
    try:
        fleet.start_sim(
            ["--lockstep", "--vehicle-model", "multirotor", "--readiness-delay", "40",
             "--duration", "170", "--case", "spread", "--lockstep-timeout", "5"]
        )  # fmt: skip
        for sysid in (1, 2, 3):
            fleet.start_companion(sysid, ["--lockstep", "--autostart", "--profile", "velocity"])
        wait_for(fleet.sim_done, 150, "the 170 s lockstep run to finish")
        for proc in fleet.companions.values():
            assert proc.stop(10) == 0, fleet.logs()
        yield fleet
    finally:
        fleet.stop_all()


@pytest.mark.parametrize("sysid", [1, 2, 3])
def test_copter_takes_off_by_the_rules_then_streams_velocity(copter_run: Fleet, sysid: int) -> None:
    recs = read_jsonl(copter_run.directory / f"companion-{sysid}.jsonl")
    log = copter_run.companions[sysid].output()
    assert "PreArm: not ready" in log  # arming was refused during the readiness delay
    assert "Arming motors" in log and f"Takeoff to {TAKEOFF_HEIGHT_M[sysid]:.1f} m" in log
    streaming = [r for r in recs if r["engagement"] == "streaming"]
    assert streaming, log[-2000:]
    first = streaming[0]
    assert first["t_s"] >= 40.0  # nothing flies before the autopilot is ready
    height = -first["position_ned_m"][2]
    assert abs(height - TAKEOFF_HEIGHT_M[sysid]) <= 1.0 + 0.5, height
    # No setpoint is streamed (only holds in lockstep) before the takeoff height is reached.
    assert all(r["setpoint"].get("hold", True) for r in recs if r["engagement"] != "streaming")
    sp = streaming[-1]["setpoint"]
    assert set(sp) >= {"velocity_ned_mps", "yaw_rate_rad_s", "mavlink_seq"} and not sp["hold"]


def test_copters_encircle_the_vessels(copter_run: Fleet) -> None:
    truth = {round(r["t_s"] * 10): r for r in read_jsonl(copter_run.directory / "truth.jsonl")}
    for sysid in (1, 2, 3):
        recs = [r for r in read_jsonl(copter_run.directory / f"companion-{sysid}.jsonl")
                if r["t_s"] >= 130.0 and round(r["t_s"] * 10) in truth]  # fmt: skip
        assert len(recs) > 300
        inside = []
        for r in recs:
            targets = np.array(
                [t["position_ned_m"] for t in truth[round(r["t_s"] * 10)]["targets"]]
            )
            centre = np.asarray(r["centre_ned_m"])
            d = np.hypot(targets[:, 0] - centre[0], targets[:, 1] - centre[1])
            inside.append(bool(np.all(d <= r["radius_m"])))
        assert np.mean(inside) >= 0.9, (sysid, np.mean(inside))
        live = recs[-1]["live"]
        assert live == [1, 2, 3] and recs[-1]["slot_rad"] == pytest.approx(
            -(sysid - 1) * 2 * np.pi / 3
        )
