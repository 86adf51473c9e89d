"""``--targets-only``: vessels and range sensors alone, stepped on the fleet's poses.

The simulator without vehicles or MAVLink, for fleets flown by real autopilot SITLs behind
companions: :class:`TargetsOnly` judges the poses it receives over Zenoh
(:func:`~vehicle_sim.core.pose_check.check_pose`), interpolates them to each step, measures and
publishes the ranges and records the truth. Its state (pose histories, the next step, the seed's
generators) is its own; it shares only the options, the Zenoh side and the drop accounting
(:mod:`vehicle_sim.drops`) with the full simulator.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from estimator.wire import PoseMessage
from vehicle_sim.core.pose_check import PoseBounds, check_pose
from vehicle_sim.core.range_sensor import (
    RangeSensorParams,
    draw_outlier_epochs,
    draw_sensor_epoch,
    draw_sensor_epochs,
    is_measurement_step,
    measurement_period_steps,
    outlier_rng,
    sensor_rngs,
)
from vehicle_sim.core.world import (
    VesselTrack,
    WorldState,
    interpolate_position,
    measure,
    vessel_from_config,
    vessel_track,
)
from vehicle_sim.drops import DROP_REPORT_S, publish_ranges_guarded, warn_once
from vehicle_sim.options import SimOptions
from vehicle_sim.zenoh_side import TruthRecorder, ZenohSide

__all__ = ["TargetsOnly"]

logger = logging.getLogger("vehicle_sim.runtime")  # the simulator's one log name (CLI quiets it)

# The seed's draws of the epochs before the first pose are replayed in chunks of about this many
# numbers, and not at all beyond _MAX_SKIPPED_DRAWS (a pose from years after the fleet epoch
# must not stall the start; the noise then differs from the batch runner's).
_DRAW_CHUNK = 1_000_000
_MAX_SKIPPED_DRAWS = 200_000_000
_POSE_HISTORY = 64  # accepted poses kept per vehicle (trimmed to half when exceeded)


class TargetsOnly:
    """``--targets-only``: vessels and range sensors alone, driven by the fleet's poses.

    The vehicles are someone else's (ArduPilot or PX4 SITL behind companions that publish
    ``…/uav/<sysid>/pose``). Step k (t = k·Δt) is processed once every vehicle seen so far has a
    pose at or after t (or the newest pose is ``wait_s`` ahead of t); positions are interpolated
    to t (extrapolated ≤ ``max_extrapolation_s``). Each measurement epoch draws the seed's (N, M)
    numbers, as the batch runner does, and publishes ranges for the vehicles with a position.

    Implausible poses (:func:`~vehicle_sim.core.pose_check.check_pose`: far from the fleet
    origin, too fast, too far ahead of the fleet or behind the step) are dropped and counted
    (``dropped_pose_<reason>``); a range the wire cannot carry is dropped too
    (``dropped_range_bound``): the other vehicles still get theirs. One warning per sysid and
    reason, a summary every ``DROP_REPORT_S`` wall s when there were new drops.

    Parameters
    ----------
    options : SimOptions
        ``zenoh`` is required; ``endpoint``/``start``/``vehicle_model`` are not used.
    """

    def __init__(
        self,
        options: SimOptions,
        *,
        wait_s: float = 0.5,
        max_extrapolation_s: float = 0.3,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if options.zenoh is None:
            raise ValueError("--targets-only needs Zenoh (drop --no-zenoh)")
        scenario = options.scenario
        self.options = options
        self.dt_s = scenario.dt_s
        self.wait_s = wait_s
        self.max_extrapolation_s = max_extrapolation_s
        self.pose_bounds = PoseBounds(max_horizontal_m=options.max_pose_distance_m)
        self._clock = clock
        self.sysids = tuple(range(1, options.vehicles + 1))
        self.vessel_ids = tuple(v.id for v in scenario.vessels)
        steps = scenario.steps
        if options.duration_s is not None:
            steps = max(steps, math.ceil(options.duration_s / self.dt_s))
        self.track: VesselTrack = vessel_track(
            [vessel_from_config(v) for v in scenario.vessels],
            dt_s=self.dt_s,
            steps=steps,
            rng=np.random.default_rng([options.seed, 2]),
        )
        sensor = scenario.sensor
        self.sensor = RangeSensorParams(
            sigma_m=sensor.sigma_m,
            interval_s=sensor.interval_s,
            dropout_probability=sensor.dropout_probability,
            max_range_m=sensor.max_range_m,
            outlier_probability=sensor.outlier_probability,
            outlier_min_m=sensor.outlier_min_m,
            outlier_max_m=sensor.outlier_max_m,
        )
        self._rngs = sensor_rngs(options.seed)
        self._outlier_rng = outlier_rng(options.seed)
        self.stop_event = threading.Event()
        self.counters: dict[str, int] = {}
        self.next_k: int | None = None
        self._history: dict[int, list[PoseMessage]] = {}
        self._newest_t_s: float | None = None
        self._warned: set[tuple[int, str]] = set()
        self._reported_drops = 0
        self.recorder = TruthRecorder(options.record_dir) if options.record_dir else None
        try:
            self.zenoh: ZenohSide = ZenohSide(
                options.zenoh, fleet=scenario.fleet, sysids=self.sysids, subscribe_poses=True
            )
        except Exception:
            if self.recorder is not None:
                self.recorder.close()
            raise

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def _drop(self, sysid: int, key: str, detail: str, n: int = 1) -> None:
        self._count(key, n)
        warn_once(self._warned, sysid, key, detail)

    def dropped(self) -> dict[str, int]:
        """Counts of dropped input by reason."""
        counts = {k: v for k, v in self.zenoh.counts().items() if k.startswith("dropped")}
        counts.update(self.zenoh.rejected())
        counts.update({k: v for k, v in self.counters.items() if k.startswith("dropped")})
        return counts

    def _report_drops(self) -> None:
        counts = self.dropped()
        total = sum(counts.values())
        new = total - self._reported_drops
        if new > 0:
            self._reported_drops = total
            logger.warning("dropped %d bad messages (total %d): %s", new, total, counts)

    def _accept_poses(self) -> None:
        """Judge the poses received since the last call; keep the plausible ones."""
        step_t_s = None if self.next_k is None else self.next_k * self.dt_s
        for sysid, pose in self.zenoh.take_poses():
            if sysid not in self.sysids:
                continue
            rejection = check_pose(
                pose.t_s,
                pose.position_ned_m,
                pose.velocity_ned_mps,
                self.pose_bounds,
                fleet_newest_t_s=self._newest_t_s,
                step_t_s=step_t_s,
            )
            if rejection is not None:
                self._drop(
                    sysid, f"dropped_pose_{rejection.reason}", f"pose dropped: {rejection.detail}"
                )
                continue
            history = self._history.setdefault(sysid, [])
            history.append(pose)
            if len(history) > _POSE_HISTORY:
                del history[: _POSE_HISTORY // 2]
            if self._newest_t_s is None or pose.t_s > self._newest_t_s:
                self._newest_t_s = pose.t_s

    def _skip_epochs(self, k_start: int) -> None:
        """Draw (and discard) the seed's numbers of the epochs at k < ``k_start``."""
        n, m = len(self.sysids), len(self.vessel_ids)
        period = measurement_period_steps(self.dt_s, self.sensor.interval_s)
        epochs = -(-k_start // period)  # k = 0, period, 2·period, … < k_start
        if epochs * n * m > _MAX_SKIPPED_DRAWS:
            logger.warning(
                "first pose at t = %.6g s: the %d sensor epochs before it are not replayed; "
                "the range noise differs from the batch runner's for seed %d",
                k_start * self.dt_s,
                epochs,
                self.options.seed,
            )
            return
        chunk = max(1, _DRAW_CHUNK // max(1, n * m))
        while epochs > 0:
            count = min(epochs, chunk)
            draw_sensor_epochs(self._rngs, count, n, m)
            draw_outlier_epochs(self._outlier_rng, count, n, m)
            epochs -= count

    def poll(self) -> int:
        """Process every step the received poses allow; returns how many."""
        self._accept_poses()
        poses = {s: h for s, h in self._history.items() if h}
        if not poses:
            return 0
        newest = {s: max(p.t_s for p in h) for s, h in poses.items()}
        latest = max(newest.values())
        if self.next_k is None:
            first = min(min(p.t_s for p in h) for h in poses.values())
            self.next_k = max(0, math.ceil(first / self.dt_s - 1e-9))
            # Epochs before the first pose are drawn and discarded so that epoch e always uses
            # the seed's e-th draws (as in the batch runner and the full simulator).
            self._skip_epochs(self.next_k)
        done = 0
        while not self.stop_event.is_set():
            t = self.next_k * self.dt_s
            if any(newest[s] < t - 1e-9 for s in poses) and latest < t + self.wait_s:
                break
            if latest < t - 1e-9:
                break
            self._step(self.next_k, t, poses)
            self.next_k += 1
            done += 1
        return done

    def _position(self, sysid: int, t: float, history: list[PoseMessage]) -> Any:
        """Interpolated position at t, or None (counted)."""
        try:
            p = interpolate_position(
                t,
                [h.t_s for h in history],
                [h.position_ned_m for h in history],
                [h.velocity_ned_mps for h in history],
                max_extrapolation_s=self.max_extrapolation_s,
            )
        except ValueError as exc:
            self._drop(sysid, "dropped_no_pose", f"no position at t = {t:.6g} s: {exc}")
            return None
        if p is None:
            self._count("dropped_no_pose")
        return p

    def _measure_and_publish(
        self, i: int, k: int, t: float, position: Any, vessels: tuple[Any, Any], draws: Any
    ) -> None:
        """Vehicle i's ranges at step k; anything the wire refuses is dropped and counted."""
        sysid = self.sysids[i]
        noise, uniform, outlier = draws
        try:
            with np.errstate(all="ignore"):  # an overflow is an inf range, left out below
                ranges = measure(
                    WorldState(
                        k=k,
                        t_s=t,
                        position_ned_m=position[None],
                        velocity_ned_mps=np.zeros((1, 3)),
                        rotation=np.eye(3)[None],
                        vessel_position_ned_m=vessels[0],
                        vessel_velocity_ned_mps=vessels[1],
                    ),
                    noise[i : i + 1],
                    uniform[i : i + 1],
                    [self.sensor],
                    outlier[i : i + 1],
                )[0]
        except ValueError as exc:
            self._drop(sysid, "dropped_range_bound", f"ranges at k = {k} not measured: {exc}")
            return
        publish_ranges_guarded(self.zenoh, self._drop, sysid, k, t, self.vessel_ids, ranges)

    def _step(self, k: int, t: float, poses: dict[int, list[PoseMessage]]) -> None:
        n, m = len(self.sysids), len(self.vessel_ids)
        vessel_p, vessel_v = self.track.state_at(k, t)
        positions = np.full((n, 3), np.nan)
        attitudes = np.zeros((n, 3))
        for s, history in poses.items():
            nearest = min(history, key=lambda h: abs(h.t_s - t))
            attitudes[s - 1] = nearest.attitude_rad
            p = self._position(s, t, history)
            if p is not None:
                positions[s - 1] = p
        known = np.all(np.isfinite(positions), axis=1)
        if is_measurement_step(k, self.dt_s, self.sensor.interval_s):
            noise, uniform = draw_sensor_epoch(self._rngs, n, m)
            draws = (noise, uniform, draw_outlier_epochs(self._outlier_rng, 1, n, m)[0])
            for i in np.flatnonzero(known):
                self._measure_and_publish(int(i), k, t, positions[i], (vessel_p, vessel_v), draws)
        record = {
            "t_s": round(t, 9),
            "k": k,
            "targets": [
                {
                    "id": vid,
                    "position_ned_m": vessel_p[j].tolist(),
                    "velocity_ned_mps": vessel_v[j].tolist(),
                }
                for j, vid in enumerate(self.vessel_ids)
            ],
            "vehicles": [
                {
                    "sysid": self.sysids[i],
                    "position_ned_m": positions[i].tolist(),
                    "attitude_rad": attitudes[i].tolist(),
                }
                for i in np.flatnonzero(known)
            ],
        }
        if self.recorder is not None:
            self.recorder.write(record)

    def done(self) -> bool:
        """The duration has been reached."""
        d = self.options.duration_s
        return d is not None and self.next_k is not None and self.next_k * self.dt_s > d + 1e-9

    def run(self) -> int:
        """Follow the fleet's poses until stopped (or the duration is reached)."""
        next_report = self._clock() + DROP_REPORT_S
        while not self.stop_event.is_set() and not self.done():
            if self.poll() == 0:
                self.stop_event.wait(0.005)
            if self._clock() >= next_report:
                next_report = self._clock() + DROP_REPORT_S
                self._report_drops()
        self._report_drops()
        return 0

    def close(self) -> None:
        """Flush records and close the Zenoh session (idempotent)."""
        if self.recorder is not None:
            self.recorder.close()
        self.zenoh.close()
