"""The engagement state machine (estimator.core.engagement): synthetic event sequences, a
Hypothesis property over arbitrary ones, and replays of real ArduCopter / PX4 traces
(tests/data/*.jsonl, recorded by tests/data/record_traces.py)."""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.core.engagement import (
    ARM,
    DO_SET_MODE,
    NAV_TAKEOFF,
    Action,
    CommandAck,
    EngagementConfig,
    EngagementState,
    Event,
    ExtendedSysState,
    Heartbeat,
    Identified,
    LinkStale,
    Log,
    Phase,
    PilotTookOver,
    Position,
    Reconnected,
    Refusal,
    Refused,
    SendCommand,
    SetpointSent,
    StackKind,
    StartSetpoints,
    StopSetpoints,
    TrackStart,
    TrackStop,
    boot_went_back,
    commanding,
    engagement_step,
    initial_state,
    px4_same_hold,
    target_mode,
    telemetry_events,
)

CFG = EngagementConfig(takeoff_height_m=10.0)
STABILIZE, GUIDED, LOITER, RTL, LAND = 0, 4, 5, 6, 9
STANDBY, ACTIVE, CRITICAL = 3, 4, 5


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


POSCTL, AUTO_TAKEOFF, AUTO_LOITER, OFFBOARD = (
    px4_mode(3), px4_mode(4, 2), px4_mode(4, 3), px4_mode(6),
)  # fmt: skip


@dataclass
class Machine:
    """Drives the state machine like the runtime: a clock, events, the actions collected."""

    stack: StackKind
    autostart: bool = False
    refusal: str = ""
    t: float = 0.0
    state: EngagementState = field(init=False)
    actions: list[tuple[float, Action]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.state = initial_state(autostart=self.autostart)
        self.step(
            Identified(stack=self.stack), LinkStale(stale=False), Refusal(reason=self.refusal)
        )

    def step(self, *events: Event, dt: float = 0.0) -> tuple[Action, ...]:
        self.t += dt
        self.state, out = engagement_step(self.state, events, self.t, CFG)
        self.actions.extend((self.t, a) for a in out)
        return out

    def wait(self, seconds: float, every: float = 0.05) -> list[Action]:
        out: list[Action] = []
        for _ in range(round(seconds / every)):
            out.extend(self.step(dt=every))
        return out

    def commands(self, since: float = -1.0) -> list[SendCommand]:
        return [a for t, a in self.actions if isinstance(a, SendCommand) and t >= since]

    def of(self, kind: type, since: float = -1.0) -> list[Action]:
        return [a for t, a in self.actions if isinstance(a, kind) and t >= since]


def hb(mode: int, armed: bool = False, status: int = STANDBY) -> Heartbeat:
    return Heartbeat(custom_mode=mode, armed=armed, system_status=status)


def cmds(actions: Sequence[Action]) -> list[tuple[int, tuple[float, ...]]]:
    return [(a.command, a.params) for a in actions if isinstance(a, SendCommand)]


# ---------------------------------------------------------------------------------- ArduPilot


def test_ardupilot_guided_arm_retry_takeoff_stream_then_pilot() -> None:
    m = Machine(StackKind.ARDUPILOT)
    assert m.step(hb(STABILIZE), ExtendedSysState(landed_state=1), dt=0.1) == ()  # not asked
    out = m.step(TrackStart(), dt=0.1)
    assert cmds(out) == [(DO_SET_MODE, (1, GUIDED))]
    assert m.state.phase is Phase.ENGAGING and m.state.reason == "switching to GUIDED"
    assert cmds(m.step(CommandAck(command=DO_SET_MODE, result=0), dt=0.05)) == []
    out = m.step(hb(GUIDED), dt=0.2)  # 0.2 s after the ACK: arm
    assert cmds(out) == [(ARM, (1,))]
    m.step(CommandAck(command=ARM, result=4), dt=0.05)  # refused (EKF not ready)
    assert cmds(m.wait(0.9)) == []  # retried after 1 s, not at once
    out = m.wait(0.2)
    assert cmds(out) == [(ARM, (1,))]
    assert m.state.reason == "arming refused (MAV_RESULT 4), retrying"
    m.step(CommandAck(command=ARM, result=0), dt=0.05)
    out = m.step(hb(GUIDED, armed=True, status=ACTIVE), dt=0.2)
    assert cmds(out) == [(NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 10.0))]
    m.step(CommandAck(command=NAV_TAKEOFF, result=0), ExtendedSysState(landed_state=3))
    # Climbing (landed_state TAKEOFF), even above the height margin: no stream yet.
    out = m.step(Position(relative_height_m=9.5), dt=1.0)
    assert not m.of(StartSetpoints) and m.state.reason == "climbing to 10.0 m"
    out = m.step(ExtendedSysState(landed_state=2), dt=1.0)
    assert [a for a in out if isinstance(a, StartSetpoints)] and commanding(m.state)
    m.wait(3.0)
    assert not m.commands(since=m.t - 3.0)  # streaming: no more commands
    switch = m.t + 0.05
    out = m.step(hb(LOITER, armed=True, status=ACTIVE), dt=0.05)
    assert m.state.phase is Phase.PILOT and not m.state.requested
    assert [a.reason for a in out if isinstance(a, PilotTookOver)] == ["autopilot left GUIDED"]
    assert [a for a in out if isinstance(a, StopSetpoints)]
    # The pilot hands GUIDED back: nothing until the operator says so.
    m.step(hb(GUIDED, armed=True, status=ACTIVE), dt=1.0)
    m.wait(3.0)
    assert not m.commands(since=switch) and not commanding(m.state)
    assert len(m.of(PilotTookOver)) == 1
    out = m.step(TrackStart(), dt=0.05)  # airborne in GUIDED, no takeoff of ours: stream
    assert [a for a in out if isinstance(a, StartSetpoints)] and not cmds(out)


