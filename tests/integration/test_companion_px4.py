"""The companion's PX4 path end to end, against a PX4-like autopilot (``px4_double.Px4Double``: real
MAVLink 2 on loopback UDP, PX4's custom modes and offboard rules) — PX4 SITL cannot be installed
here. Real ``python -m estimator`` processes; the test's own Zenoh peer is the rendezvous.

1. ``--profile velocity --autostart``: identified as PX4; arm → NAV_TAKEOFF with param7 = home
   AMSL + takeoff height → SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, mask 1479) streamed → the
   OFFBOARD request accepted only after ≥ 1 s of setpoints above 2 Hz → "streaming", ≥ 10 Hz.
2. A pilot switching out of OFFBOARD: setpoints stop within 0.5 s of the first HEARTBEAT that
   shows it, the status says "pilot" with the reason, a log line says so, no mode fight.
3. ``--profile rates`` (the Hullwatch simulator's own convention) is refused on PX4 with one line
   (``track start`` reply and the status reason) and the vehicle is never armed or commanded.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path

import pytest
from companion_testkit import Fleet, StatusWatcher, read_jsonl, wait_for
from px4_double import OFFBOARD, POSCTL, Command, Px4Double

from estimator.core.frames import DEFAULT_ORIGIN
from estimator.core.scenario import initial_tracker_states, paper_scenario

pytestmark = [pytest.mark.integration]

FLEET = "default"
SYSID = 2  # the default scenario's tracker 2 starts at 10 m: a short climb
ARM, TAKEOFF, SET_MODE = 400, 22, 176
HOME_AMSL_M = DEFAULT_ORIGIN.alt_m + 3.5  # not the fleet origin's altitude: home is on a bank
HOME = {
    "lat_deg": DEFAULT_ORIGIN.lat_deg + math.degrees(20.0 / 6378137.0),
    "lon_deg": DEFAULT_ORIGIN.lon_deg,
    "home_amsl_m": HOME_AMSL_M,
}


def _takeoff_height_m(sysid: int) -> float:
    """Companion._takeoff_height with the CLI defaults: the default scenario's ``paper_safe``
    start height of this tracker, at least 5 m above --fence-min-height (10 m), plus
    --height-offset (0)."""
    positions, _att, _gamma = initial_tracker_states(paper_scenario("spread", trackers=3),
                                                     "paper_safe")  # fmt: skip
    return max(float(-positions[sysid - 1, 2]), 15.0) + 0.0


@contextlib.contextmanager
def _companion_on_px4(
    tmp_path: Path, profile: str
) -> Iterator[tuple[Fleet, StatusWatcher, Px4Double]]:
    fleet = Fleet.allocate(tmp_path, SYSID)
    watcher = StatusWatcher(fleet, hub=True, sysid=SYSID)
    try:
        with Px4Double(fleet.companion_base + SYSID - 1, SYSID, **HOME) as px4:
            fleet.start_companion(SYSID, ["--profile", profile, "--autostart"])
            try:
                wait_for(lambda: watcher.latest().get("stack") == "px4", 20, "PX4 identified")
                yield fleet, watcher, px4
            finally:
                fleet.stop_all()
    finally:
        fleet.stop_all()
        watcher.close()


def _wait_offboard(fleet: Fleet, px4: Px4Double) -> float:
    """Wait for the double to enter OFFBOARD; the time it did."""
    wait_for(lambda: px4.mode == OFFBOARD, 30, f"OFFBOARD\n{fleet.logs()}")
    with px4.lock:
        return max(t for t, mode, _why in px4.modes if mode == OFFBOARD)


def _stream_start(times: list[float], at: float) -> float:
    """First setpoint of the gap-free (≤ 0.5 s) run of setpoints that reaches ``at``."""
    before = [t for t in times if t <= at]
    assert before and at - before[-1] <= 0.5, "no setpoint stream at that time"
    start = before[-1]
    for t in reversed(before[:-1]):
        if start - t > 0.5:
            break
        start = t
    return start


def _log(fleet: Fleet) -> str:
    return fleet.companions[SYSID].output()


@pytest.mark.timeout(60)
def test_px4_arm_takeoff_amsl_stream_then_offboard(tmp_path: Path) -> None:
    with _companion_on_px4(tmp_path, "velocity") as (fleet, watcher, px4):
        offboard_s = _wait_offboard(fleet, px4)
        start_ned = list(px4.ned)
        watcher.wait_steps(25)  # 2.5 s of fleet time in OFFBOARD, however slow the machine
        status = watcher.latest()
        with px4.lock:
            commands = list(px4.commands)
            modes = list(px4.modes)
            end_ned, mode_now = list(px4.ned), px4.mode
        fleet.stop_all()  # the records and the double's log are complete from here on
        with px4.lock:
            setpoints = list(px4.setpoints)
        log = _log(fleet)
    assert "autopilot is px4" in log, log

    # arm, then NAV_TAKEOFF with param7 = home AMSL + takeoff height, accepted.
    def of(cmd: int) -> list[Command]:
        return [c for c in commands if c.command == cmd]

    arms, takeoffs = of(ARM), of(TAKEOFF)
    assert arms and arms[0].params[0] == 1 and arms[0].result == 0, arms
    assert takeoffs and takeoffs[0].t > arms[0].t, (arms, takeoffs)
    height = _takeoff_height_m(SYSID)
    assert takeoffs[0].params[6] == pytest.approx(HOME_AMSL_M + height, abs=0.05), takeoffs[0]
    assert takeoffs[0].result == 0, takeoffs[0]

    # setpoints: velocity + yaw rate in LOCAL_NED, from after the takeoff on.
    times = [s[0] for s in setpoints]
    assert {(s[1], s[2]) for s in setpoints} == {(1, 1479)}, {(s[1], s[2]) for s in setpoints}
    assert times[0] > takeoffs[0].t

    # OFFBOARD asked for only while streaming, accepted after ≥ 1 s of setpoints.
    requests = [c for c in of(SET_MODE) if int(c.params[1]) == 6]
    assert requests and all(int(c.params[0]) & 1 for c in requests), requests
    assert all(c.t > times[0] for c in requests), (requests, times[0])
    accepted = [c for c in requests if c.result == 0]
    assert accepted, requests
    assert accepted[0].t - _stream_start(times, accepted[0].t) >= 1.0
    assert offboard_s >= accepted[0].t
    rejected = [c for c in requests if c.result != 0 and c.t < accepted[0].t]
    after_first = [round(c.t - times[0], 2) for c in requests]
    print(f"OFFBOARD requests {after_first} s after the first setpoint, {len(rejected)} refused")

    # In OFFBOARD: streaming (one setpoint per 0.1 s filter step), no failsafe, and the vehicle
    # flies the setpoints. Counted against the companion's own step records, not the wall clock,
    # so a busy machine that steps late still passes and a companion that skips setpoints fails.
    assert mode_now == OFFBOARD and not [m for m in modes if m[2] == "failsafe"], modes
    assert status.get("engagement") == "streaming", status
    moved = math.dist(start_ned[:2], end_ned[:2])
    assert moved > 0.5, (start_ned, end_ned)
    streamed = [
        r for r in read_jsonl(tmp_path / f"companion-{SYSID}.jsonl")
        if r["engagement"] == "streaming" and r["setpoint"].get("hold") is False
    ]  # fmt: skip
    assert len(streamed) >= 25, len(streamed)
    assert "velocity_ned_mps" in streamed[-1]["setpoint"]
    # Every streamed step reached the autopilot once (loopback UDP loses nothing; the last one
    # may be in flight when the companion stops).
    assert len(streamed) - 1 <= len(setpoints) <= len(streamed), (len(setpoints), len(streamed))


@pytest.mark.timeout(60)
def test_px4_pilot_leaving_offboard_stops_the_companion(tmp_path: Path) -> None:
    with _companion_on_px4(tmp_path, "velocity") as (fleet, watcher, px4):
        _wait_offboard(fleet, px4)
        # The companion must have seen OFFBOARD (a HEARTBEAT later) before the pilot leaves
        # it; otherwise the switch is "another mode before OFFBOARD", a different case.
        wait_for(lambda: "in OFFBOARD" in str(watcher.latest().get("reason", "")), 10,
                 "the companion to see OFFBOARD")  # fmt: skip
        watcher.wait_steps(10)
        switch_s = px4.pilot_switch(POSCTL)
        wait_for(lambda: watcher.latest().get("engagement") == "pilot", 5, "engagement pilot")
        # The companion goes on stepping for 1.5 s of fleet time: it could send, and must not.
        watcher.wait_steps(15)
        status = watcher.latest()
        with px4.lock:
            times = [s[0] for s in px4.setpoints]
            heartbeats = list(px4.heartbeats)
            later_modes = [c for c in px4.commands if c.command == SET_MODE and c.t > switch_s]
            mode_now = px4.mode
        log = _log(fleet)
    seen_s = min(t for t, mode in heartbeats if t >= switch_s and mode == POSCTL)
    after = [t for t in times if t > switch_s]
    assert times[-1] <= seen_s + 0.5, (
        f"setpoints went on {times[-1] - seen_s:.2f} s after the HEARTBEAT showing POSCTL"
    )
    print(f"pilot switch → HEARTBEAT {seen_s - switch_s:.2f} s → last setpoint "
          f"{times[-1] - seen_s:+.2f} s; {len(after)} setpoints after the switch")  # fmt: skip
    assert not later_modes, later_modes  # never fights the pilot
    assert mode_now == POSCTL
    assert status.get("engagement") == "pilot", status
    assert "left" in status.get("reason", "") and "OFFBOARD" in status["reason"], status
    lines = [ln for ln in log.splitlines() if "stopped commanding" in ln]
    assert len(lines) == 1, log


@pytest.mark.timeout(60)
def test_px4_refuses_the_rates_profile_in_one_line(tmp_path: Path) -> None:
    with _companion_on_px4(tmp_path, "rates") as (fleet, watcher, px4):
        wait_for(lambda: "rates" in watcher.latest().get("reason", ""), 10, "the refusal")
        accepted, reply = watcher.command("track start")
        watcher.wait_statuses(5)  # 2 s of the companion's loop in which it could have armed
        status = watcher.latest()
        with px4.lock:
            commands = [c.command for c in px4.commands]
            received = dict(px4.received)
            armed = px4.armed
        log = _log(fleet)
    assert not accepted, reply
    assert "\n" not in reply and "rates" in reply and "px4" in reply, reply
    assert status.get("engagement") == "idle" and status.get("reason") == reply, status
    warnings = [ln for ln in log.splitlines() if "not engaging: profile rates" in ln]
    assert len(warnings) == 1 and warnings[0].endswith(reply), log  # once, not per tick
    assert not {ARM, TAKEOFF, SET_MODE} & set(commands), commands
    assert not armed
    for name in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"):
        assert received.get(name, 0) == 0, received


@pytest.mark.timeout(90)
def test_px4_reboot_returns_to_idle_and_engages_again_only_on_track_start(tmp_path: Path) -> None:
    """A reboot (a new autopilot on the same link: time_boot_ms back to 0) in OFFBOARD: the
    companion goes idle even with --autostart, commands nothing, and flies again after the
    operator's ``track start``."""
    fleet = Fleet.allocate(tmp_path, SYSID)
    watcher = StatusWatcher(fleet, hub=True, sysid=SYSID)
    try:
        with Px4Double(fleet.companion_base + SYSID - 1, SYSID, **HOME) as px4:
            fleet.start_companion(SYSID, ["--profile", "velocity", "--autostart"])
            wait_for(lambda: watcher.latest().get("stack") == "px4", 20, "PX4 identified")
            _wait_offboard(fleet, px4)
            k_before = watcher.latest()["k"]
        with Px4Double(fleet.companion_base + SYSID - 1, SYSID, **HOME) as rebooted:
            wait_for(lambda: "rebooted" in watcher.latest().get("reason", ""), 10, "reset")
            k_reset = watcher.latest()["k"]
            # Steps go on (idle) on the same fleet epoch: k does not start again from 0.
            assert k_reset >= k_before, (k_before, k_reset)
            watcher.wait_steps(30)  # 3 s of fleet time in which an autostart companion would arm
            status = watcher.latest()
            with rebooted.lock:
                early = [c.command for c in rebooted.commands]
                early_setpoints = len(rebooted.setpoints)
            assert status["engagement"] == "idle", status
            assert not {ARM, TAKEOFF, SET_MODE} & set(early), early
            assert early_setpoints == 0
            accepted, reply = watcher.command("track start")
            assert accepted, reply
            wait_for(lambda: rebooted.mode == OFFBOARD, 30, f"OFFBOARD again\n{fleet.logs()}")
            wait_for(lambda: watcher.latest().get("engagement") == "streaming", 10, "streaming")
            assert watcher.latest()["k"] > k_before + 40
        log = _log(fleet)
    finally:
        fleet.stop_all()
        watcher.close()
    assert "autopilot rebooted" in log, log
