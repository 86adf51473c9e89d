"""Fleet time on real autopilots: the host clock, the autopilot's drift against it, pose timing.

A fleet of real autopilots has no common simulated clock: every ArduPilot or PX4 SITL instance
keeps its own, and at a speedup each runs as fast as its CPU share allows, so their SYSTEM_TIME
clocks drift apart (seconds within minutes). The companions of such a fleet step on the *host*
clock instead (NTP/GPS-disciplined on real companion computers, one clock for a fleet on one
machine):

    t = speedup · (Unix − epoch),   k = ⌊t / Δt⌋

and measure how far their own autopilot's clock (its ``time_boot_ms``) drifts from it. Pure
functions and frozen dataclasses; the caller passes every time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from estimator.core.types import FloatArray

__all__ = [
    "ClockSkew",
    "extrapolate_position",
    "host_fleet_time",
    "host_step",
    "observe_skew",
]

#: Skew samples are kept this far apart (s of fleet time) over the window.
_SAMPLE_SPACING_S = 0.5
_MAX_TIME_S = 1e12


def host_fleet_time(unix_s: float, epoch_unix_s: float, speedup: float) -> float:
    """Fleet time t = speedup · (Unix − epoch) [s], rounded to the ms (no k flicker)."""
    return round(speedup * (unix_s - epoch_unix_s) * 1000.0) / 1000.0


def host_step(t_s: float, dt_s: float) -> int:
    """The step that has begun at fleet time t: k = ⌊t/Δt⌋ (1 µs tolerance for rounding)."""
    return math.floor(t_s / dt_s + 1e-6)


@dataclass(frozen=True, slots=True, kw_only=True)
class ClockSkew:
    """The autopilot's clock against the fleet clock, over a sliding window.

    ``samples`` holds one (fleet t, autopilot boot time) pair per :data:`_SAMPLE_SPACING_S`
    bucket of fleet time, oldest first, covering ``window_s``: the pair with the smallest
    t − boot of its bucket, since a telemetry message received late (a busy machine, a slow
    link) only ever makes t − boot larger. Both clocks are in simulated seconds, so an autopilot
    that keeps up has ``lag_s`` ≈ 0 and ``rate`` ≈ 1 at any speedup.
    """

    window_s: float = 30.0
    samples: tuple[tuple[float, float], ...] = ()
    reboots: int = 0

    @property
    def span_s(self) -> float:
        """Fleet seconds the window covers."""
        return self.samples[-1][0] - self.samples[0][0] if len(self.samples) > 1 else 0.0

    def _ends(self) -> tuple[tuple[float, float], tuple[float, float]] | None:
        """The least-delayed sample among the first and among the last three buckets."""
        if len(self.samples) < 2:
            return None
        ends = min(3, len(self.samples) // 2) or 1
        first = min(self.samples[:ends], key=lambda s: s[0] - s[1])
        last = min(self.samples[-ends:], key=lambda s: s[0] - s[1])
        return first, last

    @property
    def lag_s(self) -> float:
        """How far the autopilot's clock fell behind the fleet clock over the window [s]
        (negative: ahead)."""
        ends = self._ends()
        if ends is None:
            return 0.0
        (t0, b0), (t1, b1) = ends
        return (t1 - t0) - (b1 - b0)

    @property
    def rate(self) -> float:
        """Autopilot seconds per fleet second over the window (1.0: keeping up)."""
        ends = self._ends()
        if ends is None or ends[1][0] <= ends[0][0]:
            return 1.0
        (t0, b0), (t1, b1) = ends
        return (b1 - b0) / (t1 - t0)


def observe_skew(skew: ClockSkew, t_s: float, boot_s: float) -> ClockSkew:
    """Add one telemetry stamp: fleet time of reception ``t_s``, the autopilot's ``boot_s``.

    A boot time that goes back (the autopilot rebooted) or a fleet time that goes back starts
    the window again (counted in ``reboots`` for the former).
    """
    if not (abs(t_s) < _MAX_TIME_S and abs(boot_s) < _MAX_TIME_S):
        return skew  # NaN, inf or absurd (beyond 30,000 years): no clock to compare
    samples = skew.samples
    if samples:
        last_t, last_b = samples[-1]
        if boot_s < last_b - 1.0:  # (messages a few ms out of order are no reboot)
            return replace(skew, samples=((t_s, boot_s),), reboots=skew.reboots + 1)
        if t_s < last_t - _SAMPLE_SPACING_S:
            return replace(skew, samples=((t_s, boot_s),))
        if math.floor(t_s / _SAMPLE_SPACING_S) == math.floor(last_t / _SAMPLE_SPACING_S):
            if t_s - boot_s < last_t - last_b:  # less delayed: the bucket's new representative
                return replace(skew, samples=(*samples[:-1], (t_s, boot_s)))
            return skew
    kept = (*samples, (t_s, boot_s))
    # Keep one sample older than the window start so that the span covers the window.
    while len(kept) > 2 and kept[1][0] <= t_s - skew.window_s:
        kept = kept[1:]
    return replace(skew, samples=kept)


def extrapolate_position(
    position_ned_m: FloatArray,
    velocity_ned_mps: FloatArray,
    from_t_s: float,
    to_t_s: float,
    max_s: float,
) -> FloatArray:
    """The position at ``to_t_s`` by constant velocity from ``from_t_s``, over at most ``max_s``
    either way (a stale pose is not carried further than that)."""
    ahead = min(max_s, max(-max_s, to_t_s - from_t_s))
    out: FloatArray = np.asarray(position_ned_m, dtype=np.float64) + ahead * np.asarray(
        velocity_ned_mps, dtype=np.float64
    )
    return out
