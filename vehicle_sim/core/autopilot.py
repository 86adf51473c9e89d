"""A small ArduCopter-like autopilot: modes, arming, navigation commands, setpoints, failsafe.

Pure state machine (design §4): every function takes the current :class:`AutopilotState`, the
:class:`ParameterTable` and the sim time ``t_s`` and returns a new state plus the command result
and the STATUSTEXT events to send; nothing here reads a clock or touches a socket. Positions are
in the vehicle's *local* NED frame, whose origin is its home (so home is ``[0, 0, 0]`` and the
ground is ``down = 0``).

Rules kept from ArduCopter:

- modes STABILIZE 0, GUIDED 4, LOITER 5, RTL 6, LAND 9 (custom_mode numbers);
- arming is refused until the readiness delay (``HW_READY_DELAY``) has passed (unless
  ``ARMING_CHECK`` = 0 or the command is forced) and in RTL / LAND ("mode not armable");
- an armed vehicle on the ground disarms after ``DISARM_DELAY`` s (0 disables it);
- NAV_TAKEOFF only armed, landed and in GUIDED; param7 is the height above home;
- NAV_LAND descends at ``LAND_SPEED`` and disarms on touchdown; RTL climbs to ``RTL_ALT``,
  flies home at ``WPNAV_SPEED`` and lands;
- setpoints are taken only in GUIDED, armed and flying; with no velocity/rate setpoint for
  ``GUID_TIMEOUT`` s the vehicle holds, stays in GUIDED and says so.

Result codes (MAV_RESULT): ACCEPTED; TEMPORARILY_REJECTED when retrying later can succeed
(readiness delay); DENIED for invalid arguments (NaN, out of range); FAILED when the vehicle's
state forbids it (not armed, wrong mode, in flight); UNSUPPORTED for unknown modes/commands.

The autopilot is a per-vehicle, message-driven state machine (scalar logic); the physics it
drives (:mod:`vehicle_sim.core.world`) is batched over vehicles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import IntEnum
from typing import Literal

import numpy as np

from estimator.core.types import FloatArray, as_finite

__all__ = [
    "FORCE_MAGIC",
    "PARAMETER_SPECS",
    "AutopilotState",
    "CommandOutcome",
    "Demand",
    "DemandKind",
    "Mode",
    "ParamSpec",
    "ParamType",
    "ParameterTable",
    "RatesSetpoint",
    "Result",
    "SetpointOutcome",
    "Severity",
    "StatusText",
    "VehicleModel",
    "VelocitySetpoint",
    "accept_attitude_target",
    "accept_position_target",
    "arm_disarm",
    "decode_param_value",
    "demand",
    "encode_param_value",
    "initial_state",
    "land",
    "make_parameter_table",
    "return_to_launch",
    "set_mode",
    "set_parameter",
    "takeoff",
    "update",
]

VehicleModel = Literal["unicycle", "multirotor"]

# param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces arming/disarming (ArduPilot's value).
FORCE_MAGIC = 21196.0

# SET_ATTITUDE_TARGET: bit 7 = ignore the attitude quaternion (body rates + thrust remain).
ATTITUDE_MASK_RATES_THRUST = 128
# SET_POSITION_TARGET_LOCAL_NED masks ArduPilot Copter GUIDED / PX4 OFFBOARD take as velocity.
POSITION_MASK_VELOCITY = 3527  # velocity only
POSITION_MASK_VELOCITY_YAW_RATE = 1479  # velocity + yaw rate
POSITION_MASK_VELOCITY_YAW = 2503  # velocity + yaw angle
# MAV_FRAME: LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED (velocity is the same in
# the offset variants; the body ones are rotated by yaw, as ArduPilot does).
_LOCAL_FRAMES = (1, 7)
_BODY_FRAMES = (8, 9)

# Touchdown: at or below this height above home (m) while descending to land.
_TOUCHDOWN_HEIGHT_M = 0.05
# A takeoff is complete within this distance of the target height (m).
_TAKEOFF_TOLERANCE_M = 0.1
# RTL: climb phase done within this of RTL_ALT; return phase done within this radius (m).
_RTL_ALT_TOLERANCE_M = 0.2
_RTL_RADIUS_M = 0.5
# Proportional gains (1/s) of the position loops used by RTL and of the yaw-angle setpoint.
_POSITION_GAIN_PER_S = 1.0
_YAW_GAIN_PER_S = 2.0
# STATUSTEXT text field length (MAVLink).
_STATUSTEXT_LEN = 50


class Mode(IntEnum):
    """ArduCopter custom modes supported by the simulator."""

    STABILIZE = 0
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9


class Result(IntEnum):
    """MAV_RESULT values used in COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Severity(IntEnum):
    """MAV_SEVERITY values used in STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class ParamType(IntEnum):
    """MAV_PARAM_TYPE values of the parameter table."""

    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    REAL32 = 9


class DemandKind(IntEnum):
    """What the world is asked to do with a vehicle over the next step."""

    GROUND = 0  # sit still on the ground
    RATES = 1  # unicycle input u = [v, p, q, r] (eq. 1)
    VELOCITY = 2  # NED velocity + yaw rate (autopilot navigation or velocity setpoints)


@dataclass(frozen=True, slots=True)
class StatusText:
    """One STATUSTEXT event (text cut to MAVLink's 50 characters)."""

    severity: Severity
    text: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "text", self.text[:_STATUSTEXT_LEN])