def test_ardupilot_refused_takeoff_says_why_and_retries() -> None:
    """The copter that came down in LOITER: armed in GUIDED on the ground, IN_AIR, every takeoff
    refused. The reason says so (the operator must clear it); the takeoff is retried."""
    m = Machine(StackKind.ARDUPILOT, autostart=True)
    out = m.step(hb(GUIDED, armed=True, status=ACTIVE), Position(relative_height_m=0.3),
                 ExtendedSysState(landed_state=1), dt=0.1)  # fmt: skip
    assert cmds(out) == [(NAV_TAKEOFF, (0,) * 6 + (10.0,))]
    assert m.state.reason == "takeoff to 10.0 m"
    m.step(CommandAck(command=NAV_TAKEOFF, result=4), dt=0.05)
    assert cmds(m.wait(0.5)) == []  # retried after 1 s, not at once
    out = m.wait(0.6)
    assert cmds(out) == [(NAV_TAKEOFF, (0,) * 6 + (10.0,))]
    assert m.state.reason == "takeoff to 10.0 m refused (MAV_RESULT 4), retrying"
    m.step(ExtendedSysState(landed_state=2), CommandAck(command=NAV_TAKEOFF, result=4), dt=0.05)
    m.wait(1.2)
    assert m.state.phase is Phase.ENGAGING
    assert m.state.reason.endswith("reports IN_AIR on the ground: land or disarm it from the GCS")
    m.step(CommandAck(command=NAV_TAKEOFF, result=0), Position(relative_height_m=9.8), dt=0.1)
    m.wait(1.2)  # taken at last: it climbed, and streams
    assert commanding(m.state), m.state.reason


def test_ardupilot_relative_height_without_extended_sys_state() -> None:
    m = Machine(StackKind.HULLWATCH, autostart=True)
    out = m.step(hb(GUIDED, armed=True, status=ACTIVE), Position(relative_height_m=0.5), dt=0.1)
    assert m.state.phase is Phase.ENGAGING and cmds(out) == [(NAV_TAKEOFF, (0,) * 6 + (10.0,))]
    m.step(CommandAck(command=NAV_TAKEOFF, result=0), Position(relative_height_m=5.0), dt=0.2)
    assert not commanding(m.state)
    m.step(Position(relative_height_m=9.2), dt=1.0)
    assert commanding(m.state) and m.state.reason == "airborne in GUIDED"


def test_a_takeoff_refused_while_airborne_below_its_height_streams() -> None:
    """A companion restarted under a vehicle flying in GUIDED below the takeoff height, whose
    first decision came before its first position: the autopilot refuses the takeoff ("already
    flying"); the companion streams instead of waiting for a climb that never comes."""
    m = Machine(StackKind.HULLWATCH, autostart=True)
    out = m.step(hb(GUIDED, armed=True, status=ACTIVE), dt=0.1)  # no position yet
    assert cmds(out) == [(NAV_TAKEOFF, (0,) * 6 + (10.0,))]
    m.step(CommandAck(command=NAV_TAKEOFF, result=4), Position(relative_height_m=7.0), dt=0.2)
    m.step(Position(relative_height_m=7.0), dt=1.0)
    assert commanding(m.state) and m.state.reason == "airborne in GUIDED"
    # Control: the same takeoff accepted at 7 m is a climb still under way.
    c = Machine(StackKind.HULLWATCH, autostart=True)
    c.step(hb(GUIDED, armed=True, status=ACTIVE), dt=0.1)
    c.step(CommandAck(command=NAV_TAKEOFF, result=0), Position(relative_height_m=7.0), dt=0.2)
    c.step(Position(relative_height_m=7.0), dt=1.0)
    assert not commanding(c.state) and c.state.reason == "climbing to 10.0 m"


def test_airborne_in_guided_streams_at_once() -> None:
    m = Machine(StackKind.HULLWATCH, autostart=True)
    out = m.step(hb(GUIDED, armed=True, status=ACTIVE), Position(relative_height_m=30.0))
    assert not cmds(out) and commanding(m.state)
    assert m.of(Log)[-1] == Log(level="info", text="streaming (airborne in GUIDED)")


def test_pilot_during_engaging_is_never_fought() -> None:
    m = Machine(StackKind.ARDUPILOT)
    m.step(hb(STABILIZE), TrackStart(), dt=0.1)
    m.step(CommandAck(command=DO_SET_MODE, result=0), hb(GUIDED), dt=0.1)
    m.step(CommandAck(command=ARM, result=0), hb(GUIDED, armed=True), dt=0.5)
    switched = m.t + 0.1
    out = m.step(hb(LOITER, armed=True), dt=0.1)  # the pilot, mid-takeoff
    assert [a.reason for a in out if isinstance(a, PilotTookOver)] == [
        "autopilot left GUIDED while engaging"
    ]
    m.wait(5.0)
    assert not m.commands(since=switched)


def test_failsafe_is_named_and_not_retaken() -> None:
    m = Machine(StackKind.ARDUPILOT, autostart=True)
    m.step(hb(GUIDED, armed=True, status=ACTIVE), ExtendedSysState(landed_state=2),
           Position(relative_height_m=20.0))  # fmt: skip
    assert commanding(m.state)
    out = m.step(hb(RTL, armed=True, status=CRITICAL), dt=1.0)
    took = [a for a in out if isinstance(a, PilotTookOver)]
    assert took and took[0].reason == "autopilot left GUIDED (failsafe)" and took[0].mode == RTL
    m.step(hb(GUIDED, armed=True, status=ACTIVE), dt=1.0)
    m.wait(2.0)
    assert not m.commands() and not commanding(m.state)


def test_disarmed_while_streaming_stops() -> None:
    m = Machine(StackKind.ARDUPILOT, autostart=True)
    m.step(hb(GUIDED, armed=True), Position(relative_height_m=20.0))
    out = m.step(hb(GUIDED, armed=False), dt=1.0)
    assert [a.reason for a in out if isinstance(a, PilotTookOver)] == ["vehicle disarmed"]


def test_no_command_while_stale_or_not_ready() -> None:
    m = Machine(StackKind.ARDUPILOT)
    m.step(hb(STABILIZE, status=1), TrackStart())  # MAV_STATE_BOOT
    m.wait(2.0)
    assert not m.commands() and "MAV_STATE_BOOT" in m.state.reason
    m.step(LinkStale(stale=True), hb(STABILIZE, status=STANDBY))
    m.wait(2.0)
    assert not m.commands()
    out = m.step(LinkStale(stale=False), dt=0.05)
    assert cmds(out) == [(DO_SET_MODE, (1, GUIDED))]


