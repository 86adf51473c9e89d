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

import queue
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from estimator.clock import FleetClock, HostClock, RateLimiter
from estimator.companion.autopilot import AutopilotTelemetry
from estimator.companion.engaging import EngagementShell
from estimator.companion.inbox import ZenohInbox
from estimator.companion.membership import Membership
from estimator.companion.options import (
    ClockChoice,
    CompanionOptions,
    Engagement,
    Profile,
    ProfileChoice,
    _with_target_model,
    _with_trackers,
)
from estimator.companion.pacing import StepPacing
from estimator.companion.records import Records
from estimator.companion.setpoints import Setpoints
from estimator.companion.state import _LOG, _Pending, _Pose
from estimator.companion.status import StatusReport
from estimator.companion.stepping import Stepping
from estimator.core.engagement import EngagementConfig, EngagementState, Event, initial_state
from estimator.core.fence import Geofence
from estimator.core.initialiser import empty_window, search_circle_state
from estimator.core.scenario import (
    Scenario,
    initial_tracker_states,
    initialiser_params,
    search_radius_flown_m,
    target_priors,
    tracker_params,
)
from estimator.core.tracker import StepDiagnostics, initial_tracker_state
from estimator.core.types import FloatArray
from estimator.jsonl import JsonlWriter
from estimator.mailbox import DropCounters, LatestMailbox, StepMailbox
from estimator.mavlink_link import LinkMessage, MavlinkLink, Stack
from estimator.peer_bus import PeerBus, Waker
from estimator.wire import ClockMessage, DekfMessage, GammaMessage, PoseMessage, RangesMessage

__all__ = ["ClockChoice", "Companion", "CompanionOptions", "Engagement", "Profile", "ProfileChoice"]

_KEEP_STEPS = 8
_EPOCH_REPEAT_S = 1.0  # "auto": the epoch in use is announced on …/clock at this period
_IDLE_TICK_S = 0.05  # longest sleep of the loop with nothing to do (timers are coarser)


class Companion(
    ZenohInbox,
    Membership,
    EngagementShell,
    AutopilotTelemetry,
    StepPacing,
    Stepping,
    Setpoints,
    Records,
    StatusReport,
):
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
        self._heard_k: dict[int, int] = {}  # each peer's newest DEKF/γ step (membership)
        self._reported: dict[int, tuple[int, frozenset[int]]] = {}  # peer → (k, its live set)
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
        # prior = "none": fly the search circle; each track starts from the own ranges' fit.
        self._initialiser = initialiser_params(sc)
        self._init_window = None
        if self._initialiser is not None:
            init = self._initialiser
            self._init_window = empty_window((), init.window_epochs, len(sc.vessels))
            self.state = search_circle_state(
                self.state, init.search_centre_ne_m, search_radius_flown_m(sc)
            )

    @property
    def last_k(self) -> int | None:
        """The last step completed."""
        return self._last_k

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