# --------------------------------------------------------------------------- parameters


_INTEGER_RANGES: dict[ParamType, tuple[int, int]] = {
    ParamType.UINT8: (0, 255),
    ParamType.INT8: (-128, 127),
    ParamType.UINT16: (0, 65535),
    ParamType.INT16: (-32768, 32767),
    ParamType.UINT32: (0, 4294967295),
    ParamType.INT32: (-2147483648, 2147483647),
}


@dataclass(frozen=True, slots=True, kw_only=True)
class ParamSpec:
    """One parameter: name (≤ 16 chars), MAVLink type, allowed range and meaning."""

    name: str
    param_type: ParamType
    minimum: float
    maximum: float
    description: str

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16 or not self.name.isascii():
            raise ValueError(f"name must be 1-16 ASCII characters, got {self.name!r}")
        if not (math.isfinite(self.minimum) and math.isfinite(self.maximum)):
            raise ValueError(f"minimum/maximum of {self.name} must be finite")
        if self.minimum > self.maximum:
            raise ValueError(f"minimum of {self.name} must be <= maximum")


def _spec(name: str, param_type: ParamType, lo: float, hi: float, text: str) -> ParamSpec:
    return ParamSpec(name=name, param_type=param_type, minimum=lo, maximum=hi, description=text)


PARAMETER_SPECS: tuple[ParamSpec, ...] = (
    _spec("MAV_SYSID", ParamType.INT16, 1, 255, "MAVLink system id (applies at restart)"),
    _spec("SYSID_MYGCS", ParamType.INT16, 1, 255, "ground station system id"),
    _spec("ARMING_CHECK", ParamType.INT32, 0, 1, "0 skips the readiness check"),
    _spec("HW_READY_DELAY", ParamType.REAL32, 0, 3600, "s after boot before arming is allowed"),
    _spec("DISARM_DELAY", ParamType.INT8, 0, 127, "s on the ground before auto-disarm; 0 off"),
    _spec("GUID_TIMEOUT", ParamType.REAL32, 0.1, 60, "s without setpoints before GUIDED holds"),
    _spec("WPNAV_SPEED", ParamType.REAL32, 10, 2000, "cm/s horizontal speed of RTL"),
    _spec("WPNAV_SPEED_UP", ParamType.REAL32, 10, 1000, "cm/s climb rate of takeoff and RTL"),
    _spec("LAND_SPEED", ParamType.INT16, 30, 200, "cm/s descent rate of LAND"),
    _spec("RTL_ALT", ParamType.INT32, 200, 300000, "cm above home RTL returns at"),
    _spec("HW_V_MIN", ParamType.REAL32, -100, 100, "m/s unicycle surge lower limit (eq. 1)"),
    _spec("HW_V_MAX", ParamType.REAL32, -100, 100, "m/s unicycle surge upper limit"),
    _spec("HW_P_MIN", ParamType.REAL32, -20, 20, "rad/s roll rate lower limit"),
    _spec("HW_P_MAX", ParamType.REAL32, -20, 20, "rad/s roll rate upper limit"),
    _spec("HW_Q_MIN", ParamType.REAL32, -20, 20, "rad/s pitch rate lower limit"),
    _spec("HW_Q_MAX", ParamType.REAL32, -20, 20, "rad/s pitch rate upper limit"),
    _spec("HW_R_MIN", ParamType.REAL32, -20, 20, "rad/s yaw rate lower limit"),
    _spec("HW_R_MAX", ParamType.REAL32, -20, 20, "rad/s yaw rate upper limit"),
    _spec("HW_MR_TAU", ParamType.REAL32, 0.01, 10, "s multirotor velocity lag"),
    _spec("HW_MR_SPD_XY", ParamType.REAL32, 0.1, 50, "m/s multirotor horizontal speed limit"),
    _spec("HW_MR_SPD_Z", ParamType.REAL32, 0.1, 20, "m/s multirotor vertical speed limit"),
    _spec("HW_MR_ACC", ParamType.REAL32, 0.1, 50, "m/s^2 multirotor acceleration limit"),
    _spec("HW_MR_YAW_RATE", ParamType.REAL32, 0.01, 10, "rad/s multirotor yaw rate limit"),
    _spec("HW_RNG_SIGMA", ParamType.REAL32, 0.001, 1000, "m range noise sigma (eq. 4)"),
    _spec("HW_RNG_INTVL", ParamType.REAL32, 0.01, 3600, "s between range measurements"),
    _spec("HW_RNG_DROP", ParamType.REAL32, 0, 0.99, "probability a range is dropped"),
    _spec("HW_RNG_MAX", ParamType.REAL32, 0, 1e7, "m maximum range; 0 = unlimited"),
)

