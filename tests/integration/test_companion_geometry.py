"""A companion refuses to fly a vehicle whose home is far from the fleet origin, with one line
naming the fix, and engages once the origin is right; on a real autopilot it tracks vessels on
the sea (surface model) unless told otherwise. Against the PX4-like autopilot double."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path

import pytest
from companion_testkit import Fleet, StatusWatcher, wait_for
from px4_double import OFFBOARD, Px4Double

from estimator.core.frames import DEFAULT_ORIGIN

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

SYSID = 2
ARM = 400
NEAR = {"lat_deg": DEFAULT_ORIGIN.lat_deg + math.degrees(20.0 / 6378137.0),
        "lon_deg": DEFAULT_ORIGIN.lon_deg, "home_amsl_m": DEFAULT_ORIGIN.alt_m}  # fmt: skip
# A PX4 home given in decimal degrees where 1e-7 integers were due: SIH puts it near 0°, 0°.
FAR = {"lat_deg": 0.0001, "lon_deg": 0.0001, "home_amsl_m": 10.0}
LOW = {**NEAR, "home_amsl_m": DEFAULT_ORIGIN.alt_m - 552.0}


@contextlib.contextmanager
def _px4(tmp_path: Path, home: dict[str, float], extra: list[str]) -> Iterator[
    tuple[Fleet, StatusWatcher, Px4Double]
]:  # fmt: skip
    fleet = Fleet.allocate(tmp_path, SYSID)
    watcher = StatusWatcher(fleet, hub=True, sysid=SYSID)
    try:
        with Px4Double(fleet.companion_base + SYSID - 1, SYSID, **home) as px4:
            fleet.start_companion(SYSID, ["--autostart", *extra])
            try:
                wait_for(lambda: watcher.latest().get("stack") == "px4", 20, "PX4 identified")
                yield fleet, watcher, px4
            finally:
                fleet.stop_all()
    finally:
        fleet.stop_all()
        watcher.close()


def _refused(watcher: StatusWatcher, words: str) -> str:
    wait_for(lambda: words in (watcher.latest().get("reason") or ""), 20, f"refusal: {words}")
    return str(watcher.latest()["reason"])


@pytest.mark.parametrize(("home", "words"), [(FAR, "km from the fleet origin"),
                                              (LOW, "552 m below the fleet origin")])  # fmt: skip
def test_a_home_far_from_the_origin_is_refused_with_the_fix(
    tmp_path: Path, home: dict[str, float], words: str
) -> None:
    with _px4(tmp_path, home, []) as (fleet, watcher, px4):
        reason = _refused(watcher, words)
        assert "--origin LAT,LON,ALT" in reason and "[origin]" in reason, reason
        accepted, answer = watcher.command("track start")
        assert not accepted and words in answer, answer
        status = watcher.latest()
        assert status["engagement"] == "idle", status
        assert not [c for c in px4.commands if c.command == ARM], px4.commands
        log = fleet.companions[SYSID].output()
        assert log.count(words) == 1, log  # one line, not one per attempt


def test_the_right_origin_lets_it_fly(tmp_path: Path) -> None:
    """The control case: the same far home, with --origin at it, engages (OFFBOARD)."""
    origin = f"--origin={FAR['lat_deg']},{FAR['lon_deg']},{FAR['home_amsl_m']}"
    with _px4(tmp_path, FAR, [origin]) as (fleet, watcher, px4):
        wait_for(lambda: px4.mode == OFFBOARD, 40, f"OFFBOARD\n{fleet.logs()}")
        assert watcher.latest()["engagement"] == "streaming"


@pytest.mark.parametrize(("extra", "model"), [([], "surface"), (["--target-model", "paper"],
                                                                  "paper")])  # fmt: skip
def test_real_autopilots_default_to_the_surface_model(
    tmp_path: Path, extra: list[str], model: str
) -> None:
    with _px4(tmp_path, NEAR, extra) as (_fleet, watcher, _px4d):
        wait_for(lambda: watcher.latest().get("target_model") == model, 20, f"{model} model")
        wait_for(lambda: watcher.latest().get("clock", {}).get("source") == "host", 10,
                 "the host fleet clock")  # fmt: skip
