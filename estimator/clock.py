"""Fleet time and loop pacing for a companion (design: "Fleet time").

- :class:`FleetClock` (``--clock autopilot``, the default on the Hullwatch simulator) turns the
  autopilot's SYSTEM_TIME (Unix time and its boot time) into fleet time t = Unix − epoch, and
  stamps each telemetry message by its ``time_boot_ms`` (boot clocks only order one vehicle's
  own telemetry). Without a Unix time it has no fleet time, and the companion refuses to engage.
- :class:`HostClock` (``--clock host``, the default on ArduPilot and PX4) takes fleet time from
  this computer's clock, t = speedup · (Unix − epoch), stamps telemetry on reception and
  measures the autopilot's drift against it (:class:`estimator.core.fleet_time.ClockSkew`).
- :class:`RateLimiter` is a deadline-based limiter on a monotonic clock that counts overruns
  (late by more than a period: re-phased, no burst).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from estimator.core.fleet_time import ClockSkew, host_fleet_time, observe_skew

__all__ = ["FleetClock", "HostClock", "RateLimiter", "step_of"]

#: Unix times before 2001-09-09 are taken as "no clock" (an autopilot without GPS time).
_MIN_UNIX_S = 1_000_000_000.0
#: A change of the autopilot's Unix − boot offset beyond this is a time jump [s].
_JUMP_S = 0.5


def step_of(t_s: float, dt_s: float) -> int:
    """Filter step k = round(t / Δt)."""
    return round(t_s / dt_s)


class FleetClock:
    """Fleet time from SYSTEM_TIME and an epoch.

    Parameters
    ----------
    epoch_unix_s : float or None
        The fleet epoch; None = "auto": the first Unix time seen (see :meth:`set_epoch`).
    """

    def __init__(self, epoch_unix_s: float | None = None) -> None:
        if epoch_unix_s is not None and not (math.isfinite(epoch_unix_s) and epoch_unix_s >= 0):
            raise ValueError("epoch_unix_s must be finite and >= 0")
        self.epoch_unix_s = epoch_unix_s
        self._boot_offset_s: float | None = None  # fleet t − boot time
        self.latest_t_s: float | None = None
        self.jumps = 0
        self.last_jump_s: float | None = None  # the latest SYSTEM_TIME step [s]

    @property
    def has_time(self) -> bool:
        """True once a Unix time and an epoch are known."""
        return self._boot_offset_s is not None and self.epoch_unix_s is not None

    def set_epoch(self, epoch_unix_s: float) -> None:
        """Adopt the fleet's epoch (e.g. from ``…/clock``); re-derives the offset."""
        if not (math.isfinite(epoch_unix_s) and epoch_unix_s >= 0):
            raise ValueError("epoch_unix_s must be finite and >= 0")
        if self.epoch_unix_s is not None and self._boot_offset_s is not None:
            self._boot_offset_s += self.epoch_unix_s - epoch_unix_s
        self.epoch_unix_s = epoch_unix_s

    def on_system_time(self, time_unix_usec: int, time_boot_ms: int) -> bool:
        """Update from SYSTEM_TIME; False if it carries no usable Unix time."""
        unix_s = time_unix_usec * 1e-6
        if not math.isfinite(unix_s) or unix_s < _MIN_UNIX_S:
            return False
        if self.epoch_unix_s is None:
            self.epoch_unix_s = math.floor(unix_s)
        offset = unix_s - self.epoch_unix_s - time_boot_ms * 1e-3
        if self._boot_offset_s is not None and abs(offset - self._boot_offset_s) > _JUMP_S:
            self.jumps += 1  # a GPS time step: follow it (a reboot resets the clock first)
            self.last_jump_s = offset - self._boot_offset_s
        self._boot_offset_s = offset
        t = unix_s - self.epoch_unix_s
        self.latest_t_s = t if self.latest_t_s is None else max(self.latest_t_s, t)
        return True

    def fleet_time_of_boot_ms(self, time_boot_ms: int) -> float | None:
        """Fleet time of a telemetry stamp, or None without a clock."""
        if self._boot_offset_s is None or self.epoch_unix_s is None:
            return None
        t = time_boot_ms * 1e-3 + self._boot_offset_s
        # Sub-ms rounding noise of the offset would make k = round(t/Δt) flicker.
        return round(t * 1000.0) / 1000.0

    def reset(self) -> None:
        """Forget the boot offset (after a reconnect the autopilot may have rebooted)."""
        self._boot_offset_s = None
        self.latest_t_s = None