_SPEC_INDEX: dict[str, int] = {spec.name: i for i, spec in enumerate(PARAMETER_SPECS)}


@dataclass(frozen=True, slots=True, kw_only=True)
class ParameterTable:
    """Immutable parameter values aligned with :data:`PARAMETER_SPECS`."""

    values: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.values) != len(PARAMETER_SPECS):
            raise ValueError(f"values must have {len(PARAMETER_SPECS)} entries")
        for spec, value in zip(PARAMETER_SPECS, self.values, strict=True):
            if not (math.isfinite(value) and spec.minimum <= value <= spec.maximum):
                raise ValueError(
                    f"{spec.name} must be in [{spec.minimum:g}, {spec.maximum:g}], got {value!r}"
                )

    def __len__(self) -> int:
        return len(self.values)

    def __getitem__(self, name: str) -> float:
        return self.values[_SPEC_INDEX[name]]

    @staticmethod
    def index(name: str) -> int:
        """Position of ``name`` in the table (PARAM_VALUE.param_index); KeyError if unknown."""
        return _SPEC_INDEX[name]

    @staticmethod
    def spec(index: int) -> ParamSpec:
        """The specification at ``index``."""
        return PARAMETER_SPECS[index]

    def with_value(self, name: str, value: float) -> ParameterTable:
        """A copy with one value replaced (validated)."""
        values = list(self.values)
        values[_SPEC_INDEX[name]] = float(value)
        return ParameterTable(values=tuple(values))


def make_parameter_table(
    *,
    sysid: int,
    surge_limits_mps: tuple[float, float] = (0.0, 10.0),
    rate_limits_rad_s: tuple[tuple[float, float], ...] = ((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)),
    multirotor_time_constant_s: float = 0.4,
    multirotor_max_horizontal_speed_mps: float = 10.0,
    multirotor_max_vertical_speed_mps: float = 3.0,
    multirotor_max_acceleration_mps2: float = 5.0,
    multirotor_max_yaw_rate_rad_s: float = 1.0,
    sensor_sigma_m: float = 10.0,
    sensor_interval_s: float = 2.0,
    sensor_dropout_probability: float = 0.0,
    sensor_max_range_m: float = 0.0,
    readiness_delay_s: float = 0.0,
    guid_timeout_s: float = 3.0,
    disarm_delay_s: int = 10,
) -> ParameterTable:
    """The default table of one vehicle (the model limits and sensor values come from the
    scenario; ``sensor_max_range_m`` 0 or inf means unlimited)."""
    if len(rate_limits_rad_s) != 3:
        raise ValueError("rate_limits_rad_s must have 3 (min, max) pairs")
    max_range = sensor_max_range_m if math.isfinite(sensor_max_range_m) else 0.0
    named = {
        "MAV_SYSID": float(sysid),
        "SYSID_MYGCS": 255.0,
        "ARMING_CHECK": 1.0,
        "HW_READY_DELAY": readiness_delay_s,
        "DISARM_DELAY": float(disarm_delay_s),
        "GUID_TIMEOUT": guid_timeout_s,
        "WPNAV_SPEED": 500.0,
        "WPNAV_SPEED_UP": 250.0,
        "LAND_SPEED": 50.0,
        "RTL_ALT": 1500.0,
        "HW_V_MIN": surge_limits_mps[0],
        "HW_V_MAX": surge_limits_mps[1],
        "HW_P_MIN": rate_limits_rad_s[0][0],
        "HW_P_MAX": rate_limits_rad_s[0][1],
        "HW_Q_MIN": rate_limits_rad_s[1][0],
        "HW_Q_MAX": rate_limits_rad_s[1][1],
        "HW_R_MIN": rate_limits_rad_s[2][0],
        "HW_R_MAX": rate_limits_rad_s[2][1],
        "HW_MR_TAU": multirotor_time_constant_s,
        "HW_MR_SPD_XY": multirotor_max_horizontal_speed_mps,
        "HW_MR_SPD_Z": multirotor_max_vertical_speed_mps,
        "HW_MR_ACC": multirotor_max_acceleration_mps2,
        "HW_MR_YAW_RATE": multirotor_max_yaw_rate_rad_s,
        "HW_RNG_SIGMA": sensor_sigma_m,
        "HW_RNG_INTVL": sensor_interval_s,
        "HW_RNG_DROP": sensor_dropout_probability,
        "HW_RNG_MAX": max_range,
    }
    # Stored as they read back over MAVLink (float32), so a PARAM_VALUE round trip is exact.
    values = tuple(encode_param_value(named[s.name], s.param_type) for s in PARAMETER_SPECS)
    return ParameterTable(values=values)


