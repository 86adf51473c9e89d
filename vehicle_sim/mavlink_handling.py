"""The simulator's MAVLink message handling: commands, mode changes, setpoints, parameters,
stream rates, missions and MAVFTP, as an ArduPilot-like autopilot answers them.

:class:`MessageHandler` acts on the messages the endpoint routed to a vehicle: commands are
answered at once (COMMAND_ACK, requested messages through :class:`~vehicle_sim.telemetry.
Telemetry`), setpoints are stored in the autopilot state and held until the next one. It writes
the autopilots' states, tables and stream schedules in the shared
:class:`~vehicle_sim.sim_state.SimState` (the step loop reads them on the same thread). Hostile
field values are dropped and counted (``dropped_invalid_fields``), never raised.
"""

from __future__ import annotations

import contextlib
import logging
import math
from typing import Any

from vehicle_sim.core import autopilot as ap
from vehicle_sim.mavlink_endpoint import Incoming, LinkId, data_stream_messages, message_name
from vehicle_sim.sim_state import SimState
from vehicle_sim.telemetry import FLAG_CUSTOM_MODE, Telemetry

__all__ = ["MessageHandler"]

logger = logging.getLogger("vehicle_sim.runtime")  # the simulator's one log name (CLI quiets it)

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
# MAVFTP: NAK opcode and error codes.
_FTP_NAK = 129
_FTP_ERR_FILE_NOT_FOUND = 10
_FTP_ERR_UNKNOWN_COMMAND = 7
_FTP_OPEN_OPS = (4, 5, 6, 11, 13)  # OpenFileRO, ReadFile... , CreateFile, OpenFileWO, ...


