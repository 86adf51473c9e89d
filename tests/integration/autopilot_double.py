"""A minimal third-party autopilot for companion tests: real MAVLink 2 over a real UDP socket.

ArduPilot and PX4 SITL cannot be installed here; the Hullwatch simulator identifies itself by
its AUTOPILOT_VERSION ids, which makes a companion take the simulator's fleet epoch. This
stand-in answers like an autopilot that is *not* the simulator (ArduPilot's MAV_AUTOPILOT id,
no AUTOPILOT_VERSION): it streams HEARTBEAT, SYSTEM_TIME (the machine's Unix time, or none),
ATTITUDE and GLOBAL_POSITION_INT of a vehicle hovering at a fixed place, 10 Hz; ``clock_rate``
makes its boot clock run slower or faster than the wall clock (a SITL that cannot keep up);
``unix_offset_s`` puts its Unix time off the machine's (set it while running: a GPS time step).
"""

from __future__ import annotations

import threading
import time

from pymavlink import mavutil

_GUIDED = 4
_ARDUPILOTMEGA = 3
_QUADROTOR = 2


class AutopilotDouble:
    """Streams to a companion's ``udpin:127.0.0.1:PORT`` from a background thread."""

    def __init__(
        self,
        port: int,
        sysid: int,
        *,
        unix_time: bool = True,
        lat_deg: float = 59.0,
        lon_deg: float = 10.0,
        height_m: float = 30.0,
        clock_rate: float = 1.0,
        unix_offset_s: float = 0.0,
    ) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1
        )
        self.sysid = sysid
        self.unix_time = unix_time
        self.lat_e7, self.lon_e7 = round(lat_deg * 1e7), round(lon_deg * 1e7)
        self.height_mm = round(height_m * 1000)
        self.boot = time.monotonic()
        self.clock_rate = clock_rate  # its boot clock's seconds per wall second (a slow SITL)
        self.unix_offset_s = unix_offset_s  # its Unix clock minus the machine's [s]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.received: list[str] = []

    def __enter__(self) -> AutopilotDouble:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.conn.close()

    def _run(self) -> None:
        mav = self.conn.mav
        n = 0
        while not self._stop.is_set():
            boot_ms = int((time.monotonic() - self.boot) * 1000 * self.clock_rate)
            if n % 10 == 0:
                mav.heartbeat_send(_QUADROTOR, _ARDUPILOTMEGA, 1 | 128, _GUIDED, 4)
            unix_us = int((time.time() + self.unix_offset_s) * 1e6) if self.unix_time else 0
            mav.system_time_send(unix_us, boot_ms)
            mav.attitude_send(boot_ms, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0)
            mav.global_position_int_send(boot_ms, self.lat_e7, self.lon_e7, self.height_mm,
                                         self.height_mm, 0, 0, 0, 0)  # fmt: skip
            n += 1
            while (msg := self.conn.recv_match(blocking=False)) is not None:
                self.received.append(msg.get_type())
            self._stop.wait(0.1)
