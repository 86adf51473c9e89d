"""The shell of the engagement state machine (pure in :mod:`estimator.core.engagement`).

Why ``track start`` is refused now, the events gathered since the last tick (identity, stale
link, refusal, operator commands) fed to :func:`engagement_step`, and its actions carried out
(MAVLink commands, setpoint start, log lines).

Mixin of :class:`estimator.runtime.Companion` (see :mod:`estimator.companion.state`).
"""

from __future__ import annotations

import logging

from estimator.companion.state import _LOG, CompanionState
from estimator.core.engagement import (
    Action,
    Event,
    Identified,
    LinkStale,
    Log,
    PilotTookOver,
    Refusal,
    SendCommand,
    StackKind,
    StartSetpoints,
    TrackStart,
    TrackStop,
    engagement_step,
)
from estimator.core.fence import home_refusal
from estimator.mavlink_link import Stack

_STACK_KIND = {
    Stack.HULLWATCH: StackKind.HULLWATCH,
    Stack.ARDUPILOT: StackKind.ARDUPILOT,
    Stack.PX4: StackKind.PX4,
    Stack.UNKNOWN: StackKind.UNKNOWN,
}
_TAKEOFF_ABOVE_FLOOR_M = 5.0  # default takeoff height: at least this far above the fence floor


class EngagementShell(CompanionState):
    """Refusals, engagement events in, actions out."""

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