def test_track_stop_holds_and_track_start_resumes() -> None:
    m = Machine(StackKind.HULLWATCH, autostart=True)
    m.step(hb(GUIDED, armed=True), Position(relative_height_m=20.0))
    out = m.step(TrackStop(), dt=0.1)
    assert m.state.phase is Phase.HOLD and [a for a in out if isinstance(a, StopSetpoints)]
    assert not m.state.requested
    m.step(TrackStart(), dt=0.1)
    assert commanding(m.state)


def test_track_stop_after_the_pilot_leaves_the_vehicle_to_the_pilot() -> None:
    m = Machine(StackKind.HULLWATCH, autostart=True)
    m.step(hb(GUIDED, armed=True), Position(relative_height_m=20.0))
    m.step(hb(LOITER, armed=True), dt=0.5)
    m.step(TrackStop(), dt=0.5)
    assert m.state.phase is Phase.PILOT


# ---------------------------------------------------------------------------------- refusals


def test_refusal_logged_once_per_reason_and_final_clears_the_request() -> None:
    m = Machine(StackKind.ARDUPILOT, autostart=True, refusal="no Unix time")
    m.step(Refusal(reason="no Unix time"), hb(GUIDED, armed=True), dt=0.05)
    m.wait(2.0)
    assert [a.reason for _, a in m.actions if isinstance(a, Refused)] == ["no Unix time"]
    warnings = [a for _, a in m.actions if isinstance(a, Log) and a.level == "warning"]
    assert [w.text for w in warnings] == ["not engaging: no Unix time"]
    assert m.state.phase is Phase.IDLE and m.state.reason == "no Unix time"
    assert not m.commands() and m.state.requested
    m.step(Refusal(reason="profile rates needs the Hullwatch simulator", final=True), dt=0.05)
    assert not m.state.requested and m.state.phase is Phase.IDLE
    m.step(Refusal(reason=""), dt=0.05)
    m.wait(1.0)
    assert m.state.phase is Phase.IDLE and not m.commands()


def test_refused_then_accepted_engages_with_autostart() -> None:
    m = Machine(StackKind.ARDUPILOT, autostart=True, refusal="no Unix time")
    m.step(hb(STABILIZE))
    m.step(Refusal(reason=""), dt=0.1)
    assert m.state.phase is Phase.ENGAGING and m.state.reason == "switching to GUIDED"


# ---------------------------------------------------------------------------------- reconnects


def test_reconnect_returns_to_idle_even_with_autostart() -> None:
    m = Machine(StackKind.ARDUPILOT, autostart=True)
    m.step(hb(GUIDED, armed=True), Position(relative_height_m=20.0))
    assert commanding(m.state)
    out = m.step(Reconnected(reason="autopilot rebooted"), dt=1.0)
    assert [a for a in out if isinstance(a, StopSetpoints)]
    assert m.state.phase is Phase.IDLE and not m.state.requested and m.state.stack is None
    since = m.t
    m.step(Identified(stack=StackKind.ARDUPILOT), hb(STABILIZE), dt=0.5)
    m.wait(3.0)
    assert not m.commands(since=since) and m.state.phase is Phase.IDLE
    out = m.step(TrackStart(), dt=0.05)
    assert cmds(out) == [(DO_SET_MODE, (1, GUIDED))]


def test_boot_went_back() -> None:
    assert not boot_went_back(None, 5)
    assert not boot_went_back(10_000, 9_500)  # reordered datagrams
    assert boot_went_back(10_000, 200)
    assert not boot_went_back((1 << 32) - 100, 50)  # uint32 wrap after 49.7 days


# ---------------------------------------------------------------------------------- PX4


def _px4_to_stream(m: Machine) -> None:
    m.step(hb(AUTO_LOITER), Position(relative_height_m=0.0, home_amsl_m=32.3),
           ExtendedSysState(landed_state=1), TrackStart(), dt=0.1)  # fmt: skip
    assert cmds(m.of(SendCommand)) == [(ARM, (1,))]
    m.step(CommandAck(command=ARM, result=0), dt=0.05)
    out = m.step(hb(AUTO_LOITER, armed=True), dt=0.2)
    (takeoff,) = [a for a in out if isinstance(a, SendCommand)]
    assert takeoff.command == NAV_TAKEOFF and takeoff.params[6] == pytest.approx(42.3)
    assert all(math.isnan(p) for p in takeoff.params[3:6])
    m.step(CommandAck(command=NAV_TAKEOFF, result=0), hb(AUTO_TAKEOFF, armed=True),
           ExtendedSysState(landed_state=3), Position(relative_height_m=3.0), dt=0.2)  # fmt: skip
    m.step(hb(AUTO_LOITER, armed=True), ExtendedSysState(landed_state=2),
           Position(relative_height_m=9.8), dt=3.0)  # fmt: skip
    m.wait(1.0)
    assert commanding(m.state) and m.state.px4_waiting, m.state
    assert not m.of(PilotTookOver)  # AUTO.TAKEOFF → AUTO.LOITER is PX4's, not a pilot


def test_px4_offboard_asked_only_after_setpoints_for_1_2_s_then_pilot() -> None:
    m = Machine(StackKind.PX4)
    _px4_to_stream(m)
    offboard = [(DO_SET_MODE, (1, 6, 0))]
    assert not [c for c in cmds(m.of(SendCommand)) if c[0] == DO_SET_MODE]
    first = m.t + 0.1
    out: Sequence[Action] = ()
    while not cmds(out):  # setpoints at 10 Hz until OFFBOARD is asked for
        out = m.step(SetpointSent(), dt=0.1)
    assert cmds(out) == offboard and 1.2 - 1e-9 <= m.t - first < 1.3
    m.step(CommandAck(command=DO_SET_MODE, result=1), dt=0.05)  # TEMPORARILY_REJECTED
    assert m.state.reason.startswith("airborne")
    retry = m.wait(1.0)
    assert cmds(retry) == offboard
    m.step(CommandAck(command=DO_SET_MODE, result=0), hb(OFFBOARD, armed=True), dt=0.05)
    assert m.state.reason == "in OFFBOARD" and not m.state.px4_waiting
    m.wait(2.0)
    out = m.step(hb(POSCTL, armed=True), dt=0.05)
    assert [a.reason for a in out if isinstance(a, PilotTookOver)] == ["autopilot left OFFBOARD"]
    m.wait(3.0)
    m.step(hb(OFFBOARD, armed=True), dt=0.5)  # whatever mode it is handed back in
    m.wait(3.0)
    assert len(m.of(PilotTookOver)) == 1 and not commanding(m.state)
    assert not [c for c in m.commands(since=m.t - 7.0)]


