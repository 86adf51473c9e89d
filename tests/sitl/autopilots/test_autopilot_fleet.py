"""Real ArduCopter SITL and PX4 SIH fleets through gcs.autopilots (marker ``autopilot``).

For each stack: two instances started concurrently in a temporary run folder; a pymavlink client
on each companion-link URL sees its vehicle's HEARTBEAT (sysid, autopilot type); each home
(HOME_POSITION, requested) is the simulator's home for that vehicle within a few metres,
altitude included (PX4: the 1e-7 integer home and SIH_LOC_H0); one instance killed and restarted
comes back on the same URL (ArduCopter with the parameter stored before); stop_all leaves no
process and no PX4 lock file. A second test per stack measures the speedup from SYSTEM_TIME.

Run them with ``make test-autopilots`` (a private network namespace and /tmp; needs root).
"""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

import autopilot_kit as kit
import pytest

from estimator.core.frames import DEFAULT_ORIGIN, GeodeticOrigin, geodetic_to_ned
from gcs.autopilots import (
    AutopilotBuild,
    AutopilotFleet,
    FleetPlan,
    Home,
    plan_fleet,
    px4_lock_files,
)

pytestmark = [pytest.mark.autopilot, pytest.mark.timeout(300)]

VEHICLES = 2
READY_S = 30.0
HEARTBEAT_S = 30.0
HOME_S = 90.0
HORIZONTAL_TOLERANCE_M = 2.0  # homes are 5 m apart: the right vehicle's home, not a neighbour's
VERTICAL_TOLERANCE_M = 3.0


def _home_error_m(fix: kit.HomeFix, home: Home) -> tuple[float, float]:
    ned = geodetic_to_ned(fix.lat_deg, fix.lon_deg, fix.alt_m,
                          GeodeticOrigin(lat_deg=home.lat_deg, lon_deg=home.lon_deg,
                                         alt_m=home.alt_m))  # fmt: skip
    return math.hypot(float(ned[0]), float(ned[1])), abs(float(ned[2]))


def _wait_homes(links: list[kit.Link], plan: FleetPlan, timeout_s: float) -> float:
    start = time.monotonic()
    asked_s = -10.0
    while True:
        missing = [i for i, link in enumerate(links) if i + 1 not in link.homes]
        if not missing:
            return time.monotonic() - start
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"no HOME_POSITION of sysid {[i + 1 for i in missing]} "
                                 f"within {timeout_s:g} s")  # fmt: skip
        if time.monotonic() - asked_s >= 2.0:
            asked_s = time.monotonic()
            for i in missing:
                links[i].request_home(plan.instances[i].sysid)
        for link in links:
            link.pump(0.05)


