"""The companion's safety behaviours end to end (real processes, loopback UDP, Zenoh peer mode):

- MAVLink 2 signing between ``hullwatch-sim`` and ``hullwatch-companion``: the same key on both
  streams setpoints; a wrong key on the companion never does (both ends drop and count the
  other's packets as badly signed);
- no Unix time from the autopilot (SYSTEM_TIME.time_unix_usec = 0, a scripted ArduPilot on a real
  UDP socket): ``track start`` is denied with one line naming the missing Unix time, the
  companion logs that once and never commands the vehicle; once a Unix time arrives it streams;
- the smallest separation to a peer is in status and records, consistent with the two records'
  positions, with one warning (on crossing, not per step) below ``--min-separation``.
"""

from __future__ import annotations

import json
import math
import os

os.environ.setdefault("MAVLINK20", "1")

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from companion_testkit import Fleet, StatusWatcher, read_jsonl, wait_for
from pymavlink import mavutil

from estimator.core.frames import DEFAULT_ORIGIN

pytestmark = [pytest.mark.integration]

FLEET = "default"
M: Any = mavutil.mavlink
KEY = bytes(range(32))
WRONG_KEY = bytes(range(100, 132))


def _write_key(path: Path, key: bytes, *, hex_text: bool = False) -> Path:
    path.write_bytes(key.hex().encode() + b"\n" if hex_text else key)
    return path