def test_px4_pilot_before_offboard() -> None:
    m = Machine(StackKind.PX4)
    _px4_to_stream(m)
    m.step(SetpointSent(), dt=0.1)
    out = m.step(hb(POSCTL, armed=True), dt=0.5)
    assert [a.reason for a in out if isinstance(a, PilotTookOver)] == [
        "the pilot chose another mode before OFFBOARD"
    ]
    m.wait(3.0)
    assert not [c for c in cmds(m.of(SendCommand)) if c[0] == DO_SET_MODE]


def test_px4_waits_for_a_global_position_before_arming() -> None:
    m = Machine(StackKind.PX4, autostart=True)
    m.step(hb(AUTO_LOITER), dt=0.1)
    m.wait(2.0)
    assert not m.commands() and "global position" in m.state.reason
    out = m.step(Position(relative_height_m=0.0, home_amsl_m=500.0), dt=0.1)
    assert cmds(out) == [(ARM, (1,))]


LAT0, LON0 = -35.363262, 149.165237
_M_PER_DEG_LAT = 110_941.0  # near LAT0: only used to move a position by about a metre


def at(north_m: float, height_m: float = 0.0, home_amsl_m: float | None = 500.0) -> Position:
    return Position(relative_height_m=height_m, home_amsl_m=home_amsl_m,
                    lat_deg=LAT0 + north_m / _M_PER_DEG_LAT, lon_deg=LON0)  # fmt: skip


@pytest.mark.parametrize("stack", [StackKind.PX4, StackKind.ARDUPILOT])
def test_arming_waits_until_the_position_estimate_has_settled(stack: StackKind) -> None:
    """A PX4 armed while its EKF still converges (the position creeping on the ground) may never
    leave the ground: no ARM until the position has held within 0.5 m for 2 s."""
    mode = AUTO_LOITER if stack is StackKind.PX4 else GUIDED
    m = Machine(stack, autostart=True)
    m.step(hb(mode), ExtendedSysState(landed_state=1), at(0.0), dt=0.1)
    for i in range(50):  # 5 s creeping at 1 m/s
        m.step(at(0.1 * (i + 1)), dt=0.1)
    assert not [c for c in m.commands() if c.command == ARM]
    assert m.state.reason.startswith("waiting for the position estimate to settle"), m.state
    still = m.t
    while not [c for c in m.commands() if c.command == ARM]:
        m.step(at(5.0 + 0.01 * math.sin(m.t)), dt=0.1)  # holding still (centimetre noise)
        assert m.t < still + 5.0, m.state.reason
    assert CFG.settle_s <= m.t - still <= CFG.settle_s + 0.3
    # Control: a vehicle still from the start arms as soon as settle_s has passed.
    c = Machine(stack, autostart=True)
    c.step(hb(mode), ExtendedSysState(landed_state=1), at(0.0), dt=0.1)
    c.wait(CFG.settle_s + 0.2)
    assert [a for a in c.commands() if a.command == ARM]


def test_no_position_fix_is_not_settled() -> None:
    """ArduPilot's GLOBAL_POSITION_INT says lat = lon = 0 until its EKF has an origin; a NaN is a
    broken packet: neither lets the machine arm."""
    fields = {"relative_alt": 0, "alt": 584_000, "lat": 0, "lon": 0}
    (zero,) = telemetry_events("GLOBAL_POSITION_INT", fields)
    m = Machine(StackKind.ARDUPILOT, autostart=True)
    m.step(hb(GUIDED), ExtendedSysState(landed_state=1), zero, dt=0.1)
    for _ in range(50):
        m.step(zero, dt=0.1)
    for _ in range(30):
        m.step(Position(relative_height_m=0.0, lat_deg=math.nan, lon_deg=LON0), dt=0.1)
    assert not [c for c in m.commands() if c.command == ARM], m.state.reason
    (fixed,) = telemetry_events("GLOBAL_POSITION_INT", dict(fields, lat=-353632620, lon=1491652370))
    for _ in range(25):
        m.step(fixed, dt=0.1)
    assert [c for c in m.commands() if c.command == ARM]  # the control: a fix, held still


def _px4_stuck_on_the_ground(m: Machine, landed_state: int = 2) -> SendCommand:
    m.step(hb(AUTO_LOITER), ExtendedSysState(landed_state=1), at(0.0), dt=0.1)
    m.wait(CFG.settle_s + 0.2)
    m.step(CommandAck(command=ARM, result=0), dt=0.05)
    out = m.step(hb(AUTO_LOITER, armed=True), dt=0.2)
    (takeoff,) = [a for a in out if isinstance(a, SendCommand)]
    m.step(CommandAck(command=NAV_TAKEOFF, result=0), hb(AUTO_TAKEOFF, armed=True),
           ExtendedSysState(landed_state=landed_state), at(0.0, height_m=0.1), dt=0.2)  # fmt: skip
    return takeoff


@pytest.mark.parametrize("landed_state", [2, 3])  # IN_AIR (what PX4 said), TAKEOFF
def test_a_stalled_takeoff_is_said_and_sent_again(landed_state: int) -> None:
    """Real PX4 SIH once sat armed on the ground in AUTO.TAKEOFF for minutes (its land detector
    saw a takeoff, its setpoint stayed below the ground): "climbing" forever told nobody."""
    m = Machine(StackKind.PX4, autostart=True)
    takeoff = _px4_stuck_on_the_ground(m, landed_state)
    sent = m.t - 0.2
    m.wait(CFG.takeoff_stall_s - 1.0, every=0.5)
    assert [c for c in m.commands(since=sent + 0.1) if c.command == NAV_TAKEOFF] == []
    assert m.state.reason == "climbing to 10.0 m"
    m.wait(1.5, every=0.5)
    again = [c for c in m.commands(since=sent + 0.1) if c.command == NAV_TAKEOFF]
    assert len(again) == 1 and again[0].params[6] == takeoff.params[6]
    assert m.state.reason.startswith("takeoff stalled: 0.1 m up 30 s after it, sent again")
    assert [a for a in m.of(Log) if isinstance(a, Log) and a.level == "warning"
            and a.text.startswith("takeoff stalled")]  # fmt: skip
    m.step(CommandAck(command=NAV_TAKEOFF, result=0), dt=0.1)
    m.wait(CFG.takeoff_stall_s + 0.5, every=0.5)
    assert len([c for c in m.commands(since=sent + 0.1) if c.command == NAV_TAKEOFF]) == 2
    # It climbs at last: streaming as usual, and no more takeoffs.
    m.step(hb(AUTO_LOITER, armed=True), ExtendedSysState(landed_state=2), at(0.0, height_m=9.8),
           dt=0.5)  # fmt: skip
    m.wait(1.0)
    assert commanding(m.state) and m.state.px4_waiting, m.state.reason