def _group_gone(pid: int) -> bool:
    try:
        os.killpg(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _fleet_round_trip(
    build: AutopilotBuild, run: Path, autopilot_type: int, kill_signal: int
) -> dict[str, float]:
    plan = plan_fleet(build, VEHICLES, run, DEFAULT_ORIGIN)
    timings: dict[str, float] = {}
    pids: list[int] = []
    with AutopilotFleet(plan) as fleet:
        start = time.monotonic()
        fleet.start()
        fleet.wait_ready(READY_S)
        timings["ports_s"] = time.monotonic() - start
        pids = [p for p in (fleet.pid(i) for i in range(VEHICLES)) if p is not None]
        links = [kit.Link(url) for url in fleet.companion_urls]
        try:
            for i, link in enumerate(links):
                heartbeat = link.wait_heartbeat(i + 1, HEARTBEAT_S)
                assert heartbeat.autopilot == autopilot_type, heartbeat
            timings["heartbeats_s"] = time.monotonic() - start
            _wait_homes(links, plan, HOME_S)
            timings["homes_s"] = time.monotonic() - start
            for i, link in enumerate(links):
                assert set(link.heartbeats) == {i + 1}, f"{link.url}: {sorted(link.heartbeats)}"
                horizontal, vertical = _home_error_m(link.homes[i + 1], plan.instances[i].home)
                assert horizontal < HORIZONTAL_TOLERANCE_M, (i, link.homes[i + 1], horizontal)
                assert vertical < VERTICAL_TOLERANCE_M, (i, link.homes[i + 1], vertical)
            if build.stack == "arducopter":
                links[1].set_param(2, "FENCE_RADIUS", 151.0, timeout_s=15.0)
        finally:
            for link in links:
                link.close()

        # one instance down and up again, same working directory and URL
        fleet.kill(1, sig=kill_signal)
        assert not fleet.alive(1) and fleet.alive(0)
        if build.stack == "px4":
            assert not any(p.exists() for p in px4_lock_files(1))
        restart_s = time.monotonic()
        fleet.restart(1)
        fleet.wait_ready(READY_S, indices=[1])
        pids.append(fleet.pid(1) or 0)
        with kit.Link(fleet.companion_url(1)) as link:
            heartbeat = link.wait_heartbeat(2, HEARTBEAT_S)
            assert heartbeat.autopilot == autopilot_type
            timings["restart_heartbeat_s"] = time.monotonic() - restart_s
            if build.stack == "arducopter":  # eeprom.bin kept: the stored parameter survives
                assert link.get_param(2, "FENCE_RADIUS", timeout_s=15.0) == pytest.approx(151.0)
        stop_s = time.monotonic()
        codes = fleet.stop_all()
        timings["stop_s"] = time.monotonic() - stop_s
        assert set(codes) == {0, 1}
    for pid in pids:
        assert _group_gone(pid), f"process group {pid} is still alive"
    if build.stack == "px4":
        for i in range(VEHICLES):
            left = [p for p in px4_lock_files(i) if p.exists()]
            assert not left, left
    for instance in plan.instances:
        assert instance.workdir.is_dir() and instance.log.stat().st_size > 0
    print(f"{build.stack}: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    return timings


@pytest.mark.xdist_group("arducopter")
def test_arducopter_fleet(arducopter: AutopilotBuild, tmp_path: Path) -> None:
    _fleet_round_trip(arducopter, tmp_path / "run", kit.MAV_AUTOPILOT_ARDUPILOTMEGA,
                      signal.SIGTERM)  # fmt: skip
    assert (tmp_path / "run" / "autopilot-2" / "eeprom.bin").is_file()


@pytest.mark.xdist_group("px4")
def test_px4_fleet(px4: AutopilotBuild, tmp_path: Path) -> None:
    # SIGKILL: a crash leaves PX4's lock file and socket behind; kill() must clear them
    _fleet_round_trip(px4, tmp_path / "run", kit.MAV_AUTOPILOT_PX4, signal.SIGKILL)
    assert (tmp_path / "run" / "autopilot-1" / "parameters.bson").is_file()


SPEEDUP = 4.0
MEASURE_WALL_S = 4.0
WARM_UP_WALL_S = 2.0  # start-up work (estimator init, parameter load) slows the first seconds


def _measured_speedup(build: AutopilotBuild, run: Path, speedup: float) -> float:
    """Autopilot seconds per wall second, from SYSTEM_TIME's time_boot_ms after a warm-up."""
    plan = plan_fleet(build, 1, run, DEFAULT_ORIGIN, speedup=speedup)
    with AutopilotFleet(plan) as fleet:
        fleet.start()
        fleet.wait_ready(READY_S)
        with kit.Link(fleet.companion_url(0)) as link:
            link.wait_heartbeat(1, HEARTBEAT_S)
            link.request_system_time(1, rate_hz=5.0)
            samples = link.boot_ms.setdefault(1, [])
            kit.wait_for(lambda: (link.pump(0.05), bool(samples))[1], 20.0, "a SYSTEM_TIME")
            booted = samples[-1]
            kit.wait_for(lambda: (link.pump(0.05), samples[-1][0] - booted[0] >= WARM_UP_WALL_S)[1],
                         WARM_UP_WALL_S + 10.0, "SYSTEM_TIME after the warm-up")  # fmt: skip
            first = samples[-1]
            kit.wait_for(lambda: (link.pump(0.05), samples[-1][0] - first[0] >= MEASURE_WALL_S)[1],
                         MEASURE_WALL_S + 10.0, "SYSTEM_TIME for the measurement")  # fmt: skip
            last = samples[-1]
    return (last[1] - first[1]) * 1e-3 / (last[0] - first[0])


@pytest.mark.parametrize("stack", kit.STACKS)
def test_speedup(stack: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    build: AutopilotBuild = request.getfixturevalue(stack)
    # control: the same measurement at speedup 1, so the ratio is the option's effect; a busy
    # CPU holds a fast autopilot back (2.2 of 4 seen on PX4), so the check is behaviour, not rate
    real_time = _measured_speedup(build, tmp_path / "run-1", 1.0)
    factor = _measured_speedup(build, tmp_path / "run-4", SPEEDUP)
    print(f"{stack}: speedup 1 measured {real_time:.2f}, {SPEEDUP:g} asked, {factor:.2f} measured")
    assert 0.5 < real_time < 1.2, "at speedup 1 the autopilot's clock should follow the wall"
    assert factor > 1.3 * real_time, "the speedup did not reach the autopilot"
    assert factor < 1.2 * SPEEDUP, "the autopilot ran faster than asked"