def encode_param_value(value: float, param_type: ParamType) -> float:
    """PARAM_VALUE.param_value with C-cast encoding (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST).

    The value is converted to float32 as a C cast ``(float)value`` would: integers keep their
    numeric value (exact up to 2²⁴), they are not bit-reinterpreted.
    """
    if param_type is not ParamType.REAL32:
        value = float(round(value))
    return float(np.float32(value))


def decode_param_value(raw: float, spec: ParamSpec) -> float | str:
    """The value a PARAM_SET asks for, or a one-line reason why it is refused.

    Integer types take the nearest integer of the float (C-cast encoding); NaN/Inf, values out of
    the type's range or out of the parameter's range are refused.
    """
    if not math.isfinite(raw):
        return f"{spec.name}: value must be finite"
    value = float(raw)
    if spec.param_type is not ParamType.REAL32:
        lo, hi = _INTEGER_RANGES[spec.param_type]
        value = float(round(value))
        if not lo <= value <= hi:
            return f"{spec.name}: out of type range"
    if not spec.minimum <= value <= spec.maximum:
        return f"{spec.name}: out of range [{spec.minimum:g},{spec.maximum:g}]"
    return encode_param_value(value, spec.param_type)


def set_parameter(
    table: ParameterTable, name: str, raw: float
) -> tuple[ParameterTable, StatusText | None]:
    """Apply a PARAM_SET; returns the (possibly unchanged) table and a STATUSTEXT if refused.

    Cross-parameter consistency is enforced: a lower limit may not exceed its upper limit.
    """
    index = _SPEC_INDEX.get(name)
    if index is None:
        return table, StatusText(Severity.WARNING, f"PARAM_SET: unknown parameter {name}")
    decoded = decode_param_value(raw, PARAMETER_SPECS[index])
    if isinstance(decoded, str):
        return table, StatusText(Severity.WARNING, f"PARAM_SET {decoded}")
    candidate = table.with_value(name, decoded)
    for lo_name, hi_name in (
        ("HW_V_MIN", "HW_V_MAX"),
        ("HW_P_MIN", "HW_P_MAX"),
        ("HW_Q_MIN", "HW_Q_MAX"),
        ("HW_R_MIN", "HW_R_MAX"),
    ):
        if candidate[lo_name] > candidate[hi_name]:
            return table, StatusText(Severity.WARNING, f"PARAM_SET {name}: {lo_name}>{hi_name}")
    return candidate, None


# --------------------------------------------------------------------------- state


@dataclass(frozen=True, slots=True, kw_only=True)
class RatesSetpoint:
    """Body rates + surge speed (Hullwatch's SET_ATTITUDE_TARGET convention), received at t_s."""

    surge_mps: float
    body_rates_rad_s: tuple[float, float, float]
    t_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class VelocitySetpoint:
    """A local-NED velocity setpoint with an optional yaw angle or yaw rate, received at t_s."""

    velocity_ned_mps: tuple[float, float, float]
    yaw_rad: float | None
    yaw_rate_rad_s: float | None
    t_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class AutopilotState:
    """State of one vehicle's autopilot.

    Attributes
    ----------
    mode : Mode
    armed : bool
    landed : bool
        On the ground (an armed vehicle on the ground counts toward DISARM_DELAY).
    landed_since_s : float
        Sim time the vehicle was last put on the ground or armed there.
    takeoff_down_m : float or None
        Local down coordinate a takeoff in progress climbs to.
    setpoint : RatesSetpoint, VelocitySetpoint or None
        The last accepted GUIDED setpoint (held between steps).
    holding : bool
        GUID_TIMEOUT failsafe active (no recent setpoint).
    rtl_phase : int
        0 climb, 1 return, 2 descend.
    last_rejection : str
        Reason of the last ignored setpoint, so each reason is said once.
    """

    mode: Mode
    armed: bool
    landed: bool
    landed_since_s: float
    takeoff_down_m: float | None = None
    setpoint: RatesSetpoint | VelocitySetpoint | None = None
    holding: bool = False
    rtl_phase: int = 0
    last_rejection: str = ""