def test_a_stalled_ardupilot_takeoff_is_sent_again() -> None:
    m = Machine(StackKind.ARDUPILOT, autostart=True)
    m.step(hb(GUIDED, armed=True, status=ACTIVE), ExtendedSysState(landed_state=1), at(0.0),
           dt=0.1)  # fmt: skip
    m.wait(CFG.settle_s)
    m.step(CommandAck(command=NAV_TAKEOFF, result=0), at(0.0, height_m=0.2), dt=0.1)
    m.wait(CFG.takeoff_stall_s + 1.0, every=0.5)
    takeoffs = [c for c in m.commands() if c.command == NAV_TAKEOFF]
    assert len(takeoffs) == 2 and takeoffs[0] == takeoffs[1], takeoffs
    assert m.state.reason.startswith("takeoff stalled: 0.2 m up"), m.state.reason


def test_a_slow_climb_is_not_a_stalled_takeoff() -> None:
    """The control: a takeoff that has left the ground, however slowly it climbs, is not sent
    again."""
    m = Machine(StackKind.PX4, autostart=True)
    _px4_stuck_on_the_ground(m)
    sent = m.t - 0.2
    for i in range(int(2 * CFG.takeoff_stall_s)):
        m.step(at(0.0, height_m=0.1 + 0.15 * i), dt=1.0)
    assert m.state.reason == "climbing to 10.0 m"
    assert [c for c in m.commands(since=sent + 0.1) if c.command == NAV_TAKEOFF] == []


def test_px4_same_hold() -> None:
    assert px4_same_hold(AUTO_TAKEOFF, AUTO_LOITER) and px4_same_hold(AUTO_LOITER, AUTO_LOITER)
    assert not px4_same_hold(AUTO_LOITER, POSCTL) and not px4_same_hold(None, POSCTL)
    assert target_mode(StackKind.PX4, OFFBOARD) and not target_mode(StackKind.PX4, GUIDED)
    assert target_mode(StackKind.ARDUPILOT, GUIDED) and not target_mode(None, GUIDED)


# ---------------------------------------------------------------------------------- property

COPTER_MODES = (STABILIZE, GUIDED, LOITER, RTL, LAND)
PX4_MODES = (POSCTL, AUTO_TAKEOFF, AUTO_LOITER, OFFBOARD, px4_mode(4, 5))


@st.composite
def scenarios(draw: st.DrawFn) -> tuple[StackKind, bool, list[tuple[float, list[Event]]]]:
    """A stack and steps of events, biased towards what a vehicle does (its own modes mostly,
    armed, airborne, accepted commands) so that sequences reach streaming and its ends."""
    stack = draw(st.sampled_from(StackKind))
    own = PX4_MODES if stack is StackKind.PX4 else COPTER_MODES
    target = OFFBOARD if stack is StackKind.PX4 else GUIDED
    modes = st.sampled_from((*own, target, target, POSCTL if target == GUIDED else GUIDED))
    benign = st.one_of(
        st.builds(ExtendedSysState, landed_state=st.sampled_from((0, 1, 2, 2, 2, 3, 4))),
        st.builds(CommandAck, command=st.sampled_from((ARM, NAV_TAKEOFF, DO_SET_MODE, 511)),
                  result=st.sampled_from((0, 0, 0, 1, 4, 5))),
        st.builds(Position, relative_height_m=st.floats(0, 30),
                  home_amsl_m=st.none() | st.floats(-10, 600)),
        st.builds(Position, relative_height_m=st.floats(9, 30)),
        st.builds(SetpointSent),
        st.builds(LinkStale, stale=st.sampled_from((False, False, False, True))),
    )  # fmt: skip
    disruptive = st.one_of(
        st.builds(TrackStart),
        st.builds(TrackStop),
        st.builds(Refusal, reason=st.sampled_from(("", "", "", "no Unix time")),
                  final=st.sampled_from((False, False, False, True))),
        st.builds(Reconnected, reason=st.just("autopilot rebooted")),
        st.builds(Identified, stack=st.sampled_from((stack, stack, stack, None, *StackKind))),
    )  # fmt: skip
    mode, armed = draw(modes), draw(st.booleans())
    steps: list[tuple[float, list[Event]]] = []
    for _ in range(draw(st.integers(1, 100))):
        batch = draw(st.lists(benign, max_size=2))
        if draw(st.integers(0, 9)) == 0:
            batch.append(draw(disruptive))
        if draw(st.integers(0, 2)) == 0:  # a HEARTBEAT, mostly the same as the last one
            if draw(st.integers(0, 7)) == 0:
                mode = draw(modes)
            if draw(st.integers(0, 11)) == 0:
                armed = not armed
            status = draw(st.sampled_from((3, 4, 4, 4, 4, 4, 5, 1)))
            heartbeat = Heartbeat(custom_mode=mode, armed=armed, system_status=status)
            batch.insert(draw(st.integers(0, len(batch))), heartbeat)
        steps.append((draw(st.sampled_from((0.0, 0.05, 0.1, 0.1, 0.1, 0.3, 1.0, 2.5))), batch))
    return stack, draw(st.booleans()), steps


@settings(max_examples=200, deadline=None)
@given(scenario=scenarios())
def test_property_never_streams_outside_its_mode_never_retakes(
    scenario: tuple[StackKind, bool, list[tuple[float, list[Event]]]],
) -> None:
    check_invariants(*scenario)


