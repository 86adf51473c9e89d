"""Thread-safe mailboxes between the transport callbacks and the companion's loop.

Zenoh (and MAVLink) deliver on their own threads; callbacks only ``put`` here and return. The
runtime reads at the start of its tick (STYLE.md "one way for the data to flow"):

- :class:`StepMailbox`: DEKF and γ messages kept per (peer, k) for the last few steps, so peers
  one or two steps apart still fuse (docs/design.md §5);
- :class:`LatestMailbox`: poses and status, the latest per peer with its age;
- :class:`DropCounters`: why messages were dropped (wire reasons, "stale", "late", …).

Times are monotonic seconds passed in by the caller or read from ``clock``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

__all__ = ["DropCounters", "LatestMailbox", "Stamped", "StepMailbox"]

T = TypeVar("T")


class DropCounters:
    """Counts of dropped messages by reason (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def add(self, reason: str, n: int = 1) -> None:
        """Count ``n`` drops for ``reason``."""
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + n

    def snapshot(self) -> dict[str, int]:
        """A copy of the counters."""
        with self._lock:
            return dict(self._counts)

    def total(self) -> int:
        """All drops."""
        with self._lock:
            return sum(self._counts.values())


class StepMailbox(Generic[T]):
    """Messages per (sender, k), keeping the ``keep_steps`` newest steps.

    Parameters
    ----------
    keep_steps : int
        Steps older than ``newest_k − keep_steps`` are forgotten (and later arrivals for them
        are dropped as "stale").
    drops : DropCounters, optional
        Where "stale" and "duplicate" drops are counted.
    """

    def __init__(self, keep_steps: int = 8, drops: DropCounters | None = None) -> None:
        if keep_steps < 1:
            raise ValueError("keep_steps must be >= 1")
        self._keep = keep_steps
        self._lock = threading.Lock()
        self._by_k: dict[int, dict[int, T]] = {}
        self._floor_k: int | None = None
        self.drops = drops if drops is not None else DropCounters()

    def put(self, sender: int, k: int, message: T) -> bool:
        """Store ``message``; False (counted) if it is stale or a duplicate of (sender, k)."""
        with self._lock:
            if self._floor_k is not None and k < self._floor_k:
                self.drops.add("stale")
                return False
            slot = self._by_k.setdefault(k, {})
            if sender in slot:
                self.drops.add("duplicate")
                return False
            slot[sender] = message
            newest = max(self._by_k)
            floor = newest - self._keep + 1
            for old in [key for key in self._by_k if key < floor]:
                del self._by_k[old]
            return True

    def at(self, k: int) -> dict[int, T]:
        """Messages of step ``k`` by sender (a copy)."""
        with self._lock:
            return dict(self._by_k.get(k, {}))

    def newest(self, sender: int | None = None) -> tuple[int, int, T] | None:
        """(k, sender, message) of the newest step held (from ``sender`` if given)."""
        with self._lock:
            for k in sorted(self._by_k, reverse=True):
                slot = self._by_k[k]
                for s in sorted(slot):
                    if sender is None or s == sender:
                        return k, s, slot[s]
            return None

    def forget_before(self, k: int) -> None:
        """Drop steps before ``k``; later arrivals for them count as "stale"."""
        with self._lock:
            self._floor_k = k if self._floor_k is None else max(self._floor_k, k)
            for old in [key for key in self._by_k if key < k]:
                del self._by_k[old]

    def reset(self) -> None:
        """Forget everything, including the stale floor (fleet time went backwards)."""
        with self._lock:
            self._by_k.clear()
            self._floor_k = None


@dataclass(frozen=True, slots=True)
class Stamped(Generic[T]):
    """A message with its monotonic arrival time."""

    message: T
    received_s: float


class LatestMailbox(Generic[T]):
    """The latest message per peer with its arrival time (monotonic ``clock``)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: dict[int, Stamped[T]] = {}

    def put(self, sender: int, message: T) -> None:
        """Replace ``sender``'s latest message."""
        now = self._clock()
        with self._lock:
            self._latest[sender] = Stamped(message, now)

    def get(self, sender: int) -> tuple[T, float] | None:
        """(message, age in s) of ``sender``, or None."""
        with self._lock:
            item = self._latest.get(sender)
        if item is None:
            return None
        return item.message, self._clock() - item.received_s

    def fresh(self, max_age_s: float) -> dict[int, T]:
        """Latest messages no older than ``max_age_s``, by sender."""
        now = self._clock()
        with self._lock:
            return {
                s: item.message
                for s, item in self._latest.items()
                if now - item.received_s <= max_age_s
            }

    def discard(self, sender: int) -> None:
        """Forget ``sender`` (it left)."""
        with self._lock:
            self._latest.pop(sender, None)
