"""One filter step in two phases (see :mod:`estimator.runtime`).

Phase A (:meth:`Stepping._begin_step`): the ranges that arrived, the correction, the own DEKF
and γ messages out, missed steps predicted over. Phase B (:meth:`Stepping._finish_step`), once
the peers' messages are in or the fusion deadline passed: Metropolis fusion, prediction and
the law, the lockstep ACK, the setpoint, the pose and the record. A step that fails on its
input is retried without it (counted in ``step_errors``), never crashes the loop.

Mixin of :class:`estimator.runtime.Companion` (see :mod:`estimator.companion.state`).
"""

from __future__ import annotations

import queue
from typing import Any

import numpy as np

from estimator.clock import HostClock
from estimator.companion.state import (
    _HOST_POSE_MAX_AGE_S,
    _LOG,
    _STEP_WINDOW,
    CompanionState,
    _Pending,
)
from estimator.core.dekf import metropolis_row
from estimator.core.engagement import commanding as is_commanding
from estimator.core.fleet_time import extrapolate_position
from estimator.core.initialiser import initialise_tracker
from estimator.core.rotation import euler_to_rotation
from estimator.core.tracker import (
    InformationMessage,
    RangeCheck,
    StepDiagnostics,
    TrackerState,
    correct,
    correct_with_check,
    fuse_predict_control,
    predict_only,
)
from estimator.core.types import FloatArray
from estimator.wire import ClockKind, ClockMessage, DekfMessage, GammaMessage, RangesMessage, encode


