"""Sim-time pacing: a deadline-based rate limiter on a monotonic clock that reports overruns.

With ``--speedup X`` step k of length Δt is due at wall time ``start + k·Δt / X``. The limiter
keeps absolute deadlines (no drift from sleep jitter); a step that starts more than one period
late counts as an overrun and the schedule is re-phased instead of bursting to catch up.
``--lockstep`` does not use wall deadlines at all: the runtime waits for the companions.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["LoopStats", "RateLimiter"]


@dataclass
class LoopStats:
    """Loop timing in wall seconds: each period between steps, busy time, overruns."""

    periods_s: list[float] = field(default_factory=list)
    busy_s: list[float] = field(default_factory=list)
    overruns: int = 0
    keep: int = 100_000

    def add(self, period_s: float, busy_s: float) -> None:
        """Record one step (bounded memory: the oldest half is dropped when full)."""
        if len(self.periods_s) >= self.keep:
            del self.periods_s[: self.keep // 2]
            del self.busy_s[: self.keep // 2]
        self.periods_s.append(period_s)
        self.busy_s.append(busy_s)


class RateLimiter:
    """Deadlines every ``period_s`` wall seconds on ``clock`` (default ``time.monotonic``).

    Parameters
    ----------
    period_s : float
        Wall period (> 0): Δt / speedup.
    clock : callable
        Monotonic time source, s.
    """

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = period_s
        self._clock = clock
        now = clock()
        self.next_deadline_s = now
        self._last_tick_s: float | None = None
        self._tick_start_s = now
        self.stats = LoopStats()

    def remaining_s(self) -> float:
        """Wall seconds until the next deadline (≤ 0: due)."""
        return self.next_deadline_s - self._clock()

    def start_step(self) -> None:
        """Mark the start of a step (call when the deadline has come)."""
        now = self._clock()
        if self._last_tick_s is not None:
            self.stats.add(now - self._last_tick_s, self._tick_start_busy())
        self._last_tick_s = now
        self._tick_start_s = now
        if now - self.next_deadline_s > self.period_s:
            self.stats.overruns += 1
            self.next_deadline_s = now + self.period_s  # re-phase, no burst
        else:
            self.next_deadline_s += self.period_s

    def end_step(self, waited_s: float = 0.0) -> None:
        """Mark the end of a step's work (for the busy-time statistic, less ``waited_s`` spent
        waiting inside the step)."""
        self._busy = self._clock() - self._tick_start_s - waited_s

    def _tick_start_busy(self) -> float:
        return getattr(self, "_busy", 0.0)