class MessageHandler:
    """Incoming MAVLink for every simulated autopilot.

    Parameters
    ----------
    sim : SimState
    telemetry : Telemetry
        Builds the messages a command requests (HOME_POSITION, AUTOPILOT_VERSION, …).
    """

    def __init__(self, sim: SimState, telemetry: Telemetry) -> None:
        self._sim = sim
        self._telemetry = telemetry

    def handle(self, messages: list[Incoming]) -> None:
        """Act on routed messages (commands answered at once, setpoints stored)."""
        for msg in messages:
            for i in msg.vehicles:
                try:
                    self._dispatch(msg, i)
                except (TypeError, ValueError, OverflowError) as exc:
                    # Hostile field values must never stop the simulator.
                    self._sim.count("dropped_invalid_fields")
                    logger.debug("sysid %d: %s dropped: %s", i + 1, msg.name, exc)

    def _dispatch(self, msg: Incoming, i: int) -> None:
        name, f = msg.name, msg.fields
        component = f.get("target_component")
        if component is not None and component not in (0, 1) and name != "FILE_TRANSFER_PROTOCOL":
            self._sim.count("dropped_other_component")
            return
        if name == "COMMAND_LONG":
            params = [f[f"param{j}"] for j in range(1, 8)]
            self._command(msg, i, int(f["command"]), params)
        elif name == "COMMAND_INT":
            params = [f["param1"], f["param2"], f["param3"], f["param4"], f["x"], f["y"], f["z"]]
            self._command(msg, i, int(f["command"]), params)
        elif name == "SET_MODE":
            vehicle = self._sim.vehicles[i]
            if not int(f["base_mode"]) & FLAG_CUSTOM_MODE:
                self._sim.ack(msg, i, MSG_ID_SET_MODE, ap.Result.UNSUPPORTED)
                return
            outcome = ap.set_mode(vehicle.state, int(f["custom_mode"]), t_s=self._sim.world.t_s)
            vehicle.state = outcome.state
            self._sim.send_texts(i, outcome.texts)
            self._sim.ack(msg, i, MSG_ID_SET_MODE, outcome.result)
        elif name == "SET_ATTITUDE_TARGET":
            self._setpoint_arrived(i, msg)
            vehicle = self._sim.vehicles[i]
            so = ap.accept_attitude_target(
                vehicle.state,
                vehicle.table,
                vehicle_model=self._sim.options.vehicle_model,
                type_mask=int(f["type_mask"]),
                body_rates_rad_s=(f["body_roll_rate"], f["body_pitch_rate"], f["body_yaw_rate"]),
                thrust=float(f["thrust"]),
                t_s=self._sim.world.t_s,
            )
            self._setpoint_outcome(i, so)
        elif name == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint_arrived(i, msg)
            vehicle = self._sim.vehicles[i]
            so = ap.accept_position_target(
                vehicle.state,
                vehicle_model=self._sim.options.vehicle_model,
                frame=int(f["coordinate_frame"]),
                type_mask=int(f["type_mask"]),
                velocity_mps=(f["vx"], f["vy"], f["vz"]),
                yaw_rad=float(f["yaw"]),
                yaw_rate_rad_s=float(f["yaw_rate"]),
                current_yaw_rad=self._sim.yaw(i),
                t_s=self._sim.world.t_s,
            )
            self._setpoint_outcome(i, so)
        elif name == "PARAM_REQUEST_LIST":
            for index in range(len(self._sim.vehicles[i].table)):
                self._param_value(msg, i, index)
        elif name == "PARAM_REQUEST_READ":
            index = int(f["param_index"])
            if index < 0:
                try:
                    index = ap.ParameterTable.index(_param_name(f["param_id"]))
                except KeyError:
                    self._sim.count("param_unknown")
                    return
            if 0 <= index < len(self._sim.vehicles[i].table):
                self._param_value(msg, i, index)
        elif name == "PARAM_SET":
            vehicle = self._sim.vehicles[i]
            pname = _param_name(f["param_id"])
            table, text = ap.set_parameter(vehicle.table, pname, float(f["param_value"]))
            vehicle.table = table
            if text is not None:
                self._sim.send_texts(i, (text,))
            with contextlib.suppress(KeyError):
                self._param_value(msg, i, ap.ParameterTable.index(pname))
        elif name == "REQUEST_DATA_STREAM":
            schedule = self._sim.vehicles[i].schedules[msg.link.kind]
            rate = float(f["req_message_rate"]) if int(f["start_stop"]) else 0.0
            for stream in data_stream_messages(int(f["req_stream_id"])):
                schedule.set_rate(stream, rate, t_s=self._sim.world.t_s)
        elif name == "MISSION_REQUEST_LIST":
            self._sim.endpoint.send(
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
        table = self._sim.vehicles[i].table
        spec = ap.ParameterTable.spec(index)
        self._sim.endpoint.send(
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
            self._sim.count("ftp_short")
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
        self._sim.endpoint.send(
            LinkId(i, msg.link.kind),
            "FILE_TRANSFER_PROTOCOL",
            target_network=0,
            target_system=msg.src_system,
            target_component=msg.src_component,
            payload=list(reply),
        )

    def _setpoint_arrived(self, i: int, msg: Incoming) -> None:
        self._sim.vehicles[i].setpoint_seqs.add(msg.seq)
        self._sim.count("setpoints")

    def _setpoint_outcome(self, i: int, so: ap.SetpointOutcome) -> None:
        self._sim.vehicles[i].state = so.state
        if not so.accepted:
            self._sim.count("setpoints_ignored")
        self._sim.send_texts(i, so.texts)

    def _command(self, msg: Incoming, i: int, command: int, params: list[Any]) -> None:
        vehicle = self._sim.vehicles[i]
        t = self._sim.world.t_s
        link = LinkId(i, msg.link.kind)
        outcome: ap.CommandOutcome | None = None
        if command == CMD_COMPONENT_ARM_DISARM:
            if not _finite(params[0], params[1]):
                self._sim.ack(msg, i, command, ap.Result.DENIED)
                return
            outcome = ap.arm_disarm(
                vehicle.state,
                vehicle.table,
                arm=float(params[0]) >= 0.5,
                force=abs(float(params[1]) - ap.FORCE_MAGIC) < 0.5,
                t_s=t,
            )
        elif command == CMD_DO_SET_MODE:
            if not _finite(params[0], params[1]) or not int(params[0]) & FLAG_CUSTOM_MODE:
                self._sim.ack(msg, i, command, ap.Result.DENIED)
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
                self._sim.ack(msg, i, command, ap.Result.DENIED)
                return
            stream = message_name(int(params[0]))
            schedule = vehicle.schedules[msg.link.kind]
            if stream is None or stream not in schedule.defaults_hz:
                self._sim.ack(msg, i, command, ap.Result.UNSUPPORTED)
                return
            schedule.set_interval(stream, float(params[1]), t_s=t)
            self._sim.ack(msg, i, command, ap.Result.ACCEPTED)
            return
        elif command == CMD_GET_MESSAGE_INTERVAL:
            stream = message_name(int(params[0])) if _finite(params[0]) else None
            schedule = vehicle.schedules[msg.link.kind]
            if stream is None or stream not in schedule.defaults_hz:
                self._sim.ack(msg, i, command, ap.Result.UNSUPPORTED)
                return
            self._sim.ack(msg, i, command, ap.Result.ACCEPTED)
            self._sim.endpoint.send(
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
            fields = self._telemetry.fields(i, requested) if requested else None
            if requested is None or fields is None:
                self._sim.ack(msg, i, command, ap.Result.UNSUPPORTED)
                return
            self._sim.ack(msg, i, command, ap.Result.ACCEPTED)
            self._sim.endpoint.send(link, requested, **fields)
            return
        else:
            self._sim.ack(msg, i, command, ap.Result.UNSUPPORTED)
            return
        vehicle.state = outcome.state
        self._sim.send_texts(i, outcome.texts)
        self._sim.ack(msg, i, command, outcome.result)


def _finite(*values: Any) -> bool:
    try:
        return all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError):
        return False


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]