class Stepping(CompanionState):
    """Phase A (correct, publish) and phase B (fuse, law, ACK, setpoint, record)."""

    def _take_ranges(self, k: int) -> tuple[FloatArray, list[dict[str, Any]]]:
        ranges = np.full(len(self.target_ids), np.nan)
        used: list[dict[str, Any]] = []
        held: list[RangesMessage] = []
        while True:
            try:
                msg = self._ranges.get_nowait()
            except queue.Empty:
                break
            if msg.k > k:
                held.append(msg)  # sensed after this step: next one
                continue
            for tid, rng in zip(msg.target_ids, msg.range_m, strict=True):
                j = self._target_index.get(int(tid))
                if j is None:
                    self.drops.add("ranges_unknown_target")
                    continue
                ranges[j] = float(rng)
                used.append({"id": int(tid), "t_s": msg.t_s, "range_m": float(rng)})
        for msg in held:
            self._ranges.put(msg)
        return ranges, used

    def _note_range_check(self, check: RangeCheck, used: list[dict[str, Any]]) -> None:
        """Count gated / down-weighted ranges; add each used range's NIS and weight."""
        gated = int(np.count_nonzero(check.gated))
        if gated:
            self._count("ranges_gated", gated)
        weighted = int(np.count_nonzero(check.down_weighted))
        if weighted:
            self._count("ranges_down_weighted", weighted)
        index = {int(t): j for j, t in enumerate(self.target_ids.tolist())}
        for entry in used:
            j = index.get(int(entry["id"]))
            if j is not None and bool(check.present[j]):
                entry["nis"] = float(check.nis[j])
                entry["weight"] = float(check.weight[j])

    def _begin_step(self, k: int, t_s: float) -> None:
        """Phase A: correction with this step's ranges; publish the own DEKF and γ messages."""
        now = self._clock()
        last = self._last_k
        if last is not None:
            if k <= last:
                if k < last - _STEP_WINDOW:  # fleet time went back (restart): start over
                    _LOG.warning("sysid %d: fleet time went back to k=%d", self.sysid, k)
                    self._last_k = None
                    self.dekf_box.reset()
                    self.gamma_box.reset()
                return
            if k - last > 1:
                self.state = predict_only(self.params, self.state, k - last - 1)
                self._count("overruns")
                self._count("missed_steps", k - last - 1)
        elif k > 0:
            self._joining = True  # started late: adopt a neighbour's estimate at phase B
        if self._last_step_start_s is not None and last is not None:
            per_step = (now - self._last_step_start_s) / max(1, k - last)
            self._step_wall_s = 0.8 * self._step_wall_s + 0.2 * per_step
        self._last_step_start_s = now
        pose = self._pose
        assert pose.position_ned_m is not None and pose.attitude_rad is not None
        position = pose.position_ned_m.copy()
        if isinstance(self.fleet_clock, HostClock) and pose.position_t_s is not None:
            # Stamped on reception: carried to the step's time at the measured velocity.
            position = extrapolate_position(
                position, pose.velocity_ned_mps, pose.position_t_s, t_s, _HOST_POSE_MAX_AGE_S
            )
        attitude = pose.attitude_rad.copy()
        ranges, used = self._take_ranges(k)
        if self._initialiser is not None and self._init_window is not None:
            self._init_window, self.state, ranges, handed = initialise_tracker(
                self.params.model, self._initialiser, self._init_window, self.state,
                ranges, position, t_s,
            )  # fmt: skip
            if handed.any():
                self._count("tracks_initialised", int(np.count_nonzero(handed)))
                _LOG.info("sysid %d: tracks initialised at k=%d: %s", self.sysid, k,
                          self.target_ids[handed].tolist())  # fmt: skip
        try:
            with np.errstate(all="ignore"):
                corrected, own, check = correct_with_check(
                    self.params, self.state, ranges, position
                )
            _check_finite(own.information_vector, own.information_matrix)
            self._note_range_check(check, used)
        except (ValueError, np.linalg.LinAlgError) as exc:
            # Never crash on input: skip this step's ranges (counted) and go on.
            self._count("step_errors")
            _LOG.warning("sysid %d: step %d ranges not used: %s", self.sysid, k, exc)
            used = []
            corrected, own = correct(
                self.params, self.state, np.full(len(self.target_ids), np.nan), position
            )
        self.state = corrected
        live = self.live()
        if self._founders is None:
            self._founders = frozenset(live) - {self.sysid}
        neighbours = self.neighbours(live)
        members = self.members(live)
        dekf = DekfMessage(
            sender=self.sysid,
            k=k,
            t_s=t_s,
            degree=len(neighbours),
            target_ids=self.target_ids,
            information_vector=own.information_vector,
            information_matrix=own.information_matrix,
        )
        gamma = GammaMessage(
            sender=self.sysid,
            k=k,
            t_s=t_s,
            gamma_rad=float(self.state.gamma_rad),
            gamma_rate_rad_s=float(self.state.gamma_rate_rad_s),
            slot_rad=self._slot(members),
            live_sysids=np.asarray(live, dtype=np.int64),
        )
        self._put(self._pub_dekf, encode(dekf, self.fleet))
        self._put(self._pub_gamma, encode(gamma, self.fleet))
        deadline = now + self.options.fusion_deadline_fraction * self._step_wall_s
        self._pending = _Pending(
            k=k,
            t_s=t_s,
            own=own,
            started_s=now,
            deadline_s=deadline,
            position_ned_m=position,
            attitude_rad=attitude,
            ranges=used,
            neighbours=neighbours,
            live=live,
            members=members,
            input_s=self._tick_started_s,
            published_s=self._clock(),
        )

    def _fusion_due(self, p: _Pending) -> bool:
        if self._peers_in(p):
            return True
        now = self._clock()
        if self._last_k is None and p.k > 0:
            return True  # a late start: peers' messages of k may predate our subscriptions
        if self.options.lockstep:
            return now - p.started_s > self.options.lockstep_peer_wait_s
        return now >= p.deadline_s

    def _finish_step(self, p: _Pending) -> None:
        """Phase B: fuse, law, setpoint, ACK, records."""
        fusing_s = self._clock()
        if self._joining:
            self._join_from_peers(p)
        dekf, gammas = self.dekf_box.at(p.k), self.gamma_box.at(p.k)
        present = [s for s in p.neighbours if s in dekf and self._fusable(p, dekf[s])]
        missing = len(p.neighbours) - len(present)
        if missing:
            self._count("fused_partial")
        weights = metropolis_row(
            len(p.neighbours), np.asarray([dekf[s].degree for s in present], dtype=np.float64),
            missing_peers=missing,
        )  # fmt: skip
        vectors = np.stack(
            [p.own.information_vector, *(np.asarray(dekf[s].information_vector) for s in present)]
        )
        matrices = np.stack(
            [p.own.information_matrix, *(np.asarray(dekf[s].information_matrix) for s in present)]
        )
        g_peers = [s for s in p.neighbours if s in gammas]
        neighbour_gamma = np.asarray([gammas[s].gamma_rad for s in g_peers], dtype=np.float64)
        neighbour_rate = np.asarray([gammas[s].gamma_rate_rad_s for s in g_peers], dtype=np.float64)
        slot = self._slot(p.members)
        position_law = p.position_ned_m + np.array([0.0, 0.0, self.options.height_offset_m])
        yaw = float(p.attitude_rad[2])
        if self.profile == "velocity":
            if self._virtual_rotation is None or not is_commanding(self._eng):
                self._virtual_rotation = euler_to_rotation(np.array([0.0, 0.0, yaw]))
            law_rotation = self._virtual_rotation
        else:
            law_rotation = euler_to_rotation(p.attitude_rad)
        state_k = self.state

        def step(
            w: FloatArray, zs: FloatArray, oms: FloatArray, gn: FloatArray, gr: FloatArray
        ) -> tuple[TrackerState, FloatArray, FloatArray, StepDiagnostics]:
            with np.errstate(all="ignore"):
                out = fuse_predict_control(
                    self.params,
                    state_k,
                    w,
                    InformationMessage(information_vector=zs, information_matrix=oms),
                    gn,
                    gr,
                    np.ones(len(gn)),
                    np.asarray(slot),
                    position_law,
                    law_rotation,
                    p.t_s,
                )
            _check_finite(out[0].mean, out[0].covariance, out[1], out[0].gamma_rad)
            return out

        try:
            self.state, u, _gamma, diag = step(
                weights, vectors, matrices, neighbour_gamma, neighbour_rate
            )
        except (ValueError, np.linalg.LinAlgError) as exc:
            # A peer's message that passed validation still broke the step: fuse alone.
            self._count("step_errors")
            _LOG.warning("sysid %d: step %d fused without peers: %s", self.sysid, p.k, exc)
            present, g_peers = [], []
            self.state, u, _gamma, diag = step(
                np.ones(1), vectors[:1], matrices[:1], np.zeros(0), np.zeros(0)
            )
        self._last_diag = diag
        self._engage_tick()
        if self.options.lockstep and self.link.can_send():
            # The ACK names the sequence the setpoint below will carry; sent first so that the
            # simulator, woken by the setpoint's datagram, finds both.
            ack = ClockMessage(
                kind=ClockKind.ACK,
                sender=self.sysid,
                k=p.k,
                t_s=p.t_s,
                setpoint_sequence=self.link.next_seq(),
            )
            self._put(self._pub_clock, encode(ack, self.fleet))
        setpoint, seq = self._send_setpoint(u, law_rotation)
        latency: float | None = None
        processing: float | None = None
        if seq is not None:  # input read at the tick that began the step → setpoint sent
            sent_s = self._clock()
            latency = sent_s - p.input_s
            # Our own work on that path: phase A up to publishing, phase B up to the setpoint
            # (the rest is waiting for the neighbours' messages of step k).
            processing = (p.published_s - p.input_s) + (sent_s - fusing_s)
            self.latency_s.append(latency)
            if len(self.latency_s) > 100_000:
                del self.latency_s[:50_000]
        self._publish_pose(p)
        self._write_record(
            p, state_k, diag, u, setpoint, dekf, present, gammas, g_peers, slot,
            position_law, law_rotation, latency, processing,
        )  # fmt: skip
        self._last_k = p.k
        self._count("steps")
        self._pending = None
        self.dekf_box.forget_before(p.k + 1)
        self.gamma_box.forget_before(p.k + 1)


def _check_finite(*arrays: FloatArray) -> None:
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise ValueError("non-finite filter quantities")