def _streamed(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Records of steps whose setpoint was sent while streaming (not a hold)."""
    return [
        r
        for r in records
        if r["engagement"] == "streaming"
        and "mavlink_seq" in r["setpoint"]
        and r["setpoint"].get("hold") is False
    ]


def _records(path: Path) -> list[dict[str, Any]]:
    """The complete lines of a record file that may be mid-write (buffered writes end anywhere)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    complete = data[: data.rfind(b"\n") + 1]
    return [json.loads(line) for line in complete.splitlines() if line.strip()]


# --------------------------------------------------------------------------- 1. signing


@pytest.mark.timeout(60)
def test_signing_same_key_streams_and_wrong_key_never_does(tmp_path: Path) -> None:
    """Vehicle 1's companion has the simulator's key, vehicle 2's another one."""
    fleet = Fleet.allocate(tmp_path / "run", 2)
    right = _write_key(tmp_path / "fleet.key", KEY)
    wrong = _write_key(tmp_path / "wrong.key", WRONG_KEY, hex_text=True)  # the other format
    watcher = None
    try:
        fleet.start_sim(["--start", "airborne", "--speedup", "4", "--signing-key", str(right)])
        fleet.start_companion(1, ["--trackers", "2", "--autostart", "--signing-key", str(right)])
        fleet.start_companion(2, ["--trackers", "2", "--autostart", "--signing-key", str(wrong)])
        watcher = StatusWatcher(fleet)
        good = fleet.directory / "companion-1.jsonl"
        wait_for(lambda: len(_streamed(_records(good))) >= 20, 30, "signed setpoints streamed")
        # The badly keyed companion has been up as long; give the simulator's drop report
        # (every few sim seconds) time to name it.
        wait_for(
            lambda: watcher.latest(2).get("link_counters", {}).get("bad_signature", 0) >= 10,
            15,
            "bad signatures counted by companion 2",
        )
        wait_for(
            lambda: "dropped_bad_signature" in fleet.sim.output(), 15, "simulator's drop report"
        )
        bad = watcher.latest(2)
        good_status = watcher.latest(1)
    finally:
        if watcher is not None:
            watcher.close()
        fleet.stop_all()
    logs = fleet.logs()
    assert "Traceback" not in logs, logs

    # Same key: identified, streaming, setpoints with MAVLink sequence numbers, no bad signatures.
    records = read_jsonl(good)
    streamed = _streamed(records)
    assert len(streamed) >= 20, logs
    assert all(math.isfinite(x) for r in streamed for x in r["setpoint"]["body_rates_rad_s"])
    assert all(0 <= r["setpoint"]["mavlink_seq"] <= 255 for r in streamed)
    assert good_status["stack"] == "hullwatch"
    assert good_status["engagement"] == "streaming"
    assert good_status["link_counters"].get("bad_signature", 0) == 0, good_status

    # Wrong key: the simulator's packets fail its signature check, so the autopilot is never
    # identified, the companion never steps, never streams, and says why.
    assert bad["stack"] is None, bad
    assert bad["engagement"] == "idle", bad
    assert "not identified" in bad["reason"] and "--signing-key" in bad["reason"], bad
    # One counter and one reason, not a log line per rejected packet.
    assert "sig mismatch" not in fleet.companions[2].output()
    assert bad["link_counters"]["bad_signature"] >= 10, bad
    assert bad["counters"].get("setpoints", 0) == 0, bad
    assert _streamed(_records(fleet.directory / "companion-2.jsonl")) == []
    # … and the simulator drops the companion's wrongly signed packets and counts them.
    sim_log = fleet.sim.output()
    drop_lines = [line for line in sim_log.splitlines() if "dropped_bad_signature" in line]
    assert drop_lines, sim_log[-3000:]

    # The simulator's truth: vehicle 1 flew its companion's signed setpoints; vehicle 2 got none
    # through, so it never left its start (GUIDED without a setpoint: zero velocity).
    truth = read_jsonl(fleet.directory / "truth.jsonl")
    track = {
        s: np.array([v["position_ned_m"] for t in truth for v in t["vehicles"] if v["sysid"] == s])
        for s in (1, 2)
    }
    assert len(track[1]) == len(track[2]) == len(truth) > 0
    assert float(np.linalg.norm(track[1][-1] - track[1][0])) > 5.0
    assert float(np.max(np.abs(track[2] - track[2][0]))) < 1e-6


# --------------------------------------------------------------------------- 2. no Unix time


class NoClockAutopilot:
    """A scripted ArduCopter (sysid 1, compid 1) over a real UDP socket: airborne and armed in
    GUIDED — a companion that engaged would stream at once — whose SYSTEM_TIME carries no Unix
    time (``time_unix_usec`` = 0, as an autopilot without GPS time) until :meth:`give_time`."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=1, source_component=1
        )
        self.unix_time = False
        self.lock = threading.Lock()
        self.received: list[tuple[str, dict[str, Any]]] = []
        self._stop = threading.Event()
        self._boot = time.monotonic()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def give_time(self) -> None:
        self.unix_time = True

    def _send_telemetry(self, heartbeat: bool) -> None:
        mav = self.conn.mav
        boot_ms = int((time.monotonic() - self._boot) * 1000)
        if heartbeat:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
            base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED
            mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 4, 4)
        unix_us = int(time.time() * 1e6) if self.unix_time else 0
        mav.system_time_send(unix_us, boot_ms)
        mav.attitude_send(boot_ms, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0)
        lat = round(DEFAULT_ORIGIN.lat_deg * 1e7)
        lon = round(DEFAULT_ORIGIN.lon_deg * 1e7)
        alt_mm = round((DEFAULT_ORIGIN.alt_m + 20.0) * 1000)
        mav.global_position_int_send(boot_ms, lat, lon, alt_mm, 20_000, 0, 0, 0, 1700)
        mav.local_position_ned_send(boot_ms, 0.0, 0.0, -20.0, 0.0, 0.0, 0.0)

    def _answer(self, msg: Any) -> None:
        name = msg.get_type()
        if name == "COMMAND_LONG" and msg.command in (
            M.MAV_CMD_SET_MESSAGE_INTERVAL,
            M.MAV_CMD_REQUEST_MESSAGE,
        ):
            self.conn.mav.command_ack_send(msg.command, M.MAV_RESULT_ACCEPTED)
            if msg.command == M.MAV_CMD_REQUEST_MESSAGE and int(msg.param1) == (
                M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            ):
                z8 = [0] * 8
                self.conn.mav.autopilot_version_send(0, 0, 0, 0, 0, z8, z8, z8, 0, 0, 0)
        elif name == "COMMAND_LONG":
            # Anything else (mode, arm, takeoff) must not come: refuse it, record it below.
            self.conn.mav.command_ack_send(msg.command, M.MAV_RESULT_DENIED)

    def _run(self) -> None:
        next_s = time.monotonic()
        n = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_s:
                self._send_telemetry(heartbeat=n % 10 == 0)
                n += 1
                next_s += 0.1
            while True:
                msg = self.conn.recv_match(blocking=False)
                if msg is None:
                    break
                if msg.get_type() == "BAD_DATA":
                    continue
                with self.lock:
                    self.received.append((msg.get_type(), msg.to_dict()))
                self._answer(msg)
            time.sleep(0.01)

    def names(self) -> list[str]:
        with self.lock:
            return [name for name, _ in self.received]

    def commands(self) -> list[int]:
        with self.lock:
            return [int(f["command"]) for name, f in self.received if name == "COMMAND_LONG"]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.conn.close()


_SETPOINTS = (
    "SET_POSITION_TARGET_LOCAL_NED",
    "SET_ATTITUDE_TARGET",
    "SET_POSITION_TARGET_GLOBAL_INT",
)
_ENGAGE_COMMANDS = (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_NAV_TAKEOFF)


@pytest.mark.timeout(60)
def test_no_unix_time_refuses_to_engage_with_one_line(tmp_path: Path) -> None:
    fleet = Fleet.allocate(tmp_path, 1)
    watcher = StatusWatcher(fleet, hub=True)  # no simulator: the test's peer is the Zenoh hub
    autopilot = None
    try:
        autopilot = NoClockAutopilot(fleet.companion_base)
        # velocity: the profile an ArduPilot takes (rates would be refused for another reason);
        # --autostart: the engagement state machine itself is asked to engage, too.
        # --clock autopilot: fleet time from its SYSTEM_TIME (with --clock host, the default on
        # ArduPilot, no Unix time is needed from the autopilot).
        companion = fleet.start_companion(
            1, ["--profile", "velocity", "--autostart", "--clock", "autopilot"]
        )
        wait_for(lambda: watcher.latest(1).get("stack") == "ardupilot", 20, "identification")
        wait_for(lambda: "HEARTBEAT" in autopilot.names(), 10, "companion's HEARTBEAT")
        accepted, reason = watcher.command("track start", 1)
        assert not accepted, reason
        assert "\n" not in reason and reason.strip() == reason
        assert "unix time" in reason.lower() and "SYSTEM_TIME" in reason, reason
        # 3 s of the companion's loop: the vehicle is airborne in GUIDED, an engaged companion
        # would stream.
        watcher.wait_statuses(7, sysid=1)
        accepted_again, reason_again = watcher.command("track start", 1)
        status = watcher.latest(1)
        log = companion.output()
        names, commands = autopilot.names(), autopilot.commands()

        assert not accepted_again and reason_again == reason
        assert status["engagement"] == "idle", status
        assert "unix time" in status["reason"].lower(), status
        assert status["k"] is None, status  # no fleet time: not a single step
        assert status["counters"].get("setpoints", 0) == 0, status
        assert not [n for n in names if n in _SETPOINTS], names
        assert not [c for c in commands if c in _ENGAGE_COMMANDS], commands
        refusals = [line for line in log.splitlines() if "unix time" in line.lower()]
        assert len(refusals) == 1, log  # one line, not one per loop tick
        assert "WARNING" in refusals[0] and "not engaging" in refusals[0], refusals
        assert _records(fleet.directory / "companion-1.jsonl") == []

        # Control: the same autopilot with a Unix time is one the companion flies with.
        autopilot.give_time()
        wait_for(
            lambda: any(n == "SET_POSITION_TARGET_LOCAL_NED" for n in autopilot.names()),
            15,
            "setpoints once SYSTEM_TIME has a Unix time",
        )
        wait_for(lambda: watcher.latest(1).get("engagement") == "streaming", 10, "streaming")
    finally:
        if autopilot is not None:
            autopilot.close()
        watcher.close()
        fleet.stop_all()
    assert "Traceback" not in fleet.logs(), fleet.logs()


# --------------------------------------------------------------------------- 3. separation

# At the simulator's airborne start (``paper_safe``) the two vehicles are ~100 m apart and hold
# still until a companion streams; once both track, they close in to ~8 m while they take their
# slots (about 1.7 m per step), then spread out again. Companion 1 warns below 80 m: the run
# crosses that once and stays below it for the rest of the test. Companion 2 keeps the default
# 5 m, which the run stops well before reaching.
THRESHOLD_M = 80.0
BELOW_STEPS = 20


@pytest.mark.timeout(60)
def test_min_separation_in_status_and_records_with_one_warning_on_crossing(
    tmp_path: Path,
) -> None:
    fleet = Fleet.allocate(tmp_path, 2)
    watcher = None
    path1, path2 = (fleet.directory / f"companion-{s}.jsonl" for s in (1, 2))

    def below() -> int:
        return sum(
            1
            for r in _records(path1)
            if r["min_separation_m"] is not None and r["min_separation_m"] < THRESHOLD_M
        )

    try:
        fleet.start_sim(["--start", "airborne", "--speedup", "4"])
        watcher = StatusWatcher(fleet)
        fleet.start_companion(1, ["--trackers", "2", "--min-separation", str(THRESHOLD_M)])
        fleet.start_companion(2, ["--trackers", "2"])
        # Idle (the vehicles hold still) until each companion has the other's pose …
        wait_for(
            lambda: (
                isinstance(watcher.latest(1).get("min_separation_m"), float)
                and isinstance(watcher.latest(2).get("min_separation_m"), float)
            ),
            20,
            "separation in both statuses",
        )
        assert watcher.latest(1)["min_separation_m"] > THRESHOLD_M  # not crossed yet
        for sysid in (1, 2):  # … then both track and the vehicles close in
            accepted, reason = watcher.command("track start", sysid)
            assert accepted, reason
        wait_for(lambda: below() >= BELOW_STEPS, 30, f"{BELOW_STEPS} steps closer than 80 m")
        status1, status2 = watcher.latest(1), watcher.latest(2)
        for proc in fleet.companions.values():
            proc.stop(5)  # SIGTERM flushes the records
    finally:
        if watcher is not None:
            watcher.close()
        fleet.stop_all()
    logs = fleet.logs()
    assert "Traceback" not in logs, logs
    log1, log2 = fleet.companions[1].output(), fleet.companions[2].output()
    rec1 = {int(r["k"]): r for r in read_jsonl(path1)}
    rec2 = {int(r["k"]): r for r in read_jsonl(path2)}

    # Records: a float distance once the peer's pose is in (None before, never a made-up value),
    # computed from the two vehicles' positions: own position at k against the peer's latest
    # published pose — its record of step k or a step or so before (the poses go out at the
    # end of a step). The records are float64 exact, so the match is exact where found.
    seps = {k: r["min_separation_m"] for k, r in rec1.items() if r["min_separation_m"] is not None}
    assert all(isinstance(s, float) and math.isfinite(s) for s in seps.values())
    assert len(seps) >= BELOW_STEPS + 5, len(seps)
    errors = []
    for k, sep in seps.items():
        own = np.asarray(rec1[k]["position_ned_m"])
        peers = [np.asarray(rec2[j]["position_ned_m"]) for j in range(k - 5, k + 3) if j in rec2]
        assert peers, f"companion 2 recorded no step near k={k}"
        errors.append(min(abs(float(np.linalg.norm(own - p)) - sep) for p in peers))
    assert max(errors) < 1.5, sorted(errors)[-5:]
    exact = sum(e < 1e-6 for e in errors) / len(errors)
    assert exact >= 0.9, (exact, sorted(errors)[-10:])
    for rec in (rec1, rec2):  # companion 2 records the same quantity about companion 1
        assert any(r["min_separation_m"] is not None for r in rec.values())

    # The run crossed the threshold once: above it at first, below it from step kc on.
    ks = sorted(seps)
    kc = next(k for k in ks if seps[k] < THRESHOLD_M)
    assert any(seps[k] >= THRESHOLD_M for k in ks if k < kc), "started below the threshold"
    assert all(seps[k] < THRESHOLD_M for k in ks if k >= kc), "crossed back above"
    assert sum(1 for k in ks if k >= kc) >= BELOW_STEPS

    # Status carries the same value as the record of the step it reports.
    for status, rec in ((status1, rec1), (status2, rec2)):
        k = status["k"]
        assert k in rec, (k, sorted(rec)[-3:])
        assert status["min_separation_m"] == pytest.approx(rec[k]["min_separation_m"], abs=1e-9)

    # One warning, at the crossing (the distance of step kc), not one per step below it …
    warnings1 = [line for line in log1.splitlines() if "separation" in line.lower()]
    assert len(warnings1) == 1, warnings1
    assert "WARNING" in warnings1[0], warnings1
    assert f"separation to a peer {seps[kc]:.1f} m < {THRESHOLD_M:.1f} m" in warnings1[0], (
        warnings1,
        seps[kc],
    )
    # … and companion 2, on the default 5 m, warns only if its peer came closer than that:
    # usually not (about 8 m at the closest); a descheduled step on a busy machine lets the
    # vehicles close further, and then its first warning names the distance it crossed at.
    seps2 = {k: r["min_separation_m"] for k, r in rec2.items() if r["min_separation_m"] is not None}
    warnings2 = [line for line in log2.splitlines() if "separation" in line.lower()]
    below2 = [k for k in sorted(seps2) if seps2[k] < 5.0]
    if not below2:
        assert not warnings2, log2
    else:
        assert warnings2 and "WARNING" in warnings2[0], log2
        assert f"separation to a peer {seps2[below2[0]]:.1f} m < 5.0 m" in warnings2[0], (
            warnings2,
            seps2[below2[0]],
        )
