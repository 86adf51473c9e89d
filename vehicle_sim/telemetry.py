"""The simulator's telemetry: field values of every stream and requested message, and sending
the streams due at a step.

:class:`Telemetry` reads the shared :class:`~vehicle_sim.sim_state.SimState` (world at step k,
autopilot states, parameters, the loop's load) and keeps only its own per-step cache (the
geodetic positions and the messages built at k, so that the same message on several links or
a REQUEST_MESSAGE answered at k costs one build). HEARTBEAT, SYS_STATUS and AUTOPILOT_VERSION
say what ArduPilot would, within what the simulator does.
"""

from __future__ import annotations

import math
from typing import Any

from estimator.core.frames import ned_to_geodetic
from vehicle_sim.core import autopilot as ap
from vehicle_sim.mavlink_endpoint import HULLWATCH_PRODUCT_ID, HULLWATCH_VENDOR_ID, LinkId
from vehicle_sim.sim_state import SimState

__all__ = ["FLAG_CUSTOM_MODE", "Telemetry"]

# HEARTBEAT constants (MAVLink common).
_MAV_TYPE_FIXED_WING = 1  # the unicycle: constant-speed forward flight steered by body rates
_MAV_TYPE_QUADROTOR = 2
_MAV_AUTOPILOT_ARDUPILOTMEGA = 3
FLAG_CUSTOM_MODE = 1
_FLAG_GUIDED = 8
_FLAG_STABILIZE = 16
_FLAG_ARMED = 128
_MAV_STATE_STANDBY = 3
_MAV_STATE_ACTIVE = 4
# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, rate/attitude/yaw/z/xy control, motors,
# AHRS; PREARM_CHECK is healthy once the readiness delay has passed.
_SENSORS = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x400 | 0x800 | 0x1000 | 0x2000 | 0x4000 | 0x8000
_SENSORS |= 0x200000
# GEOFENCE healthy (no breach) though not present, as ArduPilot reports it.
_GEOFENCE = 0x100000
_PREARM_CHECK = 0x10000000
# AUTOPILOT_VERSION capabilities: COMMAND_INT, SET_ATTITUDE_TARGET, SET_POSITION_TARGET_LOCAL_NED,
# MAVLINK2, PARAM_ENCODE_C_CAST (no missions, no FTP, no terrain: not claimed).
_CAPABILITIES = 8 | 64 | 128 | 8192 | 131072
_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255  # 0.1.0 official


