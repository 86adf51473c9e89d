"""What arrives from the peers and the simulator over Zenoh, into the mailboxes.

The subscriptions and publishers are declared here. Each callback decodes, validates (the fleet,
the step window, the targets) and stores; an invalid sample is dropped and counted in
``dropped``. A callback never steps: it only wakes the loop when the pending step's set of peer
messages is complete, a STEP arrives or a peer leaves. ``track start``/``stop`` queries are
queued for the engagement (a refused start is answered at once).

Mixin of :class:`estimator.runtime.Companion` (see :mod:`estimator.companion.state`).
"""

from __future__ import annotations

import numpy as np

from estimator.clock import HostClock, step_of
from estimator.companion.state import _STEP_WINDOW, CompanionState
from estimator.core.fleet_time import host_step
from estimator.peer_bus import Publisher
from estimator.wire import (
    ClockKind,
    ClockMessage,
    DekfMessage,
    GammaMessage,
    PoseMessage,
    RangesMessage,
    WireError,
    check_step_window,
    decode_command,
    decode_sample,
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

_MAX_RANGE_M = 100_000.0  # messages further than this from the current step are invalid ("window")


class ZenohInbox(CompanionState):
    """Zenoh callbacks: decode, validate, store in the mailboxes, wake the loop."""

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
        graph_peers = self.graph_peers()
        if graph_peers is None:
            bus.subscribe(key_all(fleet, "dekf"), self._on_dekf)
            bus.subscribe(key_all(fleet, "gamma"), self._on_gamma)
        else:
            # A sparse graph: only the neighbours' DEKF and γ are fused, so only theirs are
            # received and decoded (on a 20-ring, 2 of 19 peers' messages: the fan-out).
            for peer in graph_peers:
                bus.subscribe(key_dekf(fleet, peer), self._on_dekf)
                bus.subscribe(key_gamma(fleet, peer), self._on_gamma)
        pose_peers = self.pose_peers()
        if pose_peers is None:
            bus.subscribe(key_all(fleet, "pose"), self._on_pose)
        else:
            for peer in pose_peers:  # the separation watch over the graph neighbours
                bus.subscribe(key_pose(fleet, peer), self._on_pose)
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
            self._note_heard(msg.sender, msg.k)
            self.dekf_box.put(msg.sender, msg.k, msg)
            self._wake_if_fusable(msg.k)

    def _on_gamma(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=GammaMessage)
        except WireError as exc:
            self._invalid("gamma", exc.reason)
            return
        if msg.sender != self.sysid and self._in_window("gamma", msg.k):
            self._note_heard(msg.sender, msg.k)
            self._note_reported(msg.sender, msg.k, frozenset(int(s) for s in msg.live_sysids))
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