@dataclass(frozen=True, slots=True)
class CommandOutcome:
    """Result of a command: new state, MAV_RESULT, STATUSTEXT events."""

    state: AutopilotState
    result: Result
    texts: tuple[StatusText, ...] = ()


@dataclass(frozen=True, slots=True)
class SetpointOutcome:
    """Result of a setpoint message: new state, whether it was taken, STATUSTEXT events."""

    state: AutopilotState
    accepted: bool
    texts: tuple[StatusText, ...] = ()


@dataclass(frozen=True, slots=True)
class Demand:
    """What the world applies to one vehicle over the next step (see :class:`DemandKind`)."""

    kind: DemandKind
    u: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    velocity_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rate_rad_s: float = 0.0


def initial_state(*, airborne: bool, t_s: float = 0.0) -> AutopilotState:
    """Boot state: airborne → armed and flying in GUIDED; ground → disarmed in STABILIZE."""
    if airborne:
        return AutopilotState(mode=Mode.GUIDED, armed=True, landed=False, landed_since_s=t_s)
    return AutopilotState(mode=Mode.STABILIZE, armed=False, landed=True, landed_since_s=t_s)


def _mode_name(mode: Mode) -> str:
    return mode.name


# --------------------------------------------------------------------------- commands


def arm_disarm(
    state: AutopilotState, table: ParameterTable, *, arm: bool, force: bool, t_s: float
) -> CommandOutcome:
    """MAV_CMD_COMPONENT_ARM_DISARM (param1 = 1 arm / 0 disarm, param2 = 21196 forces)."""
    if arm:
        if state.armed:
            return CommandOutcome(state, Result.ACCEPTED)
        if not force and state.mode in (Mode.RTL, Mode.LAND):
            text = StatusText(Severity.CRITICAL, f"Arm: Mode not armable ({state.mode.name})")
            return CommandOutcome(state, Result.FAILED, (text,))
        ready_at = table["HW_READY_DELAY"]
        if not force and table["ARMING_CHECK"] != 0 and t_s < ready_at:
            text = StatusText(
                Severity.CRITICAL, f"PreArm: not ready for {ready_at - t_s:.0f} s more"
            )
            return CommandOutcome(state, Result.TEMPORARILY_REJECTED, (text,))
        new = replace(
            state,
            armed=True,
            landed=True,
            landed_since_s=t_s,
            takeoff_down_m=None,
            setpoint=None,
            holding=False,
        )
        return CommandOutcome(new, Result.ACCEPTED, (StatusText(Severity.INFO, "Arming motors"),))
    if not state.armed:
        return CommandOutcome(state, Result.ACCEPTED)
    if not state.landed and not force:
        text = StatusText(Severity.CRITICAL, "Disarm: vehicle is flying")
        return CommandOutcome(state, Result.FAILED, (text,))
    return CommandOutcome(_disarmed(state, t_s), Result.ACCEPTED, (_disarm_text("command"),))


def _disarmed(state: AutopilotState, t_s: float) -> AutopilotState:
    # Forced disarm in flight drops the vehicle: the world puts it on the ground (landed).
    return replace(
        state,
        armed=False,
        landed=True,
        landed_since_s=t_s,
        takeoff_down_m=None,
        setpoint=None,
        holding=False,
        rtl_phase=0,
    )


def _disarm_text(reason: str) -> StatusText:
    return StatusText(Severity.INFO, f"Disarming motors ({reason})")


