"""Record real autopilot message traces for the engagement state machine's tests.

The traces (``tests/data/arducopter_trace.jsonl``, ``tests/data/px4_trace.jsonl``) are replayed by
``tests/unit/estimator/test_engagement.py``. This script runs a real SITL autopilot as a
subprocess and drives it closed loop with :mod:`estimator.core.engagement` — exactly the commands
a companion sends — through a scripted flight: the operator's ``track start`` as soon as the
companion would accept it (arming is refused while the EKF is not ready and retried), takeoff,
streaming velocity setpoints, a pilot's mode switch (from a second MAVLink connection as a ground
station, system 255), the pilot handing the vehicle back and a second ``track start``, setpoints
withheld (ArduCopter's GUID_TIMEOUT holds in GUIDED; PX4's offboard loss leaves OFFBOARD), the
pilot landing, and an autopilot reboot (ArduCopter: MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, the TCP
link drops and is reopened; PX4: the process is restarted, time_boot_ms goes back).

Usage (as root: the autopilots open ports on every interface and PX4 may broadcast, so run them
ONLY in a private network namespace with loopback up; the script refuses to run otherwise)::

    unshare --net bash -c 'ip link set lo up; exec .venv/bin/python tests/data/record_traces.py \\
        arducopter --binary PATH/arducopter --defaults PATH/copter.parm'
    unshare --net bash -c 'ip link set lo up; exec .venv/bin/python tests/data/record_traces.py \\
        px4 --binary PATH/px4-sitl/bin/px4'

``--binary`` defaults to ``$HULLWATCH_ARDUCOPTER`` / ``$HULLWATCH_PX4``; ArduCopter's
``--defaults`` to ``copter.parm`` beside the binary, PX4's ROMFS to ``../etc`` beside ``bin/px4``.
PX4 runs as instance ``--instance`` (default 5: its API link is UDP 14540+i; it creates
``/tmp/px4_lock-i`` and ``/tmp/px4-sock-i`` machine-wide, removed at the end).

Output: JSONL, one object per line: ``{"t": s since start, "dir": "in", "name": …, "fields":
{…}}`` for each autopilot message kept (pymavlink ``to_dict()``; only the messages the companion
reads; GLOBAL_POSITION_INT at most 5 Hz, ATTITUDE and LOCAL_POSITION_NED 2 Hz), ``"dir":
"out"`` with ``"src"`` "companion" or "pilot" for each message this script sent (setpoints and
the pilot's RC overrides included), ``"dir": "operator"`` for ``track start`` / ``track stop``,
``"dir": "link"`` for a reconnect, ``"dir": "note"`` for the scenario's steps and what the
state machine logged; the first line (``"dir": "meta"``) says what was run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

from estimator.core.engagement import (
    EngagementConfig,
    Event,
    Identified,
    LinkStale,
    Log,
    Phase,
    Reconnected,
    Refusal,
    SendCommand,
    SetpointSent,
    StackKind,
    TrackStart,
    boot_went_back,
    commanding,
    engagement_step,
    initial_state,
    telemetry_events,
)

M: Any = mavutil.mavlink
TAKEOFF_HEIGHT_M = 10.0
KEEP = {
    "HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "EXTENDED_SYS_STATE", "COMMAND_ACK", "STATUSTEXT",
    "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "GPS_GLOBAL_ORIGIN",
    "HOME_POSITION", "AUTOPILOT_VERSION",
}  # fmt: skip
DECIMATE_S = {"GLOBAL_POSITION_INT": 0.2, "LOCAL_POSITION_NED": 0.5, "ATTITUDE": 0.5}
STREAMS_HZ = {
    "SYSTEM_TIME": 2.0, "ATTITUDE": 5.0, "LOCAL_POSITION_NED": 5.0, "GLOBAL_POSITION_INT": 5.0,
    "GPS_GLOBAL_ORIGIN": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 2.0,
}  # fmt: skip
COPTER_LOITER, COPTER_GUIDED, COPTER_LAND = 5, 4, 9
HOME = (-35.363261, 149.165230, 584.0)


def _px4_mode(main: int, sub: int = 0) -> tuple[float, float, float]:
    """DO_SET_MODE params for a PX4 main/sub mode."""
    return (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub))


class Recorder:
    """The companion's loop in miniature: MAVLink in, the state machine, commands out."""

    def __init__(self, out: Path, stack: StackKind, meta: dict[str, Any]) -> None:
        self.file = out.open("w")
        self.t0 = time.monotonic()
        self.stack = stack
        self.config = EngagementConfig(takeoff_height_m=TAKEOFF_HEIGHT_M)
        self.state = initial_state()
        self.conn: Any = None
        self.pilot: Any = None
        self.last_in_s: float | None = None
        self.last_kept: dict[str, float] = {}
        self.unix_time = False
        self.boot_ms: int | None = None
        self.withhold = False
        self.sticks = False  # the pilot holds the sticks centred (RC_CHANNELS_OVERRIDE)
        self.sticks_due = 0.0
        self.setpoint_due = 0.0
        self.heartbeat_due = 0.0
        self.stream_since: float | None = None
        self.vehicle: dict[str, Any] = {}
        self.pending: list[Event] = []
        self.sysid = 1
        self._write({"dir": "meta", **meta, "takeoff_height_m": TAKEOFF_HEIGHT_M})

    # ---------------------------------------------------------------- records

    def now(self) -> float:
        return time.monotonic() - self.t0

    def _write(self, obj: dict[str, Any]) -> None:
        obj = {"t": round(self.now(), 4), **obj}
        self.file.write(json.dumps(obj, default=_jsonable, allow_nan=True) + "\n")

    def note(self, text: str) -> None:
        print(f"[{self.now():7.2f}] {text}", file=sys.stderr, flush=True)
        self._write({"dir": "note", "text": text})

    def sent(self, src: str, msg: Any) -> None:
        self._write({"dir": "out", "src": src, "name": msg.get_type(), "fields": msg.to_dict()})

    # ---------------------------------------------------------------- sending

    def send(self, src: str, conn: Any, build: Callable[[Any], Any]) -> None:
        msg = build(conn.mav)
        try:
            conn.mav.send(msg)
        except OSError as exc:
            self.note(f"send failed: {exc}")
            return
        self.sent(src, msg)

    def command(self, src: str, conn: Any, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.send(src, conn, lambda mav: mav.command_long_encode(self.sysid, 1, command, 0, *p))

    def request_streams(self) -> None:
        for name, rate in STREAMS_HZ.items():
            msg_id = getattr(M, f"MAVLINK_MSG_ID_{name}")
            self.command("companion", self.conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate)
        self.command("companion", self.conn, M.MAV_CMD_REQUEST_MESSAGE,
                     M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)  # fmt: skip

    def operator(self, command: str) -> None:
        self._write({"dir": "operator", "name": command})
        self.note(f"operator: {command}")
        self.pending.append(TrackStart())

    def pilot_mode(self, params: tuple[float, ...], what: str) -> None:
        self.note(f"pilot: {what}")
        self.command("pilot", self.pilot, M.MAV_CMD_DO_SET_MODE, *params)

    # ---------------------------------------------------------------- the loop

    def refusal(self) -> str:
        if not self.unix_time:
            return "no Unix time from the autopilot (SYSTEM_TIME): refusing to engage"
        if self.last_in_s is None or self.now() - self.last_in_s > 1.0:
            return "autopilot link stale (no telemetry for 1 s)"
        return ""

    def step(self, events: list[Event]) -> None:
        events = [
            *events,
            LinkStale(stale=self.last_in_s is None or self.now() - self.last_in_s > 1.0),
            Refusal(reason=self.refusal()),
        ]
        was = self.state.phase
        self.state, actions = engagement_step(self.state, events, self.now(), self.config)
        for a in actions:
            if isinstance(a, SendCommand):
                self.command("companion", self.conn, a.command, *a.params)
            elif isinstance(a, Log):
                self.note(f"companion {a.level}: {a.text}")
        if self.state.phase is Phase.STREAMING and was is not Phase.STREAMING:
            self.stream_since = self.now()
        elif self.state.phase is not Phase.STREAMING:
            self.stream_since = None

    def on_message(self, msg: Any) -> None:
        name = msg.get_type()
        if name not in KEEP or msg.get_srcComponent() != 1 or msg.get_srcSystem() != self.sysid:
            return
        now = self.now()
        period = DECIMATE_S.get(name)
        if period is not None and now - self.last_kept.get(name, -1.0) < period:
            return
        self.last_kept[name] = now
        fields = msg.to_dict()
        self._write({"dir": "in", "name": name, "fields": fields})
        self.last_in_s = now
        events: list[Event] = []
        boot = fields.get("time_boot_ms")
        if boot is not None:
            if boot_went_back(self.boot_ms, int(boot)):
                self.note(f"reboot seen: time_boot_ms {self.boot_ms} → {boot}")
                events.append(Reconnected(reason="autopilot rebooted"))
            self.boot_ms = int(boot)
        if name == "HEARTBEAT":
            self.vehicle.update(mode=fields["custom_mode"], armed=bool(fields["base_mode"] & 128))
            kind = {3: StackKind.ARDUPILOT, 12: StackKind.PX4}.get(fields["autopilot"])
            if kind is not None and self.state.stack is not kind:
                events.append(Identified(stack=kind))
        elif name == "SYSTEM_TIME" and fields["time_unix_usec"] > 0:
            self.unix_time = True
        elif name == "EXTENDED_SYS_STATE":
            self.vehicle["landed"] = fields["landed_state"]
        elif name == "GLOBAL_POSITION_INT":
            self.vehicle["height"] = fields["relative_alt"] * 1e-3
        elif name == "STATUSTEXT":
            self.note(f"autopilot: {fields['text']}")
        elif name == "COMMAND_ACK":
            self.note(f"ACK {fields['command']} → {fields['result']}")
        events.extend(telemetry_events(name, fields))
        self.step(events)

    def setpoint(self) -> None:
        t = self.now()
        heading = 0.2 * t
        vn, ve = 2.0 * math.cos(heading), 2.0 * math.sin(heading)
        self.send(
            "companion",
            self.conn,
            lambda mav: mav.set_position_target_local_ned_encode(
                0, self.sysid, 1, M.MAV_FRAME_LOCAL_NED, 1479, 0, 0, 0, vn, ve, 0.0, 0, 0, 0, 0, 0.2
            ),
        )
        self.step([SetpointSent()])

    def poll(self) -> bool:
        """One pass of the loop; False if the link broke."""
        ok = True
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
            except (OSError, ConnectionError) as exc:
                self.note(f"link error: {exc}")
                ok = False
                break
            if msg is None:
                break
            if msg.get_type() != "BAD_DATA":
                self.on_message(msg)
        if self.pilot is not None:
            with contextlib.suppress(OSError, ConnectionError):
                while self.pilot.recv_match(blocking=False) is not None:
                    pass
        now = self.now()
        if now >= self.heartbeat_due:
            self.heartbeat_due = now + 1.0
            self.send(
                "companion",
                self.conn,
                lambda mav: mav.heartbeat_encode(
                    M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
                ),
            )
            if self.pilot is not None:
                self.send(
                    "pilot",
                    self.pilot,
                    lambda mav: mav.heartbeat_encode(
                        M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
                    ),
                )
        if self.sticks and now >= self.sticks_due:
            self.sticks_due = now + 0.2  # ArduPilot drops an override after RC_OVERRIDE_TIME
            centred = [1500, 1500, 1500, 1500, 0, 0, 0, 0]
            self.send("pilot", self.pilot, lambda mav: mav.rc_channels_override_encode(
                self.sysid, 1, *centred))  # fmt: skip
        if commanding(self.state) and not self.withhold and now >= self.setpoint_due:
            self.setpoint_due = now + 0.1
            self.setpoint()
        self.step(self.pending)
        self.pending = []
        return ok

    # ---------------------------------------------------------------- scenario helpers

    def wait(self, seconds: float) -> Iterator[None]:
        end = self.now() + seconds
        while self.now() < end:
            yield

    def until(self, what: str, cond: Callable[[], bool], timeout: float,
              required: bool = True) -> Iterator[None]:  # fmt: skip
        end = self.now() + timeout
        while not cond():
            if self.now() > end:
                if required:
                    raise TimeoutError(f"timed out waiting for {what}")
                self.note(f"timed out waiting for {what}")
                return
            yield
        self.note(f"reached: {what}")

    def streamed_for(self) -> float:
        return 0.0 if self.stream_since is None else self.now() - self.stream_since

    def close(self) -> None:
        self.file.close()


def _jsonable(value: Any) -> Any:
    if isinstance(value, bytes | bytearray):
        return value.decode("utf-8", "replace")
    return str(value)


def _check_namespace() -> None:
    interfaces = sorted(name for _index, name in socket.if_nameindex())
    if interfaces != ["lo"]:
        sys.exit(
            f"record_traces: network interfaces {interfaces}: run me in a private network "
            "namespace: unshare --net bash -c 'ip link set lo up; exec …'"
        )


# ---------------------------------------------------------------------------------- ArduCopter


def _copter_scenario(r: Recorder, reboot: Callable[[], None]) -> Iterator[None]:
    yield from r.until("HEARTBEAT", lambda: "mode" in r.vehicle, 60)
    r.request_streams()
    yield from r.until("the companion would accept track start", lambda: not r.refusal(), 120)
    r.operator("track start")
    yield from r.until("15 s of streaming", lambda: r.streamed_for() >= 15.0, 180)
    r.sticks = True  # a pilot with the sticks centred: LOITER holds its height
    r.pilot_mode((1, COPTER_LOITER), "LOITER")
    yield from r.until("pilot phase", lambda: r.state.phase is Phase.PILOT, 5)
    yield from r.wait(5.0)
    r.pilot_mode((1, COPTER_GUIDED), "hands GUIDED back")
    yield from r.wait(4.0)
    r.operator("track start")
    yield from r.until("8 s of streaming", lambda: r.streamed_for() >= 8.0, 30)
    r.note("setpoints withheld (a stalled companion)")
    r.withhold = True
    yield from r.wait(6.0)
    r.withhold = False
    r.note("setpoints resumed")
    yield from r.wait(4.0)
    r.pilot_mode((1, COPTER_LAND), "LAND")
    yield from r.until("landed and disarmed",
                       lambda: not r.vehicle.get("armed", True), 60, required=False)  # fmt: skip
    if r.vehicle.get("armed", True):
        r.note("pilot: force disarm")
        r.command("pilot", r.pilot, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
        yield from r.until("disarmed", lambda: not r.vehicle.get("armed", True), 10)
    yield from r.wait(2.0)
    reboot()
    yield from r.until("idle after the reboot", lambda: r.state.phase is Phase.IDLE, 60)
    yield from r.until("HEARTBEAT after the reboot", lambda: r.last_in_s is not None
                       and r.now() - r.last_in_s < 0.5, 60)  # fmt: skip
    r.request_streams()
    yield from r.wait(10.0)


def record_arducopter(args: argparse.Namespace) -> int:
    binary = Path(args.binary or os.environ.get("HULLWATCH_ARDUCOPTER", "")).resolve()
    if not binary.is_file():
        sys.exit("record_traces: no ArduCopter binary (--binary or HULLWATCH_ARDUCOPTER)")
    defaults = Path(args.defaults) if args.defaults else binary.parent / "copter.parm"
    work = Path(tempfile.mkdtemp(prefix="hullwatch-arducopter-"))
    home = ",".join(str(x) for x in (*HOME, 0))
    cmd = [str(binary), "--model", "+", "--speedup", "1", "-w", "--defaults", str(defaults),
           "-I", "0", "--sysid", "1", "--home", home]  # fmt: skip
    shown = [defaults.name if c == str(defaults) else c for c in cmd[1:]]  # no local paths
    log = (work / "arducopter.log").open("w")
    proc = subprocess.Popen(cmd, cwd=work, stdout=log, stderr=subprocess.STDOUT)
    out = Path(args.out or Path(__file__).with_name("arducopter_trace.jsonl"))
    meta = {"stack": "ardupilot", "binary": binary.name, "command": shown,
            "recorded": time.time()}  # fmt: skip
    r = Recorder(out, StackKind.ARDUPILOT, meta)

    def connect(port: int, source: int, component: int) -> Any:
        end = time.monotonic() + 30
        while True:
            try:
                return mavutil.mavlink_connection(
                    f"tcp:127.0.0.1:{port}", source_system=source, source_component=component,
                    autoreconnect=False, retries=0)  # fmt: skip
            except OSError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.3)

    def reboot() -> None:
        r.note("companion: reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)")
        r.command("companion", r.conn, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)

    try:
        r.conn = connect(5760, 1, 191)
        r.pilot = None
        scenario = _copter_scenario(r, reboot)
        pilot_connected = False
        while True:
            # pymavlink prints "EOF on TCP socket" rather than raising: a silent link (3 s, the
            # companion's reconnect_after_s) is reopened, as the companion does.
            silent = r.last_in_s is not None and r.now() - r.last_in_s > 3.0
            if not r.poll() or silent:
                r.last_in_s = None
                r.conn.close()
                time.sleep(1.0)
                r.conn = connect(5760, 1, 191)
                r._write({"dir": "link", "name": "reconnected"})
                r.note("link reopened")
                r.pending.append(Reconnected(reason="MAVLink reconnected"))
                r.boot_ms = None
            if not pilot_connected and "mode" in r.vehicle:
                r.pilot = connect(5762, 255, 190)
                pilot_connected = True
            try:
                next(scenario)
            except StopIteration:
                break
            time.sleep(0.01)
        return 0
    finally:
        r.close()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        print(f"trace: {out}; autopilot log: {work / 'arducopter.log'}", file=sys.stderr)


# ---------------------------------------------------------------------------------- PX4


def _px4_scenario(r: Recorder, restart: Callable[[], None]) -> Iterator[None]:
    yield from r.until("HEARTBEAT", lambda: "mode" in r.vehicle, 60)
    r.request_streams()
    yield from r.until("the companion would accept track start", lambda: not r.refusal(), 120)
    r.operator("track start")
    yield from r.until("10 s of streaming in OFFBOARD", lambda: r.streamed_for() >= 10.0
                       and r.state.reason == "in OFFBOARD", 240)  # fmt: skip
    r.pilot_mode(_px4_mode(4, 3), "AUTO.LOITER (Hold)")
    yield from r.until("pilot phase", lambda: r.state.phase is Phase.PILOT, 5)
    yield from r.wait(5.0)
    r.operator("track start")
    yield from r.until("8 s of streaming in OFFBOARD", lambda: r.streamed_for() >= 8.0
                       and r.state.reason == "in OFFBOARD", 40)  # fmt: skip
    r.note("setpoints withheld (a stalled companion)")
    r.withhold = True
    yield from r.wait(8.0)
    r.withhold = False
    r.note("setpoints no longer withheld")
    yield from r.wait(3.0)
    r.pilot_mode(_px4_mode(4, 6), "AUTO.LAND")
    yield from r.until("landed and disarmed",
                       lambda: not r.vehicle.get("armed", True), 90)  # fmt: skip
    yield from r.wait(2.0)
    restart()
    yield from r.until("idle after the reboot", lambda: r.state.phase is Phase.IDLE
                       and r.boot_ms is not None and r.boot_ms < 60_000, 90)  # fmt: skip
    yield from r.wait(10.0)


def record_px4(args: argparse.Namespace) -> int:
    binary = Path(args.binary or os.environ.get("HULLWATCH_PX4", "")).resolve()
    if not binary.is_file():
        sys.exit("record_traces: no PX4 binary (--binary or HULLWATCH_PX4)")
    romfs = binary.parent.parent / "etc"
    i = args.instance
    work = Path(tempfile.mkdtemp(prefix="hullwatch-px4-"))
    lat, lon, _alt = HOME
    env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim",
               PX4_SIM_MODEL="sihsim_quadx", PX4_HOME_LAT=str(round(lat * 1e7)),
               PX4_HOME_LON=str(round(lon * 1e7)))  # fmt: skip
    cmd = [str(binary), "-i", str(i), "-d", "-w", str(work), str(romfs)]
    log = (work / "px4.log").open("w")
    locks = [Path(f"/tmp/px4_lock-{i}"), Path(f"/tmp/px4-sock-{i}")]

    def start() -> subprocess.Popen[bytes]:
        return subprocess.Popen(cmd, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)  # fmt: skip

    def stop(p: subprocess.Popen[bytes]) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)
        for path in locks:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()

    for path in locks:
        if path.exists():
            sys.exit(f"record_traces: {path} exists: PX4 instance {i} is in use")
    proc = start()
    out = Path(args.out or Path(__file__).with_name("px4_trace.jsonl"))
    shown = [Path(c).name if c.startswith("/") else c for c in cmd[1:]]  # no local paths
    meta = {"stack": "px4", "binary": binary.name, "instance": i, "command": shown,
            "recorded": time.time()}  # fmt: skip
    r = Recorder(out, StackKind.PX4, meta)
    r.sysid = i + 1

    def restart() -> None:
        nonlocal proc
        r.note("PX4 process restarted (a reboot)")
        stop(proc)
        proc = start()

    try:
        r.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{14540 + i}", source_system=r.sysid, source_component=191
        )
        r.pilot = mavutil.mavlink_connection("udpin:127.0.0.1:14550", source_system=255,
                                             source_component=190)  # fmt: skip
        scenario = _px4_scenario(r, restart)
        while True:
            r.poll()
            try:
                next(scenario)
            except StopIteration:
                break
            time.sleep(0.01)
        return 0
    finally:
        r.close()
        stop(proc)
        log.close()
        print(f"trace: {out}; autopilot log: {work / 'px4.log'}", file=sys.stderr)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("stack", choices=("arducopter", "px4"))
    p.add_argument("--binary", help="the autopilot's SITL binary")
    p.add_argument("--defaults", help="ArduCopter: parameter defaults file")
    p.add_argument("--instance", type=int, default=5, help="PX4 instance number")
    p.add_argument("--out", help="trace file (default: tests/data/<stack>_trace.jsonl)")
    args = p.parse_args()
    _check_namespace()
    # SIGTERM (and SIGINT, ignored in a background job) end the recording through the
    # ``finally`` blocks that stop the autopilot.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.stack == "arducopter":
        return record_arducopter(args)
    return record_px4(args)


if __name__ == "__main__":
    raise SystemExit(main())