def check_invariants(
    stack: StackKind, autostart: bool, sequence: list[tuple[float, list[Event]]]
) -> None:
    """For any events: setpoints only in GUIDED/OFFBOARD (or PX4's pre-OFFBOARD window in the
    mode streaming began in) and armed; never GUIDED/OFFBOARD asked for after a pilot took over
    or after a reset unless a ``track start`` came after it; one "pilot took over" per start."""
    state = initial_state(autostart=autostart)
    start: list[Event] = [Identified(stack=stack), LinkStale(stale=False), Refusal(reason="")]
    state, _ = engagement_step(state, start, 0.0, CFG)
    t = 0.0
    mode: int | None = None  # the last HEARTBEAT's mode, as the test saw it
    stream_mode: int | None = None  # the mode streaming (re)started in
    pilot_since_start = False  # a PilotTookOver since the last TrackStart
    reset_since_start = False  # a Reconnected since the last TrackStart
    pilots_this_start = 0
    was_commanding = False
    for dt, batch in sequence:
        t += dt
        for e in batch:
            if isinstance(e, Heartbeat):
                mode = e.custom_mode
            elif isinstance(e, TrackStart):
                pilot_since_start = reset_since_start = False
                pilots_this_start = 0
            elif isinstance(e, Reconnected) or (
                isinstance(e, Identified) and e.stack is not state.stack and state.stack is not None
            ):
                reset_since_start = True
                mode = None
        before = state
        state, out = engagement_step(state, batch, t, CFG)
        for a in out:
            if isinstance(a, SendCommand):
                takes = a.command == DO_SET_MODE and a.params[1] in (4, 6)
                assert not (takes and pilot_since_start), (a, out)
                assert not reset_since_start, ("commanded after a reset", a)
            elif isinstance(a, PilotTookOver):
                pilot_since_start = True
                pilots_this_start += 1
                assert pilots_this_start == 1, out
            elif isinstance(a, StartSetpoints):
                assert not was_commanding, out
                stream_mode = mode
                was_commanding = True
            elif isinstance(a, StopSetpoints):
                assert was_commanding, out
                was_commanding = False
        assert commanding(state) == was_commanding, (before, batch, state)
        if commanding(state):
            kind = state.stack
            in_mode = target_mode(kind, mode)
            pre_offboard = (
                kind is StackKind.PX4 and state.px4_waiting and px4_same_hold(stream_mode, mode)
            )
            assert in_mode or pre_offboard, (mode, stream_mode, state)
            assert state.armed
        if state.phase is Phase.PILOT or reset_since_start:
            assert not state.requested


# ---------------------------------------------------------------------------------- real traces

DATA = Path(__file__).resolve().parents[2] / "data"
_KIND = {3: StackKind.ARDUPILOT, 12: StackKind.PX4}
NO_TIME = "no Unix time from the autopilot (SYSTEM_TIME): refusing to engage"
STALE = "autopilot link stale (no telemetry for 1 s)"


@dataclass
class Replay:
    """A recorded trace's events through the state machine, fed as the runtime feeds them."""

    lines: list[dict[str, Any]]
    config: EngagementConfig
    actions: list[tuple[float, Action]] = field(default_factory=list)
    states: list[tuple[float, EngagementState]] = field(default_factory=list)

    def inbound(self, name: str) -> list[tuple[float, dict[str, Any]]]:
        return [(ln["t"], ln["fields"]) for ln in self.lines
                if ln["dir"] == "in" and ln["name"] == name]  # fmt: skip

    def sent(self, src: str, command: int) -> list[tuple[float, dict[str, Any]]]:
        return [(ln["t"], ln["fields"]) for ln in self.lines if ln["dir"] == "out"
                and ln["src"] == src and ln["fields"].get("command") == command]  # fmt: skip

    def note(self, text: str) -> float:
        return next(ln["t"] for ln in self.lines if ln["dir"] == "note" and text in ln["text"])

    def operator(self) -> list[float]:
        return [ln["t"] for ln in self.lines if ln["dir"] == "operator"]

    def of(self, kind: type, start: float = -1.0, end: float = math.inf) -> list[Any]:
        return [(t, a) for t, a in self.actions if isinstance(a, kind) and start <= t < end]

    def phase_at(self, t: float) -> EngagementState:
        return [s for ts, s in self.states if ts <= t][-1]


def replay(path: Path) -> Replay:
    lines = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    meta = lines[0]
    assert meta["dir"] == "meta"
    r = Replay(lines, EngagementConfig(takeoff_height_m=meta["takeoff_height_m"]))
    state = initial_state()
    last_in: float | None = None
    unix_time = False
    boot_ms: int | None = None
    t_prev = 0.0

    def step(events: list[Event], t: float) -> None:
        nonlocal state
        stale = last_in is None or t - last_in > 1.0
        refusal = NO_TIME if not unix_time else (STALE if stale else "")
        events = [*events, LinkStale(stale=stale), Refusal(reason=refusal)]
        state, out = engagement_step(state, events, t, r.config)
        r.actions.extend((t, a) for a in out)
        r.states.append((t, state))

    for ln in lines[1:]:
        t = ln["t"]
        while t_prev + 0.05 < t:  # the runtime's loop ticks at least every 50 ms
            t_prev += 0.05
            step([], t_prev)
        t_prev = t
        events: list[Event] = []
        if ln["dir"] == "in":
            name, f = ln["name"], ln["fields"]
            last_in = t
            boot = f.get("time_boot_ms")
            if boot is not None:
                if boot_went_back(boot_ms, int(boot)):
                    events.append(Reconnected(reason="autopilot rebooted"))
                boot_ms = int(boot)
            if name == "HEARTBEAT":
                kind = _KIND.get(f["autopilot"])
                if kind is not None and kind is not state.stack:
                    events.append(Identified(stack=kind))
            if name == "SYSTEM_TIME" and f["time_unix_usec"] > 0:
                unix_time = True
            events.extend(telemetry_events(name, f))
        elif ln["dir"] == "operator":
            events.append(TrackStart() if ln["name"] == "track start" else TrackStop())
        elif ln["dir"] == "link":
            events.append(Reconnected(reason="MAVLink reconnected"))
            boot_ms = None
        elif ln["dir"] == "out" and ln["name"] == "SET_POSITION_TARGET_LOCAL_NED":
            if not commanding(state):
                continue
            events.append(SetpointSent())
        else:
            continue
        step(events, t)
    return r


def _texts(r: Replay, start: float, end: float) -> list[str]:
    return [f["text"] for t, f in r.inbound("STATUSTEXT") if start <= t <= end]


def _modes(r: Replay, start: float, end: float) -> list[int]:
    return [f["custom_mode"] for t, f in r.inbound("HEARTBEAT") if start <= t <= end]