def set_mode(state: AutopilotState, custom_mode: int, *, t_s: float) -> CommandOutcome:
    """DO_SET_MODE / SET_MODE with an ArduCopter custom mode number."""
    try:
        mode = Mode(int(custom_mode))
    except ValueError:
        text = StatusText(Severity.WARNING, f"Mode change failed: unsupported mode {custom_mode}")
        return CommandOutcome(state, Result.UNSUPPORTED, (text,))
    if mode == state.mode:
        return CommandOutcome(state, Result.ACCEPTED)
    new = replace(
        state,
        mode=mode,
        takeoff_down_m=None,
        setpoint=None,
        holding=False,
        rtl_phase=0,
        last_rejection="",
    )
    return CommandOutcome(new, Result.ACCEPTED, (StatusText(Severity.INFO, f"Mode {mode.name}"),))


def takeoff(
    state: AutopilotState, table: ParameterTable, *, height_m: float, t_s: float
) -> CommandOutcome:
    """MAV_CMD_NAV_TAKEOFF: only armed, on the ground and in GUIDED; climb to ``height_m``
    above home (param7)."""
    if not math.isfinite(height_m) or height_m <= 0.0:
        text = StatusText(Severity.WARNING, "Takeoff: height must be > 0")
        return CommandOutcome(state, Result.DENIED, (text,))
    if state.mode is not Mode.GUIDED:
        text = StatusText(Severity.WARNING, f"Takeoff: not in GUIDED ({state.mode.name})")
        return CommandOutcome(state, Result.FAILED, (text,))
    if not state.armed:
        return CommandOutcome(
            state, Result.FAILED, (StatusText(Severity.WARNING, "Takeoff: not armed"),)
        )
    if not state.landed:
        text = StatusText(Severity.WARNING, "Takeoff: already flying")
        return CommandOutcome(state, Result.FAILED, (text,))
    new = replace(
        state, landed=False, takeoff_down_m=-float(height_m), setpoint=None, holding=False
    )
    return CommandOutcome(
        new, Result.ACCEPTED, (StatusText(Severity.INFO, f"Takeoff to {height_m:.1f} m"),)
    )


def land(state: AutopilotState, *, t_s: float) -> CommandOutcome:
    """MAV_CMD_NAV_LAND: switch to LAND (descend, disarm on touchdown)."""
    return set_mode(state, Mode.LAND, t_s=t_s)


def return_to_launch(state: AutopilotState, *, t_s: float) -> CommandOutcome:
    """MAV_CMD_NAV_RETURN_TO_LAUNCH: switch to RTL."""
    return set_mode(state, Mode.RTL, t_s=t_s)


# --------------------------------------------------------------------------- setpoints


def _reject(state: AutopilotState, reason: str) -> SetpointOutcome:
    """Ignore a setpoint; say why once per distinct reason."""
    if reason == state.last_rejection:
        return SetpointOutcome(state, False)
    new = replace(state, last_rejection=reason)
    return SetpointOutcome(
        new, False, (StatusText(Severity.WARNING, f"Setpoint ignored: {reason}"),)
    )


def _guided_gate(state: AutopilotState) -> str:
    """Reason a setpoint cannot be taken now, or "" if it can."""
    if state.mode is not Mode.GUIDED:
        return f"not in GUIDED ({state.mode.name})"
    if not state.armed:
        return "disarmed"
    if state.takeoff_down_m is not None:
        return "taking off"
    if state.landed:
        return "landed, take off first"
    return ""


def _take(state: AutopilotState, setpoint: RatesSetpoint | VelocitySetpoint) -> SetpointOutcome:
    texts: tuple[StatusText, ...] = ()
    if state.holding:
        texts = (StatusText(Severity.INFO, "GUIDED: setpoints resumed"),)
    new = replace(state, setpoint=setpoint, holding=False, last_rejection="")
    return SetpointOutcome(new, True, texts)


def accept_attitude_target(
    state: AutopilotState,
    table: ParameterTable,
    *,
    vehicle_model: VehicleModel,
    type_mask: int,
    body_rates_rad_s: tuple[float, float, float],
    thrust: float,
    t_s: float,
) -> SetpointOutcome:
    """SET_ATTITUDE_TARGET, type_mask 128: body rates p, q, r and ``thrust`` ∈ [0, 1] read as
    surge speed ``v = v_min + thrust (v_max − v_min)`` between HW_V_MIN/HW_V_MAX (eq. 1 input).
    Rates are saturated by the model, as eq. (1) saturates u."""
    gate = _guided_gate(state)
    if gate:
        return _reject(state, gate)
    if vehicle_model != "unicycle":
        return _reject(state, "attitude target needs unicycle")
    if type_mask != ATTITUDE_MASK_RATES_THRUST:
        return _reject(state, f"attitude type_mask {type_mask}")
    values = (*body_rates_rad_s, thrust)
    if not all(math.isfinite(v) for v in values):
        return _reject(state, "attitude target not finite")
    if not 0.0 <= thrust <= 1.0:
        return _reject(state, "thrust outside [0, 1]")
    v_min, v_max = table["HW_V_MIN"], table["HW_V_MAX"]
    setpoint = RatesSetpoint(
        surge_mps=v_min + thrust * (v_max - v_min),
        body_rates_rad_s=(
            float(body_rates_rad_s[0]),
            float(body_rates_rad_s[1]),
            float(body_rates_rad_s[2]),
        ),
        t_s=t_s,
    )
    return _take(state, setpoint)


