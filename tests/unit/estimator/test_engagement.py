"""The engagement state machine (estimator.core.engagement): synthetic event sequences, a
Hypothesis property over arbitrary ones, and replays of real ArduCopter / PX4 traces
(tests/data/*.jsonl, recorded by tests/data/record_traces.py)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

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


def test_ardupilot_relative_height_without_extended_sys_state() -> None:
    m = Machine(StackKind.HULLWATCH, autostart=True)
    out = m.step(hb(GUIDED, armed=True, status=ACTIVE), Position(relative_height_m=0.5), dt=0.1)
    assert m.state.phase is Phase.ENGAGING and cmds(out) == [(NAV_TAKEOFF, (0,) * 6 + (10.0,))]
    m.step(CommandAck(command=NAV_TAKEOFF, result=0), Position(relative_height_m=5.0), dt=0.2)
    assert not commanding(m.state)
    m.step(Position(relative_height_m=9.2), dt=1.0)
    assert commanding(m.state) and m.state.reason == "airborne in GUIDED"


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