def _commands(r: Replay, start: float = -1.0, end: float = math.inf) -> list[SendCommand]:
    return [a for _t, a in r.of(SendCommand, start, end)]


@pytest.fixture(scope="module")
def copter() -> Replay:
    return replay(DATA / "arducopter_trace.jsonl")


@pytest.fixture(scope="module")
def px4() -> Replay:
    return replay(DATA / "px4_trace.jsonl")


def _first(items: Sequence[tuple[float, Any]], after: float = -1.0) -> float:
    return next(t for t, _ in items if t >= after)


def test_arducopter_trace_arming_refused_until_ready_then_takeoff_and_stream(
    copter: Replay,
) -> None:
    acks = [(t, f["result"]) for t, f in copter.inbound("COMMAND_ACK") if f["command"] == ARM]
    first_ok = next(t for t, res in acks if res == 0)
    refused = [t for t, res in acks if res != 0 and t < first_ok]
    assert len(refused) >= 5, acks  # the EKF is not ready for tens of seconds
    texts = _texts(copter, 0.0, first_ok)
    assert "Arm: Need Position Estimate" in texts, texts
    assert {res for t, res in acks if t < first_ok} == {4}, acks  # MAV_RESULT_FAILED
    start = copter.operator()[0]
    arms = [t for t, a in copter.of(SendCommand, start, first_ok) if a.command == ARM]
    # No ARM before the position has settled: ArduCopter sends lat = lon = 0 until its EKF has
    # an origin, then the position, which must hold still for settle_s first.
    fixed = next(t for t, f in copter.inbound("GLOBAL_POSITION_INT") if f["lat"] or f["lon"])
    assert fixed > start and arms[0] >= fixed + CFG.settle_s, (fixed, arms[:2])
    refused_after = [t for t in refused if t > arms[0]]
    assert len(arms) >= len(refused_after), (arms, refused)  # retried about once a second
    assert all(0.9 <= b - a <= 1.2 for a, b in itertools.pairwise(arms[1:])), arms
    assert not copter.of(StartSetpoints, 0.0, first_ok)  # never streams while refused
    # GUIDED first (accepted at once, even before the EKF has a position), then arm, takeoff.
    first_cmds = _commands(copter, start, first_ok + 2.0)
    assert (first_cmds[0].command, first_cmds[0].params) == (DO_SET_MODE, (1, GUIDED))
    (takeoff,) = [a for a in _commands(copter) if a.command == NAV_TAKEOFF]
    assert takeoff.params[6] == 10.0
    t_takeoff = _first([(t, a) for t, a in copter.of(SendCommand) if a.command == NAV_TAKEOFF])
    armed_hb = _first([(t, f) for t, f in copter.inbound("HEARTBEAT") if f["base_mode"] & 128])
    assert armed_hb <= t_takeoff < armed_hb + 0.5
    # Streams once IN_AIR within 1 m of the takeoff height, not during the climb (TAKEOFF).
    t_stream = _first(copter.of(StartSetpoints))
    landed = [(t, f["landed_state"]) for t, f in copter.inbound("EXTENDED_SYS_STATE")]
    assert 3 in [s for t, s in landed if t_takeoff < t < t_stream], landed
    assert [s for t, s in landed if t <= t_stream][-1] == 2
    height = [f["relative_alt"] * 1e-3 for t, f in copter.inbound("GLOBAL_POSITION_INT")
              if t <= t_stream][-1]  # fmt: skip
    assert height >= 9.0, height


def test_arducopter_trace_pilot_then_hand_back_then_track_start(copter: Replay) -> None:
    assert [f["param2"] for _t, f in copter.sent("pilot", DO_SET_MODE)][:2] == [LOITER, GUIDED]
    t_seen = _first([(t, f) for t, f in copter.inbound("HEARTBEAT") if f["custom_mode"] == LOITER])
    second_start = copter.operator()[1]
    pilots = copter.of(PilotTookOver, 0.0, second_start)
    assert [(round(t - t_seen, 3), a.reason) for t, a in pilots] == [(0.0, "autopilot left GUIDED")]
    assert copter.of(StopSetpoints, t_seen, t_seen + 1e-6)
    # The pilot hands GUIDED back: the HEARTBEAT says so, the companion still does nothing.
    assert GUIDED in _modes(copter, t_seen + 1.0, second_start)
    assert not copter.of(SendCommand, t_seen, second_start)
    assert not copter.of(StartSetpoints, t_seen, second_start)
    assert copter.phase_at(second_start - 0.01).phase is Phase.PILOT
    # The operator's track start: airborne in GUIDED, so it streams at once, commanding nothing.
    restart = copter.of(StartSetpoints, second_start, second_start + 0.5)
    assert restart and not copter.of(SendCommand, second_start, second_start + 0.5)


def test_arducopter_trace_setpoints_withheld_the_copter_holds_in_guided(copter: Replay) -> None:
    start, end = copter.note("setpoints withheld"), copter.note("setpoints resumed")
    assert set(_modes(copter, start, end + 2.0)) == {GUIDED}  # GUID_TIMEOUT: holds, stays
    assert not copter.of(PilotTookOver, start, end + 2.0)
    assert not copter.of(SendCommand, start, end + 2.0)
    assert commanding(copter.phase_at(end + 2.0))


def test_arducopter_trace_land_then_reboot_resets_without_retaking(copter: Replay) -> None:
    (t_land, _), *_ = [x for x in copter.sent("pilot", DO_SET_MODE) if x[1]["param2"] == LAND]
    pilots = copter.of(PilotTookOver, t_land)
    assert len(pilots) == 1 and pilots[0][1].mode == LAND
    t_reboot = copter.note("reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)")
    assert not copter.of(SendCommand, t_land)
    reconnects = [ln["t"] for ln in copter.lines if ln["dir"] == "link"]
    boots = [f["time_boot_ms"] for t, f in copter.inbound("SYSTEM_TIME") if t > t_reboot]
    assert reconnects or (boots and boots[0] < 30_000), (reconnects, boots[:3])
    last = copter.states[-1][1]
    assert (
        last.phase is Phase.IDLE
        and not last.requested
        and "waiting for track start" in (last.reason)
    )
    assert len(copter.of(PilotTookOver)) == 2


