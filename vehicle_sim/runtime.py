"""The simulator's imperative shell: one loop that paces sim time, talks MAVLink and Zenoh.

Per step k (t = k·Δt, sim time):

1. messages that arrived since the last step are already handled (commands answered at once,
   setpoints stored and held);
2. every autopilot is advanced to t (timeouts, disarm delay, touchdown), its STATUSTEXTs sent;
3. the streams due at t go out on each link, from the world state at k;
4. ranges are measured at measurement steps (true positions at k, the seed's draws) and
   published with the truth; ``truth.jsonl`` gets a line;
5. lockstep: STEP k is published and the loop waits until every live companion acknowledged k
   and its setpoint has arrived;
6. each autopilot's demand is applied over Δt: the world moves to k+1.

With ``--speedup X`` steps start on wall deadlines k·Δt/X (a monotonic rate limiter that counts
overruns); incoming messages are handled while waiting for the next deadline.

This module is the step loop and its wiring. The parts it composes share one
:class:`~vehicle_sim.sim_state.SimState` (world, autopilots, links, counters), each in its own
module: :mod:`vehicle_sim.telemetry` (streams and requested messages),
:mod:`vehicle_sim.mavlink_handling` (commands, setpoints, parameters),
:mod:`vehicle_sim.lockstep` (the handshake with the companions). :class:`SimOptions` and
:class:`TargetsOnly` (``--targets-only``) are re-exported from :mod:`vehicle_sim.options` and
:mod:`vehicle_sim.targets_only`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from vehicle_sim.clock import RateLimiter
from vehicle_sim.core import autopilot as ap
from vehicle_sim.core.range_sensor import (
    RangeSensorParams,
    draw_outlier_epochs,
    draw_sensor_epoch,
    is_measurement_step,
    outlier_rng,
    sensor_rngs,
)
from vehicle_sim.core.world import (
    WorldConfig,
    WorldState,
    body_rates_between,
    build_world,
    demands_to_arrays,
    measure,
    step_world,
    truth_record,
)
from vehicle_sim.drops import DROP_REPORT_S, publish_ranges_guarded
from vehicle_sim.lockstep import Lockstep
from vehicle_sim.mavlink_endpoint import (
    COMPANION_DEFAULT_RATES_HZ,
    GCS_DEFAULT_RATES_HZ,
    Endpoint,
    EndpointConfig,
    Incoming,
    LinkKind,
    StreamSchedule,
)
from vehicle_sim.mavlink_handling import MessageHandler
from vehicle_sim.options import SimOptions
from vehicle_sim.sim_state import SimState, SimVehicle
from vehicle_sim.targets_only import TargetsOnly
from vehicle_sim.telemetry import Telemetry
from vehicle_sim.zenoh_side import TruthRecorder, ZenohSide

__all__ = ["SimOptions", "Simulator", "TargetsOnly"]  # the first and last re-exported

logger = logging.getLogger(__name__)

_EPOCH_REPEAT_S = 10.0
# Free running: the fraction of a step that setpoints have before the step is integrated.
_SETPOINT_WINDOW = 0.5
_MIN_SETPOINT_WINDOW_S = 0.005  # a companion answers in ~3 ms: no window at speedups above 10


class Simulator:
    """The running simulator: world + autopilots + MAVLink endpoint + Zenoh side.

    Parameters
    ----------
    options : SimOptions
    clock : callable
        Wall monotonic clock (tests and benchmarks may pass their own).
    """

    def __init__(self, options: SimOptions, clock: Callable[[], float] = time.monotonic) -> None:
        self.options = options
        self._clock = clock
        scenario = options.scenario
        n = options.vehicles
        self.dt_s = scenario.dt_s
        steps = scenario.steps
        if options.duration_s is not None:
            steps = max(steps, math.ceil(options.duration_s / self.dt_s))
        home = np.asarray(options.home_ned_m, dtype=np.float64)
        config, world = build_world(
            scenario,
            vehicles=n,
            vehicle_model=options.vehicle_model,
            airborne=options.start == "airborne",
            home_ned_m=home,
            vessel_rng=np.random.default_rng([options.seed, 2]),
            steps=steps,
            substeps=options.substeps,
        )
        self._sensor_rngs = sensor_rngs(options.seed)
        self._outlier_rng = outlier_rng(options.seed)  # own stream: noise draws unchanged
        self._scenario_sensor = scenario.sensor
        self._truth_due = False
        self.epoch_unix_s = scenario.epoch_unix_s
        endpoint_config = options.endpoint or EndpointConfig(vehicles=n)
        kinds: tuple[LinkKind, ...] = (
            ("companion", "gcs") if endpoint_config.link == "udp" else ("tcp",)
        )
        sensor, uni, mr = scenario.sensor, scenario.unicycle, scenario.multirotor
        vehicles: list[SimVehicle] = []
        for i in range(n):
            table = ap.make_parameter_table(
                sysid=i + 1,
                surge_limits_mps=(uni.u_min[0], uni.u_max[0]),
                rate_limits_rad_s=tuple((uni.u_min[j], uni.u_max[j]) for j in range(1, 4)),
                multirotor_time_constant_s=mr.time_constant_s,
                multirotor_max_horizontal_speed_mps=mr.max_horizontal_speed_mps,
                multirotor_max_vertical_speed_mps=mr.max_vertical_speed_mps,
                multirotor_max_acceleration_mps2=mr.max_acceleration_mps2,
                multirotor_max_yaw_rate_rad_s=mr.max_yaw_rate_rad_s,
                sensor_sigma_m=sensor.sigma_m,
                sensor_interval_s=sensor.interval_s,
                sensor_dropout_probability=sensor.dropout_probability,
                sensor_max_range_m=sensor.max_range_m,
                readiness_delay_s=options.readiness_delay_s,
            )
            schedules = {
                kind: StreamSchedule(
                    GCS_DEFAULT_RATES_HZ if kind == "gcs" else COMPANION_DEFAULT_RATES_HZ
                )
                for kind in kinds
            }
            vehicles.append(
                SimVehicle(
                    index=i,
                    sysid=i + 1,
                    state=ap.initial_state(airborne=options.start == "airborne"),
                    table=table,
                    schedules=schedules,
                )
            )
        self._sim = SimState(
            options=options,
            config=config,
            world=world,
            vehicles=vehicles,
            endpoint=Endpoint(endpoint_config),
            clock=clock,
        )
        self._telemetry = Telemetry(self._sim, epoch_unix_s=self.epoch_unix_s)
        self._handler = MessageHandler(self._sim, self._telemetry)
        self._lockstep = Lockstep(self._sim, self._pump)
        self.recorder: TruthRecorder | None = None
        try:
            if options.zenoh is not None:
                self._sim.zenoh = ZenohSide(
                    options.zenoh, fleet=scenario.fleet, sysids=self.config.sysids
                )
            if options.record_dir is not None:
                self.recorder = TruthRecorder(options.record_dir)
        except Exception:
            self.close()
            raise
        self._limiter: RateLimiter | None = None
        self._reported_drops = 0

    # ------------------------------------------------------------------ shared state

    @property
    def world(self) -> WorldState:
        """The world at the current step k."""
        return self._sim.world

    @property
    def config(self) -> WorldConfig:
        return self._sim.config

    @property
    def vehicles(self) -> list[SimVehicle]:
        return self._sim.vehicles

    @property
    def endpoint(self) -> Endpoint:
        return self._sim.endpoint

    @property
    def zenoh(self) -> ZenohSide | None:
        return self._sim.zenoh

    @property
    def counters(self) -> dict[str, int]:
        """Runtime counters (drops, setpoints, lockstep waits) by name."""
        return self._sim.counters

    @property
    def stop_event(self) -> threading.Event:
        """Set it (from any thread) to stop :meth:`run`."""
        return self._sim.stop_event

    def handle(self, messages: list[Incoming]) -> None:
        """Act on routed messages (commands answered at once, setpoints stored)."""
        self._handler.handle(messages)

    # ------------------------------------------------------------------ stepping

    def begin_step(self) -> None:
        """Phase A of step k: autopilots to t, telemetry, ranges, truth."""
        world = self.world
        k, t = world.k, world.t_s
        for vehicle in self.vehicles:
            state, texts = ap.update(
                vehicle.state,
                vehicle.table,
                t_s=t,
                position_local_ned_m=self._sim.local(vehicle.index),
            )
            vehicle.state = state
            self._sim.send_texts(vehicle.index, texts)
            vehicle.setpoint_seqs.clear()
        self._telemetry.send()
        if k % max(1, round(DROP_REPORT_S / self.dt_s)) == 0:
            self._report_drops()
        self._sense(k, t)
        if self.zenoh is not None and (
            k == 0 or k % max(1, round(_EPOCH_REPEAT_S / self.dt_s)) == 0
        ):
            self.zenoh.publish_epoch(k=k, t_s=t, epoch_unix_s=self.epoch_unix_s)

    def dropped(self) -> dict[str, int]:
        """Counts of dropped input by reason (endpoint, runtime and Zenoh side)."""
        counts = {k: v for k, v in self.endpoint.counters.items() if k.startswith("dropped")}
        counts.update({k: v for k, v in self.counters.items() if k.startswith("dropped")})
        if self.zenoh is not None:  # malformed Zenoh payloads (clock)
            counts.update(self.zenoh.rejected())
        return counts

    def _report_drops(self) -> None:
        counts = self.dropped()
        total = sum(counts.values())
        new = total - self._reported_drops
        if new <= 0:
            return
        self._reported_drops = total
        worst = max(counts, key=lambda key: counts[key]).removeprefix("dropped_")
        logger.warning("dropped %d bad messages (total %d): %s", new, total, counts)
        text = ap.StatusText(
            ap.Severity.WARNING, f"Dropped {new} bad msgs (total {total}, {worst})"
        )
        for vehicle in self.vehicles:
            self._sim.send_texts(vehicle.index, (text,))

    def _with_outliers(self, sensor: RangeSensorParams) -> RangeSensorParams:
        """The parameter table's sensor with the scenario's multipath outliers ([sensor])."""
        o = self._scenario_sensor
        return replace(sensor, outlier_probability=o.outlier_probability,
                       outlier_min_m=o.outlier_min_m, outlier_max_m=o.outlier_max_m)  # fmt: skip

    def _sense(self, k: int, t: float) -> None:
        sensors = [self._with_outliers(v.sensor()) for v in self.vehicles]
        measuring = np.array([is_measurement_step(k, self.dt_s, s.interval_s) for s in sensors])
        if measuring.any():
            n, m = self.config.vehicles, len(self.config.vessel_ids)
            noise, uniform = draw_sensor_epoch(self._sensor_rngs, n, m)
            outlier = draw_outlier_epochs(self._outlier_rng, 1, n, m)[0]
            ranges: Any
            try:
                with np.errstate(all="ignore"):  # an overflow is an inf range, left out below
                    ranges = measure(self.world, noise, uniform, sensors, outlier)
            except ValueError as exc:
                for i in np.flatnonzero(measuring):
                    self._sim.drop(self.config.sysids[i], "dropped_range_bound",
                                   f"ranges at k = {k} not measured: {exc}")  # fmt: skip
                ranges = None
            if self.zenoh is not None and ranges is not None:
                for i in np.flatnonzero(measuring):
                    self._publish_ranges(self.config.sysids[i], k, t, ranges[i])
            self._sim.count("range_epochs")
        self._truth_due = True  # sent at the start of end_step: off the companions' busy moment

    def _publish_ranges(self, sysid: int, k: int, t: float, ranges: Any) -> None:
        """One vehicle's ranges; a range the wire cannot carry is dropped, never raised."""
        assert self.zenoh is not None
        publish_ranges_guarded(
            self.zenoh, self._sim.drop, sysid, k, t, self.config.vessel_ids, ranges
        )

    def _emit_truth(self) -> None:
        """Truth of step k (world still at t_k): published and recorded once per step."""
        if not self._truth_due:
            return
        self._truth_due = False
        k, t = self.world.k, self.world.t_s
        attitude = self.world.attitude_rad
        if self.zenoh is not None:
            self.zenoh.publish_truth(
                k=k,
                t_s=t,
                target_ids=self.config.vessel_ids,
                target_position_ned_m=self.world.vessel_position_ned_m,
                target_velocity_ned_mps=self.world.vessel_velocity_ned_mps,
                vehicle_position_ned_m=self.world.position_ned_m,
                vehicle_attitude_rad=attitude,
            )
        if self.recorder is not None:
            self.recorder.write(truth_record(self.world, self.config))

    def end_step(self) -> None:
        """Phase B: apply every vehicle's demand over Δt (world k → k+1)."""
        self._emit_truth()
        demands = [
            ap.demand(
                v.state,
                v.table,
                position_local_ned_m=self._sim.local(v.index),
                yaw_rad=self._sim.yaw(v.index),
            )
            for v in self.vehicles
        ]
        previous = self.world.rotation
        self._sim.world = step_world(
            self.world,
            self.config,
            demands_to_arrays(demands),
            limits=[v.limits() for v in self.vehicles],
            multirotor=[v.multirotor() for v in self.vehicles],
        )
        self._sim.body_rates = body_rates_between(previous, self.world.rotation, self.dt_s)

    def _setpoint_window(self, started: float, period_s: float) -> float:
        """Free running: take setpoints for a part of the step before integrating it.

        A real autopilot applies a setpoint when it arrives; integrating right after sending
        the telemetry would apply the companions' answer to it only one step later. Waiting
        :data:`_SETPOINT_WINDOW` of the period (the companions answer in a few ms) applies it
        within the step, and keeps the simulator's own work out of the companions' busiest
        moment. Returns the wall seconds spent waiting.
        """
        window = _SETPOINT_WINDOW * period_s
        if window < _MIN_SETPOINT_WINDOW_S:
            return 0.0  # too fast for companions to answer within the step anyway
        until = started + window
        t0 = self._clock()
        while not self.stop_event.is_set():
            remaining = until - self._clock()
            if remaining <= 0:
                break
            self._pump(min(remaining, 0.05))
        return self._clock() - t0

    def _pump(self, timeout_s: float) -> None:
        self._sim.polls += 1
        if self.zenoh is None:
            self.endpoint.wait(timeout_s)
        else:
            self.endpoint.wait(timeout_s, also=(self.zenoh.waker.fileno(),))
            self.zenoh.waker.drain()
        self.handle(self.endpoint.poll())

    # ------------------------------------------------------------------ loop

    def done(self) -> bool:
        """The duration has been reached (phase A of the last step done)."""
        d = self.options.duration_s
        return d is not None and self.world.t_s >= d - 1e-9

    def run(self) -> int:
        """Run until the duration is reached or :attr:`stop_event` is set; returns 0."""
        lockstep = self.options.lockstep and self.zenoh is not None
        if lockstep:
            self._lockstep.wait_companions()
        limiter = None if lockstep else RateLimiter(self.dt_s / self.options.speedup, self._clock)
        self._limiter = limiter
        while not self.stop_event.is_set():
            if limiter is not None:
                while not self.stop_event.is_set():
                    remaining = limiter.remaining_s()
                    if remaining <= 0:
                        break
                    self._pump(min(remaining, 0.05))
                limiter.start_step()
            self.handle(self.endpoint.poll())
            started = self._clock()
            self.begin_step()
            if self.done():
                self._emit_truth()
                break
            waited = 0.0
            if lockstep:
                assert self.zenoh is not None
                self.zenoh.publish_step(k=self.world.k, t_s=self.world.t_s)
                self._lockstep.wait_acks(self.world.k, self.world.t_s)
            elif limiter is not None:
                waited = self._setpoint_window(started, limiter.period_s)
            self.end_step()
            if limiter is not None:
                limiter.end_step(waited_s=waited)
                busy = self._clock() - started - waited
                self._sim.busy_fraction = (
                    0.9 * self._sim.busy_fraction + 0.1 * busy / limiter.period_s
                )
        return 0

    @property
    def limiter(self) -> RateLimiter | None:
        """The pacing limiter (None in lockstep)."""
        return self._limiter

    def close(self) -> None:
        """Flush records, close sockets and the Zenoh session (idempotent)."""
        if self.recorder is not None:
            self.recorder.close()
        self.endpoint.close()
        if self._sim.zenoh is not None:
            try:
                self._sim.zenoh.close()
            except Exception as exc:  # closing must not mask the reason we stop
                logger.warning("zenoh close: %s", exc)
            self._sim.zenoh = None
