"""The peers: who is live, who we fuse with, our phase slot among them, joining late.

The live set comes from liveliness tokens; the neighbours are the scenario's graph among the
live trackers; a companion that starts after the fleet adopts a neighbour's estimate at its
first step. Our pose goes out to the peers each step, and the nearest peer's distance is
watched (one warning when closer than ``min_separation_m``).

Mixin of :class:`estimator.runtime.Companion` (see :mod:`estimator.companion.state`).
"""

from __future__ import annotations

import numpy as np

from estimator.companion.options import POSE_FANOUT_TRACKERS
from estimator.companion.state import _LOG, CompanionState, _Pending
from estimator.core.reference_path import phase_slots, rank_among_live
from estimator.core.scenario import GraphConfig, adjacency
from estimator.core.tracker import InformationMessage, TrackerState
from estimator.core.types import FloatArray
from estimator.wire import DekfMessage, PoseMessage, encode

# A peer whose DEKF or γ messages arrive is live for this many steps after its newest one, token
# or not: on a lossy link a liveliness declaration can be lost for good while the data flows,
# and two companions that disagree on who is live take the same slot (docs/design.md §5).
_HEARD_LIVE_STEPS = 10

# (graph, trackers, sysid) → the graph neighbours: the graph is fixed for a run, and the step
# loop asks every step.
_GRAPH_PEERS: dict[tuple[GraphConfig, int, int], tuple[int, ...]] = {}


