"""The state every role of the companion shares, declared once.

:class:`CompanionState` is the base of the role mixins (:mod:`estimator.companion`) and of
:class:`estimator.runtime.Companion`: it declares, for the type checker, the attributes that
``Companion.__init__`` sets and the methods one role calls on another, and holds the three
helpers every role uses (counting, publishing, dropping invalid input). The roles are mixins,
not separate objects, because their state is deeply shared: the pose, the last step, the
mailboxes, the link and the counters are read and written by nearly every role, and a step
runs through all of them in one thread.

Also here: the latest pose (:class:`_Pose`), a step between its two phases (:class:`_Pending`),
the constants more than one role uses, and the loop's logger (its lines keep the name
``estimator.runtime``).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from estimator.clock import FleetClock, HostClock, RateLimiter
from estimator.companion.options import CompanionOptions, Profile
from estimator.core.engagement import Action, EngagementConfig, EngagementState, Event
from estimator.core.fence import Geofence
from estimator.core.initialiser import InitialiserParams, RangeWindow
from estimator.core.scenario import Scenario
from estimator.core.tracker import InformationMessage, StepDiagnostics, TrackerParams, TrackerState
from estimator.core.types import FloatArray
from estimator.jsonl import JsonlWriter
from estimator.mailbox import DropCounters, LatestMailbox, StepMailbox
from estimator.mavlink_link import LinkMessage, MavlinkLink, Stack
from estimator.peer_bus import PeerBus, Publisher, Waker
from estimator.wire import ClockMessage, DekfMessage, GammaMessage, PoseMessage, RangesMessage

_LOG = logging.getLogger("estimator.runtime")

_STEP_WINDOW = 50
_HOST_POSE_MAX_AGE_S = 0.5  # host clock: a step needs a pose at most this old (fleet s)


@dataclass(slots=True)
class _Pose:
    """The autopilot's latest pose in the fleet frame, with the fleet times of its parts."""

    position_ned_m: FloatArray | None = None
    position_t_s: float | None = None
    velocity_ned_mps: FloatArray = field(default_factory=lambda: np.zeros(3))
    attitude_rad: FloatArray | None = None
    attitude_t_s: float | None = None
    relative_height_m: float = 0.0
    local_origin_ned_m: FloatArray | None = None  # the autopilot's EKF origin, fleet frame
    home_ned_m: FloatArray | None = None  # the ground below the vehicle's home, fleet frame

    def stamp(self) -> float | None:
        if self.position_t_s is None or self.attitude_t_s is None:
            return None
        return min(self.position_t_s, self.attitude_t_s)


@dataclass(slots=True)
class _Pending:
    """A step between phase A and phase B."""

    k: int
    t_s: float
    own: InformationMessage
    started_s: float
    deadline_s: float
    position_ned_m: FloatArray
    attitude_rad: FloatArray
    ranges: list[dict[str, Any]]
    neighbours: tuple[int, ...]
    live: tuple[int, ...]
    members: tuple[int, ...]  # live, and the peers the live ones hear (the slot's count)
    input_s: float
    published_s: float  # own DEKF and γ messages out (phase A's processing ends)