def accept_position_target(
    state: AutopilotState,
    *,
    vehicle_model: VehicleModel,
    frame: int,
    type_mask: int,
    velocity_mps: tuple[float, float, float],
    yaw_rad: float,
    yaw_rate_rad_s: float,
    current_yaw_rad: float,
    t_s: float,
) -> SetpointOutcome:
    """SET_POSITION_TARGET_LOCAL_NED as velocity: masks 3527 (velocity), 1479 (+ yaw rate),
    2503 (+ yaw angle); frames LOCAL_NED/LOCAL_OFFSET_NED (1, 7) or BODY_NED/BODY_OFFSET_NED
    (8, 9; rotated by the current yaw, as ArduPilot does). Anything else is ignored."""
    gate = _guided_gate(state)
    if gate:
        return _reject(state, gate)
    if vehicle_model != "multirotor":
        return _reject(state, "velocity target needs multirotor")
    if type_mask not in (
        POSITION_MASK_VELOCITY,
        POSITION_MASK_VELOCITY_YAW_RATE,
        POSITION_MASK_VELOCITY_YAW,
    ):
        return _reject(state, f"position type_mask {type_mask}")
    if frame not in _LOCAL_FRAMES + _BODY_FRAMES:
        return _reject(state, f"frame {frame}")
    used = list(velocity_mps)
    if type_mask == POSITION_MASK_VELOCITY_YAW_RATE:
        used.append(yaw_rate_rad_s)
    if type_mask == POSITION_MASK_VELOCITY_YAW:
        used.append(yaw_rad)
    if not all(math.isfinite(v) for v in used):
        return _reject(state, "velocity target not finite")
    vn, ve, vd = (float(v) for v in velocity_mps)
    yaw_sp: float | None = None
    if frame in _BODY_FRAMES:
        c, s = math.cos(current_yaw_rad), math.sin(current_yaw_rad)
        vn, ve = c * vn - s * ve, s * vn + c * ve
    if type_mask == POSITION_MASK_VELOCITY_YAW:
        yaw_sp = float(yaw_rad) + (current_yaw_rad if frame in _BODY_FRAMES else 0.0)
    setpoint = VelocitySetpoint(
        velocity_ned_mps=(vn, ve, vd),
        yaw_rad=yaw_sp,
        yaw_rate_rad_s=float(yaw_rate_rad_s)
        if type_mask == POSITION_MASK_VELOCITY_YAW_RATE
        else None,
        t_s=t_s,
    )
    return _take(state, setpoint)


# --------------------------------------------------------------------------- time step


def update(
    state: AutopilotState,
    table: ParameterTable,
    *,
    t_s: float,
    position_local_ned_m: FloatArray,
) -> tuple[AutopilotState, tuple[StatusText, ...]]:
    """Advance the state machine to ``t_s`` given the vehicle's local position.

    Handles takeoff completion, touchdown (LAND / RTL disarm), the RTL phases, DISARM_DELAY and
    the GUID_TIMEOUT hold.
    """
    position = as_finite("position_local_ned_m", position_local_ned_m)
    down = float(position[2])
    texts: list[StatusText] = []
    if not state.armed:
        return state, ()
    if state.landed:
        if state.mode in (Mode.LAND, Mode.RTL):
            texts.append(_disarm_text("landed"))
            return _disarmed(state, t_s), tuple(texts)
        delay = table["DISARM_DELAY"]
        if delay > 0 and t_s - state.landed_since_s >= delay:
            texts.append(_disarm_text(f"DISARM_DELAY {delay:.0f} s"))
            return _disarmed(state, t_s), tuple(texts)
        return state, ()
    if state.takeoff_down_m is not None and down <= state.takeoff_down_m + _TAKEOFF_TOLERANCE_M:
        state = replace(state, takeoff_down_m=None)
        texts.append(StatusText(Severity.INFO, f"Takeoff complete at {-down:.1f} m"))
    if state.mode is Mode.RTL:
        rtl_down = -table["RTL_ALT"] / 100.0
        if state.rtl_phase == 0 and down <= rtl_down + _RTL_ALT_TOLERANCE_M:
            state = replace(state, rtl_phase=1)
        if state.rtl_phase == 1 and math.hypot(position[0], position[1]) <= _RTL_RADIUS_M:
            state = replace(state, rtl_phase=2)
            texts.append(StatusText(Severity.INFO, "RTL: home reached, landing"))
    descending = state.mode is Mode.LAND or (state.mode is Mode.RTL and state.rtl_phase == 2)
    if descending and down >= -_TOUCHDOWN_HEIGHT_M:
        texts.append(StatusText(Severity.INFO, "Land complete"))
        texts.append(_disarm_text("landed"))
        return _disarmed(state, t_s), tuple(texts)
    if (
        state.mode is Mode.GUIDED
        and state.setpoint is not None
        and not state.holding
        and t_s - state.setpoint.t_s > table["GUID_TIMEOUT"]
    ):
        state = replace(state, holding=True)
        texts.append(
            StatusText(
                Severity.WARNING, f"GUIDED: no setpoint for {table['GUID_TIMEOUT']:g} s, holding"
            )
        )
    return state, tuple(texts)