class Telemetry:
    """Telemetry of every vehicle at the shared state's current step.

    Parameters
    ----------
    sim : SimState
        Read, never written.
    epoch_unix_s : float
        Unix time of t = 0 (SYSTEM_TIME, GPS time stamps).
    """

    def __init__(self, sim: SimState, *, epoch_unix_s: float) -> None:
        self._sim = sim
        self.epoch_unix_s = epoch_unix_s
        self._home_geodetic = ned_to_geodetic(sim.config.home_ned_m, sim.config.origin)
        self._cache: dict[tuple[int, str], dict[str, Any]] = {}
        self._cache_k = -1
        self._geodetic: tuple[Any, Any, Any] | None = None
        self._attitude = sim.world.attitude_rad

    def fields(self, i: int, name: str) -> dict[str, Any] | None:
        """Field values of a telemetry message for vehicle i at the current step (cached)."""
        if self._cache_k != self._sim.world.k:
            self._cache.clear()
            self._cache_k = self._sim.world.k
            self._geodetic = ned_to_geodetic(
                self._sim.world.position_ned_m, self._sim.config.origin
            )
            self._attitude = self._sim.world.attitude_rad
        key = (i, name)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        built = self._build(i, name)
        if built is not None:
            self._cache[key] = built
        return built

    def _build(self, i: int, name: str) -> dict[str, Any] | None:
        world, vehicle = self._sim.world, self._sim.vehicles[i]
        t = world.t_s
        boot_ms = round(t * 1000.0)
        unix_us = round((self.epoch_unix_s + t) * 1e6)
        assert self._geodetic is not None
        lat, lon, alt = (float(a[i]) for a in self._geodetic)
        home_lat, home_lon, home_alt = (float(a[i]) for a in self._home_geodetic)
        v = world.velocity_ned_mps[i]
        state = vehicle.state
        if name == "HEARTBEAT":
            base = FLAG_CUSTOM_MODE | _FLAG_STABILIZE
            if state.mode in (ap.Mode.GUIDED, ap.Mode.RTL, ap.Mode.LOITER):
                base |= _FLAG_GUIDED
            if state.armed:
                base |= _FLAG_ARMED
            return {
                "type": _MAV_TYPE_FIXED_WING
                if self._sim.options.vehicle_model == "unicycle"
                else _MAV_TYPE_QUADROTOR,
                "autopilot": _MAV_AUTOPILOT_ARDUPILOTMEGA,
                "base_mode": base,
                "custom_mode": int(state.mode),
                "system_status": _MAV_STATE_ACTIVE if state.armed else _MAV_STATE_STANDBY,
            }
        if name == "SYS_STATUS":
            ready = t >= vehicle.table["HW_READY_DELAY"] or vehicle.table["ARMING_CHECK"] == 0
            health = _SENSORS | _GEOFENCE | (_PREARM_CHECK if ready else 0)
            return {
                "onboard_control_sensors_present": _SENSORS | _PREARM_CHECK,
                "onboard_control_sensors_enabled": _SENSORS | _PREARM_CHECK,
                "onboard_control_sensors_health": health,
                "load": min(1000, int(self._sim.busy_fraction * 1000)),
                "voltage_battery": 12600,
                "current_battery": -1,
                "battery_remaining": 100,
                "drop_rate_comm": 0,
                "errors_comm": min(
                    65535,
                    sum(
                        v for k, v in self._sim.endpoint.counters.items() if k.startswith("dropped")
                    ),
                ),
                "errors_count1": 0,
                "errors_count2": 0,
                "errors_count3": 0,
                "errors_count4": 0,
            }
        if name == "SYSTEM_TIME":
            return {"time_unix_usec": unix_us, "time_boot_ms": boot_ms}
        if name == "GPS_RAW_INT":
            speed = math.hypot(v[0], v[1])
            cog = math.degrees(math.atan2(v[1], v[0])) % 360.0 if speed > 0.1 else 0.0
            return {
                "time_usec": unix_us,
                "fix_type": 3,
                "lat": round(lat * 1e7),
                "lon": round(lon * 1e7),
                "alt": round(alt * 1000),
                "eph": 80,
                "epv": 120,
                "vel": min(65534, round(speed * 100)),
                "cog": round(cog * 100) % 36000,
                "satellites_visible": 12,
            }
        if name == "GPS_GLOBAL_ORIGIN":
            return {
                "latitude": round(home_lat * 1e7),
                "longitude": round(home_lon * 1e7),
                "altitude": round(home_alt * 1000),
                "time_usec": unix_us,
            }
        if name == "ATTITUDE":
            roll, pitch, yaw = (float(x) for x in self._attitude[i])
            p, q, r = (float(x) for x in self._sim.body_rates[i])
            return {
                "time_boot_ms": boot_ms,
                "roll": roll,
                "pitch": pitch,
                "yaw": yaw,
                "rollspeed": p,
                "pitchspeed": q,
                "yawspeed": r,
            }
        if name == "LOCAL_POSITION_NED":
            local = self._sim.local(i)
            return {
                "time_boot_ms": boot_ms,
                "x": float(local[0]),
                "y": float(local[1]),
                "z": float(local[2]),
                "vx": float(v[0]),
                "vy": float(v[1]),
                "vz": float(v[2]),
            }
        if name == "GLOBAL_POSITION_INT":
            heading = math.degrees(self._sim.yaw(i)) % 360.0
            return {
                "time_boot_ms": boot_ms,
                "lat": round(lat * 1e7),
                "lon": round(lon * 1e7),
                "alt": round(alt * 1000),
                "relative_alt": round((alt - home_alt) * 1000),
                "vx": round(v[0] * 100),
                "vy": round(v[1] * 100),
                "vz": round(v[2] * 100),
                "hdg": round(heading * 100) % 36000,
            }
        if name == "HOME_POSITION":
            return {
                "latitude": round(home_lat * 1e7),
                "longitude": round(home_lon * 1e7),
                "altitude": round(home_alt * 1000),
                "x": 0.0,
                "y": 0.0,
                "z": 0.0,
                "q": [1.0, 0.0, 0.0, 0.0],
                "approach_x": 0.0,
                "approach_y": 0.0,
                "approach_z": 0.0,
                "time_usec": unix_us,
            }
        if name == "AUTOPILOT_VERSION":
            return {
                "capabilities": _CAPABILITIES,
                "flight_sw_version": _SW_VERSION,
                "middleware_sw_version": 0,
                "os_sw_version": 0,
                "board_version": 0,
                "flight_custom_version": [0] * 8,
                "middleware_custom_version": [0] * 8,
                "os_custom_version": [0] * 8,
                "vendor_id": HULLWATCH_VENDOR_ID,
                "product_id": HULLWATCH_PRODUCT_ID,
                "uid": vehicle.sysid,
            }
        return None

    def send(self) -> None:
        """Send the streams due at the current step on every link."""
        t = self._sim.world.t_s
        # Companion links first, every vehicle, then the GCS links: the companions' step waits
        # for this telemetry (and for each other), a ground station does not.
        for kinds in (("companion", "tcp"), ("gcs",)):
            for vehicle in self._sim.vehicles:
                with self._sim.endpoint.batch():  # one datagram per link and step, like ArduPilot
                    for kind, schedule in vehicle.schedules.items():
                        if kind not in kinds:
                            continue
                        for name in schedule.due(t):
                            fields = self.fields(vehicle.index, name)
                            if fields is not None:
                                self._sim.endpoint.send(LinkId(vehicle.index, kind), name, **fields)
