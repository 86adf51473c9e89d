"""The simulator's Zenoh side: ranges and truth publishing, ``truth.jsonl``, lockstep handshake.

Speaks only through :mod:`estimator.peer_bus` (the one zenoh import) and :mod:`estimator.wire`
(the payload formats). Zenoh callbacks run on zenoh threads and only fill mailboxes under a lock;
the runtime reads them from its loop.

- ``…/uav/<sysid>/ranges``: a :class:`~estimator.wire.RangesMessage` per measurement epoch
  (t = k·Δt, k), only the targets actually measured (and only ranges the wire can carry).
- ``…/uav/*/pose`` (``--targets-only``): decoded poses queued for the runtime, which judges them.
- ``…/truth``: a :class:`~estimator.wire.TruthMessage` every step.
- ``…/clock``: EPOCH at start (and every 10 s), STEP k in lockstep; ACKs from companions are
  collected per (k, sysid) with the MAVLink sequence of their setpoint.
- liveliness ``…/alive/uav/*``: the set of live companions.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
from pathlib import Path
from typing import IO, Any

import numpy as np

from estimator.core.types import FloatArray
from estimator.peer_bus import PeerBus, Publisher, Waker, ZenohOptions
from estimator.wire import (
    MAX_RANGE_M,
    SIMULATOR_SENDER,
    ClockKind,
    ClockMessage,
    PoseMessage,
    RangesMessage,
    TruthMessage,
    WireError,
    decode,
    decode_sample,
    encode,
    key_alive_all,
    key_all,
    key_clock,
    key_ranges,
    key_truth,
)

__all__ = ["TruthRecorder", "ZenohSide"]

logger = logging.getLogger(__name__)

_SIM_SENDER = SIMULATOR_SENDER  # companions obey STEPs of this sender only
#: Decoded poses waiting for the runtime; beyond this the oldest half is dropped (counted).
_POSE_BACKLOG = 8192


class TruthRecorder:
    """Appends to ``truth.jsonl`` (design §6), one line per step, flushed every ``flush_every``.

    A simulator restarted into the same folder appends; a last line cut short by a kill is cut
    off first. A failed write (a full disk) stops the recording with one warning line, and the
    simulator keeps running (:attr:`failed` says why).
    """

    def __init__(self, directory: Path, *, flush_every: int = 10) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / "truth.jsonl"
        _cut_torn_tail(self.path)
        self._file: IO[str] | None = self.path.open("a", encoding="utf-8")
        self._flush_every = flush_every
        self._buffer: list[str] = []
        self.lines = 0
        self.failed: str | None = None

    def write(self, record: dict[str, Any]) -> None:
        """Append one record."""
        if self._file is None:
            return
        self._buffer.append(json.dumps(record, separators=(",", ":")) + "\n")
        self.lines += 1
        if len(self._buffer) >= self._flush_every:
            self._flush()

    def _flush(self) -> None:
        if self._file is None or not self._buffer:
            return
        text = "".join(self._buffer)
        self._buffer.clear()
        try:
            self._file.write(text)
            self._file.flush()
        except OSError as exc:
            self.failed = exc.strerror or str(exc)
            logger.warning(
                "%s: recording stopped: %s (%d lines written)", self.path, self.failed, self.lines
            )
            file, self._file = self._file, None
            with contextlib.suppress(OSError):
                file.close()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        self._flush()
        if self._file is not None:
            file, self._file = self._file, None
            with contextlib.suppress(OSError):
                file.close()


def _cut_torn_tail(path: Path) -> None:
    """Cut a last line without its newline (a write cut short by a kill) off ``path``."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return
    if data and not data.endswith(b"\n"):
        with path.open("r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


class ZenohSide:
    """One PeerBus session for the simulator.

    Parameters
    ----------
    options : ZenohOptions
    fleet : str
    sysids : sequence of int
        The simulated vehicles.
    subscribe_poses : bool
        Collect ``…/uav/*/pose`` (``--targets-only``).
    """

    def __init__(
        self,
        options: ZenohOptions,
        *,
        fleet: str,
        sysids: tuple[int, ...],
        subscribe_poses: bool = False,
    ) -> None:
        self.fleet = fleet
        self.sysids = sysids
        self.counters: dict[str, int] = {}
        self._lock = threading.Lock()
        self._live: set[int] = set()
        self._acks: dict[int, dict[int, int]] = {}  # k -> sysid -> setpoint seq
        # Companions lockstep waits for: those present at the start, and joiners once they have
        # acknowledged a step (a joiner cannot before the step it first sees telemetry of).
        self._awaited: set[int] = set()
        self._new_poses: list[tuple[int, PoseMessage]] = []
        # An ACK (or a companion leaving) wakes the lockstep loop's select at once: the ACK is
        # sent just before the setpoint, but Zenoh is slower than the setpoint's UDP datagram.
        self.waker = Waker()
        self.bus = PeerBus(options)
        try:
            self._ranges: dict[int, Publisher] = {
                s: self.bus.publisher(key_ranges(fleet, s), drop_if_congested=False) for s in sysids
            }
            self._truth = self.bus.publisher(key_truth(fleet))
            self._clock = self.bus.publisher(key_clock(fleet), drop_if_congested=False)
            self.bus.subscribe(key_clock(fleet), self._on_clock)
            self.bus.subscribe(key_all(fleet, "clock"), self._on_clock)  # companions' ACKs
            self.bus.watch_liveliness(key_alive_all(fleet), self._on_alive)
            if subscribe_poses:
                self.bus.subscribe(key_all(fleet, "pose"), self._on_pose)
        except Exception:
            self.bus.close()
            raise

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def counts(self) -> dict[str, int]:
        """A copy of the counters (they are also written on zenoh threads)."""
        with self._lock:
            return dict(self.counters)

    def rejected(self) -> dict[str, int]:
        """The payloads received and rejected, by key kind and reason (``clock_invalid_length``,
        ``pose_invalid``, …): what the runtimes report with their dropped input."""
        with self._lock:
            return {k: v for k, v in self.counters.items() if "invalid" in k}

    # ------------------------------------------------------------------ callbacks (zenoh threads)

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            sysid = int(key.rsplit("/", 1)[1])
        except ValueError:
            return
        with self._lock:
            if alive:
                self._live.add(sysid)
            else:
                self._live.discard(sysid)
                self._awaited.discard(sysid)
        if not alive:
            self.waker.wake()

    def _on_clock(self, key: str, payload: bytes) -> None:
        try:
            message = decode_sample(key, payload, fleet=self.fleet, expected_type=ClockMessage)
        except WireError as exc:
            with self._lock:
                self._count(f"clock_invalid_{exc.reason}")
            return
        if message.kind is not ClockKind.ACK:
            return
        with self._lock:
            self._acks.setdefault(message.k, {})[message.sender] = message.setpoint_sequence
            if message.sender in self._live:
                self._awaited.add(message.sender)
        self.waker.wake()

    def _on_pose(self, key: str, payload: bytes) -> None:
        try:
            sysid = int(key.split("/")[-2])
            message = decode(
                payload, fleet=self.fleet, expected_sender=sysid, expected_type=PoseMessage
            )
        except (WireError, ValueError, IndexError):
            with self._lock:
                self._count("pose_invalid")
            return
        with self._lock:
            self._new_poses.append((sysid, message))
            if len(self._new_poses) > _POSE_BACKLOG:
                self._count("dropped_pose_backlog", _POSE_BACKLOG // 2)
                del self._new_poses[: _POSE_BACKLOG // 2]

    # ------------------------------------------------------------------ runtime side

    def await_companions(self, sysids: set[int]) -> None:
        """Wait for these companions' ACKs from now on (the ones present at the start)."""
        with self._lock:
            self._awaited |= sysids & self._live

    def awaited_sysids(self) -> set[int]:
        """Live companions whose ACK each lockstep step waits for."""
        with self._lock:
            return self._awaited & self._live

    def live_sysids(self) -> set[int]:
        """Sysids whose liveliness token is present."""
        with self._lock:
            return set(self._live)

    def acks(self, k: int) -> dict[int, int]:
        """ACKs received for step ``k``: sysid → setpoint MAVLink sequence."""
        with self._lock:
            return dict(self._acks.get(k, {}))

    def forget_acks_before(self, k: int) -> None:
        """Drop ACK bookkeeping of steps before ``k``."""
        with self._lock:
            for old in [key for key in self._acks if key < k]:
                del self._acks[old]

    def take_poses(self) -> list[tuple[int, PoseMessage]]:
        """The (sysid, pose) pairs received since the last call, in arrival order."""
        with self._lock:
            poses, self._new_poses = self._new_poses, []
        return poses

    def publish_ranges(
        self, sysid: int, *, k: int, t_s: float, target_ids: tuple[int, ...], range_m: FloatArray
    ) -> int:
        """Publish one vehicle's measured ranges (NaN entries = not measured, left out).

        Eq. (4) can give a slightly negative range very close to a target; the wire format
        requires ≥ 0, so such a value is sent as 0 and counted (``ranges_clipped``). A range the
        wire cannot carry (> ``MAX_RANGE_M`` or infinite) is left out; returns how many were.
        """
        values = np.asarray(range_m, dtype=np.float64)
        out_of_bounds = np.isinf(values) | (values > MAX_RANGE_M)
        measured = np.isfinite(values) & ~out_of_bounds
        if measured.any():
            kept = values[measured]
            if np.any(kept < 0.0):
                with self._lock:
                    self._count("ranges_clipped")
                kept = np.maximum(kept, 0.0)
            ids = np.asarray(target_ids, dtype=np.int64)[measured]
            message = RangesMessage(sender=sysid, k=k, t_s=t_s, target_ids=ids, range_m=kept)
            self._ranges[sysid].put(encode(message, self.fleet))
        return int(np.count_nonzero(out_of_bounds))

    def publish_truth(
        self,
        *,
        k: int,
        t_s: float,
        target_ids: tuple[int, ...],
        target_position_ned_m: FloatArray,
        target_velocity_ned_mps: FloatArray,
        vehicle_position_ned_m: FloatArray,
        vehicle_attitude_rad: FloatArray,
    ) -> None:
        """Publish the step's ground truth."""
        message = TruthMessage(
            k=k,
            t_s=t_s,
            target_ids=np.asarray(target_ids, dtype=np.int64),
            target_position_ned_m=target_position_ned_m,
            target_velocity_ned_mps=target_velocity_ned_mps,
            vehicle_sysids=np.asarray(self.sysids, dtype=np.int64),
            vehicle_position_ned_m=vehicle_position_ned_m,
            vehicle_attitude_rad=vehicle_attitude_rad,
        )
        self._truth.put(encode(message, self.fleet))

    def publish_step(self, *, k: int, t_s: float) -> None:
        """Lockstep: step k starts at fleet time t_s."""
        message = ClockMessage(kind=ClockKind.STEP, sender=_SIM_SENDER, k=k, t_s=t_s)
        self._clock.put(encode(message, self.fleet))

    def publish_epoch(self, *, k: int, t_s: float, epoch_unix_s: float) -> None:
        """The fleet epoch (fleet time = Unix time − epoch)."""
        message = ClockMessage(
            kind=ClockKind.EPOCH, sender=_SIM_SENDER, k=k, t_s=t_s, epoch_unix_s=epoch_unix_s
        )
        self._clock.put(encode(message, self.fleet))

    def close(self) -> None:
        """Close the session (declarations are undeclared by PeerBus.close)."""
        self.bus.close()
        self.waker.close()
