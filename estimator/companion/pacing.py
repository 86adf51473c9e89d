"""When the next step starts: the simulator's STEP in lockstep, else fleet time.

Also the ``--epoch auto`` exchange on the clock key (adopt the earliest epoch heard, announce
the one in use), which decides what fleet time is before the first step.

Mixin of :class:`estimator.runtime.Companion` (see :mod:`estimator.companion.state`).
"""

from __future__ import annotations

import queue

from estimator.clock import HostClock, step_of
from estimator.companion.state import _HOST_POSE_MAX_AGE_S, _LOG, _STEP_WINDOW, CompanionState
from estimator.core.fleet_time import host_step
from estimator.wire import ClockKind, ClockMessage, encode


class StepPacing(CompanionState):
    """The step to start now, the wait until the next one, the fleet epoch."""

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

    def _pose_ready(self, t_s: float) -> bool:
        stamp = self._pose.stamp()
        return stamp is not None and stamp >= t_s - 5e-4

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
