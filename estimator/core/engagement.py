"""Engagement of one vehicle as a pure state machine.

The companion engages its vehicle — GUIDED (ArduPilot, the Hullwatch simulator) or OFFBOARD
(PX4), arm, takeoff, stream setpoints — and stops for good when a pilot (or a failsafe) takes the
vehicle. Everything here is data in, data out: :func:`engagement_step` takes the state, the
events seen since the last step and the time, and returns the next state and the actions to carry
out. The runtime feeds telemetry and operator commands in, sends the commands out, logs the log
lines and streams setpoints while :func:`commanding` says so. No I/O, no clock, no logging.

Phases (:class:`Phase`)::

    IDLE ──track start / autostart (not refused)──▶ ENGAGING ──ready──▶ STREAMING
      ▲                                               │  ▲                │
      │ reconnect / reboot (from any phase:           │  └─track start─┐  │ the vehicle leaves
      │ requested = False)                track stop  ▼                │  ▼ our mode / disarms
      └──────────────────────────────────────────── HOLD ◀─track stop─ PILOT (never re-takes)

- ArduPilot and the simulator: DO_SET_MODE GUIDED, ARM (retried while refused), NAV_TAKEOFF
  (param7 = height above home), stream once airborne within 1 m of the takeoff height (at once
  when found airborne in GUIDED without a takeoff of ours).
- PX4: ARM, NAV_TAKEOFF (param7 = home AMSL + height; PX4 flies AUTO.TAKEOFF → AUTO.LOITER),
  stream in the mode found once at the height, and ask for OFFBOARD only
  ``px4_offboard_after_s`` after the first setpoint sent (PX4 wants > 2 Hz for ≥ 1 s first).
- "Airborne" is EXTENDED_SYS_STATE.landed_state = IN_AIR where the autopilot sends it, else a
  relative height above ``airborne_height_m``.
- No ARM before the autopilot's position estimate has settled: its horizontal position within
  ``settle_radius_m`` for ``settle_s``. A PX4 armed while its EKF still converges after GPS fusion
  began believes it moves on the ground, and its takeoff can stay on the ground for good.
- A takeoff that leaves the vehicle on the ground for ``takeoff_stall_s`` is reported as stalled
  and sent again (never a disarm: a wrong height estimate must not drop a flying vehicle).
- Once the vehicle has been in the companion's mode (GUIDED, OFFBOARD, PX4's AUTO.TAKEOFF of our
  takeoff, or the mode pre-OFFBOARD streaming began in) any other mode is a pilot or a failsafe:
  one :class:`PilotTookOver`, setpoints stop, ``requested`` is cleared, and nothing is commanded
  until the operator's next ``track start`` — whatever mode the pilot hands back.
- An autopilot reconnect or reboot (:class:`Reconnected`) returns to IDLE with ``requested``
  False, even with autostart: re-engaging is the operator's decision.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from estimator.core.frames import local_radii_m

__all__ = [
    "ARM",
    "DO_SET_MODE",
    "NAV_TAKEOFF",
    "Action",
    "CommandAck",
    "EngagementConfig",
    "EngagementState",
    "Event",
    "ExtendedSysState",
    "Heartbeat",
    "Identified",
    "LinkStale",
    "Log",
    "Phase",
    "PilotTookOver",
    "Position",
    "Reconnected",
    "Refusal",
    "Refused",
    "SendCommand",
    "SetpointSent",
    "StackKind",
    "StartSetpoints",
    "StopSetpoints",
    "TrackStart",
    "TrackStop",
    "boot_went_back",
    "commanding",
    "engagement_step",
    "initial_state",
    "px4_same_hold",
    "target_mode",
    "telemetry_events",
]

# MAVLink numbers (common.xml); the core has no pymavlink.
ARM = 400  # MAV_CMD_COMPONENT_ARM_DISARM
NAV_TAKEOFF = 22
DO_SET_MODE = 176
RESULT_ACCEPTED = 0
RESULT_IN_PROGRESS = 5
COPTER_GUIDED = 4  # ArduCopter (and the simulator) custom mode
PX4_OFFBOARD_MAIN = 6  # PX4 main mode in custom_mode bits 16–23, sub mode in bits 24–31
PX4_AUTO_MAIN, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER = 4, 2, 3
LANDED_UNDEFINED, ON_GROUND, IN_AIR, TAKEOFF, LANDING = 0, 1, 2, 3, 4  # MAV_LANDED_STATE
MAV_STATE_UNINIT, MAV_STATE_BOOT, MAV_STATE_CALIBRATING = 0, 1, 2
MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY = 5, 6
_NOT_READY = {
    MAV_STATE_UNINIT: "UNINIT",
    MAV_STATE_BOOT: "BOOT",
    MAV_STATE_CALIBRATING: "CALIBRATING",
}
_BOOT_MS_WRAP = 1 << 32
_FLAG_ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED


class StackKind(enum.Enum):
    """The autopilot on the other end (the runtime maps its link's identification to this)."""

    HULLWATCH = "hullwatch"
    ARDUPILOT = "ardupilot"
    PX4 = "px4"
    UNKNOWN = "unknown"  # driven like ArduPilot (GUIDED = custom mode 4)


class Phase(enum.StrEnum):
    """Engagement phases; the values are what status and records show."""

    IDLE = "idle"
    ENGAGING = "engaging"
    STREAMING = "streaming"
    HOLD = "hold"
    PILOT = "pilot"  # the autopilot left the companion's mode: never fight the pilot


# ---------------------------------------------------------------------------------- events


@dataclass(frozen=True, slots=True, kw_only=True)
class Heartbeat:
    custom_mode: int
    armed: bool
    system_status: int


@dataclass(frozen=True, slots=True, kw_only=True)
class ExtendedSysState:
    landed_state: int


@dataclass(frozen=True, slots=True, kw_only=True)
class CommandAck:
    command: int
    result: int


@dataclass(frozen=True, slots=True, kw_only=True)
class Position:
    """GLOBAL_POSITION_INT: height above home, home's AMSL altitude (alt − relative_alt), and the
    horizontal position (degrees) whose steadiness on the ground allows arming."""

    relative_height_m: float
    home_amsl_m: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class TrackStart:
    """The operator's ``track start`` (accepted by the runtime's refusal check)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class TrackStop:
    """The operator's ``track stop``."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SetpointSent:
    """A commanding (not hold) setpoint went out."""


@dataclass(frozen=True, slots=True, kw_only=True)
class LinkStale:
    """The autopilot link's staleness (a level, fed every step)."""

    stale: bool


@dataclass(frozen=True, slots=True, kw_only=True)
class Refusal:
    """Why engaging is refused now ("" if it is not), a level fed every step; ``final``: it cannot
    change while the process runs (e.g. a profile the stack cannot fly)."""

    reason: str
    final: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class Reconnected:
    """The autopilot link was reopened, or the autopilot rebooted."""

    reason: str


@dataclass(frozen=True, slots=True, kw_only=True)
class Identified:
    stack: StackKind | None


Event = (
    Heartbeat | ExtendedSysState | CommandAck | Position | TrackStart | TrackStop | SetpointSent
    | LinkStale | Refusal | Reconnected | Identified
)  # fmt: skip


def telemetry_events(name: str, fields: Mapping[str, Any]) -> tuple[Event, ...]:
    """The engagement's events in one MAVLink message (its name and field values)."""
    if name == "HEARTBEAT":
        armed = bool(int(fields["base_mode"]) & _FLAG_ARMED)
        return (Heartbeat(custom_mode=int(fields["custom_mode"]), armed=armed,
                          system_status=int(fields["system_status"])),)  # fmt: skip
    if name == "EXTENDED_SYS_STATE":
        return (ExtendedSysState(landed_state=int(fields["landed_state"])),)
    if name == "COMMAND_ACK":
        return (CommandAck(command=int(fields["command"]), result=int(fields["result"])),)
    if name == "GLOBAL_POSITION_INT":
        relative = float(fields["relative_alt"]) * 1e-3
        home = float(fields["alt"]) * 1e-3 - relative
        lat_deg, lon_deg = float(fields["lat"]) * 1e-7, float(fields["lon"]) * 1e-7
        if lat_deg == lon_deg == 0.0:  # ArduPilot's "no position yet": not settled
            lat_deg = lon_deg = math.nan
        return (Position(relative_height_m=relative, home_amsl_m=home, lat_deg=lat_deg,
                         lon_deg=lon_deg),)  # fmt: skip
    return ()


# ---------------------------------------------------------------------------------- actions


@dataclass(frozen=True, slots=True, kw_only=True)
class SendCommand:
    """COMMAND_LONG ``command`` with ``params`` (param1…, the rest 0)."""

    command: int
    params: tuple[float, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class StartSetpoints:
    reason: str


@dataclass(frozen=True, slots=True, kw_only=True)
class StopSetpoints:
    reason: str


@dataclass(frozen=True, slots=True, kw_only=True)
class PilotTookOver:
    reason: str
    mode: int | None


@dataclass(frozen=True, slots=True, kw_only=True)
class Refused:
    """Engaging was asked for and is refused (once per distinct reason)."""

    reason: str


@dataclass(frozen=True, slots=True, kw_only=True)
class Log:
    level: Literal["info", "warning"]
    text: str


Action = SendCommand | StartSetpoints | StopSetpoints | PilotTookOver | Refused | Log


# ---------------------------------------------------------------------------------- state


@dataclass(frozen=True, slots=True, kw_only=True)
class EngagementConfig:
    """Attributes
    ----------
    takeoff_height_m : float
        NAV_TAKEOFF height above home.
    retry_s : float
        Period of a command not answered or refused.
    px4_offboard_after_s : float
        PX4: OFFBOARD is asked for this long after the first setpoint sent (PX4 wants > 2 Hz
        setpoints for ≥ 1 s, plus a margin).
    height_margin_m : float
        Streaming starts within this of the takeoff height.
    airborne_height_m : float
        Without EXTENDED_SYS_STATE: airborne above this relative height.
    settle_radius_m, settle_s : float
        ARM waits until the horizontal position has stayed within ``settle_radius_m`` for
        ``settle_s`` (the autopilot's estimate has converged).
    takeoff_stall_s : float
        A takeoff after which the vehicle is still at most ``airborne_height_m`` up this long is
        stalled: said so, and sent again, every ``takeoff_stall_s``.
    """

    takeoff_height_m: float
    retry_s: float = 1.0
    px4_offboard_after_s: float = 1.2
    height_margin_m: float = 1.0
    airborne_height_m: float = 1.0
    settle_radius_m: float = 0.5
    settle_s: float = 2.0
    takeoff_stall_s: float = 30.0


@dataclass(frozen=True, slots=True, kw_only=True)
class EngagementState:
    phase: Phase = Phase.IDLE
    reason: str = "waiting for track start"
    requested: bool = False  # the operator (or --autostart) wants the vehicle engaged
    stack: StackKind | None = None
    # The vehicle, as last heard.
    mode: int | None = None
    armed: bool = False
    system_status: int | None = None
    landed_state: int | None = None  # None: no EXTENDED_SYS_STATE from this autopilot
    relative_height_m: float = 0.0
    home_amsl_m: float | None = None
    # The horizontal position (lat, lon degrees) the vehicle has stayed within settle_radius_m
    # of since settle_since_s; None: no horizontal position heard.
    settle_anchor: tuple[float, float] | None = None
    settle_since_s: float | None = None
    link_stale: bool = True
    refusal: str = ""
    refusal_final: bool = False
    refusal_warned: str = ""
    # This engagement attempt.
    ours: int | None = None  # the mode the vehicle is in by the companion's doing
    next_try_s: float = 0.0
    pending: int | None = None  # the command waiting for its COMMAND_ACK
    results: tuple[tuple[int, int], ...] = ()  # (command, MAV_RESULT) of this attempt
    takeoff_sent_s: float | None = None
    px4_waiting: bool = False  # PX4: streaming in ``ours``, OFFBOARD not yet taken
    first_setpoint_s: float | None = None  # PX4: the first setpoint sent while waiting


def initial_state(*, autostart: bool = False) -> EngagementState:
    return EngagementState(requested=autostart)


def commanding(state: EngagementState) -> bool:
    """Setpoints are to be streamed (the runtime also needs a fresh link)."""
    return state.phase is Phase.STREAMING


def target_mode(stack: StackKind | None, mode: int | None) -> bool:
    """The vehicle is in the mode a companion commands in (GUIDED, or PX4's OFFBOARD)."""
    if mode is None or stack is None:
        return False
    if stack is StackKind.PX4:
        return (mode >> 16) & 0xFF == PX4_OFFBOARD_MAIN
    return mode == COPTER_GUIDED


def px4_same_hold(started: int | None, now: int | None) -> bool:
    """PX4 modes in which streaming before OFFBOARD may go on: the one it began in, or PX4's own
    AUTO.TAKEOFF → AUTO.LOITER hand-over (main mode in bits 16–23, sub mode in bits 24–31)."""
    if started is None or now is None or started == now:
        return started == now
    main_a, sub_a = (started >> 16) & 0xFF, (started >> 24) & 0xFF
    main_b, sub_b = (now >> 16) & 0xFF, (now >> 24) & 0xFF
    auto = {PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER}
    return main_a == main_b == PX4_AUTO_MAIN and sub_a in auto and sub_b in auto


def boot_went_back(last_ms: int | None, boot_ms: int, tolerance_ms: int = 1000) -> bool:
    """time_boot_ms went backwards by more than ``tolerance_ms`` (reordered datagrams): the
    autopilot rebooted. The uint32 wrap after 49.7 days is not a reboot."""
    if last_ms is None or boot_ms + tolerance_ms >= last_ms:
        return False
    return not (last_ms > _BOOT_MS_WRAP - 60_000 and boot_ms < 60_000)


# ---------------------------------------------------------------------------------- the step


def engagement_step(
    state: EngagementState, events: Iterable[Event], now_s: float, config: EngagementConfig
) -> tuple[EngagementState, tuple[Action, ...]]:
    """Apply ``events`` (in order) at ``now_s``, then advance on time; the new state and actions."""
    out: list[Action] = []
    for event in events:
        state = _apply(state, event, now_s, config, out)
    state = _advance(state, now_s, config, out)
    return state, tuple(out)


def _set(state: EngagementState, phase: Phase, reason: str, out: list[Action]) -> EngagementState:
    """Change phase/reason with an info line; starting/stopping setpoints on STREAMING's edges."""
    if phase is state.phase and reason == state.reason:
        return state
    out.append(Log(level="info", text=f"{phase.value} ({reason})"))
    if state.phase is Phase.STREAMING and phase is not Phase.STREAMING:
        out.append(StopSetpoints(reason=reason))
    elif phase is Phase.STREAMING and state.phase is not Phase.STREAMING:
        out.append(StartSetpoints(reason=reason))
    return dataclasses.replace(state, phase=phase, reason=reason)


def _new_attempt(state: EngagementState, reason: str, now_s: float, out: list[Action]
                 ) -> EngagementState:  # fmt: skip
    state = _set(state, Phase.ENGAGING, reason, out)
    return dataclasses.replace(
        state, ours=None, next_try_s=now_s, pending=None, results=(), takeoff_sent_s=None,
        px4_waiting=False, first_setpoint_s=None,
    )  # fmt: skip


def _apply(state: EngagementState, event: Event, now_s: float, config: EngagementConfig,
           out: list[Action]) -> EngagementState:  # fmt: skip
    replace = dataclasses.replace
    # The levels (most events) seldom change: no copy of the state then (the runtime steps at
    # every loop tick).
    if isinstance(event, LinkStale):
        return state if state.link_stale == event.stale else replace(state, link_stale=event.stale)
    if isinstance(event, Refusal):
        if state.refusal == event.reason and state.refusal_final == event.final:
            return state
        return replace(state, refusal=event.reason, refusal_final=event.final)
    if isinstance(event, Heartbeat):
        if (state.mode, state.armed, state.system_status) == (
            event.custom_mode, event.armed, event.system_status,
        ):  # fmt: skip
            return state
        changed = (state.mode, state.armed) != (event.custom_mode, event.armed)
        return replace(
            state,
            mode=event.custom_mode,
            armed=event.armed,
            system_status=event.system_status,
            next_try_s=min(state.next_try_s, now_s) if changed else state.next_try_s,
        )
    if isinstance(event, ExtendedSysState):
        landed = event.landed_state if event.landed_state != LANDED_UNDEFINED else None
        if landed == state.landed_state:
            return state
        return replace(state, landed_state=landed, next_try_s=min(state.next_try_s, now_s))
    if isinstance(event, Position):
        home = event.home_amsl_m if event.home_amsl_m is not None else state.home_amsl_m
        anchor, since = state.settle_anchor, state.settle_since_s
        if event.lat_deg is not None and event.lon_deg is not None:
            here = (event.lat_deg, event.lon_deg)
            # NaN compares false: a non-finite position counts as a move.
            if anchor is None or not _ground_distance_m(anchor, here) <= config.settle_radius_m:
                anchor, since = here, now_s
        if (
            state.relative_height_m == event.relative_height_m
            and state.home_amsl_m == home
            and anchor is state.settle_anchor
        ):
            return state
        return replace(state, relative_height_m=event.relative_height_m, home_amsl_m=home,
                       settle_anchor=anchor, settle_since_s=since)  # fmt: skip
    if isinstance(event, Identified):
        if state.stack is not None and event.stack is not state.stack:
            state = _apply(state, Reconnected(reason="autopilot identity changed"), now_s,
                           config, out)  # fmt: skip
        return replace(state, stack=event.stack)
    if isinstance(event, CommandAck):
        if event.command not in (ARM, NAV_TAKEOFF, DO_SET_MODE):
            return state  # stream requests and the like: the link's business
        results = (*((c, r) for c, r in state.results if c != event.command),
                   (event.command, event.result))  # fmt: skip
        state = replace(state, results=results)
        if state.pending == event.command and event.result != RESULT_IN_PROGRESS:
            # Answered. Accepted: what it does shows in the telemetry (a HEARTBEAT's mode or
            # armed flag, landed_state: each change wakes the machine); a mode or arming shows
            # in the next 1 Hz HEARTBEAT, so it is not sent again before that (real PX4 got a
            # second ARM 1 s after an accepted one). Refused: retried after ``retry_s``.
            next_try = state.next_try_s
            if event.result == RESULT_ACCEPTED and event.command in (ARM, DO_SET_MODE):
                next_try = max(next_try, now_s + 1.5 * config.retry_s)
            state = replace(state, pending=None, next_try_s=next_try)
        return state
    if isinstance(event, SetpointSent):
        if state.px4_waiting and state.first_setpoint_s is None and commanding(state):
            return replace(state, first_setpoint_s=now_s)
        return state
    if isinstance(event, TrackStart):
        state = replace(state, requested=True)
        if state.phase in (Phase.IDLE, Phase.HOLD, Phase.PILOT):
            state = _new_attempt(state, "track start", now_s, out)
        return state
    if isinstance(event, TrackStop):
        state = replace(state, requested=False)
        if state.phase in (Phase.ENGAGING, Phase.STREAMING):
            state = _set(state, Phase.HOLD, "track stop", out)
        return state  # in PILOT the vehicle is the pilot's: nothing to hold
    if isinstance(event, Reconnected):
        out.append(Log(level="warning", text=f"{event.reason}: engagement reset, waiting for "
                                             "track start"))  # fmt: skip
        state = _set(state, Phase.IDLE, f"{event.reason}: waiting for track start", out)
        return replace(
            state, requested=False, stack=None, mode=None, armed=False, system_status=None,
            landed_state=None, home_amsl_m=None, settle_anchor=None, settle_since_s=None,
            ours=None, pending=None, results=(),
            takeoff_sent_s=None, px4_waiting=False, first_setpoint_s=None, refusal_warned="",
        )  # fmt: skip
    raise TypeError(f"not an engagement event: {event!r}")


def _result(state: EngagementState, command: int) -> int | None:
    for c, r in state.results:
        if c == command:
            return r
    return None


def _refused(state: EngagementState, command: int) -> bool:
    r = _result(state, command)
    return r is not None and r not in (RESULT_ACCEPTED, RESULT_IN_PROGRESS)


def _airborne(state: EngagementState, config: EngagementConfig) -> bool:
    """Flying steadily: armed, above ``airborne_height_m`` and, where the autopilot sends
    EXTENDED_SYS_STATE, IN_AIR (not taking off or landing). Both, as neither is enough alone: a
    real ArduCopter that came down in LOITER and sits armed on the ground in GUIDED goes on
    reporting IN_AIR (tests/data/arducopter_landed_in_air_trace.jsonl)."""
    if not state.armed or state.relative_height_m <= config.airborne_height_m:
        return False
    return state.landed_state in (None, IN_AIR)


def _ground_distance_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Horizontal distance between two nearby (lat, lon) positions in degrees, metres."""
    meridian, prime_vertical = local_radii_m(a[0])
    north = math.radians(b[0] - a[0]) * meridian
    east = math.radians(b[1] - a[1]) * prime_vertical * math.cos(math.radians(a[0]))
    return math.hypot(north, east)


def _settling(state: EngagementState, now_s: float, config: EngagementConfig) -> str:
    """Why ARM must wait for the position estimate ("" if it need not). No horizontal position
    heard (an autopilot without GLOBAL_POSITION_INT) is not waited for."""
    since = state.settle_since_s
    if since is None or now_s - since >= config.settle_s:
        return ""
    return (f"waiting for the position estimate to settle (within {config.settle_radius_m:g} m "
            f"for {config.settle_s:g} s)")  # fmt: skip


def _stalled(state: EngagementState, now_s: float, config: EngagementConfig) -> bool:
    """Our takeoff (not refused) went out ``takeoff_stall_s`` ago, and the armed vehicle is still
    on the ground (whatever its landed_state says)."""
    sent = state.takeoff_sent_s
    return (
        sent is not None
        and state.armed
        and not _refused(state, NAV_TAKEOFF)
        and now_s - sent >= config.takeoff_stall_s
        and state.relative_height_m <= config.airborne_height_m
    )


def _resend_stalled_takeoff(
    state: EngagementState,
    params: tuple[float, ...],
    now_s: float,
    config: EngagementConfig,
    out: list[Action],
) -> EngagementState:
    why = (f"takeoff stalled: {state.relative_height_m:.1f} m up "
           f"{config.takeoff_stall_s:g} s after it, sent again")  # fmt: skip
    out.append(Log(level="warning", text=why))
    state = _command(state, NAV_TAKEOFF, params, now_s, config, out)
    return _progress(_replace_takeoff(state, now_s), why, out)


def _off_ground(state: EngagementState, config: EngagementConfig) -> bool:
    """Airborne, or taking off or landing."""
    if state.armed and state.landed_state in (TAKEOFF, LANDING):
        return True
    return _airborne(state, config)


def _left_ours(state: EngagementState) -> bool:
    ours, mode = state.ours, state.mode
    if ours is None or mode is None or mode == ours or target_mode(state.stack, mode):
        return False
    return not (state.stack is StackKind.PX4 and px4_same_hold(ours, mode))


def _pilot(state: EngagementState, reason: str, out: list[Action]) -> EngagementState:
    """Stop commanding at once and for good (never fight the pilot)."""
    if state.system_status in (MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY):
        reason += " (failsafe)"
    state = _set(state, Phase.PILOT, reason, out)
    out.append(PilotTookOver(reason=reason, mode=state.mode))
    out.append(Log(level="warning", text=f"{reason} (mode {state.mode}): stopped commanding"))
    return dataclasses.replace(state, requested=False, ours=None, pending=None,
                               px4_waiting=False, first_setpoint_s=None)  # fmt: skip


def _command(state: EngagementState, command: int, params: tuple[float, ...], now_s: float,
             config: EngagementConfig, out: list[Action]) -> EngagementState:  # fmt: skip
    out.append(SendCommand(command=command, params=params))
    return dataclasses.replace(state, pending=command, next_try_s=now_s + config.retry_s)


def _advance(state: EngagementState, now_s: float, config: EngagementConfig, out: list[Action]
             ) -> EngagementState:  # fmt: skip
    replace = dataclasses.replace
    px4 = state.stack is StackKind.PX4
    if state.phase in (Phase.ENGAGING, Phase.STREAMING, Phase.HOLD):
        if _left_ours(state):
            if state.px4_waiting:
                return _pilot(state, "the pilot chose another mode before OFFBOARD", out)
            where = ("OFFBOARD" if px4 else "GUIDED") if target_mode(state.stack, state.ours) \
                else "its takeoff"  # fmt: skip
            suffix = " while engaging" if state.phase is Phase.ENGAGING else ""
            return _pilot(state, f"autopilot left {where}{suffix}", out)
        if state.phase is Phase.STREAMING and not state.armed:
            return _pilot(state, "vehicle disarmed", out)
        if target_mode(state.stack, state.mode) and state.ours != state.mode:
            state = replace(state, ours=state.mode)
    if state.phase is Phase.IDLE and state.requested:
        if state.refusal:
            if state.refusal != state.refusal_warned:
                out.append(Refused(reason=state.refusal))
                out.append(Log(level="warning", text=f"not engaging: {state.refusal}"))
            state = replace(state, reason=state.refusal, refusal_warned=state.refusal)
            if state.refusal_final:
                state = replace(state, requested=False)
            return state
        state = _new_attempt(state, "autostart", now_s, out)
    if state.phase is Phase.STREAMING:
        if state.px4_waiting:
            if target_mode(state.stack, state.mode):
                state = replace(state, px4_waiting=False, first_setpoint_s=None)
                return _set(state, Phase.STREAMING, "in OFFBOARD", out)
            since = state.first_setpoint_s
            if (
                since is not None
                and now_s - since >= config.px4_offboard_after_s
                and (now_s >= state.next_try_s)
            ):
                state = _command(state, DO_SET_MODE, (1, PX4_OFFBOARD_MAIN, 0), now_s, config, out)
                if _refused(state, DO_SET_MODE):
                    state = replace(state, reason=f"OFFBOARD refused (MAV_RESULT "
                                    f"{_result(state, DO_SET_MODE)}), retrying")  # fmt: skip
        return state
    if state.phase is not Phase.ENGAGING:
        return state
    if now_s < state.next_try_s or state.link_stale or state.mode is None or state.stack is None:
        return state
    if state.system_status in _NOT_READY:
        return _progress(state, "waiting for the autopilot (MAV_STATE_"
                         f"{_NOT_READY[state.system_status]})", out)  # fmt: skip
    if px4:
        return _engage_px4(state, now_s, config, out)
    return _engage_copter(state, now_s, config, out)


def _progress(state: EngagementState, reason: str, out: list[Action]) -> EngagementState:
    return _set(state, state.phase, reason, out)


def _engage_copter(state: EngagementState, now_s: float, config: EngagementConfig,
                   out: list[Action]) -> EngagementState:  # fmt: skip
    height = config.takeoff_height_m
    guided = state.mode == COPTER_GUIDED
    if guided and _airborne(state, config):
        # A takeoff refused while airborne is an autopilot saying "already flying" (a companion
        # that restarted under a flying vehicle decided before its first position): stream.
        if (
            state.takeoff_sent_s is None
            or _refused(state, NAV_TAKEOFF)
            or state.relative_height_m >= height - config.height_margin_m
        ):
            return _set(state, Phase.STREAMING, "airborne in GUIDED", out)
        return _progress(state, f"climbing to {height:.1f} m", out)
    if not guided:
        state = _command(state, DO_SET_MODE, (1, COPTER_GUIDED), now_s, config, out)
        why = "switching to GUIDED"
        if _refused(state, DO_SET_MODE):
            why = f"GUIDED refused (MAV_RESULT {_result(state, DO_SET_MODE)}), retrying"
        return _progress(state, why, out)
    params = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, height)
    if _stalled(state, now_s, config):
        return _resend_stalled_takeoff(state, params, now_s, config, out)
    if _off_ground(state, config):  # taking off (or landing): let it finish
        if state.takeoff_sent_s is not None:
            return _progress(state, f"climbing to {height:.1f} m", out)
        return _progress(state, "waiting for the vehicle to take off or land", out)
    if not state.armed:
        return _arm(state, now_s, config, out)
    if state.takeoff_sent_s is None or _refused(state, NAV_TAKEOFF):
        why = _takeoff_reason(state, height)
        state = _command(state, NAV_TAKEOFF, params, now_s, config, out)
        state = _replace_takeoff(state, now_s)
        return _progress(state, why, out)
    return state


def _arm(state: EngagementState, now_s: float, config: EngagementConfig, out: list[Action]
         ) -> EngagementState:  # fmt: skip
    """ARM (retried while refused), once the position estimate has settled."""
    settling = _settling(state, now_s, config)
    if settling:
        return _progress(state, settling, out)
    why = "arming"
    if _refused(state, ARM):
        why = f"arming refused (MAV_RESULT {_result(state, ARM)}), retrying"
    state = _command(state, ARM, (1,), now_s, config, out)
    return _progress(_replace_takeoff(state, None), why, out)


def _takeoff_reason(state: EngagementState, height_m: float) -> str:
    """The engagement reason for a takeoff about to be (re)sent: says why when the last one was
    refused. An ArduCopter that came down in LOITER may sit armed on the ground reporting IN_AIR
    and refuse every takeoff ("already flying"): only the operator can clear that."""
    why = f"takeoff to {height_m:.1f} m"
    if not _refused(state, NAV_TAKEOFF):
        return why
    why += f" refused (MAV_RESULT {_result(state, NAV_TAKEOFF)}), retrying"
    if state.landed_state == IN_AIR:
        why += "; the autopilot reports IN_AIR on the ground: land or disarm it from the GCS"
    return why


def _replace_takeoff(state: EngagementState, sent_s: float | None) -> EngagementState:
    return dataclasses.replace(state, takeoff_sent_s=sent_s)


def _engage_px4(state: EngagementState, now_s: float, config: EngagementConfig,
                out: list[Action]) -> EngagementState:  # fmt: skip
    height = config.takeoff_height_m
    if target_mode(state.stack, state.mode) and state.armed:
        return _set(state, Phase.STREAMING, "in OFFBOARD", out)
    if _airborne(state, config) and state.relative_height_m >= height - config.height_margin_m:
        # PX4 accepts OFFBOARD only after setpoints have been arriving for a while: stream
        # first (the clock starts at the first setpoint sent), in the mode we found.
        state = dataclasses.replace(
            state,
            px4_waiting=True,
            first_setpoint_s=None,
            ours=state.mode,
            next_try_s=now_s + config.retry_s,
        )
        return _set(state, Phase.STREAMING, "airborne: streaming before OFFBOARD", out)
    mode = state.mode
    if (
        state.takeoff_sent_s is not None
        and mode is not None
        and (mode >> 16) & 0xFF == PX4_AUTO_MAIN
        and (mode >> 24) & 0xFF == PX4_AUTO_TAKEOFF
    ):
        state = dataclasses.replace(state, ours=mode)  # our takeoff: a pilot's switch ends it
    home = state.home_amsl_m
    if home is not None and _stalled(state, now_s, config):
        return _resend_stalled_takeoff(state, _px4_takeoff(home, height), now_s, config, out)
    if _off_ground(state, config) and (state.takeoff_sent_s is not None or state.ours is not None):
        return _climbing(state, height, out)
    if home is None:  # no takeoff without it: do not arm either
        return _progress(state, "waiting for a global position (home altitude)", out)
    params = _px4_takeoff(home, height)
    if not state.armed:
        return _arm(state, now_s, config, out)
    if state.takeoff_sent_s is None or _refused(state, NAV_TAKEOFF):
        why = _takeoff_reason(state, height)
        state = _command(state, NAV_TAKEOFF, params, now_s, config, out)
        return _progress(_replace_takeoff(state, now_s), why, out)
    return _climbing(state, height, out)


def _px4_takeoff(home_amsl_m: float, height_m: float) -> tuple[float, ...]:
    """NAV_TAKEOFF's params for PX4: here (NaN position and yaw), param7 AMSL."""
    nan = float("nan")
    return (0.0, 0.0, 0.0, nan, nan, nan, home_amsl_m + height_m)


def _climbing(state: EngagementState, height_m: float, out: list[Action]) -> EngagementState:
    if state.reason.startswith("takeoff stalled"):
        return state  # said until it climbs
    return _progress(state, f"climbing to {height_m:.1f} m", out)