def test_arducopter_trace_on_the_ground_in_air_is_not_airborne() -> None:
    """First recording: the pilot's LOITER (SITL's throttle stick low) brought the copter down;
    armed in GUIDED on the ground, ArduCopter kept reporting landed_state IN_AIR. The machine
    must not take that for airborne: no stream at 0 m, a takeoff instead (unanswered here: the
    recorder's older machine streamed), and the pilot's LAND ends it."""
    r = replay(DATA / "arducopter_landed_in_air_trace.jsonl")
    second = r.operator()[1]
    ground = [(t, f["relative_alt"] * 1e-3) for t, f in r.inbound("GLOBAL_POSITION_INT")
              if t > second]  # fmt: skip
    assert max(h for _t, h in ground) < 0.5
    landed = {f["landed_state"] for t, f in r.inbound("EXTENDED_SYS_STATE") if second < t}
    assert 2 in landed
    assert not r.of(StartSetpoints, second)
    assert [a.command for _t, a in r.of(SendCommand, second)][:1] == [NAV_TAKEOFF]
    pilots = r.of(PilotTookOver, second)
    assert [a.reason for _t, a in pilots] == ["autopilot left GUIDED while engaging"]


def _px4_main_sub(mode: int) -> tuple[int, int]:
    return (mode >> 16) & 0xFF, (mode >> 24) & 0xFF


def test_px4_trace_waits_while_uninit_arms_and_takes_off_amsl(px4: Replay) -> None:
    start = px4.operator()[0]
    heartbeats = px4.inbound("HEARTBEAT")
    ready = _first([(t, f) for t, f in heartbeats if f["system_status"] != 0])
    assert ready - start > 20.0  # PX4 SIH says MAV_STATE_UNINIT until its estimator is up
    assert not px4.of(SendCommand, start, ready)
    assert "MAV_STATE_UNINIT" in px4.phase_at(ready - 0.1).reason
    first = _commands(px4, ready)[0]
    assert (first.command, first.params) == (ARM, (1,))
    arm_acks = [f["result"] for t, f in px4.inbound("COMMAND_ACK") if f["command"] == ARM]
    assert arm_acks and set(arm_acks) == {0}, arm_acks
    (t_takeoff, takeoff), *_ = [(t, a) for t, a in px4.of(SendCommand) if a.command == NAV_TAKEOFF]
    gpi = [f for t, f in px4.inbound("GLOBAL_POSITION_INT") if t <= t_takeoff][-1]
    home_amsl = (gpi["alt"] - gpi["relative_alt"]) * 1e-3
    assert takeoff.params[6] == pytest.approx(home_amsl + 10.0, abs=1e-6)
    assert all(math.isnan(p) for p in takeoff.params[3:6])
    # PX4 flies its AUTO.TAKEOFF, then AUTO.LOITER: PX4's own hand-over, not a pilot.
    t_stream = _first(px4.of(StartSetpoints))
    modes = [_px4_main_sub(m) for m in _modes(px4, t_takeoff, t_stream)]
    assert (4, 2) in modes and modes[-1] == (4, 3), modes
    assert not px4.of(PilotTookOver, 0.0, t_stream)
    assert px4.phase_at(t_stream).reason == "airborne: streaming before OFFBOARD"


def test_px4_trace_offboard_after_1_2_s_of_setpoints(px4: Replay) -> None:
    for start in px4.operator()[:2]:
        t_stream = _first(px4.of(StartSetpoints, start))
        setpoints = [ln["t"] for ln in px4.lines if ln["dir"] == "out" and ln["t"] >= t_stream
                     and ln["name"] == "SET_POSITION_TARGET_LOCAL_NED"]  # fmt: skip
        requests = [t for t, a in px4.of(SendCommand, t_stream)
                    if a.command == DO_SET_MODE and a.params == (1, 6, 0)]  # fmt: skip
        assert requests and requests[0] - setpoints[0] >= 1.2, (requests, setpoints[:3])
        assert requests[0] - setpoints[0] < 1.5
        ack = next((t, f["result"]) for t, f in px4.inbound("COMMAND_ACK")
                   if f["command"] == DO_SET_MODE and t >= requests[0])  # fmt: skip
        assert ack[1] == 0, ack  # accepted at once: > 2 Hz setpoints for ≥ 1 s before it
        t_offboard = _first([(t, f) for t, f in px4.inbound("HEARTBEAT") if t >= ack[0]
                             and _px4_main_sub(f["custom_mode"]) == (6, 0)])  # fmt: skip
        assert px4.phase_at(t_offboard).reason == "in OFFBOARD"


def test_px4_trace_pilot_hold_then_track_start(px4: Replay) -> None:
    (t_switch, _), *_ = px4.sent("pilot", DO_SET_MODE)
    second = px4.operator()[1]
    pilots = px4.of(PilotTookOver, t_switch, second)
    assert [a.reason for _t, a in pilots] == ["autopilot left OFFBOARD"]
    assert _px4_main_sub(pilots[0][1].mode) == (4, 3)  # Hold
    assert not px4.of(SendCommand, t_switch, second)
    assert px4.phase_at(second - 0.01).phase is Phase.PILOT


def test_px4_trace_offboard_loss_failsafe_is_not_retaken(px4: Replay) -> None:
    withheld = px4.note("setpoints withheld")
    pilots = px4.of(PilotTookOver, withheld)
    assert len(pilots) == 1, pilots
    t, took = pilots[0]
    assert took.reason == "autopilot left OFFBOARD (failsafe)"  # MAV_STATE_CRITICAL
    assert _px4_main_sub(took.mode) == (3, 0)  # COM_OBL_RC_ACT 0: Position mode
    assert 0.5 < t - withheld < 4.0  # COM_OF_LOSS_T (1 s) + the next HEARTBEAT
    assert not px4.of(SendCommand, withheld)  # never asks for OFFBOARD again


def test_px4_trace_restart_resets_to_idle(px4: Replay) -> None:
    restarted = px4.note("PX4 process restarted")
    boots = [f["time_boot_ms"] for t, f in px4.inbound("LOCAL_POSITION_NED") if t > restarted]
    assert boots and boots[0] < 5_000
    last = px4.states[-1][1]
    assert last.phase is Phase.IDLE and not last.requested
    assert last.reason == "autopilot rebooted: waiting for track start"
    assert not px4.of(SendCommand, restarted)
    assert len(px4.of(PilotTookOver)) == 2
