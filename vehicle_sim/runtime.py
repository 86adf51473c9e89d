"""The simulator's imperative shell: one loop that paces sim time, talks MAVLink and Zenoh.

Per step k (t = k·Δt, sim time):

1. messages that arrived since the last step are already handled (commands answered at once,
   setpoints stored and held);
2. every autopilot is advanced to t (timeouts, disarm delay, touchdown), its STATUSTEXTs sent;
3. the streams due at t go out on each link, from the world state at k;
4. ranges are measured at measurement steps (true positions at k, the seed's draws) and
   published with the truth; ``truth.jsonl`` gets a line;
5. lockstep: STEP k is published and the loop waits until every live companion acknowledged k
   and its setpoint has arrived;
6. each autopilot's demand is applied over Δt: the world moves to k+1.

With ``--speedup X`` steps start on wall deadlines k·Δt/X (a monotonic rate limiter that counts
overruns); incoming messages are handled while waiting for the next deadline.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimator.core.frames import ned_to_geodetic
from vehicle_sim.clock import RateLimiter
from vehicle_sim.core import autopilot as ap
from vehicle_sim.core.kinematics import UnicycleLimits
from vehicle_sim.core.multirotor import MultirotorParams
from vehicle_sim.core.range_sensor import (
    RangeSensorParams,
    draw_sensor_epoch,
    is_measurement_step,
    sensor_rngs,
)
from vehicle_sim.core.world import (
    WorldConfig,
    WorldState,
    body_rates_between,
    build_world,
    demands_to_arrays,
    measure,
    step_world,
    truth_record,
)
from vehicle_sim.drops import DROP_REPORT_S, publish_ranges_guarded, warn_once
from vehicle_sim.mavlink_endpoint import (
    COMPANION_DEFAULT_RATES_HZ,
    GCS_DEFAULT_RATES_HZ,
    HULLWATCH_PRODUCT_ID,
    HULLWATCH_VENDOR_ID,
    Endpoint,
    EndpointConfig,
    Incoming,
    LinkId,
    LinkKind,
    StreamSchedule,
    data_stream_messages,
    message_name,
)
from vehicle_sim.options import SimOptions
from vehicle_sim.targets_only import TargetsOnly
from vehicle_sim.zenoh_side import TruthRecorder, ZenohSide

__all__ = ["SimOptions", "Simulator", "TargetsOnly"]  # the last two re-exported

logger = logging.getLogger(__name__)

# MAV_CMD numbers handled here.
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_GET_HOME_POSITION = 410
CMD_GET_MESSAGE_INTERVAL = 510
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MSG_ID_SET_MODE = 11

# HEARTBEAT constants (MAVLink common).
_MAV_TYPE_FIXED_WING = 1  # the unicycle: constant-speed forward flight steered by body rates
_MAV_TYPE_QUADROTOR = 2
_MAV_AUTOPILOT_ARDUPILOTMEGA = 3
_FLAG_CUSTOM_MODE = 1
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
# MAVFTP: NAK opcode and error codes.
_FTP_NAK = 129
_FTP_ERR_FILE_NOT_FOUND = 10
_FTP_ERR_UNKNOWN_COMMAND = 7
_FTP_OPEN_OPS = (4, 5, 6, 11, 13)  # OpenFileRO, ReadFile... , CreateFile, OpenFileWO, ...

_EPOCH_REPEAT_S = 10.0
_LOCKSTEP_SETTLE_S = 0.5  # wall s between "every companion is live" and step 0
# Free running: the fraction of a step that setpoints have before the step is integrated.
_SETPOINT_WINDOW = 0.5
_MIN_SETPOINT_WINDOW_S = 0.005  # a companion answers in ~3 ms: no window at speedups above 10


@dataclass
class _Vehicle:
    index: int
    sysid: int
    state: ap.AutopilotState
    table: ap.ParameterTable
    schedules: dict[LinkKind, StreamSchedule]
    setpoint_seqs: set[int] = field(default_factory=set)


def _finite(*values: Any) -> bool:
    try:
        return all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError):
        return False


class Simulator:
    """The running simulator: world + autopilots + MAVLink endpoint + Zenoh side.

    Parameters
    ----------
    options : SimOptions
    clock : callable
        Wall monotonic clock (tests and benchmarks may pass their own).
    """

    def __init__(self, options: SimOptions, clock: Callable[[], float] = time.monotonic) -> None:
        self.options = options
        self._clock = clock
        scenario = options.scenario
        n = options.vehicles
        self.dt_s = scenario.dt_s
        steps = scenario.steps
        if options.duration_s is not None:
            steps = max(steps, math.ceil(options.duration_s / self.dt_s))
        home = np.asarray(options.home_ned_m, dtype=np.float64)
        self.config: WorldConfig
        self.world: WorldState
        self.config, self.world = build_world(
            scenario,
            vehicles=n,
            vehicle_model=options.vehicle_model,
            airborne=options.start == "airborne",
            home_ned_m=home,
            vessel_rng=np.random.default_rng([options.seed, 2]),
            steps=steps,
            substeps=options.substeps,
        )
        self._previous_rotation = self.world.rotation
        self._sensor_rngs = sensor_rngs(options.seed)
        self.counters: dict[str, int] = {}
        self.stop_event = threading.Event()
        self._busy_fraction = 0.0
        self._stepped_with_companions = False  # lockstep: some step was acknowledged
        self._polls = 0  # _pump calls (each reads every socket once)
        self._truth_due = False
        self.epoch_unix_s = scenario.epoch_unix_s
        self._home_geodetic = ned_to_geodetic(self.config.home_ned_m, self.config.origin)
        self._cache: dict[tuple[int, str], dict[str, Any]] = {}
        self._cache_k = -1
        self._geodetic: tuple[Any, Any, Any] | None = None
        self._attitude = self.world.attitude_rad
        self._body_rates = np.zeros((n, 3))
        endpoint_config = options.endpoint or EndpointConfig(vehicles=n)
        kinds: tuple[LinkKind, ...] = (
            ("companion", "gcs") if endpoint_config.link == "udp" else ("tcp",)
        )
        sensor, uni, mr = scenario.sensor, scenario.unicycle, scenario.multirotor
        self.vehicles: list[_Vehicle] = []
        for i in range(n):
            table = ap.make_parameter_table(
                sysid=i + 1,
                surge_limits_mps=(uni.u_min[0], uni.u_max[0]),
                rate_limits_rad_s=tuple((uni.u_min[j], uni.u_max[j]) for j in range(1, 4)),
                multirotor_time_constant_s=mr.time_constant_s,
                multirotor_max_horizontal_speed_mps=mr.max_horizontal_speed_mps,
                multirotor_max_vertical_speed_mps=mr.max_vertical_speed_mps,
                multirotor_max_acceleration_mps2=mr.max_acceleration_mps2,
                multirotor_max_yaw_rate_rad_s=mr.max_yaw_rate_rad_s,
                sensor_sigma_m=sensor.sigma_m,
                sensor_interval_s=sensor.interval_s,
                sensor_dropout_probability=sensor.dropout_probability,
                sensor_max_range_m=sensor.max_range_m,
                readiness_delay_s=options.readiness_delay_s,
            )
            schedules = {
                kind: StreamSchedule(
                    GCS_DEFAULT_RATES_HZ if kind == "gcs" else COMPANION_DEFAULT_RATES_HZ
                )
                for kind in kinds
            }
            self.vehicles.append(
                _Vehicle(
                    index=i,
                    sysid=i + 1,
                    state=ap.initial_state(airborne=options.start == "airborne"),
                    table=table,
                    schedules=schedules,
                )
            )
        self.endpoint = Endpoint(endpoint_config)
        self.zenoh: ZenohSide | None = None
        self.recorder: TruthRecorder | None = None
        try:
            if options.zenoh is not None:
                self.zenoh = ZenohSide(
                    options.zenoh, fleet=scenario.fleet, sysids=self.config.sysids
                )
            if options.record_dir is not None:
                self.recorder = TruthRecorder(options.record_dir)
        except Exception:
            self.close()
            raise
        self._limiter: RateLimiter | None = None
        self._reported_drops = 0
        self._warned: set[tuple[int, str]] = set()

    # ------------------------------------------------------------------ helpers

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def _drop(self, sysid: int, key: str, detail: str, n: int = 1) -> None:
        self._count(key, n)
        warn_once(self._warned, sysid, key, detail)

    def _local(self, i: int) -> Any:
        return self.world.position_ned_m[i] - self.config.home_ned_m[i]

    def _yaw(self, i: int) -> float:
        r = self.world.rotation[i]
        return math.atan2(float(r[1, 0]), float(r[0, 0]))

    def _links(self, i: int) -> list[LinkId]:
        return [LinkId(i, kind) for kind in self.vehicles[i].schedules]

    def _send_texts(self, i: int, texts: tuple[ap.StatusText, ...]) -> None:
        for text in texts:
            logger.info("sysid %d: %s", i + 1, text.text)
            for link in self._links(i):
                self.endpoint.send(
                    link, "STATUSTEXT", severity=int(text.severity), text=text.text.encode()
                )

    def _ack(self, msg: Incoming, i: int, command: int, result: ap.Result) -> None:
        self.endpoint.send(
            LinkId(i, msg.link.kind),
            "COMMAND_ACK",
            command=command,
            result=int(result),
            target_system=msg.src_system,
            target_component=msg.src_component,
        )

    # ------------------------------------------------------------------ telemetry

    def _fields(self, i: int, name: str) -> dict[str, Any] | None:
        """Field values of a telemetry message for vehicle i at the current step (cached)."""
        if self._cache_k != self.world.k:
            self._cache.clear()
            self._cache_k = self.world.k
            self._geodetic = ned_to_geodetic(self.world.position_ned_m, self.config.origin)
            self._attitude = self.world.attitude_rad
        key = (i, name)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        built = self._build(i, name)
        if built is not None:
            self._cache[key] = built
        return built

    def _build(self, i: int, name: str) -> dict[str, Any] | None:
        world, vehicle = self.world, self.vehicles[i]
        t = world.t_s
        boot_ms = round(t * 1000.0)
        unix_us = round((self.epoch_unix_s + t) * 1e6)
        assert self._geodetic is not None
        lat, lon, alt = (float(a[i]) for a in self._geodetic)
        home_lat, home_lon, home_alt = (float(a[i]) for a in self._home_geodetic)
        v = world.velocity_ned_mps[i]
        state = vehicle.state
        if name == "HEARTBEAT":
            base = _FLAG_CUSTOM_MODE | _FLAG_STABILIZE
            if state.mode in (ap.Mode.GUIDED, ap.Mode.RTL, ap.Mode.LOITER):
                base |= _FLAG_GUIDED
            if state.armed:
                base |= _FLAG_ARMED
            return {
                "type": _MAV_TYPE_FIXED_WING
                if self.options.vehicle_model == "unicycle"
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
                "load": min(1000, int(self._busy_fraction * 1000)),
                "voltage_battery": 12600,
                "current_battery": -1,
                "battery_remaining": 100,
                "drop_rate_comm": 0,
                "errors_comm": min(
                    65535,
                    sum(v for k, v in self.endpoint.counters.items() if k.startswith("dropped")),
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
            p, q, r = (float(x) for x in self._body_rates[i])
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
            local = self._local(i)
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
            heading = math.degrees(self._yaw(i)) % 360.0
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

    def _send_telemetry(self) -> None:
        t = self.world.t_s
        # Companion links first, every vehicle, then the GCS links: the companions' step waits
        # for this telemetry (and for each other), a ground station does not.
        for kinds in (("companion", "tcp"), ("gcs",)):
            for vehicle in self.vehicles:
                with self.endpoint.batch():  # one datagram per link and step, like ArduPilot
                    for kind, schedule in vehicle.schedules.items():
                        if kind not in kinds:
                            continue
                        for name in schedule.due(t):
                            fields = self._fields(vehicle.index, name)
                            if fields is not None:
                                self.endpoint.send(LinkId(vehicle.index, kind), name, **fields)

    # ------------------------------------------------------------------ incoming

    def handle(self, messages: list[Incoming]) -> None:
        """Act on routed messages (commands answered at once, setpoints stored)."""
        for msg in messages:
            for i in msg.vehicles:
                try:
                    self._dispatch(msg, i)
                except (TypeError, ValueError, OverflowError) as exc:
                    # Hostile field values must never stop the simulator.
                    self._count("dropped_invalid_fields")
                    logger.debug("sysid %d: %s dropped: %s", i + 1, msg.name, exc)

    def _dispatch(self, msg: Incoming, i: int) -> None:
        name, f = msg.name, msg.fields
        component = f.get("target_component")
        if component is not None and component not in (0, 1) and name != "FILE_TRANSFER_PROTOCOL":
            self._count("dropped_other_component")
            return
        if name == "COMMAND_LONG":
            params = [f[f"param{j}"] for j in range(1, 8)]
            self._command(msg, i, int(f["command"]), params)
        elif name == "COMMAND_INT":
            params = [f["param1"], f["param2"], f["param3"], f["param4"], f["x"], f["y"], f["z"]]
            self._command(msg, i, int(f["command"]), params)
        elif name == "SET_MODE":
            vehicle = self.vehicles[i]
            if not int(f["base_mode"]) & _FLAG_CUSTOM_MODE:
                self._ack(msg, i, MSG_ID_SET_MODE, ap.Result.UNSUPPORTED)
                return
            outcome = ap.set_mode(vehicle.state, int(f["custom_mode"]), t_s=self.world.t_s)
            vehicle.state = outcome.state
            self._send_texts(i, outcome.texts)
            self._ack(msg, i, MSG_ID_SET_MODE, outcome.result)
        elif name == "SET_ATTITUDE_TARGET":
            self._setpoint_arrived(i, msg)
            vehicle = self.vehicles[i]
            so = ap.accept_attitude_target(
                vehicle.state,
                vehicle.table,
                vehicle_model=self.options.vehicle_model,
                type_mask=int(f["type_mask"]),
                body_rates_rad_s=(f["body_roll_rate"], f["body_pitch_rate"], f["body_yaw_rate"]),
                thrust=float(f["thrust"]),
                t_s=self.world.t_s,
            )
            self._setpoint_outcome(i, so)
        elif name == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint_arrived(i, msg)
            vehicle = self.vehicles[i]
            so = ap.accept_position_target(
                vehicle.state,
                vehicle_model=self.options.vehicle_model,
                frame=int(f["coordinate_frame"]),
                type_mask=int(f["type_mask"]),
                velocity_mps=(f["vx"], f["vy"], f["vz"]),
                yaw_rad=float(f["yaw"]),
                yaw_rate_rad_s=float(f["yaw_rate"]),
                current_yaw_rad=self._yaw(i),
                t_s=self.world.t_s,
            )
            self._setpoint_outcome(i, so)
        elif name == "PARAM_REQUEST_LIST":
            for index in range(len(self.vehicles[i].table)):
                self._param_value(msg, i, index)
        elif name == "PARAM_REQUEST_READ":
            index = int(f["param_index"])
            if index < 0:
                try:
                    index = ap.ParameterTable.index(_param_name(f["param_id"]))
                except KeyError:
                    self._count("param_unknown")
                    return
            if 0 <= index < len(self.vehicles[i].table):
                self._param_value(msg, i, index)
        elif name == "PARAM_SET":
            vehicle = self.vehicles[i]
            pname = _param_name(f["param_id"])
            table, text = ap.set_parameter(vehicle.table, pname, float(f["param_value"]))
            vehicle.table = table
            if text is not None:
                self._send_texts(i, (text,))
            with contextlib.suppress(KeyError):
                self._param_value(msg, i, ap.ParameterTable.index(pname))
        elif name == "REQUEST_DATA_STREAM":
            schedule = self.vehicles[i].schedules[msg.link.kind]
            rate = float(f["req_message_rate"]) if int(f["start_stop"]) else 0.0
            for stream in data_stream_messages(int(f["req_stream_id"])):
                schedule.set_rate(stream, rate, t_s=self.world.t_s)
        elif name == "MISSION_REQUEST_LIST":
            self.endpoint.send(
                LinkId(i, msg.link.kind),
                "MISSION_COUNT",
                target_system=msg.src_system,
                target_component=msg.src_component,
                count=0,
                mission_type=int(f.get("mission_type", 0)),
            )
        elif name == "FILE_TRANSFER_PROTOCOL":
            self._ftp_nak(msg, i)

    def _param_value(self, msg: Incoming, i: int, index: int) -> None:
        table = self.vehicles[i].table
        spec = ap.ParameterTable.spec(index)
        self.endpoint.send(
            LinkId(i, msg.link.kind),
            "PARAM_VALUE",
            param_id=spec.name.encode(),
            param_value=ap.encode_param_value(table.values[index], spec.param_type),
            param_type=int(spec.param_type),
            param_count=len(table),
            param_index=index,
        )

    def _ftp_nak(self, msg: Incoming, i: int) -> None:
        payload = bytes(msg.fields["payload"])
        if len(payload) < 12:
            self._count("ftp_short")
            return
        seq = int.from_bytes(payload[0:2], "little")
        opcode = payload[3]
        error = _FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_OPEN_OPS else _FTP_ERR_UNKNOWN_COMMAND
        reply = bytearray(251)
        reply[0:2] = ((seq + 1) % 65536).to_bytes(2, "little")
        reply[2] = payload[2]
        reply[3] = _FTP_NAK
        reply[4] = 1
        reply[5] = opcode
        reply[12] = error
        self.endpoint.send(
            LinkId(i, msg.link.kind),
            "FILE_TRANSFER_PROTOCOL",
            target_network=0,
            target_system=msg.src_system,
            target_component=msg.src_component,
            payload=list(reply),
        )

    def _setpoint_arrived(self, i: int, msg: Incoming) -> None:
        self.vehicles[i].setpoint_seqs.add(msg.seq)
        self._count("setpoints")

    def _setpoint_outcome(self, i: int, so: ap.SetpointOutcome) -> None:
        self.vehicles[i].state = so.state
        if not so.accepted:
            self._count("setpoints_ignored")
        self._send_texts(i, so.texts)

    def _command(self, msg: Incoming, i: int, command: int, params: list[Any]) -> None:
        vehicle = self.vehicles[i]
        t = self.world.t_s
        link = LinkId(i, msg.link.kind)
        outcome: ap.CommandOutcome | None = None
        if command == CMD_COMPONENT_ARM_DISARM:
            if not _finite(params[0], params[1]):
                self._ack(msg, i, command, ap.Result.DENIED)
                return
            outcome = ap.arm_disarm(
                vehicle.state,
                vehicle.table,
                arm=float(params[0]) >= 0.5,
                force=abs(float(params[1]) - ap.FORCE_MAGIC) < 0.5,
                t_s=t,
            )
        elif command == CMD_DO_SET_MODE:
            if not _finite(params[0], params[1]) or not int(params[0]) & _FLAG_CUSTOM_MODE:
                self._ack(msg, i, command, ap.Result.DENIED)
                return
            outcome = ap.set_mode(vehicle.state, int(params[1]), t_s=t)
        elif command == CMD_NAV_TAKEOFF:
            height = float(params[6])
            outcome = ap.takeoff(vehicle.state, vehicle.table, height_m=height, t_s=t)
        elif command == CMD_NAV_LAND:
            outcome = ap.land(vehicle.state, t_s=t)
        elif command == CMD_NAV_RETURN_TO_LAUNCH:
            outcome = ap.return_to_launch(vehicle.state, t_s=t)
        elif command == CMD_SET_MESSAGE_INTERVAL:
            if not _finite(params[0], params[1]):
                self._ack(msg, i, command, ap.Result.DENIED)
                return
            stream = message_name(int(params[0]))
            schedule = vehicle.schedules[msg.link.kind]
            if stream is None or stream not in schedule.defaults_hz:
                self._ack(msg, i, command, ap.Result.UNSUPPORTED)
                return
            schedule.set_interval(stream, float(params[1]), t_s=t)
            self._ack(msg, i, command, ap.Result.ACCEPTED)
            return
        elif command == CMD_GET_MESSAGE_INTERVAL:
            stream = message_name(int(params[0])) if _finite(params[0]) else None
            schedule = vehicle.schedules[msg.link.kind]
            if stream is None or stream not in schedule.defaults_hz:
                self._ack(msg, i, command, ap.Result.UNSUPPORTED)
                return
            self._ack(msg, i, command, ap.Result.ACCEPTED)
            self.endpoint.send(
                link,
                "MESSAGE_INTERVAL",
                message_id=int(params[0]),
                interval_us=schedule.interval_us(stream),
            )
            return
        elif command in (
            CMD_REQUEST_MESSAGE,
            CMD_GET_HOME_POSITION,
            CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        ):
            if command == CMD_REQUEST_MESSAGE:
                requested = message_name(int(params[0])) if _finite(params[0]) else None
            else:
                requested = {
                    CMD_GET_HOME_POSITION: "HOME_POSITION",
                    CMD_REQUEST_AUTOPILOT_CAPABILITIES: "AUTOPILOT_VERSION",
                }[command]
            fields = self._fields(i, requested) if requested else None
            if requested is None or fields is None:
                self._ack(msg, i, command, ap.Result.UNSUPPORTED)
                return
            self._ack(msg, i, command, ap.Result.ACCEPTED)
            self.endpoint.send(link, requested, **fields)
            return
        else:
            self._ack(msg, i, command, ap.Result.UNSUPPORTED)
            return
        vehicle.state = outcome.state
        self._send_texts(i, outcome.texts)
        self._ack(msg, i, command, outcome.result)

    # ------------------------------------------------------------------ stepping

    def _limits(self, vehicle: _Vehicle) -> UnicycleLimits:
        t = vehicle.table
        return UnicycleLimits(
            u_min=(t["HW_V_MIN"], t["HW_P_MIN"], t["HW_Q_MIN"], t["HW_R_MIN"]),
            u_max=(t["HW_V_MAX"], t["HW_P_MAX"], t["HW_Q_MAX"], t["HW_R_MAX"]),
        )

    def _multirotor(self, vehicle: _Vehicle) -> MultirotorParams:
        t = vehicle.table
        return MultirotorParams(
            time_constant_s=t["HW_MR_TAU"],
            max_horizontal_speed_mps=t["HW_MR_SPD_XY"],
            max_vertical_speed_mps=t["HW_MR_SPD_Z"],
            max_acceleration_mps2=t["HW_MR_ACC"],
            max_yaw_rate_rad_s=t["HW_MR_YAW_RATE"],
        )

    def _sensor(self, vehicle: _Vehicle) -> RangeSensorParams:
        t = vehicle.table
        return RangeSensorParams(
            sigma_m=t["HW_RNG_SIGMA"],
            interval_s=t["HW_RNG_INTVL"],
            dropout_probability=t["HW_RNG_DROP"],
            max_range_m=t["HW_RNG_MAX"] if t["HW_RNG_MAX"] > 0 else math.inf,
        )

    def begin_step(self) -> None:
        """Phase A of step k: autopilots to t, telemetry, ranges, truth."""
        world = self.world
        k, t = world.k, world.t_s
        for vehicle in self.vehicles:
            state, texts = ap.update(
                vehicle.state, vehicle.table, t_s=t, position_local_ned_m=self._local(vehicle.index)
            )
            vehicle.state = state
            self._send_texts(vehicle.index, texts)
            vehicle.setpoint_seqs.clear()
        self._send_telemetry()
        if k % max(1, round(DROP_REPORT_S / self.dt_s)) == 0:
            self._report_drops()
        self._sense(k, t)
        if self.zenoh is not None and (
            k == 0 or k % max(1, round(_EPOCH_REPEAT_S / self.dt_s)) == 0
        ):
            self.zenoh.publish_epoch(k=k, t_s=t, epoch_unix_s=self.epoch_unix_s)

    def dropped(self) -> dict[str, int]:
        """Counts of dropped input by reason (endpoint and runtime)."""
        counts = {k: v for k, v in self.endpoint.counters.items() if k.startswith("dropped")}
        counts.update({k: v for k, v in self.counters.items() if k.startswith("dropped")})
        return counts

    def _report_drops(self) -> None:
        counts = self.dropped()
        total = sum(counts.values())
        new = total - self._reported_drops
        if new <= 0:
            return
        self._reported_drops = total
        worst = max(counts, key=lambda key: counts[key]).removeprefix("dropped_")
        logger.warning("dropped %d bad messages (total %d): %s", new, total, counts)
        text = ap.StatusText(
            ap.Severity.WARNING, f"Dropped {new} bad msgs (total {total}, {worst})"
        )
        for vehicle in self.vehicles:
            self._send_texts(vehicle.index, (text,))

    def _sense(self, k: int, t: float) -> None:
        sensors = [self._sensor(v) for v in self.vehicles]
        measuring = np.array([is_measurement_step(k, self.dt_s, s.interval_s) for s in sensors])
        if measuring.any():
            n, m = self.config.vehicles, len(self.config.vessel_ids)
            noise, uniform = draw_sensor_epoch(self._sensor_rngs, n, m)
            ranges: Any
            try:
                with np.errstate(all="ignore"):  # an overflow is an inf range, left out below
                    ranges = measure(self.world, noise, uniform, sensors)
            except ValueError as exc:
                for i in np.flatnonzero(measuring):
                    self._drop(self.config.sysids[i], "dropped_range_bound",
                               f"ranges at k = {k} not measured: {exc}")  # fmt: skip
                ranges = None
            if self.zenoh is not None and ranges is not None:
                for i in np.flatnonzero(measuring):
                    self._publish_ranges(self.config.sysids[i], k, t, ranges[i])
            self._count("range_epochs")
        self._truth_due = True  # sent at the start of end_step: off the companions' busy moment

    def _publish_ranges(self, sysid: int, k: int, t: float, ranges: Any) -> None:
        """One vehicle's ranges; a range the wire cannot carry is dropped, never raised."""
        assert self.zenoh is not None
        publish_ranges_guarded(self.zenoh, self._drop, sysid, k, t, self.config.vessel_ids, ranges)

    def _emit_truth(self) -> None:
        """Truth of step k (world still at t_k): published and recorded once per step."""
        if not self._truth_due:
            return
        self._truth_due = False
        k, t = self.world.k, self.world.t_s
        attitude = self.world.attitude_rad
        if self.zenoh is not None:
            self.zenoh.publish_truth(
                k=k,
                t_s=t,
                target_ids=self.config.vessel_ids,
                target_position_ned_m=self.world.vessel_position_ned_m,
                target_velocity_ned_mps=self.world.vessel_velocity_ned_mps,
                vehicle_position_ned_m=self.world.position_ned_m,
                vehicle_attitude_rad=attitude,
            )
        if self.recorder is not None:
            self.recorder.write(truth_record(self.world, self.config))

    def end_step(self) -> None:
        """Phase B: apply every vehicle's demand over Δt (world k → k+1)."""
        self._emit_truth()
        demands = [
            ap.demand(
                v.state,
                v.table,
                position_local_ned_m=self._local(v.index),
                yaw_rad=self._yaw(v.index),
            )
            for v in self.vehicles
        ]
        previous = self.world.rotation
        self.world = step_world(
            self.world,
            self.config,
            demands_to_arrays(demands),
            limits=[self._limits(v) for v in self.vehicles],
            multirotor=[self._multirotor(v) for v in self.vehicles],
        )
        self._body_rates = body_rates_between(previous, self.world.rotation, self.dt_s)

    # ------------------------------------------------------------------ lockstep

    def _wait_companions(self) -> None:
        assert self.zenoh is not None
        deadline = self._clock() + self.options.lockstep_wait_s
        expected = set(self.config.sysids)
        while not self.stop_event.is_set() and self._clock() < deadline:
            if expected <= self.zenoh.live_sysids():
                self.zenoh.await_companions(expected)
                self._settle()
                return
            self._pump(0.02)
        live = self.zenoh.live_sysids() & expected
        self.zenoh.await_companions(live)
        logger.warning("lockstep: starting with companions %s of %s", sorted(live),
                       sorted(expected))  # fmt: skip

    def _settle(self) -> None:
        """Let Zenoh declarations spread before step 0.

        A companion's token can reach us before its peers have learnt of its subscribers; a
        step-0 message published then is routed to nobody, and lockstep would wait for it until
        a timeout (seen on a slow machine).
        """
        until = self._clock() + _LOCKSTEP_SETTLE_S
        while not self.stop_event.is_set() and self._clock() < until:
            self._pump(min(0.02, max(0.0, until - self._clock())))

    def _hold_while_alone(self, k: int, t_s: float) -> None:
        """Lockstep with every companion gone (all crashed, or their router restarting): hold
        at step k until one is live again, then publish STEP k anew (the first went to nobody).
        Stepping on alone would run the world unpaced with no one flying the vehicles."""
        assert self.zenoh is not None
        expected = set(self.config.sysids)
        if self.zenoh.live_sysids() & expected:
            return
        self._count("lockstep_holds")
        logger.warning("lockstep: no companion is live; holding at step %d until one is", k)
        while not self.stop_event.is_set() and not self.zenoh.live_sysids() & expected:
            self._pump(0.05)
        if self.stop_event.is_set():
            return
        self._settle()
        live = self.zenoh.live_sysids() & expected
        self.zenoh.await_companions(live)
        logger.warning("lockstep: companions %s are back; step %d again", sorted(live), k)
        self.zenoh.publish_step(k=k, t_s=t_s)

    def _wait_acks(self, k: int, t_s: float) -> None:
        assert self.zenoh is not None
        if self._stepped_with_companions:
            self._hold_while_alone(k, t_s)
        deadline = self._clock() + self.options.lockstep_step_timeout_s
        # sysid → (wall s, polls) when its ACK was first seen without its setpoint: the setpoint
        # is lost once the wait is over and the socket was read since (a descheduled loop
        # must not take a datagram waiting in the socket for a lost one).
        acked_at: dict[int, tuple[float, int]] = {}
        lost: set[int] = set()
        while not self.stop_event.is_set():
            live = self.zenoh.awaited_sysids() & set(self.config.sysids)
            acks = self.zenoh.acks(k)
            now = self._clock()
            missing = []
            for s in live:
                if s not in acks:
                    missing.append(s)
                elif acks[s] % 256 not in self.vehicles[s - 1].setpoint_seqs:
                    since, polls = acked_at.setdefault(s, (now, self._polls))
                    waited = now - since > self.options.lockstep_setpoint_wait_s
                    if not waited or self._polls - polls < 2:
                        missing.append(s)
                    elif s not in lost:
                        lost.add(s)
                        self._count("lockstep_setpoints_lost")  # the held setpoint stays
            if not missing:
                self._stepped_with_companions = self._stepped_with_companions or bool(live)
                self.zenoh.forget_acks_before(k + 1)
                return
            if self._clock() >= deadline:
                self._count("lockstep_timeouts")
                logger.warning("lockstep: step %d went ahead without %s", k, missing)
                self.zenoh.forget_acks_before(k + 1)
                return
            self._pump(0.005)

    def _setpoint_window(self, started: float, period_s: float) -> float:
        """Free running: take setpoints for a part of the step before integrating it.

        A real autopilot applies a setpoint when it arrives; integrating right after sending
        the telemetry would apply the companions' answer to it only one step later. Waiting
        :data:`_SETPOINT_WINDOW` of the period (the companions answer in a few ms) applies it
        within the step, and keeps the simulator's own work out of the companions' busiest
        moment. Returns the wall seconds spent waiting.
        """
        window = _SETPOINT_WINDOW * period_s
        if window < _MIN_SETPOINT_WINDOW_S:
            return 0.0  # too fast for companions to answer within the step anyway
        until = started + window
        t0 = self._clock()
        while not self.stop_event.is_set():
            remaining = until - self._clock()
            if remaining <= 0:
                break
            self._pump(min(remaining, 0.05))
        return self._clock() - t0

    def _pump(self, timeout_s: float) -> None:
        self._polls += 1
        if self.zenoh is None:
            self.endpoint.wait(timeout_s)
        else:
            self.endpoint.wait(timeout_s, also=(self.zenoh.waker.fileno(),))
            self.zenoh.waker.drain()
        self.handle(self.endpoint.poll())

    # ------------------------------------------------------------------ loop

    def done(self) -> bool:
        """The duration has been reached (phase A of the last step done)."""
        d = self.options.duration_s
        return d is not None and self.world.t_s >= d - 1e-9

    def run(self) -> int:
        """Run until the duration is reached or :attr:`stop_event` is set; returns 0."""
        lockstep = self.options.lockstep and self.zenoh is not None
        if lockstep:
            self._wait_companions()
        limiter = None if lockstep else RateLimiter(self.dt_s / self.options.speedup, self._clock)
        self._limiter = limiter
        while not self.stop_event.is_set():
            if limiter is not None:
                while not self.stop_event.is_set():
                    remaining = limiter.remaining_s()
                    if remaining <= 0:
                        break
                    self._pump(min(remaining, 0.05))
                limiter.start_step()
            self.handle(self.endpoint.poll())
            started = self._clock()
            self.begin_step()
            if self.done():
                self._emit_truth()
                break
            waited = 0.0
            if lockstep:
                assert self.zenoh is not None
                self.zenoh.publish_step(k=self.world.k, t_s=self.world.t_s)
                self._wait_acks(self.world.k, self.world.t_s)
            elif limiter is not None:
                waited = self._setpoint_window(started, limiter.period_s)
            self.end_step()
            if limiter is not None:
                limiter.end_step(waited_s=waited)
                busy = self._clock() - started - waited
                self._busy_fraction = 0.9 * self._busy_fraction + 0.1 * busy / limiter.period_s
        return 0

    @property
    def limiter(self) -> RateLimiter | None:
        """The pacing limiter (None in lockstep)."""
        return self._limiter

    def close(self) -> None:
        """Flush records, close sockets and the Zenoh session (idempotent)."""
        if self.recorder is not None:
            self.recorder.close()
        if getattr(self, "endpoint", None) is not None:
            self.endpoint.close()
        if self.zenoh is not None:
            try:
                self.zenoh.close()
            except Exception as exc:  # closing must not mask the reason we stop
                logger.warning("zenoh close: %s", exc)
            self.zenoh = None


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]