def _wrap(angle_rad: float) -> float:
    return math.atan2(math.sin(angle_rad), math.cos(angle_rad))


def demand(
    state: AutopilotState,
    table: ParameterTable,
    *,
    position_local_ned_m: FloatArray,
    yaw_rad: float,
) -> Demand:
    """What the vehicle does over the next step, from its mode and setpoint.

    GROUND when disarmed or landed; a held RatesSetpoint becomes the unicycle input
    ``u = [v, p, q, r]``; everything else (velocity setpoints, takeoff, LAND, RTL, holds) is a
    NED velocity with a yaw rate. Holding means zero velocity (the vehicle stops).
    """
    if not state.armed or state.landed:
        return Demand(DemandKind.GROUND)
    position = as_finite("position_local_ned_m", position_local_ned_m)
    up_mps = table["WPNAV_SPEED_UP"] / 100.0
    if state.takeoff_down_m is not None:
        error = state.takeoff_down_m - float(position[2])
        return Demand(DemandKind.VELOCITY, velocity_ned_mps=(0.0, 0.0, max(-up_mps, error)))
    if state.mode is Mode.LAND:
        return Demand(DemandKind.VELOCITY, velocity_ned_mps=(0.0, 0.0, table["LAND_SPEED"] / 100.0))
    if state.mode is Mode.RTL:
        return _rtl_demand(state, table, position)
    if state.mode is Mode.GUIDED and not state.holding:
        setpoint = state.setpoint
        if isinstance(setpoint, RatesSetpoint):
            return Demand(DemandKind.RATES, u=(setpoint.surge_mps, *setpoint.body_rates_rad_s))
        if isinstance(setpoint, VelocitySetpoint):
            yaw_rate = 0.0
            if setpoint.yaw_rate_rad_s is not None:
                yaw_rate = setpoint.yaw_rate_rad_s
            elif setpoint.yaw_rad is not None:
                yaw_rate = _YAW_GAIN_PER_S * _wrap(setpoint.yaw_rad - yaw_rad)
            return Demand(
                DemandKind.VELOCITY,
                velocity_ned_mps=setpoint.velocity_ned_mps,
                yaw_rate_rad_s=yaw_rate,
            )
    return Demand(DemandKind.VELOCITY)


def _rtl_demand(state: AutopilotState, table: ParameterTable, position: FloatArray) -> Demand:
    up_mps = table["WPNAV_SPEED_UP"] / 100.0
    if state.rtl_phase == 0:
        error = -table["RTL_ALT"] / 100.0 - float(position[2])
        return Demand(DemandKind.VELOCITY, velocity_ned_mps=(0.0, 0.0, max(-up_mps, error)))
    if state.rtl_phase == 1:
        horizontal = -position[:2]
        distance = float(np.hypot(horizontal[0], horizontal[1]))
        speed = min(table["WPNAV_SPEED"] / 100.0, _POSITION_GAIN_PER_S * distance)
        direction = horizontal / max(distance, 1e-9)
        return Demand(
            DemandKind.VELOCITY,
            velocity_ned_mps=(float(direction[0] * speed), float(direction[1] * speed), 0.0),
        )
    return Demand(DemandKind.VELOCITY, velocity_ned_mps=(0.0, 0.0, table["LAND_SPEED"] / 100.0))