class Membership(CompanionState):
    """Live set, neighbours, slots, the messages awaited, joining, separation."""

    def _note_heard(self, sysid: int, k: int) -> None:
        with self._live_lock:
            self._heard_k[sysid] = max(k, self._heard_k.get(sysid, k))

    def _note_reported(self, sysid: int, k: int, live: frozenset[int]) -> None:
        with self._live_lock:
            old = self._reported.get(sysid)
            if old is None or k >= old[0]:
                self._reported[sysid] = (k, live)

    def members(self, live: tuple[int, ...]) -> tuple[int, ...]:
        """``live`` and the companions that our live peers hear (their γ messages of the last
        :data:`_HEARD_LIVE_STEPS` steps): the count of phase slots (eq. 9).

        Links need not be transitive: two companions that cannot hear each other but both
        hear a third would otherwise count the same fleet minus each other and take the same
        slot. Only the peers' own sets are forwarded (one hop, never a union of unions), so a
        companion that leaves drops out as soon as nobody hears it.
        """
        last = self._last_k
        if last is None:
            return live
        members = set(live)
        with self._live_lock:
            for sysid, (k, theirs) in self._reported.items():
                if sysid in members and k >= last - _HEARD_LIVE_STEPS:
                    members |= theirs
        return tuple(sorted(members))

    def live(self) -> tuple[int, ...]:
        """Live companions' sysids, self included: the liveliness tokens, and the peers whose
        DEKF or γ messages of the last :data:`_HEARD_LIVE_STEPS` steps arrived."""
        last = self._last_k
        with self._live_lock:
            live = self._live | {self.sysid}
            if last is not None:
                live |= {s for s, k in self._heard_k.items() if k >= last - _HEARD_LIVE_STEPS}
            return tuple(sorted(live))

    def graph_peers(self) -> tuple[int, ...] | None:
        """This tracker's neighbours in a sparse graph (other than complete) over the scenario's
        ``trackers`` sysids; None with the complete graph, or for a sysid outside the graph."""
        graph, n = self.scenario.graph, self.scenario.trackers
        if graph.kind == "complete" or self.sysid > n:
            return None
        key = (graph, n, self.sysid)
        cached = _GRAPH_PEERS.get(key)
        if cached is None:
            row = adjacency(graph, n)[self.sysid - 1]
            cached = _GRAPH_PEERS[key] = tuple(int(s) + 1 for s in np.flatnonzero(row))
        return cached

    def pose_peers(self) -> tuple[int, ...] | None:
        """The peers whose poses this companion receives (``peer_poses``); None: every peer."""
        choice = self.options.peer_poses
        graph_peers = self.graph_peers()
        if choice == "all" or graph_peers is None:
            return None
        if choice == "auto" and self.scenario.trackers <= POSE_FANOUT_TRACKERS:
            return None
        return graph_peers

    def neighbours(self, live: tuple[int, ...]) -> tuple[int, ...]:
        """Live peers this tracker fuses with (the scenario's graph among known trackers).

        In a sparse graph a tracker hears only its graph neighbours (:meth:`graph_peers`), so
        it fuses with those of them that are live, whoever else joins.
        """
        peers = tuple(s for s in live if s != self.sysid)
        graph_peers = self.graph_peers()
        if graph_peers is not None:
            return tuple(s for s in peers if s in graph_peers)
        graph = self.scenario.graph
        if graph.kind == "complete":
            return peers
        n = max((*live, self.scenario.trackers))
        adj = adjacency(graph, n) if n <= self.scenario.trackers else None
        if adj is None:
            return peers
        return tuple(s for s in peers if adj[self.sysid - 1, s - 1])

    def _slot(self, live: tuple[int, ...]) -> float:
        cached = self._slot_of
        if cached is None or cached[0] != live:
            cached = (live, float(phase_slots(rank_among_live(self.sysid, live), len(live))))
            self._slot_of = cached
        return cached[1]

    def _awaited(self, p: _Pending) -> tuple[int, ...]:
        """The neighbours whose step-k messages the fusion waits for.

        Free running: all (the deadline bounds the wait). Lockstep: those with a liveliness
        token that were there at our first step or have sent a DEKF message since they joined
        — a companion whose token just appeared cannot send before the simulator's next step,
        which waits for us (waiting for it would stall the fleet until a timeout).
        """
        if not self.options.lockstep:
            return p.neighbours
        # Tokens only: a peer kept live by its recent messages may be dead, and waiting for it
        # would hold every step until the peer wait runs out.
        with self._live_lock:
            live = set(self._live)
        founders = self._founders or frozenset()
        heard = self._heard
        return tuple(s for s in p.neighbours if s in live and (s in founders or s in heard))

    def _peers_in(self, p: _Pending) -> bool:
        dekf, gamma = self.dekf_box.at(p.k), self.gamma_box.at(p.k)
        return all(s in dekf and s in gamma for s in self._awaited(p))

    def _fusable(self, p: _Pending, msg: DekfMessage) -> bool:
        """A peer's step-k message has our own message's shapes.

        Checked on arrival too, but the own filter can change after that (the target model
        chosen once the autopilot is identified): such a message is dropped, counted.
        """
        if np.shape(msg.information_vector) == np.shape(p.own.information_vector) and np.shape(
            msg.information_matrix
        ) == np.shape(p.own.information_matrix):
            return True
        self._invalid("dekf", "targets")
        return False

    def _join_from_peers(self, p: _Pending) -> None:
        """A late starter adopts a neighbour's message of step k as its own (its estimate) and
        the mean of the neighbours' (γ, γ̇) of step k."""
        dekf, gammas = self.dekf_box.at(p.k), self.gamma_box.at(p.k)
        sources = [s for s in p.neighbours if s in dekf and self._fusable(p, dekf[s])]
        if not sources:
            return  # try again next step (the first one may predate our subscriptions)
        source = dekf[sources[0]]
        p.own = InformationMessage(
            information_vector=np.array(source.information_vector),
            information_matrix=np.array(source.information_matrix),
        )
        peers = [gammas[s] for s in p.neighbours if s in gammas]
        if peers:
            self.state = TrackerState(
                mean=self.state.mean,
                covariance=self.state.covariance,
                gamma_rad=np.asarray(np.mean([m.gamma_rad for m in peers]), dtype=np.float64),
                gamma_rate_rad_s=np.asarray(
                    np.mean([m.gamma_rate_rad_s for m in peers]), dtype=np.float64
                ),
                held_centre_ned_m=self.state.held_centre_ned_m,
                held_radius_m=self.state.held_radius_m,
            )
        self._joining = False
        self.counters["joined"] = 1
        _LOG.info("sysid %d: joined at k=%d from sysid %d", self.sysid, p.k, source.sender)

    def _publish_pose(self, p: _Pending) -> None:
        msg = PoseMessage(
            sender=self.sysid,
            k=p.k,
            t_s=p.t_s,
            position_ned_m=p.position_ned_m,
            velocity_ned_mps=self._pose.velocity_ned_mps,
            attitude_rad=p.attitude_rad,
        )
        self._put(self._pub_pose, encode(msg, self.fleet))
        self._update_separation(p.position_ned_m)

    def _update_separation(self, position: FloatArray) -> None:
        peers = self.poses.fresh(2.0)
        if not peers:
            self._min_separation_m = None
            return
        # One array operation over the peers (a 20-UAV fleet has 19 poses each step).
        others = np.array([m.position_ned_m for m in peers.values()], dtype=np.float64)
        d = float(np.sqrt(np.min(np.sum((others - position) ** 2, axis=1))))
        self._min_separation_m = d
        if d < self.options.min_separation_m and not self._separation_warned:
            _LOG.warning("sysid %d: separation to a peer %.1f m < %.1f m", self.sysid, d,
                         self.options.min_separation_m)  # fmt: skip
        self._separation_warned = d < self.options.min_separation_m
