"""A PX4-like autopilot for companion tests: real MAVLink 2 over a real UDP socket.

PX4 SITL cannot be installed here. This stand-in follows PX4's documented rules for an offboard
companion: HEARTBEAT with MAV_AUTOPILOT_PX4 and PX4's custom_mode (main mode in bits 16–23, sub
mode in bits 24–31); SYSTEM_TIME with Unix time; ATTITUDE, LOCAL_POSITION_NED (EKF origin = home),
GPS_GLOBAL_ORIGIN and GLOBAL_POSITION_INT at 10 Hz; a COMMAND_ACK for every COMMAND_LONG. Arming
(400), NAV_TAKEOFF (22: param7 = AMSL altitude, at least home + MIS_TAKEOFF_ALT; AUTO.TAKEOFF,
then AUTO.LOITER), and DO_SET_MODE (176): OFFBOARD only once SET_POSITION_TARGET_LOCAL_NED has
been arriving above 2 Hz (no gap over 0.5 s) for the last second, else TEMPORARILY_REJECTED with
PX4's STATUSTEXT (what PX4's commander answers). In OFFBOARD the commanded NED velocity and yaw
rate move the vehicle; setpoints stopping for over 0.5 s fail it safe to AUTO.LOITER. Disarms 10 s
after arming without a takeoff (COM_DISARM_PRFLT). REQUEST_MESSAGE and SET_MESSAGE_INTERVAL are
acked; SET_MESSAGE_INTERVAL sets the pose streams' rate (ATTITUDE, LOCAL_POSITION_NED,
GLOBAL_POSITION_INT; 10 Hz until asked, 1–50 Hz), the others stay fixed; AUTOPILOT_VERSION
looks like PX4 v1.14 SITL (vendor/product 0).

Recorded for assertions (under ``lock``; times are ``time.monotonic()``): ``commands`` (each
COMMAND_LONG with its params and MAV_RESULT), ``setpoints`` (t, frame, type_mask, vx, vy, vz, yaw
rate), ``modes`` (t, (main, sub), why), ``heartbeats`` sent (t, mode), ``received`` counts by type.
:meth:`pilot_switch` is a pilot's RC mode switch.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

M: Any = mavutil.mavlink
POSCTL, TAKEOFF, LOITER, OFFBOARD = (3, 0), (4, 2), (4, 3), (6, 0)  # (main, sub)
REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED  # PX4's answer to a refused mode or takeoff
_R_EARTH_M = 6378137.0
_TAKEOFF_MIN_M = 2.5  # MIS_TAKEOFF_ALT
_PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # v1.14.0, FIRMWARE_VERSION_TYPE_OFFICIAL


def custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Command:
    t: float  # time.monotonic() of receipt
    command: int
    params: tuple[float, ...]
    result: int


class Px4Double:
    """Streams to a companion's ``udpin:127.0.0.1:PORT`` and obeys it from a background thread."""

    def __init__(self, port: int, sysid: int, *, lat_deg: float, lon_deg: float,
                 home_amsl_m: float, climb_mps: float = 2.0) -> None:  # fmt: skip
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1
        )
        self.sysid, self.climb_mps = sysid, climb_mps
        self.lat0, self.lon0, self.home_amsl_m = lat_deg, lon_deg, home_amsl_m
        self.lock = threading.Lock()
        self.mode, self.armed = LOITER, False
        self.ned = [0.0, 0.0, 0.0]  # about the EKF origin (= home)
        self.vel = [0.0, 0.0, 0.0]
        self.yaw, self.yaw_rate = 0.0, 0.0
        self.takeoff_down: float | None = None
        self.armed_s: float | None = None
        self.commands: list[Command] = []
        self.setpoints: list[tuple[float, int, int, float, float, float, float]] = []
        self.modes: list[tuple[float, tuple[int, int], str]] = [(time.monotonic(), LOITER, "boot")]
        self.heartbeats: list[tuple[float, tuple[int, int]]] = []
        self.received: dict[str, int] = {}
        self._stream_since: float | None = None  # first setpoint of the current > 2 Hz stream
        self._last_sp: float | None = None
        self._boot = time.monotonic()
        self.pose_period_s = 0.1  # the pose streams' period (SET_MESSAGE_INTERVAL)
        self._slow_due = {"heartbeat": 0.0, "origin": 0.0, "time": 0.0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Px4Double:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.conn.close()

    # ---------------------------------------------------------------- for the tests

    def pilot_switch(self, mode: tuple[int, int] = POSCTL) -> float:
        """A pilot flips the RC mode switch; returns the time of the switch."""
        with self.lock:
            self._set_mode(mode, "pilot")
            return time.monotonic()

    # ---------------------------------------------------------------- the autopilot

    def _set_mode(self, mode: tuple[int, int], why: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self.modes.append((time.monotonic(), mode, why))

    def _signal_ok(self, now: float) -> bool:
        """PX4's offboard rule: setpoints above 2 Hz for the last second."""
        since, last = self._stream_since, self._last_sp
        return since is not None and last is not None and now - last <= 0.5 and now - since >= 1.0

    def _text(self, text: str, severity: int = M.MAV_SEVERITY_CRITICAL) -> None:
        self.conn.mav.statustext_send(severity, text.encode()[:50])

    def _run(self) -> None:
        next_tx = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_tx:
                with self.lock:
                    period = self.pose_period_s
                    self._physics(now, period)
                    self._telemetry(now)
                next_tx = max(next_tx + period, now - period / 2)
            select.select([self.conn.fd], [], [], max(0.0, next_tx - time.monotonic()))
            while (msg := self.conn.recv_match(blocking=False)) is not None:
                with self.lock:
                    self._handle(msg, time.monotonic())

    def _physics(self, now: float, dt: float) -> None:
        if self.mode == OFFBOARD and (self._last_sp is None or now - self._last_sp > 0.5):
            self._set_mode(LOITER, "failsafe")
            self._text("Failsafe: no offboard signal, holding")
        if self.mode == TAKEOFF and self.takeoff_down is not None:
            climb = min(self.climb_mps * dt, self.ned[2] - self.takeoff_down)
            self.vel = [0.0, 0.0, -max(climb, 0.0) / dt]
            if climb <= 1e-6:
                self._set_mode(LOITER, "takeoff done")
        elif self.mode != OFFBOARD:
            self.vel, self.yaw_rate = [0.0, 0.0, 0.0], 0.0
        self.ned = [p + v * dt for p, v in zip(self.ned, self.vel, strict=True)]
        self.ned[2] = min(self.ned[2], 0.0)  # the ground
        self.yaw = math.remainder(self.yaw + self.yaw_rate * dt, 2 * math.pi)
        on_ground = self.ned[2] > -0.1 and self.mode != TAKEOFF
        if self.armed and on_ground and self.armed_s is not None and now - self.armed_s > 10.0:
            self.armed = False  # COM_DISARM_PRFLT
            self._text("Disarmed by auto preflight disarming", M.MAV_SEVERITY_INFO)

    def _due(self, name: str, now: float, period_s: float) -> bool:
        if now < self._slow_due[name]:
            return False
        self._slow_due[name] = now + period_s
        return True

    def _telemetry(self, now: float) -> None:
        mav, boot_ms = self.conn.mav, int((now - self._boot) * 1000)
        if self._due("heartbeat", now, 1.0):
            self._heartbeat()
        if self._due("origin", now, 1.0):
            lat_e7, lon_e7 = round(self.lat0 * 1e7), round(self.lon0 * 1e7)
            mav.gps_global_origin_send(lat_e7, lon_e7, round(self.home_amsl_m * 1000))
        if self._due("time", now, 0.5):
            mav.system_time_send(int(time.time() * 1e6), boot_ms)
        north, east, down = self.ned
        mav.attitude_send(boot_ms, 0.0, 0.0, self.yaw, 0.0, 0.0, self.yaw_rate)
        mav.local_position_ned_send(boot_ms, north, east, down, *self.vel)
        lat = self.lat0 + math.degrees(north / _R_EARTH_M)
        lon = self.lon0 + math.degrees(east / (_R_EARTH_M * math.cos(math.radians(self.lat0))))
        mav.global_position_int_send(
            boot_ms, round(lat * 1e7), round(lon * 1e7), round((self.home_amsl_m - down) * 1000),
            round(-down * 1000), *(round(v * 100) for v in self.vel),
            round(math.degrees(self.yaw) % 360 * 100),
        )  # fmt: skip

    def _heartbeat(self) -> None:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED * self.armed)
        state = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        self.conn.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base,
                                     custom_mode(*self.mode), state)  # fmt: skip
        self.heartbeats.append((time.monotonic(), self.mode))

    def _handle(self, msg: Any, now: float) -> None:
        name = msg.get_type()
        self.received[name] = self.received.get(name, 0) + 1
        if getattr(msg, "target_system", 0) not in (0, self.sysid):
            return
        if name == "SET_POSITION_TARGET_LOCAL_NED":
            self.setpoints.append((now, msg.coordinate_frame, msg.type_mask, msg.vx, msg.vy,
                                   msg.vz, msg.yaw_rate))  # fmt: skip
            if self._last_sp is None or now - self._last_sp > 0.5:
                self._stream_since = now
            self._last_sp = now
            if self.mode == OFFBOARD and msg.coordinate_frame == M.MAV_FRAME_LOCAL_NED:
                if not msg.type_mask & 0b111000:  # velocity used
                    self.vel = [msg.vx, msg.vy, msg.vz]
                self.yaw_rate = 0.0 if msg.type_mask & 2048 else msg.yaw_rate
        elif name == "COMMAND_LONG":
            params = tuple(getattr(msg, f"param{i}") for i in range(1, 8))
            result = self._command(int(msg.command), params, now)
            self.commands.append(Command(now, int(msg.command), params, result))
            self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                           msg.get_srcComponent())  # fmt: skip
        elif name == "COMMAND_INT":  # the companion sends none
            self.conn.mav.command_ack_send(msg.command, M.MAV_RESULT_UNSUPPORTED, 0, 0,
                                           msg.get_srcSystem(), msg.get_srcComponent())  # fmt: skip

    def _command(self, command: int, p: tuple[float, ...], now: float) -> int:
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1 and not self.armed:
                self.armed, self.armed_s = True, now
            elif p[0] == 0:
                if self.ned[2] < -0.1 and p[1] != 21196:
                    return M.MAV_RESULT_DENIED  # in the air: only a forced disarm
                self.armed = False
            return M.MAV_RESULT_ACCEPTED
        if command == M.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return REJECTED
            floor = self.home_amsl_m - self.ned[2] + _TAKEOFF_MIN_M
            alt = p[6] if math.isfinite(p[6]) else floor
            if alt < floor:
                self._text(f"Using minimum takeoff altitude: {floor - self.home_amsl_m:.2f} m")
            self.takeoff_down = self.home_amsl_m - max(alt, floor)
            self._set_mode(TAKEOFF, "takeoff")
            return M.MAV_RESULT_ACCEPTED
        if command == M.MAV_CMD_DO_SET_MODE:
            mode = (int(p[1]), int(p[2]) if int(p[1]) == 4 else 0)
            custom = int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if not custom or mode not in (POSCTL, LOITER, OFFBOARD):
                return M.MAV_RESULT_UNSUPPORTED
            if mode == OFFBOARD and not self._signal_ok(now):
                self._text("Switching to Offboard is currently not available")
                return REJECTED
            self._set_mode(mode, "command")
            return M.MAV_RESULT_ACCEPTED
        if command == M.MAV_CMD_REQUEST_MESSAGE:
            if int(p[0]) == 0:
                self._heartbeat()
            elif int(p[0]) == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self.conn.mav.autopilot_version_send(
                    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                    _PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0,
                )  # fmt: skip
            return M.MAV_RESULT_ACCEPTED
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            pose_ids = (
                M.MAVLINK_MSG_ID_ATTITUDE,
                M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            )
            if int(p[0]) in pose_ids and p[1] > 0:
                self.pose_period_s = min(1.0, max(0.02, p[1] * 1e-6))
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED
