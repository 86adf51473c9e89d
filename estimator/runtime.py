"""The companion's imperative shell: one loop on fleet time.

Per filter step k (fleet time t = k·Δt; in ``--lockstep`` the simulator's STEP k):

A. the pose of step k (fleet frame) and the ranges that arrived → :func:`correct` → the own
   DEKF message and (γ, γ̇) of step k are published;
B. once every live neighbour's DEKF and γ messages of step k are in (free running: or a deadline
   inside the step has passed; late ones are dropped and counted) → :func:`fuse_predict_control`
   with the Metropolis weights of the messages present → u_k → setpoint (``rates`` or
   ``velocity``) → lockstep ACK naming the setpoint's MAVLink sequence → record line.

If fleet time jumps n > 1 steps, the missed steps get one (n−1)·Δt prediction on top of the
one already made (an n·Δt prediction from the last fused estimate), no fusion, and an overrun
is counted. Transport callbacks only fill the mailboxes; everything else happens in this loop.

The roles are mixins in :mod:`estimator.companion` (one module each: Zenoh inbox, membership,
engagement, autopilot telemetry, pacing, stepping, setpoints, records, status; their shared
state is declared in :mod:`estimator.companion.state`); this module holds the loop and the
wiring, and re-exports the names the CLI imports.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from estimator.clock import FleetClock, HostClock, RateLimiter, step_of
from estimator.companion.options import (
    ClockChoice,
    CompanionOptions,
    Engagement,
    Profile,
    ProfileChoice,
    _with_target_model,
    _with_trackers,
)
from estimator.companion.state import (
    _HOST_POSE_MAX_AGE_S,
    _LOG,
    _STEP_WINDOW,
    CompanionState,
    _Pending,
    _Pose,
)
from estimator.core.dekf import metropolis_row
from estimator.core.engagement import (
    Action,
    EngagementConfig,
    EngagementState,
    Event,
    Identified,
    LinkStale,
    Log,
    Phase,
    PilotTookOver,
    Reconnected,
    Refusal,
    SendCommand,
    SetpointSent,
    StackKind,
    StartSetpoints,
    TrackStart,
    TrackStop,
    boot_went_back,
    engagement_step,
    initial_state,
    telemetry_events,
)
from estimator.core.engagement import commanding as is_commanding
from estimator.core.fence import Geofence, cap_body_rates, cap_velocity, home_refusal
from estimator.core.fleet_time import extrapolate_position, host_step
from estimator.core.frames import GeodeticOrigin, geodetic_to_ned
from estimator.core.reference_path import phase_slots, rank_among_live
from estimator.core.rotation import (
    euler_rates,
    euler_to_rotation,
    reorthonormalize,
    rotation_to_euler,
    so3_exp,
)
from estimator.core.scenario import (
    Scenario,
    adjacency,
    initial_tracker_states,
    target_priors,
    tracker_params,
)
from estimator.core.tracker import (
    InformationMessage,
    StepDiagnostics,
    TrackerState,
    correct,
    fuse_predict_control,
    initial_tracker_state,
    predict_only,
)
from estimator.core.types import FloatArray
from estimator.jsonl import JsonlWriter
from estimator.mailbox import DropCounters, LatestMailbox, StepMailbox
from estimator.mavlink_link import LinkMessage, MavlinkLink, Stack
from estimator.peer_bus import PeerBus, Publisher, Waker
from estimator.wire import (
    ClockKind,
    ClockMessage,
    DekfMessage,
    GammaMessage,
    PoseMessage,
    RangesMessage,
    StatusMessage,
    WireError,
    check_step_window,
    decode_command,
    decode_sample,
    encode,
    encode_reply,
    key_alive,
    key_alive_all,
    key_all,
    key_clock,
    key_clock_uav,
    key_cmd,
    key_dekf,
    key_gamma,
    key_pose,
    key_ranges,
    key_status,
    sysid_from_key,
)

__all__ = ["ClockChoice", "Companion", "CompanionOptions", "Engagement", "Profile", "ProfileChoice"]

_FLAG_ARMED = 128
_STACK_KIND = {
    Stack.HULLWATCH: StackKind.HULLWATCH,
    Stack.ARDUPILOT: StackKind.ARDUPILOT,
    Stack.PX4: StackKind.PX4,
    Stack.UNKNOWN: StackKind.UNKNOWN,
}
# What the loop reads, no more: every MAVLink message parsed costs ~40 µs of the companion's CPU.
_STREAM_RATES_HZ = {
    "SYSTEM_TIME": 2.0,  # the boot→Unix offset only: it is constant while the autopilot runs
    "GPS_RAW_INT": 0.0,  # off on this link (unused; the GCS link keeps its own rate)
    "ATTITUDE": 10.0,
    "LOCAL_POSITION_NED": 10.0,
    "GLOBAL_POSITION_INT": 10.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "SYS_STATUS": 1.0,
}
# Asked of real autopilots only (the simulator has none): landed_state decides "airborne".
_AUTOPILOT_RATES_HZ = {"EXTENDED_SYS_STATE": 2.0}
_POSE_MESSAGES = ("GPS_GLOBAL_ORIGIN", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")
_MAX_RANGE_M = 100_000.0  # messages further than this from the current step are invalid ("window")
_KEEP_STEPS = 8
_EPOCH_LISTEN_S = 1.5  # "auto": listen this long for a fleet epoch before announcing our own
_EPOCH_REPEAT_S = 1.0  # "auto": the epoch in use is announced on …/clock at this period
_IDLE_TICK_S = 0.05  # longest sleep of the loop with nothing to do (timers are coarser)
_MAV_TYPE_FIXED_WING = 1  # what the Hullwatch simulator's unicycle says it is
_TAKEOFF_ABOVE_FLOOR_M = 5.0  # default takeoff height: at least this far above the fence floor
_PEER_OFFSET_WARN_STEPS = 2.0  # a peer whose messages run this many steps off: clocks disagree


class Companion(CompanionState):
    """One companion process: MAVLink link, Zenoh bus, DEKF + pursuit loop.

    Parameters
    ----------
    options : CompanionOptions
    clock : callable
        Monotonic wall clock.
    """

    def __init__(
        self, options: CompanionOptions, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.options = options
        self._clock = clock
        sc = options.scenario
        if options.target_model in ("paper", "surface"):
            sc = _with_target_model(sc, options.target_model)
        self.fleet = sc.fleet
        self.sysid = options.sysid
        self.target_ids = np.asarray([v.id for v in sc.vessels], dtype=np.int64)
        self._target_index = {int(t): j for j, t in enumerate(self.target_ids)}
        self._fence = Geofence(
            options.fence_radius_m, options.fence_min_height_m, options.fence_max_height_m
        )
        self._slot_of: tuple[tuple[int, ...], float] | None = None
        self._configure(sc)
        # "auto" is resolved when the autopilot is identified: until then, the guess for the
        # Hullwatch simulator (the only stack that answers as fast as a companion starts).
        self.profile: Profile = "velocity" if options.profile == "velocity" else "rates"
        self.stop_event = threading.Event()
        self._waker = Waker()  # Zenoh callbacks wake the loop's select (no polling latency)
        self.drops = DropCounters()
        self.dekf_box: StepMailbox[DekfMessage] = StepMailbox(_KEEP_STEPS, self.drops)
        self.gamma_box: StepMailbox[GammaMessage] = StepMailbox(_KEEP_STEPS, self.drops)
        self.poses: LatestMailbox[PoseMessage] = LatestMailbox(clock)
        self._ranges: queue.SimpleQueue[RangesMessage] = queue.SimpleQueue()
        self._steps: queue.SimpleQueue[ClockMessage] = queue.SimpleQueue()
        self._live_lock = threading.Lock()
        self._live: set[int] = set()
        self._heard: set[int] = set()  # peers that sent a DEKF message since they joined
        self._founders: frozenset[int] | None = None  # live peers at our first step
        self._cmd_lock = threading.Lock()
        self._commands: list[str] = []
        self.counters: dict[str, int] = {}
        self._eng: EngagementState = initial_state(autostart=options.autostart)
        self._eng_config = EngagementConfig(takeoff_height_m=self._takeoff_height())
        self._eng_events: list[Event] = []  # telemetry for the engagement, since its last step
        self._boot_ms: int | None = None  # the autopilot's latest time_boot_ms (reboot watch)
        self._silent = False  # the link has been silent: the next HEARTBEAT is a new boot
        self.stack: Stack | None = None
        self.fleet_clock: FleetClock | HostClock | None = None
        self.clock_source: Literal["host", "autopilot", "lockstep"] | None = None
        self._skew_warned = False
        self._peer_offset: dict[int, float] = {}  # peer → EWMA of (its k − ours) on arrival
        self._peer_offset_warned: set[int] = set()
        self._clock_epoch_heard: float | None = None
        self._auto_epoch = False  # --epoch auto with a stack other than the Hullwatch simulator
        self._epoch_listen_until_s = 0.0
        self._epoch_limiter = RateLimiter(_EPOCH_REPEAT_S, clock)
        self._epoch_conflict_warned = False
        self._last_system_time: tuple[int, int] | None = None
        self._mode: int | None = None
        self._armed = False
        self._pose = _Pose()
        self._last_raw: dict[str, LinkMessage] = {}
        self._statustext_seen: dict[str, float] = {}
        self._heartbeat_asked_s = -1.0
        self._virtual_rotation: FloatArray | None = None
        self._last_k: int | None = None
        self._pending: _Pending | None = None
        self._joining = False
        self._step_wall_s = self.params.dt_s
        self._last_step_start_s: float | None = None
        self._lockstep_k: int | None = None
        self._lockstep_since_s: float | None = None
        self._started_s = clock()
        self._last_setpoint: dict[str, Any] = {}
        self._last_diag: StepDiagnostics | None = None
        self._min_separation_m: float | None = None
        self._separation_warned = False
        self._stale_reported = False
        self._loop_busy_s: list[float] = []
        self.latency_s: list[float] = []
        self._tick_started_s = clock()
        self.zenoh_bytes = 0
        self._record: JsonlWriter | None = None
        if options.record_dir is not None:
            self._record = JsonlWriter(options.record_dir / f"companion-{self.sysid}.jsonl")
        self.link = MavlinkLink(
            options.mavlink_url,
            sysid=options.sysid,
            baud=options.baud,
            signing_key=options.signing_key,
            clock=clock,
        )
        try:
            self.bus = PeerBus(options.zenoh)
        except Exception:
            self.link.close()
            self._close_record()
            raise
        try:
            self._declare()
        except Exception:
            self.close()
            raise
        self._heartbeat = RateLimiter(1.0, clock)
        self._status_limiter = RateLimiter(0.4, clock)
        self._streams_requested = False

    def _configure(self, sc: Scenario) -> None:
        """The filter, law and tracker state of scenario ``sc`` (before the first step only)."""
        self.scenario = sc
        self.params = tracker_params(sc)
        prior_mean, prior_cov = target_priors(sc)
        self.n_state = int(prior_mean.shape[-1])
        self._triu = np.triu_indices(self.n_state)
        index = self.sysid - 1
        positions, _att, gammas = initial_tracker_states(
            sc if sc.trackers > index else _with_trackers(sc, index + 1), "paper_safe"
        )
        self._start_height_m = float(-positions[index, 2])
        self.state = initial_tracker_state(
            self.params, prior_mean, prior_cov, np.asarray(gammas[index])
        )

    def _declare(self) -> None:
        bus, fleet, me = self.bus, self.fleet, self.sysid
        # remote_only: our own subscribers to …/dekf/* etc. would only decode and drop them.
        self._pub_dekf: Publisher = bus.publisher(
            key_dekf(fleet, me), drop_if_congested=False, remote_only=True
        )
        self._pub_gamma: Publisher = bus.publisher(
            key_gamma(fleet, me), drop_if_congested=False, remote_only=True
        )
        self._pub_pose: Publisher = bus.publisher(key_pose(fleet, me), remote_only=True)
        self._pub_status: Publisher = bus.publisher(key_status(fleet, me))
        self._pub_clock: Publisher = bus.publisher(
            key_clock_uav(fleet, me), drop_if_congested=False
        )  # ACKs and epochs on the own key; the simulator's STEPs and epochs on key_clock
        bus.subscribe(key_all(fleet, "dekf"), self._on_dekf)
        bus.subscribe(key_all(fleet, "gamma"), self._on_gamma)
        bus.subscribe(key_all(fleet, "pose"), self._on_pose)
        bus.subscribe(key_ranges(fleet, me), self._on_ranges)
        bus.subscribe(key_clock(fleet), self._on_clock)
        bus.subscribe(key_all(fleet, "clock"), self._on_clock)  # peers' epochs
        bus.declare_queryable(key_cmd(fleet, me), self._on_cmd)
        bus.watch_liveliness(key_alive_all(fleet), self._on_alive)
        bus.declare_token(key_alive(fleet, me))  # last: the simulator waits for it

    def _wake_if_fusable(self, k: int) -> None:
        # Only the message that completes the pending step's set wakes the loop (one wake per
        # step, not one per message). The loop sets _pending before it checks the mailboxes,
        # and a callback stores before it reads _pending, so no completion is missed.
        pending = self._pending
        if pending is not None and pending.k == k and self._peers_in(pending):
            self._waker.wake()

    def _clock_step(self) -> int | None:
        """The step our fleet clock is at now (None before it runs, and in lockstep)."""
        clock = self.fleet_clock
        if self.options.lockstep or clock is None:
            return None  # the simulator's STEP sets everybody's k
        if isinstance(clock, HostClock):
            return host_step(clock.now_t_s(), self.params.dt_s) if clock.epoch_unix_s else None
        stamp = self._pose.stamp()  # the autopilot's clock, through its newest telemetry
        return None if stamp is None else step_of(stamp, self.params.dt_s)

    def _in_window(self, kind: str, k: int) -> bool:
        current = self._last_k
        if current is None:
            return True
        try:
            check_step_window(k, current, _STEP_WINDOW)
        except WireError as exc:
            self._invalid(kind, exc.reason)
            return False
        return True

    def _on_dekf(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=DekfMessage)
        except WireError as exc:
            self._invalid("dekf", exc.reason)
            return
        if msg.sender == self.sysid:
            return
        if msg.state_size != self.n_state or not np.array_equal(msg.target_ids, self.target_ids):
            self._invalid("dekf", "targets")
            return
        now_k = self._clock_step()
        if now_k is not None and abs(msg.k - now_k) <= _STEP_WINDOW:
            # Against our clock's step now, not our last step: a companion that pauses (no
            # pose, its autopilot rebooting) is not a clock disagreement.
            old = self._peer_offset.get(msg.sender)
            offset = float(msg.k - now_k)
            self._peer_offset[msg.sender] = offset if old is None else 0.9 * old + 0.1 * offset
        if self._in_window("dekf", msg.k):
            self._heard.add(msg.sender)
            self.dekf_box.put(msg.sender, msg.k, msg)
            self._wake_if_fusable(msg.k)

    def _on_gamma(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=GammaMessage)
        except WireError as exc:
            self._invalid("gamma", exc.reason)
            return
        if msg.sender != self.sysid and self._in_window("gamma", msg.k):
            self.gamma_box.put(msg.sender, msg.k, msg)
            self._wake_if_fusable(msg.k)

    def _on_pose(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=PoseMessage)
        except WireError as exc:
            self._invalid("pose", exc.reason)
            return
        if msg.sender != self.sysid:
            self.poses.put(msg.sender, msg)

    def _on_ranges(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=RangesMessage)
        except WireError as exc:
            self._invalid("ranges", exc.reason)
            return
        if not np.all(msg.range_m <= _MAX_RANGE_M):
            self._invalid("ranges", "value")  # finite but absurd: would overflow the filter
            return
        if self._in_window("ranges", msg.k):
            self._ranges.put(msg)

    def _on_clock(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=ClockMessage)
        except WireError as exc:
            self._invalid("clock", exc.reason)
            return
        if msg.kind is ClockKind.STEP:
            if not msg.from_simulator:  # a companion's or a stray process's STEP paces nothing
                self._invalid("clock", "sender")
                return
            self._steps.put(msg)
            self._waker.wake()
        elif msg.kind is ClockKind.EPOCH and msg.sender != self.sysid:
            heard = self._clock_epoch_heard
            # The fleet's epoch is the earliest one announced (design §2 "auto"): every process
            # converges on it whatever order they start in.
            if heard is None or msg.epoch_unix_s < heard:
                self._clock_epoch_heard = msg.epoch_unix_s

    def _on_alive(self, key: str, alive: bool) -> None:
        sysid = sysid_from_key(key)
        if sysid is None:
            return
        with self._live_lock:
            if alive:
                self._live.add(sysid)
            else:
                self._live.discard(sysid)
                self._heard.discard(sysid)  # back later = a new joiner
                if self._founders is not None:
                    self._founders = self._founders - {sysid}
        if not alive:
            self.poses.discard(sysid)
            self._waker.wake()  # a lockstep step may have been waiting for it

    def _on_cmd(self, payload: bytes) -> bytes:
        try:
            command = decode_command(payload)
        except WireError as exc:
            self.drops.add("invalid")
            self.drops.add(f"cmd_{exc.reason}")
            return encode_reply(False, f"bad command: {exc.detail}")
        if command == "track start":
            reason = self.refusal()
            if reason:
                return encode_reply(False, reason)
        with self._cmd_lock:
            self._commands.append(command)
        return encode_reply(True, f"{command}: accepted")

    @property
    def last_k(self) -> int | None:
        """The last step completed."""
        return self._last_k

    def live(self) -> tuple[int, ...]:
        """Live companions' sysids (liveliness tokens), self included."""
        with self._live_lock:
            return tuple(sorted(self._live | {self.sysid}))

    def neighbours(self, live: tuple[int, ...]) -> tuple[int, ...]:
        """Live peers this tracker fuses with (the scenario's graph among known trackers)."""
        peers = tuple(s for s in live if s != self.sysid)
        graph = self.scenario.graph
        if graph.kind == "complete":
            return peers
        n = max((*live, self.scenario.trackers))
        adj = adjacency(graph, n) if n <= self.scenario.trackers else None
        if adj is None:
            return peers
        return tuple(s for s in peers if adj[self.sysid - 1, s - 1])

    def refusal(self) -> str:
        """Why ``track start`` cannot be accepted now ("" if it can)."""
        if self.stack is None:
            bad = sum(
                self.link.counters.get(k, 0) for k in ("bad_signature", "unsigned", "replayed")
            )
            if bad:
                return (
                    f"autopilot not identified: {bad} MAVLink messages rejected by signing "
                    "(check --signing-key against the autopilot's key)"
                )
            return "autopilot not identified yet (no HEARTBEAT)"
        if self.profile == "rates" and self.stack is not Stack.HULLWATCH:
            return (
                f"profile rates needs the Hullwatch simulator (this is {self.stack.value}); "
                "use --profile velocity"
            )
        if self.fleet_clock is None or not self.fleet_clock.has_time:
            return "no Unix time from the autopilot (SYSTEM_TIME): refusing to engage"
        if self._link_stale():
            return "autopilot link stale (no telemetry for 1 s)"
        home = self._pose.home_ned_m
        if home is None:
            return "no position from the autopilot yet (GLOBAL_POSITION_INT)"
        return home_refusal(self._fence, home)

    def _link_stale(self) -> bool:
        """No telemetry for 1 s — except in lockstep, where the simulator sets the pace and a
        STEP's telemetry is fresh by construction however long the previous step took."""
        return self.link.stale and not (self.options.lockstep and self._lockstep_k is not None)

    def _takeoff_height(self) -> float:
        h = self.options.takeoff_height_m
        if h is None:
            # Clear of the fence floor: streaming starts within 1 m of the takeoff height.
            h = max(self._start_height_m, self.options.fence_min_height_m + _TAKEOFF_ABOVE_FLOOR_M)
        return h + self.options.height_offset_m

    @property
    def engagement(self) -> str:
        """The engagement phase (:class:`Engagement` value)."""
        return self._eng.phase.value

    @property
    def engagement_reason(self) -> str:
        return self._eng.reason

    @property
    def requested(self) -> bool:
        """The operator (or ``--autostart``) wants the vehicle engaged."""
        return self._eng.requested

    def _engage_tick(self) -> None:
        """One step of the engagement state machine with what happened since the last one."""
        with self._cmd_lock:
            commands, self._commands = self._commands, []
        events = self._eng_events
        self._eng_events = []
        kind = None if self.stack is None else _STACK_KIND[self.stack]
        if kind is not self._eng.stack:
            events.append(Identified(stack=kind))
        events.append(LinkStale(stale=self._link_stale()))
        final = self.profile == "rates" and self.stack not in (None, Stack.HULLWATCH)
        events.append(Refusal(reason=self.refusal(), final=final))
        events.extend(TrackStart() if c == "track start" else TrackStop() for c in commands)
        self._engage(events)

    def _engage(self, events: list[Event]) -> None:
        """Events in, actions out: the runtime's whole part in the engagement."""
        self._eng, actions = engagement_step(self._eng, events, self._clock(), self._eng_config)
        for action in actions:
            self._act(action)

    def _act(self, action: Action) -> None:
        if isinstance(action, SendCommand):
            self.link.command(action.command, *action.params)
        elif isinstance(action, StartSetpoints):
            self._virtual_rotation = None  # level at the measured yaw, from now
        elif isinstance(action, PilotTookOver):
            self._count("pilot_took_over")
        elif isinstance(action, Log):
            level = logging.WARNING if action.level == "warning" else logging.INFO
            _LOG.log(level, "sysid %d: %s", self.sysid, action.text)

    def _watch_autopilot(self, messages: list[LinkMessage]) -> None:
        """Engagement events from the telemetry; a reboot (time_boot_ms back, or a HEARTBEAT
        after the link was found silent) is handled as a reconnect."""
        if not messages:
            last = self.link.last_message_s
            if (
                not self.options.lockstep  # lockstep: the simulator sets the pace
                and last is not None
                and self._clock() - last >= self.link.reconnect_after_s
            ):
                self._silent = True
            return
        events = self._eng_events
        for msg in messages:
            f = msg.fields
            name = msg.name
            boot_ms = f.get("time_boot_ms")
            if boot_ms is not None:
                if boot_went_back(self._boot_ms, int(boot_ms)):
                    self._autopilot_restarted(
                        f"autopilot rebooted (time_boot_ms {self._boot_ms} → {boot_ms})"
                    )
                self._boot_ms = int(boot_ms)
            if name == "HEARTBEAT" and self._silent:
                self._autopilot_restarted("autopilot back after a silence")
            events.extend(telemetry_events(name, f))

    def _autopilot_restarted(self, why: str) -> None:
        """A reconnect or a reboot: identify again, new streams and clock; engagement IDLE."""
        _LOG.warning("sysid %d: %s", self.sysid, why)
        self._streams_requested = False
        self.stack = None
        self._last_system_time = None  # the old boot's: would misplace the new boot's poses
        clock = self.fleet_clock
        if clock is not None:
            epoch, heard = clock.epoch_unix_s, self._clock_epoch_heard
            if epoch is not None and (heard is None or epoch < heard):
                # --epoch auto: the clock made anew keeps the epoch flown on, else k would
                # start again from 0 and no step would run until it passed the last one.
                self._clock_epoch_heard = epoch
            clock.reset()
            self.fleet_clock = None
        self._silent = False
        self._boot_ms = None
        self._eng_events.append(Reconnected(reason=why))

    def _on_telemetry(self, messages: list[LinkMessage]) -> None:
        pose = self._pose
        origin = self.scenario.origin
        for msg in messages:
            try:
                self._on_message(msg, pose, origin)
            except (ValueError, TypeError, KeyError) as exc:
                # A field out of its domain (a latitude of 214°, a NaN): dropped and counted.
                self.drops.add("invalid")
                self.drops.add("telemetry_value")
                _LOG.debug("sysid %d: %s dropped: %s", self.sysid, msg.name, exc)

    def _on_message(self, msg: LinkMessage, pose: _Pose, origin: GeodeticOrigin) -> None:
        """One autopilot message into the pose, mode and clock (raises on a bad value)."""
        f = msg.fields
        name = msg.name
        if name in _POSE_MESSAGES:
            self._last_raw[name] = msg  # replayed once the fleet clock exists
        if name == "HEARTBEAT":
            self._mode = int(f["custom_mode"])
            self._armed = bool(int(f["base_mode"]) & _FLAG_ARMED)
        elif name == "SYSTEM_TIME":
            self._last_system_time = (int(f["time_unix_usec"]), int(f["time_boot_ms"]))
            clock = self.fleet_clock
            if clock is not None:
                jumps = clock.jumps
                clock.on_system_time(*self._last_system_time)
                if clock.jumps > jumps and clock.last_jump_s is not None:
                    follows = "fleet time follows it" if isinstance(clock, FleetClock) else (
                        "fleet time stays on this computer's clock")  # fmt: skip
                    _LOG.warning("sysid %d: the autopilot's Unix time (SYSTEM_TIME) jumped "
                                 "%+.1f s against its boot time; %s", self.sysid,
                                 clock.last_jump_s, follows)  # fmt: skip
        elif name == "GPS_GLOBAL_ORIGIN":
            if f["latitude"] == 0 and f["longitude"] == 0:
                return  # not set yet
            pose.local_origin_ned_m = geodetic_to_ned(
                f["latitude"] * 1e-7, f["longitude"] * 1e-7, f["altitude"] * 1e-3, origin
            )
        elif name == "ATTITUDE":
            t = self._fleet_t(f["time_boot_ms"])
            if t is not None:
                pose.attitude_rad = np.array([f["roll"], f["pitch"], f["yaw"]], dtype=np.float64)
                pose.attitude_t_s = t
        elif name == "LOCAL_POSITION_NED":
            t = self._fleet_t(f["time_boot_ms"])
            pose.velocity_ned_mps = np.array([f["vx"], f["vy"], f["vz"]], dtype=np.float64)
            if t is not None and pose.local_origin_ned_m is not None:
                local = np.array([f["x"], f["y"], f["z"]], dtype=np.float64)
                pose.position_ned_m = pose.local_origin_ned_m + local
                pose.position_t_s = t
        elif name == "GLOBAL_POSITION_INT":
            if f["lat"] == 0 and f["lon"] == 0:
                return  # no position fix yet (ArduPilot and PX4 send zeros until then)
            pose.relative_height_m = f["relative_alt"] * 1e-3
            pose.home_ned_m = geodetic_to_ned(
                f["lat"] * 1e-7, f["lon"] * 1e-7, (f["alt"] - f["relative_alt"]) * 1e-3, origin
            )
            t = self._fleet_t(f["time_boot_ms"])
            if t is not None and pose.local_origin_ned_m is None:
                pose.position_ned_m = geodetic_to_ned(
                    f["lat"] * 1e-7, f["lon"] * 1e-7, f["alt"] * 1e-3, origin
                )
                pose.velocity_ned_mps = (
                    np.array([f["vx"], f["vy"], f["vz"]], dtype=np.float64) * 0.01
                )
                pose.position_t_s = t
        elif name == "STATUSTEXT":
            text = f["text"]
            if isinstance(text, bytes):
                text = text.decode("utf-8", "replace")
            text = str(text).rstrip("\x00")
            now = self._clock()
            # An autopilot repeats its pre-arm failures at every arming attempt: once per 10 s.
            if now - self._statustext_seen.get(text, -math.inf) >= 10.0:
                _LOG.info("sysid %d autopilot: %s", self.sysid, text)
                self._statustext_seen[text] = now

    def _fleet_t(self, time_boot_ms: int) -> float | None:
        if self.fleet_clock is None:
            return None
        return self.fleet_clock.fleet_time_of_boot_ms(int(time_boot_ms))

    def _identify(self) -> None:
        if self.stack is not None:
            return
        stack = self.link.identify()
        if stack is None:
            return
        self.stack = stack
        _LOG.info("sysid %d: autopilot is %s", self.sysid, stack.value)
        self._resolve_auto(stack)
        epoch = self.options.epoch
        host = self.clock_source == "host"
        clock: FleetClock | HostClock
        if isinstance(epoch, float | int):
            clock = (
                HostClock(float(epoch), speedup=self.options.speedup)
                if host
                else FleetClock(float(epoch))
            )
        elif epoch == "scenario" or (stack is Stack.HULLWATCH and not host):
            e = self.scenario.epoch_unix_s
            clock = HostClock(e, speedup=self.options.speedup) if host else FleetClock(e)
        else:
            heard = self._clock_epoch_heard
            clock = HostClock(heard, speedup=self.options.speedup) if host else FleetClock(heard)
            self._auto_epoch = True
            self._epoch_listen_until_s = self._clock() + _EPOCH_LISTEN_S
        self.fleet_clock = clock
        if self._last_system_time is not None:
            clock.on_system_time(*self._last_system_time)
        self._on_telemetry([self._last_raw[n] for n in _POSE_MESSAGES if n in self._last_raw])
        if not self._streams_requested:
            rates = dict(_STREAM_RATES_HZ)
            if stack is not Stack.HULLWATCH:
                # A real autopilot's 10 Hz stream is not aligned with our steps: at 10 Hz a
                # jittered sample near a half-step boundary skips a step (seen against a PX4-like
                # autopilot). Twice the step rate gives every step a fresh pose.
                for name in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                    rates[name] = 2.0 / self.params.dt_s
                rates.update(_AUTOPILOT_RATES_HZ)
            self.link.request_streams(rates)
            self._streams_requested = True

    def _resolve_auto(self, stack: Stack) -> None:
        """Resolve the "auto" profile, clock and target model for the identified stack."""
        opts = self.options
        hullwatch = stack is Stack.HULLWATCH
        if opts.profile == "auto":
            unicycle = hullwatch and self.link.identity.vehicle_type == _MAV_TYPE_FIXED_WING
            self.profile = "rates" if unicycle else "velocity"
        if opts.lockstep:
            self.clock_source = "lockstep"
        elif opts.clock == "auto":
            self.clock_source = "autopilot" if hullwatch else "host"
        else:
            self.clock_source = opts.clock
        if (
            opts.target_model == "auto"
            and not hullwatch
            and self._last_k is None
            and self.scenario.filter.target_model != "surface"
        ):
            self._configure(_with_target_model(self.scenario, "surface"))
        _LOG.info("sysid %d: profile %s, clock %s%s, target model %s", self.sysid, self.profile,
                  self.clock_source,
                  f" x{opts.speedup:g}" if self.clock_source == "host" else "",
                  self.scenario.filter.target_model)  # fmt: skip

    def _pose_ready(self, t_s: float) -> bool:
        stamp = self._pose.stamp()
        return stamp is not None and stamp >= t_s - 5e-4

    def _take_ranges(self, k: int) -> tuple[FloatArray, list[dict[str, Any]]]:
        ranges = np.full(len(self.target_ids), np.nan)
        used: list[dict[str, Any]] = []
        held: list[RangesMessage] = []
        while True:
            try:
                msg = self._ranges.get_nowait()
            except queue.Empty:
                break
            if msg.k > k:
                held.append(msg)  # sensed after this step: next one
                continue
            for tid, rng in zip(msg.target_ids, msg.range_m, strict=True):
                j = self._target_index.get(int(tid))
                if j is None:
                    self.drops.add("ranges_unknown_target")
                    continue
                ranges[j] = float(rng)
                used.append({"id": int(tid), "t_s": msg.t_s, "range_m": float(rng)})
        for msg in held:
            self._ranges.put(msg)
        return ranges, used

    def _join_from_peers(self, p: _Pending) -> None:
        """A late starter adopts a neighbour's message of step k as its own (its estimate) and
        the mean of the neighbours' (γ, γ̇) of step k."""
        dekf, gammas = self.dekf_box.at(p.k), self.gamma_box.at(p.k)
        sources = [s for s in p.neighbours if s in dekf and self._fusable(p, dekf[s])]
        if not sources:
            return  # try again next step (the first one may predate our subscriptions)
        source = dekf[sources[0]]
        p.own = InformationMessage(
            information_vector=np.array(source.information_vector),
            information_matrix=np.array(source.information_matrix),
        )
        peers = [gammas[s] for s in p.neighbours if s in gammas]
        if peers:
            self.state = TrackerState(
                mean=self.state.mean,
                covariance=self.state.covariance,
                gamma_rad=np.asarray(np.mean([m.gamma_rad for m in peers]), dtype=np.float64),
                gamma_rate_rad_s=np.asarray(
                    np.mean([m.gamma_rate_rad_s for m in peers]), dtype=np.float64
                ),
                held_centre_ned_m=self.state.held_centre_ned_m,
                held_radius_m=self.state.held_radius_m,
            )
        self._joining = False
        self.counters["joined"] = 1
        _LOG.info("sysid %d: joined at k=%d from sysid %d", self.sysid, p.k, source.sender)

    def _begin_step(self, k: int, t_s: float) -> None:
        """Phase A: correction with this step's ranges; publish the own DEKF and γ messages."""
        now = self._clock()
        last = self._last_k
        if last is not None:
            if k <= last:
                if k < last - _STEP_WINDOW:  # fleet time went back (restart): start over
                    _LOG.warning("sysid %d: fleet time went back to k=%d", self.sysid, k)
                    self._last_k = None
                    self.dekf_box.reset()
                    self.gamma_box.reset()
                return
            if k - last > 1:
                self.state = predict_only(self.params, self.state, k - last - 1)
                self._count("overruns")
                self._count("missed_steps", k - last - 1)
        elif k > 0:
            self._joining = True  # started late: adopt a neighbour's estimate at phase B
        if self._last_step_start_s is not None and last is not None:
            per_step = (now - self._last_step_start_s) / max(1, k - last)
            self._step_wall_s = 0.8 * self._step_wall_s + 0.2 * per_step
        self._last_step_start_s = now
        pose = self._pose
        assert pose.position_ned_m is not None and pose.attitude_rad is not None
        position = pose.position_ned_m.copy()
        if isinstance(self.fleet_clock, HostClock) and pose.position_t_s is not None:
            # Stamped on reception: carried to the step's time at the measured velocity.
            position = extrapolate_position(
                position, pose.velocity_ned_mps, pose.position_t_s, t_s, _HOST_POSE_MAX_AGE_S
            )
        attitude = pose.attitude_rad.copy()
        ranges, used = self._take_ranges(k)
        try:
            with np.errstate(all="ignore"):
                corrected, own = correct(self.params, self.state, ranges, position)
            _check_finite(own.information_vector, own.information_matrix)
        except (ValueError, np.linalg.LinAlgError) as exc:
            # Never crash on input: skip this step's ranges (counted) and go on.
            self._count("step_errors")
            _LOG.warning("sysid %d: step %d ranges not used: %s", self.sysid, k, exc)
            used = []
            corrected, own = correct(
                self.params, self.state, np.full(len(self.target_ids), np.nan), position
            )
        self.state = corrected
        live = self.live()
        if self._founders is None:
            self._founders = frozenset(live) - {self.sysid}
        neighbours = self.neighbours(live)
        dekf = DekfMessage(
            sender=self.sysid,
            k=k,
            t_s=t_s,
            degree=len(neighbours),
            target_ids=self.target_ids,
            information_vector=own.information_vector,
            information_matrix=own.information_matrix,
        )
        gamma = GammaMessage(
            sender=self.sysid,
            k=k,
            t_s=t_s,
            gamma_rad=float(self.state.gamma_rad),
            gamma_rate_rad_s=float(self.state.gamma_rate_rad_s),
            slot_rad=self._slot(live),
        )
        self._put(self._pub_dekf, encode(dekf, self.fleet))
        self._put(self._pub_gamma, encode(gamma, self.fleet))
        deadline = now + self.options.fusion_deadline_fraction * self._step_wall_s
        self._pending = _Pending(
            k=k,
            t_s=t_s,
            own=own,
            started_s=now,
            deadline_s=deadline,
            position_ned_m=position,
            attitude_rad=attitude,
            ranges=used,
            neighbours=neighbours,
            live=live,
            input_s=self._tick_started_s,
            published_s=self._clock(),
        )

    def _slot(self, live: tuple[int, ...]) -> float:
        cached = self._slot_of
        if cached is None or cached[0] != live:
            cached = (live, float(phase_slots(rank_among_live(self.sysid, live), len(live))))
            self._slot_of = cached
        return cached[1]

    def _awaited(self, p: _Pending) -> tuple[int, ...]:
        """The neighbours whose step-k messages the fusion waits for.

        Free running: all (the deadline bounds the wait). Lockstep: the live ones that were
        there at our first step or have sent a DEKF message since they joined — a companion
        whose token just appeared cannot send before the simulator's next step, which waits
        for us (waiting for it would stall the fleet until a timeout).
        """
        if not self.options.lockstep:
            return p.neighbours
        live = set(self.live())
        founders = self._founders or frozenset()
        heard = self._heard
        return tuple(s for s in p.neighbours if s in live and (s in founders or s in heard))

    def _peers_in(self, p: _Pending) -> bool:
        dekf, gamma = self.dekf_box.at(p.k), self.gamma_box.at(p.k)
        return all(s in dekf and s in gamma for s in self._awaited(p))

    def _fusion_due(self, p: _Pending) -> bool:
        if self._peers_in(p):
            return True
        now = self._clock()
        if self._last_k is None and p.k > 0:
            return True  # a late start: peers' messages of k may predate our subscriptions
        if self.options.lockstep:
            return now - p.started_s > self.options.lockstep_peer_wait_s
        return now >= p.deadline_s

    def _fusable(self, p: _Pending, msg: DekfMessage) -> bool:
        """A peer's step-k message has our own message's shapes.

        Checked on arrival too, but the own filter can change after that (the target model
        chosen once the autopilot is identified): such a message is dropped, counted.
        """
        if np.shape(msg.information_vector) == np.shape(p.own.information_vector) and np.shape(
            msg.information_matrix
        ) == np.shape(p.own.information_matrix):
            return True
        self._invalid("dekf", "targets")
        return False

    def _finish_step(self, p: _Pending) -> None:
        """Phase B: fuse, law, setpoint, ACK, records."""
        fusing_s = self._clock()
        if self._joining:
            self._join_from_peers(p)
        dekf, gammas = self.dekf_box.at(p.k), self.gamma_box.at(p.k)
        present = [s for s in p.neighbours if s in dekf and self._fusable(p, dekf[s])]
        missing = len(p.neighbours) - len(present)
        if missing:
            self._count("fused_partial")
        weights = metropolis_row(
            len(p.neighbours), np.asarray([dekf[s].degree for s in present], dtype=np.float64),
            missing_peers=missing,
        )  # fmt: skip
        vectors = np.stack(
            [p.own.information_vector, *(np.asarray(dekf[s].information_vector) for s in present)]
        )
        matrices = np.stack(
            [p.own.information_matrix, *(np.asarray(dekf[s].information_matrix) for s in present)]
        )
        g_peers = [s for s in p.neighbours if s in gammas]
        neighbour_gamma = np.asarray([gammas[s].gamma_rad for s in g_peers], dtype=np.float64)
        neighbour_rate = np.asarray([gammas[s].gamma_rate_rad_s for s in g_peers], dtype=np.float64)
        slot = self._slot(p.live)
        position_law = p.position_ned_m + np.array([0.0, 0.0, self.options.height_offset_m])
        yaw = float(p.attitude_rad[2])
        if self.profile == "velocity":
            if self._virtual_rotation is None or not is_commanding(self._eng):
                self._virtual_rotation = euler_to_rotation(np.array([0.0, 0.0, yaw]))
            law_rotation = self._virtual_rotation
        else:
            law_rotation = euler_to_rotation(p.attitude_rad)
        state_k = self.state

        def step(
            w: FloatArray, zs: FloatArray, oms: FloatArray, gn: FloatArray, gr: FloatArray
        ) -> tuple[TrackerState, FloatArray, FloatArray, StepDiagnostics]:
            with np.errstate(all="ignore"):
                out = fuse_predict_control(
                    self.params,
                    state_k,
                    w,
                    InformationMessage(information_vector=zs, information_matrix=oms),
                    gn,
                    gr,
                    np.ones(len(gn)),
                    np.asarray(slot),
                    position_law,
                    law_rotation,
                    p.t_s,
                )
            _check_finite(out[0].mean, out[0].covariance, out[1], out[0].gamma_rad)
            return out

        try:
            self.state, u, _gamma, diag = step(
                weights, vectors, matrices, neighbour_gamma, neighbour_rate
            )
        except (ValueError, np.linalg.LinAlgError) as exc:
            # A peer's message that passed validation still broke the step: fuse alone.
            self._count("step_errors")
            _LOG.warning("sysid %d: step %d fused without peers: %s", self.sysid, p.k, exc)
            present, g_peers = [], []
            self.state, u, _gamma, diag = step(
                np.ones(1), vectors[:1], matrices[:1], np.zeros(0), np.zeros(0)
            )
        self._last_diag = diag
        self._engage_tick()
        if self.options.lockstep and self.link.can_send():
            # The ACK names the sequence the setpoint below will carry; sent first so that the
            # simulator, woken by the setpoint's datagram, finds both.
            ack = ClockMessage(
                kind=ClockKind.ACK,
                sender=self.sysid,
                k=p.k,
                t_s=p.t_s,
                setpoint_sequence=self.link.next_seq(),
            )
            self._put(self._pub_clock, encode(ack, self.fleet))
        setpoint, seq = self._send_setpoint(u, law_rotation)
        latency: float | None = None
        processing: float | None = None
        if seq is not None:  # input read at the tick that began the step → setpoint sent
            sent_s = self._clock()
            latency = sent_s - p.input_s
            # Our own work on that path: phase A up to publishing, phase B up to the setpoint
            # (the rest is waiting for the neighbours' messages of step k).
            processing = (p.published_s - p.input_s) + (sent_s - fusing_s)
            self.latency_s.append(latency)
            if len(self.latency_s) > 100_000:
                del self.latency_s[:50_000]
        self._publish_pose(p)
        self._write_record(
            p, state_k, diag, u, setpoint, dekf, present, gammas, g_peers, slot,
            position_law, law_rotation, latency, processing,
        )  # fmt: skip
        self._last_k = p.k
        self._count("steps")
        self._pending = None
        self.dekf_box.forget_before(p.k + 1)
        self.gamma_box.forget_before(p.k + 1)

    def _send_setpoint(
        self, u: FloatArray, law_rotation: FloatArray
    ) -> tuple[dict[str, Any], int | None]:
        """The setpoint of this step, if commanding (or a hold answering a lockstep STEP)."""
        dt = self.params.dt_s
        v = float(u[0])
        rates = (float(u[1]), float(u[2]), float(u[3]))
        streaming = is_commanding(self._eng)
        stale = self._link_stale()
        if stale and streaming and not self._stale_reported:
            _LOG.warning("sysid %d: autopilot link stale: not commanding", self.sysid)
        self._stale_reported = stale
        commanding = streaming and not stale
        hold = self._eng.phase is Phase.HOLD or (self.options.lockstep and not commanding)
        seq: int | None = None
        setpoint: dict[str, Any] = {}
        can_send = self.link.can_send() and (not stale or self.options.lockstep)
        if self.profile == "velocity":
            # v_NED = R_virtual [v, 0, 0]ᵀ, yaw rate = ψ̇ of the virtual attitude.
            velocity = law_rotation[:, 0] * v
            yaw_rate = float(euler_rates(rotation_to_euler(law_rotation), np.asarray(rates))[2])
            half = so3_exp(np.asarray(rates) * (0.5 * dt))
            self._virtual_rotation = reorthonormalize(law_rotation @ half @ half)
            velocity = self._fence_velocity(velocity)
            if commanding:
                setpoint = {"velocity_ned_mps": velocity.tolist(), "yaw_rate_rad_s": yaw_rate}
                if can_send:
                    seq = self.link.send_velocity(
                        (float(velocity[0]), float(velocity[1]), float(velocity[2])), yaw_rate
                    )
            elif hold and can_send:
                setpoint = {"velocity_ned_mps": [0.0, 0.0, 0.0], "yaw_rate_rad_s": 0.0}
                seq = self.link.send_velocity((0.0, 0.0, 0.0), 0.0)
        else:
            lo, hi = self.params.u_min[0], self.params.u_max[0]
            thrust = min(1.0, max(0.0, (v - lo) / (hi - lo))) if hi > lo else 0.0
            if commanding:
                rates = self._fence_rates(v, rates, law_rotation)
                setpoint = {"surge_mps": v, "body_rates_rad_s": list(rates), "thrust": thrust}
                if can_send:
                    seq = self.link.send_rates(rates, thrust)
            elif hold and can_send:
                setpoint = {"surge_mps": lo, "body_rates_rad_s": [0.0, 0.0, 0.0], "thrust": 0.0}
                seq = self.link.send_rates((0.0, 0.0, 0.0), 0.0)
        if seq is not None:
            setpoint["mavlink_seq"] = seq
            setpoint["hold"] = not commanding
            self._count("setpoints")
        self._last_setpoint = setpoint
        if commanding and seq is not None:
            self._engage([SetpointSent()])  # PX4's OFFBOARD clock starts at the first one
        return setpoint, seq

    def _fence_velocity(self, velocity: FloatArray) -> FloatArray:
        """Cap a velocity setpoint at the geofence cylinder (no motion further outside)."""
        pos = self._pose.position_ned_m
        if pos is None:
            return velocity
        capped = cap_velocity(self._fence, pos, velocity)
        if not np.array_equal(capped, velocity):
            self._count("fence_caps")
        return capped

    def _fence_rates(
        self, surge_mps: float, rates: tuple[float, float, float], rotation: FloatArray
    ) -> tuple[float, float, float]:
        """Cap the rates profile's body rates at the geofence (no turn further outside)."""
        pos = self._pose.position_ned_m
        if pos is None:
            return rates
        law = np.asarray(rates)
        capped = cap_body_rates(
            self._fence, pos, rotation, surge_mps, law, self.params.dt_s,
            self.params.u_min[1:], self.params.u_max[1:],
        )  # fmt: skip
        if np.array_equal(capped, law):
            return rates
        self._count("fence_caps")
        return (float(capped[0]), float(capped[1]), float(capped[2]))

    def _publish_pose(self, p: _Pending) -> None:
        msg = PoseMessage(
            sender=self.sysid,
            k=p.k,
            t_s=p.t_s,
            position_ned_m=p.position_ned_m,
            velocity_ned_mps=self._pose.velocity_ned_mps,
            attitude_rad=p.attitude_rad,
        )
        self._put(self._pub_pose, encode(msg, self.fleet))
        self._update_separation(p.position_ned_m)

    def _update_separation(self, position: FloatArray) -> None:
        peers = self.poses.fresh(2.0)
        if not peers:
            self._min_separation_m = None
            return
        d = min(float(np.linalg.norm(m.position_ned_m - position)) for m in peers.values())
        self._min_separation_m = d
        if d < self.options.min_separation_m and not self._separation_warned:
            _LOG.warning("sysid %d: separation to a peer %.1f m < %.1f m", self.sysid, d,
                         self.options.min_separation_m)  # fmt: skip
        self._separation_warned = d < self.options.min_separation_m

    def _write_record(
        self,
        p: _Pending,
        state_k: TrackerState,
        diag: StepDiagnostics,
        u: FloatArray,
        setpoint: dict[str, Any],
        dekf: dict[int, DekfMessage],
        present: list[int],
        gammas: dict[int, GammaMessage],
        g_peers: list[int],
        slot: float,
        position_law: FloatArray,
        law_rotation: FloatArray,
        latency_s: float | None,
        processing_s: float | None,
    ) -> None:
        if self._record is None:
            return
        rows, cols = self._triu
        own = p.own
        fused = [
            _fused_entry(
                self.sysid,
                p.k,
                len(p.neighbours),
                self.target_ids,
                own.information_vector,
                own.information_matrix[:, rows, cols],
            )
        ]
        for s in present:
            m = dekf[s]
            fused.append(_fused_entry(s, m.k, m.degree, m.target_ids, m.information_vector,
                                      m.information_matrix[:, rows, cols]))  # fmt: skip
        record = {
            "t_s": p.t_s,
            "k": p.k,
            "sysid": self.sysid,
            "position_ned_m": p.position_ned_m,
            "attitude_rad": p.attitude_rad,
            # What the law was given (eqs. 15–16): the position with the height offset, and the
            # attitude (measured for `rates`, the virtual one for `velocity`), so that a replay
            # recomputes γ and u for either profile.
            "law_position_ned_m": position_law,
            "law_rotation": law_rotation,
            "gamma_rad": float(state_k.gamma_rad),
            "gamma_rate_rad_s": float(state_k.gamma_rate_rad_s),
            "slot_rad": slot,
            "radius_m": float(diag.radius_m),
            "centre_ned_m": diag.centre_ned_m,
            "reference_point_ned_m": diag.reference_point_ned_m,
            "u": u,
            "setpoint": setpoint,
            "engagement": self.engagement,
            "mode": self._mode,  # the autopilot's custom mode when the setpoint went out
            "estimates": [
                {
                    "id": tid,
                    "position_ned_m": position,
                    "velocity_ned_mps": velocity,
                    "sigma_position_m": sigma,
                }
                for tid, position, velocity, sigma in zip(
                    self.target_ids.tolist(),
                    diag.estimate_position_ned_m.tolist(),
                    diag.estimate_velocity_ned_mps.tolist(),
                    diag.sigma_position_m.tolist(),
                    strict=True,
                )
            ],
            "ranges": p.ranges,
            "fused": fused,
            "peer_gamma": [
                {
                    "sysid": s,
                    "k": gammas[s].k,
                    "gamma_rad": gammas[s].gamma_rad,
                    "gamma_rate_rad_s": gammas[s].gamma_rate_rad_s,
                }
                for s in g_peers
            ],
            "rank": rank_among_live(self.sysid, p.live),
            "live": list(p.live),
            "neighbours": list(p.neighbours),
            "min_separation_m": self._min_separation_m,
            "dropped": self.dropped(),
            # Input read → setpoint sent [s] (None without a setpoint), and the part of it that
            # was this companion's own processing (not waiting for peers): benchmarks/ reads them.
            "latency_s": latency_s,
            "processing_s": processing_s,
        }
        self._record.write(record)

    def status_body(self) -> dict[str, Any]:
        """The status object published at ≥ 2 Hz (and printed by the GCS)."""
        diag = self._last_diag
        body: dict[str, Any] = {
            "sysid": self.sysid,
            "engagement": self.engagement,
            "reason": self.engagement_reason,
            "stack": None if self.stack is None else self.stack.value,
            "profile": self.profile,
            "target_model": self.scenario.filter.target_model,
            "mode": self._mode,
            "armed": self._armed,
            "link_stale": self.link.stale,
            "k": self._last_k,
            # The vehicle's latest pose in the fleet frame (the monitor's top view).
            "position_ned_m": None
            if self._pose.position_ned_m is None
            else [float(x) for x in self._pose.position_ned_m],
            "live": list(self.live()),
            "neighbours": list(self.neighbours(self.live())),
            "dropped": self.dropped(),
            "counters": dict(self.counters),
            "link_counters": dict(self.link.counters),
            "min_separation_m": self._min_separation_m,
            "loop": self._loop_figures(),
            "setpoint": self._last_setpoint,
            "clock": self.clock_figures(),
        }
        if diag is not None:
            body.update(
                centre_ned_m=diag.centre_ned_m.tolist(),
                radius_m=float(diag.radius_m),
                slot_rad=self._slot(self.live()),
                gamma_rad=float(self.state.gamma_rad),
                estimates=[
                    {
                        "id": int(tid),
                        "position_ned_m": diag.estimate_position_ned_m[j].tolist(),
                        "velocity_ned_mps": diag.estimate_velocity_ned_mps[j].tolist(),
                        "sigma_position_m": float(diag.sigma_position_m[j]),
                        # Horizontal position covariance [P_nn, P_ne, P_ee] (m²): the
                        # monitor's 2σ ellipses.
                        "covariance_ne_m2": [
                            float(diag.estimate_covariance[j][0, 0]),
                            float(diag.estimate_covariance[j][0, 1]),
                            float(diag.estimate_covariance[j][1, 1]),
                        ],
                    }
                    for j, tid in enumerate(self.target_ids)
                ],
            )
        return body

    def clock_figures(self) -> dict[str, Any]:
        """Where fleet time comes from and how far the autopilot's and the peers' clocks are off."""
        clock = self.fleet_clock
        out: dict[str, Any] = {
            "source": self.clock_source,
            "speedup": self.options.speedup if self.clock_source == "host" else None,
            "epoch_unix_s": None if clock is None else clock.epoch_unix_s,
            "jumps": 0 if clock is None else clock.jumps,
            "autopilot_lag_s": None,
            "autopilot_rate": None,
            "peer_step_offset": {str(s): round(v, 2) for s, v in sorted(self._peer_offset.items())},
        }
        if isinstance(clock, HostClock) and clock.skew.span_s > 0:
            out["autopilot_lag_s"] = round(clock.skew.lag_s, 3)
            out["autopilot_rate"] = round(clock.skew.rate, 4)
        return out

    def _check_clocks(self) -> None:
        """One warning line (each) when the autopilot's clock or a peer's steps disagree with
        the fleet clock by more than a step, with the figure and the remedy."""
        dt = self.params.dt_s
        clock = self.fleet_clock
        if isinstance(clock, HostClock) and not self._skew_warned:
            skew = clock.skew
            if abs(skew.lag_s) > dt and skew.span_s > 0:
                behind = skew.lag_s > 0
                remedy = (
                    "lower --speedup (of the autopilots and the companions), or give the "
                    "autopilot more CPU"
                    if behind
                    else f"give the companions the autopilots' speedup (--speedup "
                    f"{clock.speedup * skew.rate:.3g}?)"
                )
                _LOG.warning(
                    "sysid %d: autopilot clock %.2f s %s the fleet clock over %.0f s (it runs "
                    "at %.3fx fleet time, speedup %g): %s",
                    self.sysid, abs(skew.lag_s), "behind" if behind else "ahead of",
                    skew.span_s, skew.rate, clock.speedup, remedy,
                )  # fmt: skip
                self._skew_warned = True
                self._count("clock_warnings")
        for peer, offset in list(self._peer_offset.items()):
            if abs(offset) < _PEER_OFFSET_WARN_STEPS or peer in self._peer_offset_warned:
                continue
            self._peer_offset_warned.add(peer)
            self._count("clock_warnings")
            side = "ahead of" if offset > 0 else "behind"
            remedy = (
                "sync the companion computers' clocks (NTP/chrony) or check their --speedup"
                if self.clock_source == "host"
                else "fly on one fleet clock: --clock host (the default on ArduPilot and PX4)"
            )
            _LOG.warning(
                "sysid %d: sysid %d steps %.0f steps (%.1f s) %s ours: fleet clocks disagree, "
                "its messages cannot be fused; %s",
                self.sysid, peer, abs(offset), abs(offset) * dt, side, remedy,
            )  # fmt: skip

    def _loop_figures(self) -> dict[str, float]:
        # Over the last 2000 steps / ticks: one conversion each (status goes out at 2.5 Hz).
        latency = np.asarray(self.latency_s[-2000:])
        busy = np.asarray(self._loop_busy_s[-2000:])
        lat50, lat99 = np.percentile(latency, (50, 99)) if latency.size else (0.0, 0.0)
        return {
            "step_wall_s": self._step_wall_s,
            "latency_p50_s": float(lat50),
            "latency_p99_s": float(lat99),
            "zenoh_bytes_per_step": self.zenoh_bytes / max(1, self.counters.get("steps", 1)),
            "busy_p50_s": float(np.median(busy)) if busy.size else 0.0,
            "busy_max_s": float(busy.max()) if busy.size else 0.0,
        }

    def _publish_status(self) -> None:
        k = self._last_k or 0
        t = k * self.params.dt_s
        try:
            msg = StatusMessage(sender=self.sysid, k=k, t_s=t, body=self.status_body())
            self._put(self._pub_status, encode(msg, self.fleet))
        except WireError as exc:
            self._count("status_errors")
            _LOG.debug("status not sent: %s", exc)

    def _auto_epoch_tick(self) -> None:
        """``--epoch auto``: adopt the earliest fleet epoch heard, announce the one in use.

        Before its first step a companion adopts any earlier epoch it hears (and waits
        :data:`_EPOCH_LISTEN_S` for one); once stepping it keeps its epoch — a later, different
        one is counted and warned about once (k would jump).
        """
        clock = self.fleet_clock
        if not self._auto_epoch or clock is None:
            return
        heard = self._clock_epoch_heard
        if heard is not None and heard != clock.epoch_unix_s:
            if self._last_k is None and (clock.epoch_unix_s is None or heard < clock.epoch_unix_s):
                clock.set_epoch(heard)
                _LOG.info("sysid %d: fleet epoch %.0f (heard on the clock)", self.sysid, heard)
            elif clock.epoch_unix_s is not None and heard < clock.epoch_unix_s:
                self._count("epoch_conflicts")
                if not self._epoch_conflict_warned:
                    _LOG.warning("sysid %d: another fleet epoch %.0f heard while flying on %.0f",
                                 self.sysid, heard, clock.epoch_unix_s)  # fmt: skip
                    self._epoch_conflict_warned = True
        if clock.epoch_unix_s is not None and self._epoch_limiter.due():
            k = self._last_k or 0
            msg = ClockMessage(
                kind=ClockKind.EPOCH, sender=self.sysid, k=k, t_s=k * self.params.dt_s,
                epoch_unix_s=float(clock.epoch_unix_s),
            )  # fmt: skip
            self._put(self._pub_clock, encode(msg, self.fleet))

    def _next_step(self) -> tuple[int, float] | None:
        """The step to start now, if any (lockstep: the simulator's STEP; else fleet time)."""
        if self.fleet_clock is None:
            return None
        if (
            self._auto_epoch
            and self._last_k is None
            and self._clock_epoch_heard is None
            and self._clock() < self._epoch_listen_until_s
        ):
            return None  # an earlier process may announce the fleet's epoch
        dt = self.params.dt_s
        if self.options.lockstep:
            while True:
                try:
                    msg = self._steps.get_nowait()
                except queue.Empty:
                    break
                behind = self._lockstep_k is not None and msg.k < self._lockstep_k - _STEP_WINDOW
                if self._lockstep_k is None or msg.k > self._lockstep_k or behind:  # (a restart)
                    self._lockstep_k, self._lockstep_since_s = msg.k, self._clock()
            stamp = self._pose.stamp()
            if self._lockstep_k is None and self._last_k is None and stamp is not None:
                # Joined between STEP messages: follow the telemetry's step.
                k_pose = step_of(stamp, dt)
                if self._clock() - self._started_s > 0.3:
                    self._lockstep_k, self._lockstep_since_s = k_pose, self._clock()
            k = self._lockstep_k
            if k is None or self._done_already(k):
                return None
            t = k * dt
            if self._pose_ready(t):
                return k, t
            since = self._lockstep_since_s or self._clock()
            waited_s = self._clock() - since
            if waited_s > self.options.lockstep_pose_wait_s and self._pose.stamp() is not None:
                self._count("stale_pose_steps")
                return k, t
            return None
        clock = self.fleet_clock
        if isinstance(clock, HostClock):
            # Every companion of the fleet starts step k when the shared clock reaches k·Δt,
            # with the latest pose (extrapolated to k·Δt in _begin_step).
            t_now = clock.now_t_s()
            k = host_step(t_now, dt)
            if self._done_already(k):
                return None
            stamp = self._pose.stamp()
            if stamp is None or stamp < t_now - _HOST_POSE_MAX_AGE_S:
                return None
            return k, k * dt
        stamp = self._pose.stamp()
        if stamp is None:
            return None
        k = step_of(stamp, dt)
        if self._done_already(k):
            return None
        return k, k * dt

    def _done_already(self, k: int) -> bool:
        """Step k is the last one or shortly before it. Far before it, fleet time went back (a
        restarted simulator): the step runs, and :meth:`_begin_step` starts over from it."""
        last = self._last_k
        return last is not None and last - _STEP_WINDOW <= k <= last

    def _wall_to_next_step_s(self) -> float | None:
        """Host clock: wall seconds until the next step begins (the loop's longest sleep)."""
        clock = self.fleet_clock
        if not isinstance(clock, HostClock) or clock.epoch_unix_s is None:
            return None
        dt = self.params.dt_s
        t_now = clock.now_t_s()
        return max(0.0, ((host_step(t_now, dt) + 1) * dt - t_now) / clock.speedup)

    def tick(self, link_ready: bool = True) -> None:
        """One loop iteration: input, periodic work, the step's phases.

        ``link_ready`` False (``select`` saw nothing on the MAVLink descriptor) skips the poll.
        """
        started = self._clock()
        self._tick_started_s = started
        messages = self.link.poll() if link_ready else []
        if messages:
            self._on_telemetry(messages)
        self._watch_autopilot(messages)
        self._identify()
        if self._heartbeat.due():
            self.link.send_heartbeat()
            self.link.check_streams()
            if self.link.maybe_reconnect():
                self._autopilot_restarted(f"MAVLink silent, reconnected {self.link.url}")
        if (
            self.stack is None
            and self.link.identity.first_heartbeat_s is None
            and self.link.last_message_s is not None
            and started - self._heartbeat_asked_s > 0.5
        ):
            self.link.request_message(0)  # HEARTBEAT now rather than in up to 1 s
            self._heartbeat_asked_s = started
        self._engage_tick()
        self._auto_epoch_tick()
        if self._pending is None:
            ready_identity = self.stack is not None or (started - self._started_s > 3.0)
            nxt = self._next_step() if ready_identity else None
            if (
                nxt is not None
                and self._pose.position_ned_m is not None
                and (self._pose.attitude_rad is not None)
            ):
                self._begin_step(*nxt)
        pending = self._pending
        if pending is not None and self._fusion_due(pending):
            self._finish_step(pending)
        if self._status_limiter.due():
            self._check_clocks()
            self._publish_status()
        busy = self._clock() - started
        self._loop_busy_s.append(busy)
        if len(self._loop_busy_s) > 10_000:
            del self._loop_busy_s[:5_000]

    def run(self) -> int:
        """Loop until :attr:`stop_event` is set; returns 0.

        Event driven: a tick runs when MAVLink input arrives, when a Zenoh callback completes
        what the pending step waits for (or a STEP / a peer leaving), at the fusion deadline,
        and at least every :data:`_IDLE_TICK_S` for the timers (heartbeat, status, engagement).
        """
        wake_fd = self._waker.fileno()
        link_ready = True
        while not self.stop_event.is_set():
            self.tick(link_ready)
            timeout = _IDLE_TICK_S
            if self._pending is not None and not self.options.lockstep:
                timeout = max(0.0, min(timeout, self._pending.deadline_s - self._clock()))
            elif self._pending is None:
                to_step = self._wall_to_next_step_s()
                if to_step is not None:
                    timeout = min(timeout, to_step + 1e-4)
            link_ready, ready = self.link.wait(timeout, also=(wake_fd,))
            if wake_fd in ready:
                self._waker.drain()
        return 0

    def _close_record(self) -> None:
        if self._record is not None:
            self._record.close()

    def close(self) -> None:
        """Flush records, close the Zenoh session and the MAVLink link (idempotent)."""
        self._close_record()
        bus = getattr(self, "bus", None)
        if bus is not None:
            try:
                bus.close()
            except Exception as exc:  # closing must not mask why we stop
                _LOG.warning("zenoh close: %s", exc)
        self.link.close()
        self._waker.close()


def _fused_entry(
    sysid: int, k: int, degree: int, ids: Any, vectors: FloatArray, uppers: FloatArray
) -> dict[str, Any]:
    """One fused message of a record (design §6): Ω̃ as its upper triangle, row-major."""
    return {
        "sysid": sysid,
        "k": k,
        "degree": degree,
        "targets": [
            {"id": tid, "information_vector": z, "information_matrix_upper": w}
            for tid, z, w in zip(ids.tolist(), vectors.tolist(), uppers.tolist(), strict=True)
        ],
    }


def _check_finite(*arrays: FloatArray) -> None:
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise ValueError("non-finite filter quantities")