class CompanionState:
    """The attributes of a companion (set by ``Companion.__init__``) and its shared helpers."""

    # identity, scenario, filter (``_configure``)
    options: CompanionOptions
    _clock: Callable[[], float]
    fleet: str
    sysid: int
    target_ids: npt.NDArray[np.int64]
    _target_index: dict[int, int]
    scenario: Scenario
    params: TrackerParams
    n_state: int
    _triu: tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]
    _start_height_m: float
    state: TrackerState
    _initialiser: InitialiserParams | None  # prior = "none": the track initialiser
    _init_window: RangeWindow | None  # its window of own ranges
    profile: Profile
    _fence: Geofence
    # transport and mailboxes
    link: MavlinkLink
    bus: PeerBus
    stop_event: threading.Event
    _waker: Waker
    drops: DropCounters
    dekf_box: StepMailbox[DekfMessage]
    gamma_box: StepMailbox[GammaMessage]
    poses: LatestMailbox[PoseMessage]
    _ranges: queue.SimpleQueue[RangesMessage]
    _steps: queue.SimpleQueue[ClockMessage]
    _pub_dekf: Publisher
    _pub_gamma: Publisher
    _pub_pose: Publisher
    _pub_status: Publisher
    _pub_clock: Publisher
    zenoh_bytes: int
    # membership
    _live_lock: threading.Lock
    _live: set[int]
    _heard: set[int]
    _heard_k: dict[int, int]
    _reported: dict[int, tuple[int, frozenset[int]]]
    _founders: frozenset[int] | None
    _slot_of: tuple[tuple[int, ...], float] | None
    _joining: bool
    _min_separation_m: float | None
    _separation_warned: bool
    # engagement
    _cmd_lock: threading.Lock
    _commands: list[str]
    _eng: EngagementState
    _eng_config: EngagementConfig
    _eng_events: list[Event]
    # autopilot and telemetry
    _boot_ms: int | None
    _silent: bool
    stack: Stack | None
    _mode: int | None
    _armed: bool
    _pose: _Pose
    _last_raw: dict[str, LinkMessage]
    _statustext_seen: dict[str, float]
    _heartbeat_asked_s: float
    _heartbeat: RateLimiter
    _streams_requested: bool
    # fleet clock
    fleet_clock: FleetClock | HostClock | None
    clock_source: Literal["host", "autopilot", "lockstep"] | None
    _skew_warned: bool
    _peer_offset: dict[int, float]
    _peer_offset_warned: set[int]
    _clock_epoch_heard: float | None
    _auto_epoch: bool
    _epoch_listen_until_s: float
    _epoch_limiter: RateLimiter
    _epoch_conflict_warned: bool
    _last_system_time: tuple[int, int] | None
    # stepping and setpoints
    _last_k: int | None
    _pending: _Pending | None
    _step_wall_s: float
    _last_step_start_s: float | None
    _lockstep_k: int | None
    _lockstep_since_s: float | None
    _started_s: float
    _tick_started_s: float
    _virtual_rotation: FloatArray | None
    _last_setpoint: dict[str, Any]
    _last_diag: StepDiagnostics | None
    _stale_reported: bool
    # figures, records, status
    counters: dict[str, int]
    _loop_busy_s: list[float]
    latency_s: list[float]
    _record: JsonlWriter | None
    _status_limiter: RateLimiter

    def _put(self, publisher: Publisher, payload: bytes) -> None:
        self.zenoh_bytes += len(payload)
        try:
            publisher.put(payload)
        except Exception as exc:  # a closing session must not kill the loop
            self._count("publish_errors")
            _LOG.debug("publish failed: %s", exc)

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def dropped(self) -> dict[str, int]:
        """Drop counters for records and status (always with "stale" and "invalid")."""
        out = {"stale": 0, "invalid": 0}
        out.update(self.drops.snapshot())
        return out

    def _invalid(self, kind: str, reason: str) -> None:
        self.drops.add("invalid")
        self.drops.add(f"{kind}_{reason}")

    if TYPE_CHECKING:  # one role calling another (each is defined in one mixin)

        def _configure(self, sc: Scenario) -> None: ...
        def live(self) -> tuple[int, ...]: ...
        def _note_heard(self, sysid: int, k: int) -> None: ...
        def _note_reported(self, sysid: int, k: int, live: frozenset[int]) -> None: ...
        def members(self, live: tuple[int, ...]) -> tuple[int, ...]: ...
        def neighbours(self, live: tuple[int, ...]) -> tuple[int, ...]: ...
        def graph_peers(self) -> tuple[int, ...] | None: ...
        def pose_peers(self) -> tuple[int, ...] | None: ...
        def _slot(self, live: tuple[int, ...]) -> float: ...
        def _peers_in(self, p: _Pending) -> bool: ...
        def _fusable(self, p: _Pending, msg: DekfMessage) -> bool: ...
        def _join_from_peers(self, p: _Pending) -> None: ...
        def _publish_pose(self, p: _Pending) -> None: ...
        def refusal(self) -> str: ...
        def _link_stale(self) -> bool: ...
        def _takeoff_height(self) -> float: ...
        @property
        def engagement(self) -> str: ...
        @property
        def engagement_reason(self) -> str: ...
        def _engage_tick(self) -> None: ...
        def _engage(self, events: list[Event]) -> None: ...
        def _act(self, action: Action) -> None: ...
        def _watch_autopilot(self, messages: list[LinkMessage]) -> None: ...
        def _autopilot_restarted(self, why: str) -> None: ...
        def _on_telemetry(self, messages: list[LinkMessage]) -> None: ...
        def _identify(self) -> None: ...
        def _pose_ready(self, t_s: float) -> bool: ...
        def _next_step(self) -> tuple[int, float] | None: ...
        def _wall_to_next_step_s(self) -> float | None: ...
        def _auto_epoch_tick(self) -> None: ...
        def _begin_step(self, k: int, t_s: float) -> None: ...
        def _fusion_due(self, p: _Pending) -> bool: ...
        def _finish_step(self, p: _Pending) -> None: ...
        def _send_setpoint(
            self, u: FloatArray, law_rotation: FloatArray
        ) -> tuple[dict[str, Any], int | None]: ...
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
        ) -> None: ...
        def _check_clocks(self) -> None: ...
        def _publish_status(self) -> None: ...