class HostClock:
    """Fleet time from this computer's clock: t = speedup · (Unix − epoch).

    The interface of :class:`FleetClock`, so the companion's loop uses either. Telemetry is
    stamped with the fleet time of its reception; each stamp also feeds the autopilot's
    :class:`ClockSkew` (its ``time_boot_ms`` against fleet time).

    Parameters
    ----------
    epoch_unix_s : float or None
        The fleet epoch; None: ⌊Unix now⌋ at the first use (unless :meth:`set_epoch` first).
    speedup : float
        Fleet seconds per wall second (a SITL fleet at ``--speedup``); 1 on real vehicles.
    wall : callable
        Unix time now [s].
    """

    def __init__(
        self,
        epoch_unix_s: float | None = None,
        *,
        speedup: float = 1.0,
        wall: Callable[[], float] = time.time,
        skew_window_s: float = 30.0,
    ) -> None:
        if epoch_unix_s is not None and not (math.isfinite(epoch_unix_s) and epoch_unix_s >= 0):
            raise ValueError("epoch_unix_s must be finite and >= 0")
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError("speedup must be finite and > 0")
        self.epoch_unix_s = epoch_unix_s
        self.speedup = speedup
        self._wall = wall
        self.latest_t_s: float | None = None
        self.jumps = 0
        self.last_jump_s: float | None = None  # the latest SYSTEM_TIME step [s]
        self._system_offset_s: float | None = None  # the autopilot's Unix − boot time
        self.skew = ClockSkew(window_s=skew_window_s)

    @property
    def has_time(self) -> bool:
        """Always: this computer's clock is the fleet clock."""
        return True

    def set_epoch(self, epoch_unix_s: float) -> None:
        """Adopt the fleet's epoch (e.g. from ``…/clock``)."""
        if not (math.isfinite(epoch_unix_s) and epoch_unix_s >= 0):
            raise ValueError("epoch_unix_s must be finite and >= 0")
        if self.epoch_unix_s != epoch_unix_s:
            self.skew = ClockSkew(window_s=self.skew.window_s, reboots=self.skew.reboots)
        self.epoch_unix_s = epoch_unix_s

    def now_t_s(self) -> float:
        """Fleet time now [s]."""
        unix_s = self._wall()
        if self.epoch_unix_s is None:
            self.epoch_unix_s = float(math.floor(unix_s))
        t = host_fleet_time(unix_s, self.epoch_unix_s, self.speedup)
        if self.latest_t_s is not None and t < self.latest_t_s - 0.5:
            self.jumps += 1  # the system clock was stepped back
            self.latest_t_s = t
        self.latest_t_s = t if self.latest_t_s is None else max(self.latest_t_s, t)
        return t

    def on_system_time(self, time_unix_usec: int, time_boot_ms: int) -> bool:
        """The autopilot's Unix time does not make fleet time (its boot time feeds the skew
        through the stamps); a step of it against its boot time is counted in :attr:`jumps`."""
        unix_s = time_unix_usec * 1e-6
        if not math.isfinite(unix_s) or unix_s < _MIN_UNIX_S:
            return True
        offset = unix_s - time_boot_ms * 1e-3
        if self._system_offset_s is not None and abs(offset - self._system_offset_s) > _JUMP_S:
            self.jumps += 1
            self.last_jump_s = offset - self._system_offset_s
        self._system_offset_s = offset
        return True

    def fleet_time_of_boot_ms(self, time_boot_ms: int) -> float | None:
        """Fleet time of a telemetry message received now (its boot stamp feeds the skew)."""
        t = self.now_t_s()
        self.skew = observe_skew(self.skew, t, time_boot_ms * 1e-3)
        return t

    def reset(self) -> None:
        """Forget the autopilot's clock (after a reconnect it may have rebooted)."""
        self.skew = ClockSkew(window_s=self.skew.window_s, reboots=self.skew.reboots)
        self._system_offset_s = None


class RateLimiter:
    """Deadlines every ``period_s`` on a monotonic ``clock``; counts overruns.

    :meth:`due` is non-blocking (for a loop that polls sockets); :meth:`remaining_s` says how
    long the loop may wait for input before the next deadline.
    """

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be finite and > 0, got {period_s!r}")
        self.period_s = period_s
        self._clock = clock
        self.next_deadline_s = clock()
        self.overruns = 0
        self.ticks = 0

    def remaining_s(self) -> float:
        """Seconds until the next deadline (≤ 0: due)."""
        return self.next_deadline_s - self._clock()

    def due(self) -> bool:
        """True (and the deadline advanced) if the deadline has come."""
        now = self._clock()
        if now < self.next_deadline_s:
            return False
        self.ticks += 1
        if now - self.next_deadline_s > self.period_s:
            self.overruns += 1
            self.next_deadline_s = now + self.period_s  # re-phase, no burst
        else:
            self.next_deadline_s += self.period_s
        return True
